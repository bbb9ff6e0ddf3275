"""`eventsae serve` against hostile, broken and unlucky clients (the server part of the fault catalogue,
docs/reliability.md): bounded work and memory per request and connection, decoding that cannot stall other
clients, the per-step change limit across errors, deadlines, episodes, reconnects and restarts, one connection per
arm, idle sockets that cannot lock a robot out, shadow mode that reports what live mode would send, a failed write
answered as a failure, and strict control types. Every server here starts through start_server on its default
loopback address."""

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from serve_helpers import (
    SITE,
    Client,
    Scripted,
    aligned_sae,
    config,
    control_key,
    obs_msg,
    plain_chunk,
    scripted_msg,
)
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from eventsae.serve import BackgroundServer
from eventsae.serve.client import ServeClient
from eventsae.serve.control import send_control
from eventsae.serve.steplog import StepLog

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")


def lines(srv, kind: str | None = None) -> list[dict]:
    rows = [json.loads(x) for x in srv.server.layout.serve_requests.read_text().splitlines()]
    return [r for r in rows if kind is None or r.get("kind") == kind]


def _loopback(srv) -> None:
    assert {s.getsockname()[0] for s in srv.server.sockets} == {"127.0.0.1"}


# -- bounded work and memory per request ----------------------------------------------------------


def test_a_step_jump_beyond_the_last_chunk_is_refused(serve, token_vla):
    """`step` 0 then `step` 200000 made the episode hold 200,001 rows, each with a copy of the image (1.25 -> 5.67
    GB); the jump is refused naming the largest step the arm can be at, and the episode keeps its one row."""
    srv = serve(token_vla)
    _loopback(srv)
    client = Client(srv.uri)
    client.infer(obs_msg(0, step=0))
    with pytest.raises(RuntimeError, match=r"'step': 2000 is 2000 steps after .* at step 1 at most"):
        client.infer(obs_msg(1, step=2000))
    client.infer(obs_msg(1, step=1))  # the step the arm is at is fine
    with pytest.raises(RuntimeError, match=r"'step': expected an integer in \[0, 1073741824\)"):
        client.infer(obs_msg(2, step=2**40))  # accepted up to 2^62 before
    assert client.infer({"eventsae": {"op": "end_episode"}}) == {"ok": True, "episode": 0}
    from eventsae.rollouts import Rollouts

    assert Rollouts.open(srv.server.layout.root).steps([0])["t"].tolist() == [0, 1]


def test_a_flow_chunk_allows_its_length_and_a_new_episode_any_step(serve, flow_vla):
    srv = serve(flow_vla)
    client = Client(srv.uri)
    client.infer(obs_msg(0, step=10))
    client.infer(obs_msg(1, step=14))  # the chunk has 4 actions: the arm can be 4 steps on
    with pytest.raises(RuntimeError, match="at step 18 at most"):
        client.infer(obs_msg(2, step=19))
    assert client.infer(obs_msg(3, step=5000, episode=7))["episode"] == 1  # another episode starts anywhere


def test_paths_are_kept_compactly_and_an_episode_is_cut_at_its_byte_bound(serve, flow_vla):
    """ee_path was kept as float64 for all its (up to 10,000) steps until the episode ended (about 300 KB a
    request); it is kept as float32 for the steps it covers, and an episode past max_episode_mb is cut."""
    srv = serve(flow_vla, max_episode_mb=0.2)
    client = Client(srv.uri)
    client.infer(obs_msg(0, step=0))
    path = np.random.default_rng(0).normal(size=(10_000, 3))
    client.infer(obs_msg(1, step=3, ee_path=path, gripper_path=np.ones(10_000)))
    entry = srv.call(lambda: srv.server.steplog.open[0].entries[-1])
    assert entry.parsed.ee_path.dtype == np.float32 and entry.parsed.ee_path.shape == (2, 3)
    np.testing.assert_allclose(entry.parsed.ee_path, path[:2], rtol=1e-6)
    assert entry.parsed.gripper_path.shape == (2,) and entry.nbytes < 20_000
    episodes = {client.infer(obs_msg(k, step=3 * k))["episode"] for k in range(2, 30)}
    assert len(episodes) >= 2  # 64x64 images of 12 KB: cut after about 0.2 MB
    assert all(ep.nbytes <= 0.2 * 2**20 + 20_000 for ep in srv.call(lambda: list(srv.server.steplog.open.values())))


