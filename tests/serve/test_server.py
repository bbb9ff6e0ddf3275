"""`eventsae serve` driven by the real openpi-client: round trips, errors, non-blocking inference, batching,
live interventions, the governor (bound, shadow mode, fail-closed, watchdog) and the per-step log."""

import json
import math
import threading
import time

import numpy as np
import pytest
from serve_helpers import SITE, Client, Slow, aligned_sae, config, control_key, obs_msg, plain_chunk, served_seed
from websockets.sync.client import connect

from eventsae.rollouts import Rollouts
from eventsae.serve import BackgroundServer
from eventsae.serve.control import send_control

# openpi_client 0.1.2 opens its connection outside a context manager, which websockets >= 14 warns about
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")


def lines(srv, kind: str | None = None) -> list[dict]:
    rows = [json.loads(line) for line in srv.server.layout.serve_requests.read_text().splitlines()]
    return [r for r in rows if kind is None or r.get("kind") == kind]


def test_round_trip_actions_and_metadata_token_and_flow(serve, token_vla, flow_vla):
    srv = serve(token_vla)
    client = Client(srv.uri)
    meta = client.get_server_metadata()
    assert meta["protocol"] == "eventsae-serve/1" and meta["policy"] == "token-vla-default" and meta["action_horizon"] == 1
    assert meta["governor"]["rho_max"] == 0.5 and meta["intervention_id"] == 0
    msg = obs_msg(0)
    out = client.infer(msg)
    assert out["actions"].shape == (1, 4) and out["actions"].dtype == np.float32
    np.testing.assert_array_equal(out["actions"], plain_chunk(token_vla, msg, 0))
    assert out["intervention_id"] == 0 and out["t"] == 0 and out["governor"]["status"] == "ok"
    assert out["server_timing"]["batch_size"] == 1 and out["server_timing"]["infer_ms"] > 0

    fsrv = serve(flow_vla)
    fclient = Client(fsrv.uri)
    assert fclient.get_server_metadata()["action_horizon"] == 4
    chunk = fclient.infer(obs_msg(1, seed=7, step=8))["actions"]
    assert chunk.shape == (4, 4)
    np.testing.assert_array_equal(chunk, plain_chunk(flow_vla, obs_msg(1), served_seed(7, 8)))


@pytest.mark.parametrize("bad, match", [
    ({"prompt": None}, "prompt"),
    ({"image": np.zeros((32, 32, 4), np.uint8)}, "image"),
    ({"image": np.zeros((64, 64, 3), np.float32)}, "image"),
    ({"proprio": np.array([np.nan, 0, 0, 1], np.float32)}, "NaN"),
    ({"goal_pos": np.zeros(2, np.float32)}, "goal_pos"),
    ({"colour": 1}, "unknown observation keys"),
    ({"step": -3}, "step"),
])
def test_bad_observations_get_an_error_and_the_connection_goes_on(serve, token_vla, bad, match):
    srv = serve(token_vla)
    client = Client(srv.uri)
    msg = {k: v for k, v in {**obs_msg(0), **bad}.items() if v is not None}
    with pytest.raises(RuntimeError, match=match):
        client.infer(msg)
    np.testing.assert_array_equal(client.infer(obs_msg(0))["actions"], plain_chunk(token_vla, obs_msg(0), 0))
    assert lines(srv, "infer")[0]["status"] == "rejected"


def test_inference_does_not_block_metadata_or_pings(serve, token_vla):
    srv = serve(Slow(token_vla, 1.5), governor={"deadline_s": 10})
    client = Client(srv.uri)
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("out", client.infer(obs_msg(0))))
    t0 = time.perf_counter()
    worker.start()
    time.sleep(0.2)
    with connect(srv.uri, compression=None, max_size=None) as other:
        meta_at = time.perf_counter() - t0
        assert isinstance(other.recv(timeout=1.0), bytes)
        other.ping().wait(1.0)
        pong_at = time.perf_counter() - t0
    worker.join(10)
    done_at = time.perf_counter() - t0
    assert meta_at < 1.0 and pong_at < 1.2 < done_at, (meta_at, pong_at, done_at)
    assert result["out"]["actions"].shape == (1, 4)