def test_a_frame_of_empty_maps_does_not_stall_another_client(serve, token_vla):
    """A 7.6 MiB frame of empty maps took 2.1 s to decode on the event loop, and another client got `deadline
    exceeded`; the decoder stops at its container budget, and the other client is answered as usual."""
    srv = serve(token_vla, max_frame_bytes=16 * 2**20)
    good = Client(srv.uri)
    good.infer(obs_msg(0))  # warm
    frame = b"\xdd" + (60_000).to_bytes(4, "big") + b"\x80" * 60_000  # an array of 60,000 empty maps...
    frame = b"\xdd" + (250).to_bytes(4, "big") + frame * 250  # ... 250 times: 15 MiB of maps
    assert len(frame) > 14 * 2**20
    out: dict = {}

    def hostile():
        with connect(srv.uri, max_size=None) as ws:
            ws.recv()
            ws.send(frame)
            out["sent"] = time.perf_counter()
            out["reply"] = ws.recv(timeout=60)
            out["hostile_s"] = time.perf_counter() - out["sent"]

    th = threading.Thread(target=hostile)
    th.start()
    deadline = time.time() + 30
    while "sent" not in out and time.time() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)  # the frame is in; the old server was decoding it on its event loop now
    t0 = time.perf_counter()
    answer = good.infer(obs_msg(1, step=1))
    good_s = time.perf_counter() - t0
    th.join(60)
    assert good_s < 1.0 and out["hostile_s"] < 1.0, (good_s, out["hostile_s"])
    assert answer["governor"]["status"] == "ok"
    assert isinstance(out["reply"], str) and "more than 20000 arrays and maps" in out["reply"]


# -- the per-step change limit from the last action sent ------------------------------------------

GOV = {"action_low": -1.0, "action_high": 1.0, "max_delta": 0.5, "deadline_s": 0.4}


def _between(a, b, d=0.5):
    return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max()) <= d + 1e-6


@pytest.mark.parametrize("between", ["deadline", "forward error", "bad frame", "refused step", "new episode key",
                                     "end_episode", "reconnect"])
def test_the_change_limit_runs_from_the_last_action_sent(serve, token_vla, between):
    """-1 at t0, then `between`, then +1: the old server limited +1 from the episode's last entry, so a deadline or
    an error at t1 (no chunk) and +1 at t2, a new episode or a reconnect let the arm jump by 2 against max_delta
    0.5. (A malformed frame in between was already harmless: it is a guard here.)"""
    srv = serve(Scripted(token_vla), governor=GOV)
    client = Client(srv.uri)
    first = client.infer(scripted_msg(-1.0, step=0, episode=1))["actions"]
    assert first.tolist() == [[-1.0] * 4]
    step, extra = 1, {"episode": 1}
    if between == "deadline":
        with pytest.raises(RuntimeError, match="deadline exceeded"):
            client.infer(scripted_msg(1.0, delay=0.8, step=1, episode=1))
        time.sleep(0.6)  # the late chunk comes and is dropped
        step = 2  # the client counts the step it held
    elif between == "forward error":
        with pytest.raises(RuntimeError, match="policy forward failed"):
            client.infer(scripted_msg(1.0, fail=True, step=1, episode=1))
        step = 2
    elif between == "bad frame":
        client._ws.send(b"\xc1")
        assert client._ws.recv(timeout=5).startswith("error: malformed frame")
    elif between == "refused step":
        with pytest.raises(RuntimeError, match="at most"):
            client.infer(scripted_msg(1.0, step=50, episode=1))
    elif between == "new episode key":
        step, extra = 0, {"episode": 2}
    elif between == "end_episode":
        client.infer({"eventsae": {"op": "end_episode"}})
        step, extra = 0, {"episode": 2}
    else:
        client._ws.close()
        client = Client(srv.uri)
        step, extra = 0, {"episode": 1}
    out = client.infer(scripted_msg(1.0, step=step, **extra))
    assert out["actions"].tolist() == [[-0.5] * 4], out["actions"]
    assert out["governor"]["actions_rate_limited"] == 4