def test_requests_arriving_together_are_batched(serve, token_vla):
    srv = serve(Slow(token_vla, 0.3), governor={"deadline_s": 20})
    clients = [Client(srv.uri) for _ in range(4)]
    outs: dict[int, dict] = {}

    def run(i):
        outs[i] = clients[i].infer(obs_msg(10 + i))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(20)
    sizes = [outs[i]["server_timing"]["batch_size"] for i in range(4)]
    assert max(sizes) >= 2, sizes
    for i in range(4):  # a row's chunk does not depend on the batch it ran in
        np.testing.assert_array_equal(outs[i]["actions"], plain_chunk(token_vla, obs_msg(10 + i), 0))


def test_watchdog_sends_an_error_never_a_stale_chunk(serve, token_vla):
    slow = Slow(token_vla, 0.8)
    srv = serve(slow, governor={"deadline_s": 0.3})
    client = Client(srv.uri)
    with pytest.raises(RuntimeError, match="deadline exceeded"):
        client.infer(obs_msg(0, step=0))
    slow.delay = 0.0
    time.sleep(0.8)  # the late chunk of the first request is computed meanwhile, and must be dropped
    out = client.infer(obs_msg(5, step=1))
    assert out["t"] == 1
    np.testing.assert_array_equal(out["actions"], plain_chunk(token_vla, obs_msg(5), 0))
    assert [r["status"] for r in lines(srv, "infer")] == ["deadline", "ok"]


def _set(srv, **spec) -> dict:
    return send_control(srv.uri, {"op": "set", "site": SITE, "features": [0], "alpha": 0.0, **spec},
                        api_key=control_key(srv))


def test_live_zero_out_switched_on_and_off(serve, token_vla):
    msg = obs_msg(0)
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, msg, 0.4)})
    client = Client(srv.uri)
    base = plain_chunk(token_vla, msg, 0)
    assert client.infer(msg)["intervention_id"] == 0
    assert _set(srv)["intervention_id"] == 1
    on = client.infer(msg)
    assert on["intervention_id"] == 1 and on["governor"]["status"] == "edited"
    assert on["governor"]["max_rho"] == pytest.approx(0.4, abs=1e-3)
    assert not np.array_equal(on["actions"], base)
    assert send_control(srv.uri, {"op": "off"}, api_key=control_key(srv))["intervention_id"] == 2
    off = client.infer(msg)
    assert off["intervention_id"] == 2 and off["governor"]["status"] == "ok"
    np.testing.assert_array_equal(off["actions"], base)
    assert [r["intervention_id"] for r in lines(srv, "infer")] == [0, 1, 2]
    ids = [json.loads(x)["id"] for x in srv.server.layout.serve_interventions.read_text().splitlines()]
    assert ids == [0, 1, 2]


@pytest.mark.parametrize("bound", ["refuse", "clip"])
def test_edits_over_rho_max_are_refused_or_clipped(serve, token_vla, bound):
    msg = obs_msg(0)
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, msg, 0.9)}, governor={"edit_bound": bound})
    client = Client(srv.uri)
    base = plain_chunk(token_vla, msg, 0)
    _set(srv)
    out = client.infer(msg)
    assert out["governor"]["max_rho"] == pytest.approx(0.9, abs=1e-3)
    if bound == "refuse":
        assert out["governor"]["status"] == "edit_refused" and "rho_max=0.5" in out["governor"]["reasons"][0]
        np.testing.assert_array_equal(out["actions"], base)
    else:
        assert out["governor"]["status"] == "edit_clipped" and out["governor"]["clipped_tokens"] >= 1


def test_shadow_mode_returns_unedited_and_logs_the_difference(serve, token_vla):
    msg = obs_msg(0)
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, msg, 0.4)})
    client = Client(srv.uri)
    base = plain_chunk(token_vla, msg, 0)
    _set(srv, shadow=True)
    out = client.infer(msg)
    assert out["governor"]["status"] == "shadow" and out["intervention_id"] == 1
    np.testing.assert_array_equal(out["actions"], base)
    edited = out["shadow"]["edited_actions"]
    assert out["shadow"]["max_abs_diff"] == pytest.approx(float(np.abs(edited - base).max()))
    assert out["shadow"]["max_abs_diff"] > 0
    row = lines(srv, "infer")[-1]
    assert row["status"] == "shadow" and row["shadow_max_abs_diff"] == pytest.approx(out["shadow"]["max_abs_diff"])