def test_a_flow_chunk_starts_from_where_the_arm_is_in_the_previous_chunk(serve, token_vla):
    srv = serve(Scripted(token_vla, horizon=4), governor=GOV)
    client = Client(srv.uri)
    a = client.infer(scripted_msg(0.0, ramp=0.25, step=0))["actions"][:, 0]
    assert a.tolist() == [0.0, 0.25, 0.5, 0.75]
    b = client.infer(scripted_msg(-1.0, step=2))["actions"][:, 0]  # two actions run: the arm is at 0.25
    assert b.tolist() == [-0.25, -0.75, -1.0, -1.0]
    c = client.infer(scripted_msg(1.0, step=2))["actions"][:, 0]  # a retry of t=2: the arm is still at 0.25
    assert c.tolist() == [0.75, 1.0, 1.0, 1.0]
    d = client.infer(scripted_msg(-1.0, episode=5, step=0))["actions"][:, 0]  # a new episode: at the chunk's end
    assert d.tolist() == [0.5, 0.0, -0.5, -1.0]


def test_the_change_limit_holds_across_a_restart_on_the_same_run(tmp_path, token_vla):
    cfg = config(tmp_path, governor=GOV)
    with BackgroundServer(cfg, policy=Scripted(token_vla), saes={}) as srv:
        Client(srv.uri).infer(scripted_msg(-1.0, step=0))
    with BackgroundServer(cfg, policy=Scripted(token_vla), saes={}) as srv:
        out = Client(srv.uri).infer(scripted_msg(1.0, step=0))
    assert out["actions"].tolist() == [[-0.5] * 4]


def test_one_connection_drives_an_arm_and_others_cannot_pull_it(serve, token_vla):
    """A second keyless client gets an arm of its own (its +1 does not pull the robot's actions), and an arm named
    by `robot` is refused to a second connection while the first is open (a guard on the design of the fix above,
    not a case of the old server, which limited per episode)."""
    srv = serve(Scripted(token_vla), governor=GOV)
    robot, other = Client(srv.uri), Client(srv.uri)
    assert robot.infer(scripted_msg(-1.0, step=0))["actions"].tolist() == [[-1.0] * 4]
    # the other arm starts from the default arm's last action, and ramps on its own
    assert [other.infer(scripted_msg(1.0, step=t))["actions"][0, 0] for t in range(4)] == [-0.5, 0.0, 0.5, 1.0]
    assert robot.infer(scripted_msg(-1.0, step=1))["actions"].tolist() == [[-1.0] * 4]
    arm1 = Client(srv.uri)
    arm1.infer(scripted_msg(0.0, robot="arm1"))
    intruder = Client(srv.uri)
    with pytest.raises(RuntimeError, match="'arm1' is driven by another open connection"):
        intruder.infer(scripted_msg(1.0, robot="arm1"))
    with pytest.raises(RuntimeError, match="this connection drives 'robot:arm1'"):
        arm1.infer(scripted_msg(1.0, robot="arm2"))
    arm1._ws.close()
    time.sleep(0.2)
    assert intruder.infer(scripted_msg(1.0, robot="arm1"))["actions"].tolist() == [[0.5] * 4]  # from arm1's 0.0


# -- connections ------------------------------------------------------------------------------------


def test_an_idle_connection_is_closed(serve, token_vla):
    srv = serve(token_vla, idle_timeout_s=0.5)
    client = ServeClient(srv.uri)
    client.infer(obs_msg(0))
    time.sleep(1.0)
    with pytest.raises(ConnectionClosed) as exc:
        client.infer(obs_msg(1))
    assert exc.value.rcvd is not None and exc.value.rcvd.code == 1001 and "idle" in exc.value.rcvd.reason
    assert any("idle timeout" in (r.get("error") or "") for r in lines(srv, "connection"))


def test_idle_sockets_cannot_lock_the_robot_out(serve, token_vla):
    """16 idle sockets from any local process got every later connection a 503; at the limit the connection idle
    longest is closed to admit the new one, and busy ones are not."""
    srv = serve(token_vla, max_connections=3)
    idle = [connect(srv.uri, max_size=None) for _ in range(3)]
    for ws in idle:
        ws.recv()
    time.sleep(5.2)  # evict_idle_s: 5 s by default
    robot = Client(srv.uri)
    np.testing.assert_array_equal(robot.infer(obs_msg(0))["actions"], plain_chunk(token_vla, obs_msg(0), 0))
    with pytest.raises(ConnectionClosed):
        idle[0].recv(timeout=5)
    assert srv.server.evicted == 1
    for ws in idle:
        ws.close()


def test_the_per_client_limit_refuses_a_client_whose_connections_are_all_in_use(serve, token_vla):
    srv = serve(token_vla, max_connections=8, max_connections_per_client=2, evict_idle_s=60)
    held = [Client(srv.uri), Client(srv.uri)]
    with pytest.raises(InvalidStatus) as exc:
        Client(srv.uri)
    assert exc.value.response.status_code == 503
    held[0]._ws.close()
    time.sleep(0.2)
    Client(srv.uri).infer(obs_msg(0))


# -- shadow mode ------------------------------------------------------------------------------------


@pytest.mark.parametrize("gain, edit, rho_max", [(0.9, {"alpha": 0.0}, 0.5),
                                                  (0.4, {"alpha": 2.0, "mode": "steer"}, 1.4)])
def test_shadow_mode_reports_a_refused_edit_as_refused(serve, token_vla, gain, edit, rho_max):
    """Shadow mode said max_abs_diff 0.0 for an edit live mode refuses (a zero-out at rho 0.9), and gave a partly
    edited chunk for a steering edit live mode refuses (rho 1.81 in some of the token-VLA's forward calls, -0.082
    where live mode sends -0.035); it reports live mode's status and reasons, and its edited_actions are the chunk
    live mode sends (the unedited one here)."""
    msg = obs_msg(0)
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, msg, gain)}, governor={"rho_max": rho_max})
    client = Client(srv.uri)
    spec = {"op": "set", "site": SITE, "features": [0], **edit}
    send_control(srv.uri, {**spec, "shadow": True}, api_key=control_key(srv))
    out = client.infer({**msg, "step": 0})
    assert out["governor"]["status"] == "shadow"
    np.testing.assert_array_equal(out["shadow"]["edited_actions"], out["actions"])
    assert out["shadow"]["status"] == "edit_refused" and f"rho_max={rho_max}" in out["shadow"]["reasons"][0]
    send_control(srv.uri, spec, api_key=control_key(srv))
    live = client.infer({**msg, "step": 0})
    assert live["governor"]["status"] == "edit_refused"
    np.testing.assert_array_equal(live["actions"], out["shadow"]["edited_actions"])