def test_nonfinite_edit_fails_closed_to_the_unedited_chunk(serve, token_vla):
    msg = obs_msg(0)
    sae = aligned_sae(token_vla, msg, 0.4)
    with __import__("torch").no_grad():
        sae.W_dec[0, 3] = math.nan
    srv = serve(token_vla, saes={SITE: sae})
    client = Client(srv.uri)
    _set(srv)
    out = client.infer(msg)
    assert out["governor"]["status"] == "fail_closed" and "NaN/Inf" in out["governor"]["reasons"][0]
    np.testing.assert_array_equal(out["actions"], plain_chunk(token_vla, msg, 0))


class NaNPolicy(Slow):
    def act(self, obs, slots=None):
        return np.full((len(obs.instruction), 4), np.nan, np.float32)


def test_nonfinite_actions_stop(serve, token_vla):
    srv = serve(NaNPolicy(token_vla, 0.0))
    client = Client(srv.uri)
    with pytest.raises(RuntimeError, match="stop: the policy's actions are NaN/Inf"):
        client.infer(obs_msg(0))
    assert lines(srv, "infer")[-1]["status"] == "stop"


def test_control_messages_need_the_key_and_valid_fields(serve, token_vla):
    msg = obs_msg(0)
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, msg, 0.4)})
    anonymous = Client(srv.uri)  # loopback inference needs no key; control does
    with pytest.raises(RuntimeError, match="control messages need a connection that presented the API key"):
        anonymous.infer({"eventsae": {"op": "set", "site": SITE, "features": [0], "alpha": 0.0}})
    keyed = Client(srv.uri, api_key=control_key(srv))
    for bad, match in (({"site": "backbone.blocks.0.hook_resid_post"}, "no SAE loaded"),
                       ({"features": [999]}, "out of range"), ({"features": [0, 1], "mode": "steer"}, "one feature"),
                       ({"alpha": "big"}, "alpha"), ({"colour": 1}, "colour")):
        with pytest.raises(RuntimeError, match=match):
            keyed.infer({"eventsae": {"op": "set", "site": SITE, "features": [0], "alpha": 0.0, **bad}})
    with pytest.raises(RuntimeError, match="unknown control op"):
        keyed.infer({"eventsae": {"op": "reboot"}})
    assert keyed.infer({"eventsae": {"op": "status"}})["intervention_id"] == 0
    assert anonymous.infer(msg)["intervention_id"] == 0


def test_per_step_log_aligns_chunks_to_env_steps(serve, flow_vla):
    srv = serve(flow_vla)
    client = Client(srv.uri)
    first = client.infer(obs_msg(0, step=0, episode=3, seed=11, task="reach-v3", variation=2))["actions"]
    path = np.array([[0.1, 0.6, 0.2], [0.11, 0.6, 0.2], [0.12, 0.6, 0.2]])
    second = client.infer(obs_msg(1, step=4, episode=3, seed=11, ee_path=path, gripper_path=np.ones(3) * 0.5))["actions"]
    ack = client.infer({"eventsae": {"op": "end_episode", "executed": 2, "ee_path": [[0.2, 0.7, 0.2]],
                                      "success": True}})
    assert ack == {"ok": True, "episode": 0}
    client.infer(obs_msg(2, episode=4))  # the next episode, closed with the connection
    client._ws.close()
    deadline = time.time() + 10
    while len(srv.server.steplog.written) < 2 and time.time() < deadline:
        time.sleep(0.05)
    ro = Rollouts.open(srv.server.layout.root)
    assert ro.episodes() == [0, 1]
    ep = ro.steps([0])
    assert ep["t"].tolist() == [0, 1, 2, 3, 4, 5]
    assert ep["t_chunk"].tolist() == [0, 0, 0, 0, 4, 4] and ep["r"].tolist() == [0, 1, 2, 3, 0, 1]
    np.testing.assert_array_equal(np.stack(ep["action"].to_numpy()), np.concatenate([first, second[:2]]))
    np.testing.assert_allclose(ep[["ee_x", "ee_y", "ee_z"]].to_numpy()[1:4], path)
    np.testing.assert_allclose(ep[["ee_x", "ee_y", "ee_z"]].to_numpy()[5], [0.2, 0.7, 0.2])
    np.testing.assert_allclose(ep["ee_x"].to_numpy()[[0, 4]], [obs_msg(0)["proprio"][0], obs_msg(1)["proprio"][0]],
                               rtol=1e-6)
    assert ep["gripper"].tolist()[1:4] == [0.5, 0.5, 0.5]
    assert ep["success"].tolist() == [False] * 5 + [True]
    assert set(ep["task"]) == {"reach-v3"} and set(ep["seed"]) == {11} and set(ep["variation"]) == {2}
    frames = ro.frames(0)
    assert np.array_equal(frames[3], obs_msg(0)["image"]) and np.array_equal(frames[4], obs_msg(1)["image"])
    assert ro.steps([1])["t"].tolist() == [0]


def test_action_chunk_broker_runs_a_flow_chunk_open_loop(serve, flow_vla):
    broker_mod = pytest.importorskip("openpi_client.action_chunk_broker")
    srv = serve(flow_vla)
    client = Client(srv.uri)
    broker = broker_mod.ActionChunkBroker(client, client.get_server_metadata()["action_horizon"])
    steps = [broker.infer(obs_msg(0))["actions"] for _ in range(4)]
    assert [a.shape for a in steps] == [(4,)] * 4
    np.testing.assert_array_equal(np.stack(steps), plain_chunk(flow_vla, obs_msg(0), served_seed(0, 0)))
    assert len(lines(srv, "infer")) == 1  # one request per chunk


def test_intervene_command(serve, token_vla, capsys, monkeypatch):
    from eventsae.cli import run as cli_run

    monkeypatch.delenv("EVENTSAE_API_KEY", raising=False)
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, obs_msg(0), 0.4)})
    key_file = str(srv.server.key_file)
    assert cli_run(["intervene", "--url", srv.uri, "--api-key-file", key_file, "--site", SITE, "--features", "0",
                    "--alpha", "0", "--shadow"]) == 0
    assert json.loads(capsys.readouterr().out)["intervention_id"] == 1
    assert srv.server.control.current.spec is not None and srv.server.control.current.spec.shadow
    assert cli_run(["intervene", "--url", srv.uri, "--api-key-file", key_file, "--off"]) == 0
    assert json.loads(capsys.readouterr().out)["intervention_id"] == 2
    assert cli_run(["intervene", "--url", srv.uri, "--off"]) == 1  # no key
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "control messages need a connection that presented the API key" in err[0]
    assert srv.server.control.current.id == 2


def test_a_recorded_run_is_not_served_into(tmp_path, token_vla):
    from eventsae.layout import RunLayout
    from eventsae.serve import BackgroundServer, ServeConfig, ServeError

    lay = RunLayout(tmp_path / "recorded")
    lay.rollouts.mkdir(parents=True)
    lay.rollouts_config.write_text("{}")
    with pytest.raises(ServeError, match="recorded by `eventsae record`"):
        BackgroundServer(ServeConfig(run=lay.root, port=0), policy=token_vla, saes={}).__enter__()
    assert not lay.serve.exists()


def test_serves_an_openvla_checkpoint_named_by_its_policy_spec(tmp_path):
    """`--policy openvla:<folder>` goes through the same resolution as every other stage: the server loads the
    tiny OpenVLA checkpoint itself and answers with the adapter's own actions."""
    from eventsae.policies.openvla.tiny import write_tiny_openvla
    from eventsae.policies.resolve import open_policy

    folder = write_tiny_openvla(tmp_path / "openvla-tiny")
    with BackgroundServer(config(tmp_path, policy=f"openvla:{folder}")) as srv:
        client = Client(srv.uri)
        assert client.get_server_metadata()["action_horizon"] == 1
        msg = obs_msg(3)
        out = client.infer(msg)
    assert out["actions"].shape == (1, 4) and out["governor"]["status"] == "ok"
    np.testing.assert_array_equal(out["actions"], plain_chunk(open_policy(f"openvla:{folder}"), msg, 0))