def test_shadow_edited_actions_are_what_live_mode_sends_within_the_limits(serve, token_vla):
    """edited_actions skipped the action limits (here the steered chunk starts at -0.082, under an action_low of
    -0.05); they go through the governor from the same arm position, so the live answer to the same step is exactly
    them (switched immediately; a blend reaches them over the next steps)."""
    msg = obs_msg(0)
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, msg, 0.4)}, edit_switch="immediate",
                governor={"action_low": -0.05, "max_delta": 0.01, "rho_max": 1.0})
    client = Client(srv.uri)
    first = client.infer({**msg, "step": 0})["actions"]
    np.testing.assert_array_equal(first, plain_chunk(token_vla, msg, 0))  # inside the limits: unchanged
    steer = {"op": "set", "site": SITE, "features": [0], "alpha": 0.8, "mode": "steer"}  # max rho 0.76
    send_control(srv.uri, {**steer, "shadow": True}, api_key=control_key(srv))
    shadow = client.infer({**msg, "step": 1})
    edited = shadow["shadow"]["edited_actions"]
    assert edited.min() >= -0.05 - 1e-6
    assert np.abs(edited - first).max() <= 0.01 + 1e-6  # the change limit from the arm's position
    assert shadow["shadow"]["status"] == "edited" and shadow["shadow"]["max_abs_diff"] > 0
    send_control(srv.uri, steer, api_key=control_key(srv))
    live = client.infer({**msg, "step": 1})  # a retry of step 1: the arm is where the shadow chunk started
    assert live["governor"]["status"] == "edited"
    np.testing.assert_array_equal(live["actions"], edited)


# -- writes, control types, restarts ----------------------------------------------------------------


def test_a_failed_write_at_end_episode_is_answered_as_a_failure(serve, token_vla, monkeypatch):
    """A full disk at end_episode answered {'ok': True, 'episode': -1} and dropped the episode; it is an error
    naming the cause, the episode is kept, and end_episode again writes it once there is room."""
    srv = serve(token_vla)
    client = Client(srv.uri)
    client.infer(obs_msg(0, step=0))
    client.infer(obs_msg(1, step=1))
    real = StepLog.write

    def full(self, ep, end=None):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(StepLog, "write", full)
    with pytest.raises(RuntimeError, match=r"episode 0 could not be written .*No space left on device.*again"):
        client.infer({"eventsae": {"op": "end_episode", "success": True}})
    monkeypatch.setattr(StepLog, "write", real)
    assert client.infer({"eventsae": {"op": "end_episode", "success": True}}) == {"ok": True, "episode": 0}
    from eventsae.rollouts import Rollouts

    steps = Rollouts.open(srv.server.layout.root).steps([0])
    assert steps["t"].tolist() == [0, 1] and steps["success"].tolist() == [False, True]
    assert [r["status"] for r in lines(srv, "episode")] == ["write_failed"]


@pytest.mark.parametrize("body, match", [
    ({"op": "set", "site": SITE, "features": [True]}, "features.0"),
    ({"op": "set", "site": SITE, "features": [0], "alpha": "1e3"}, "alpha"),
    ({"op": "set", "site": SITE, "features": [0], "shadow": "yes"}, "shadow"),
    ({"op": "set", "site": SITE, "features": [0.0]}, "features.0"),
    ({"op": "set", "site": SITE, "features": [0], "token_kind": 3}, "token_kind"),
    ({"op": "status", "site": SITE}, "'status' takes no fields"),
    ({"op": "off", "colour": 1}, "'off' takes no fields"),
])
def test_control_messages_have_strict_types(serve, token_vla, body, match):
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, obs_msg(0), 0.4)})
    keyed = Client(srv.uri, api_key=control_key(srv))
    with pytest.raises(RuntimeError, match=match):
        keyed.infer({"eventsae": body})
    # `eventsae intervene`'s path: one "refused the message" line, not the server's "error: " twice
    with pytest.raises(ValueError, match=rf"refused the message: (?!error:).*{match}") as refused:
        send_control(srv.uri, body, api_key=control_key(srv))
    assert str(refused.value).count("error:") == 0
    assert srv.server.control.current.id == 0
    with pytest.raises(RuntimeError, match="alone"):
        keyed.infer({"eventsae": {"op": "status"}, "image": 1})
    for bad in ({"ee_path": [["a", "b", "c"]]}, {"ee_path": [[1.0, 2.0], [3.0]]}, {"executed": True}):
        with pytest.raises(RuntimeError, match="end_episode: '(ee_path|executed)'"):
            keyed.infer({"eventsae": {"op": "end_episode", **bad}})
    assert keyed.infer({"eventsae": {"op": "end_episode", "executed": np.int64(1), "success": np.bool_(True)}})["ok"]
    # numpy values a client may send are what they hold
    out = keyed.infer({"eventsae": {"op": "set", "site": SITE, "features": np.array([0, 1]), "alpha": np.float32(0.5),
                                    "shadow": np.bool_(True)}})
    assert out["intervention"]["spec"]["features"] == [0, 1] and out["intervention"]["spec"]["shadow"] is True


def _start(run, *extra):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("EVENTSAE_API_KEY", None)
    proc = subprocess.Popen([sys.executable, "-m", "eventsae.cli", "serve", "--run", str(run), "--port", "0", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline() if proc.stdout else ""
    assert line.startswith("serving token-vla on ws://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() else "")
    return proc, f"ws://127.0.0.1:{int(line.split('ws://127.0.0.1:')[1].split()[0])}"


def test_ids_episodes_and_key_survive_a_kill_and_restart(tmp_path):
    """After `kill -9` and a restart on the same run, episode, request, connection and intervention ids restarted
    (two "episode 0" in requests.jsonl, id 1 mapped to two specs), the open episode was lost without a trace and a
    new api_key was written; the ids continue, the lost episode is marked incomplete, and the key is kept."""
    run = tmp_path / "run"
    proc, uri = _start(run)
    try:
        key = (run / "serve" / "api_key").read_text().strip()
        client = ServeClient(uri)
        client.infer(obs_msg(0, step=0))
        client.infer({"eventsae": {"op": "end_episode"}})
        client.infer(obs_msg(1, step=0))  # episode 1, open when the server is killed
        client.infer(obs_msg(2, step=1))
        send_control(uri, {"op": "off"}, api_key=key)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    with open(run / "serve" / "requests.jsonl", "a") as fh:
        fh.write('{"time": 1, "kind": "infer", "connec')  # a line cut off by the kill
    before = [json.loads(x) for x in (run / "serve" / "requests.jsonl").read_text().splitlines()[:-1]]
    proc, uri = _start(run)
    try:
        assert (run / "serve" / "api_key").read_text().strip() == key
        assert oct((run / "serve" / "api_key").stat().st_mode & 0o777) == "0o600"
        client = ServeClient(uri)
        out = client.infer(obs_msg(3, step=0))
        assert out["episode"] == 2 and out["request_id"] == 3 and out["intervention_id"] == 2
        assert send_control(uri, {"op": "status"}, api_key=key)["intervention_id"] == 2  # the old key still works
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
    text = (run / "serve" / "requests.jsonl").read_text().splitlines()
    after = [json.loads(x) for x in text[len(before) + 1:]]  # the cut line stays as it was, on its own
    assert text[len(before)] == '{"time": 1, "kind": "infer", "connec'
    old_conn = {r["connection"] for r in before if "connection" in r}
    assert not old_conn & {r["connection"] for r in after if "connection" in r}
    marked = [r for r in after if r.get("kind") == "episode"]
    assert [(r["episode"], r["status"]) for r in marked] == [(1, "incomplete")]
    ids = [json.loads(x)["id"] for x in (run / "serve" / "interventions.jsonl").read_text().splitlines()]
    assert ids == [0, 1, 2]
    assert sorted(p.name for p in (run / "rollouts" / "episodes").iterdir()) == ["episode_000000.parquet",
                                                                                "episode_000002.parquet"]


def test_the_project_client_fails_fast_without_a_server():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(OSError):
        ServeClient("127.0.0.1", port, open_timeout=2)
    assert time.perf_counter() - t0 < 5


def test_a_generated_key_is_kept_across_restarts_unless_others_could_read_it(tmp_path, token_vla):
    cfg = config(tmp_path)
    keys = []
    for mode in (None, None, 0o644):
        if mode is not None:
            os.chmod(tmp_path / "run" / "serve" / "api_key", mode)
        with BackgroundServer(cfg, policy=token_vla, saes={}) as srv:
            keys.append(control_key(srv))
            assert (srv.server.layout.serve_api_key.stat().st_mode & 0o777) == 0o600
    assert keys[0] == keys[1] != keys[2]
