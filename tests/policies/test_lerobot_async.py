"""LeRobot's own async-inference RobotClient (lerobot.async_inference, LeRobot 0.3-0.4) drives `eventsae serve
--grpc-port`: its threads, its pickles, its gRPC stub, its action queue. Runs only where that package is importable
(the LeRobot async environment, scripts/lerobot_async_env.sh; LeRobot 0.5+ replaced this client, so the LeRobot 0.7
environment alone skips it). The robot is a stand-in (no hardware): LeRobot's client is given it in place of the one
its config would build; everything else is LeRobot's code as released. The slow test serves a `lerobot:` policy (a tiny
pi0) from the LeRobot 0.7 environment underneath, as a separate `eventsae serve` process (see below)."""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import queue
import re
import signal
import subprocess
import sys
import sysconfig
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("grpc")
pytest.importorskip("lerobot.async_inference.robot_client", reason="LeRobot's async-inference client (LeRobot <= 0.4)")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "serve"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from lerobot_standin import SITE as LEROBOT_SITE  # noqa: E402  # pyright: ignore[reportMissingImports]
from lerobot_standin import TASK, StandInRobot, ws_observation  # noqa: E402  # pyright: ignore[reportMissingImports]
from serve_helpers import SITE, aligned_sae, config, control_key, obs_msg  # noqa: E402  # pyright: ignore[reportMissingImports]

from eventsae.layout import RunLayout  # noqa: E402
from eventsae.policies.base import load_policy  # noqa: E402
from eventsae.serve import BackgroundServer  # noqa: E402
from eventsae.serve.client import ServeClient  # noqa: E402
from eventsae.serve.control import send_control  # noqa: E402

MAX_DELTA = 0.2
NAMES = ["x.pos", "y.pos", "z.pos", "gripper.pos", "obj_x", "obj_y", "obj_z", "goal_x", "goal_y", "goal_z"]
VALUES = [0.0, 0.6, 0.15, 1.0, 0.0, 0.65, 0.02, 0.05, 0.85, 0.2]


def test_lerobot_robot_client_drives_the_grpc_endpoint(tmp_path, monkeypatch):
    from lerobot.async_inference import robot_client  # pyright: ignore[reportMissingImports]
    from lerobot.async_inference.configs import RobotClientConfig  # pyright: ignore[reportMissingImports]

    monkeypatch.chdir(tmp_path)  # LeRobot's loggers write logs/ into the working directory
    policy = load_policy("flow-vla-default")
    saes = {SITE: aligned_sae(policy, obs_msg(0), 0.3)}
    robot = StandInRobot(NAMES, VALUES, fixed_image=False)
    monkeypatch.setattr(robot_client, "make_robot_from_config", lambda cfg: robot)
    cfg = config(tmp_path, grpc_port=0, lerobot_fps=30.0, lerobot_obs_wait_s=0.5, governor={"max_delta": MAX_DELTA})
    with BackgroundServer(cfg, policy=policy, saes=saes) as srv:
        assert srv.server is not None and srv.server.grpc is not None
        client = robot_client.RobotClient(RobotClientConfig(
            policy_type="act", pretrained_name_or_path="eventsae/flow-vla", robot=SimpleNamespace(type="stand-in"),
            actions_per_chunk=4, task="reach the red goal", server_address=f"127.0.0.1:{srv.server.grpc.port}",
            fps=30, chunk_size_threshold=0.5, aggregate_fn_name="latest_only"))
        assert client.start()
        threads = [threading.Thread(target=client.receive_actions, daemon=True),
                   threading.Thread(target=client.control_loop, args=("reach the red goal",), daemon=True)]
        for t in threads:
            t.start()
        key = control_key(srv)
        time.sleep(1.5)
        send_control(srv.uri, {"op": "set", "site": SITE, "features": [0], "alpha": 0.0}, api_key=key)
        time.sleep(1.5)
        send_control(srv.uri, {"op": "off"}, api_key=key)
        time.sleep(1.5)
        client.stop()
        for t in threads:
            t.join(10)
        rows = [json.loads(x) for x in srv.server.layout.serve_requests.read_text().splitlines()]
    infer = [r for r in rows if r.get("kind") == "infer" and r.get("status") in ("ok", "edited")]
    assert len(infer) >= 5 and len(robot.sent) >= 20
    assert {r["intervention_id"] for r in infer} >= {0, 1, 2}
    assert any(r["status"] == "edited" for r in infer)
    ts = [r["t"] for r in infer]
    assert ts == sorted(ts) and ts[0] == 0
    for r in infer:  # every chunk sent went through the governor's per-step bound
        assert np.abs(np.diff(np.asarray(r["actions"]), axis=0)).max() <= MAX_DELTA + 1e-5
    assert all(r.get("transport") == "lerobot-grpc" for r in rows if r.get("kind") == "connection")


# --- a `lerobot:` policy: the server in the LeRobot 0.7 environment, LeRobot 0.4.4's client here ---------------------
# This environment's own lerobot (0.4.4) shadows the base's 0.7.1, whose policies the `lerobot:` adapter needs, so
# the server runs as a separate process of the base environment's Python (found from the .pth file through which
# this environment reads the base's site-packages, or $EVENTSAE_LEROBOT_PYTHON), as a robot's server would run.

SRC = Path(__file__).resolve().parents[2] / "src"
FPS = 30.0


def lerobot_base_python() -> Path | None:
    """The LeRobot 0.7 environment's Python under this layer environment (None where there is none)."""
    if os.environ.get("EVENTSAE_LEROBOT_PYTHON"):
        return Path(os.environ["EVENTSAE_LEROBOT_PYTHON"])
    for pth in sorted(Path(sysconfig.get_paths()["purelib"]).glob("*.pth")):
        for line in pth.read_text().splitlines():
            site = Path(line.strip())
            if line.strip() and site.name == "site-packages" and (site / "lerobot").is_dir():
                python = site.parents[2] / "bin" / "python"
                if python.exists():
                    return python
    return None


def base_env() -> dict:
    return {**os.environ, "PYTHONPATH": str(SRC), "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}


@contextlib.contextmanager
def lerobot_server(python: Path, tmp_path: Path):
    """`eventsae serve --policy lerobot:<tiny pi0> --grpc-port 0` in the base environment; yields its addresses."""
    run = tmp_path / "run"
    made = subprocess.run([str(python), str(Path(__file__).with_name("lerobot_grpc_setup.py")), str(tmp_path), str(run)],
                          env=base_env(), capture_output=True, text=True, timeout=300)
    assert made.returncode == 0, made.stderr[-3000:]
    setup = json.loads(made.stdout.strip().splitlines()[-1])
    cmd = [str(python), "-m", "eventsae.cli", "serve", "--policy", f"lerobot:{setup['checkpoint']}", "--run", str(run),
           "--sae", setup["sae"], "--port", "0", "--grpc-port", "0", "--lerobot-fps", str(FPS),
           "--max-delta", "100", "--action-low", "-100", "--action-high", "100"]  # a no-op governor: chunks compare
    with open(tmp_path / "serve.err", "w") as err:
        proc = subprocess.Popen(cmd, env=base_env(), stdout=subprocess.PIPE, stderr=err, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in iter(proc.stdout.readline, "")], daemon=True).start()  # type: ignore[union-attr]
    found: dict[str, str] = {}
    try:
        deadline = time.monotonic() + 240
        while len(found) < 3:
            try:
                line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"the server did not start: {(tmp_path / 'serve.err').read_text()[-3000:]}") from None
            for key, pattern in (("ws", r" on (ws://\S+) "), ("grpc", r"\(gRPC\) on (\S+)"), ("key", r"key in (\S+)")):
                if m := re.search(pattern, line):
                    found[key] = m.group(1)
        yield {**found, "run": run}
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def intervene(*args: str) -> dict:
    """`eventsae intervene ...` (the command line, run here); its reply."""
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    _register_all()
    res = CliRunner().invoke(app, ["intervene", *args])
    assert res.exit_code == 0, res.output + repr(res.exception)
    return json.loads(res.output.strip().splitlines()[-1])


def received_chunks(client) -> list[list[tuple[int, float]]]:
    """Records the (timestep, timestamp) of every action of every chunk LeRobot's client receives."""
    chunks: list[list[tuple[int, float]]] = []
    get_actions = client.stub.GetActions

    def recording(request, *a, **kw):
        reply = get_actions(request, *a, **kw)
        if len(reply.data):
            chunks.append([(int(x.timestep), float(x.timestamp)) for x in pickle.loads(reply.data)])  # noqa: S301
        return reply

    client.stub.GetActions = recording
    return chunks


def reference_chunks(ws: str, rows: list[dict]) -> dict[int, np.ndarray]:
    """For each row: the chunk the served policy gives, under no edit, for the stand-in observation at the row's
    episode seed and t (the websocket endpoint of the same server; a new episode for each), by request id."""
    client = ServeClient(ws)
    try:
        return {r["request"]: np.asarray(client.infer(ws_observation(
            step=int(r["t"]), seed=int(r["episode"]), episode=1_000_000 + int(r["request"])))["actions"], np.float64)
            for r in rows}
    finally:
        client.close()


def drive(addr: dict, tmp_path: Path, monkeypatch) -> tuple[StandInRobot, list, list[dict], list[dict]]:
    """LeRobot's client against the server for ~6 s; a zero-out switched on after 2 s and off after 4 s."""
    from lerobot.async_inference import robot_client  # pyright: ignore[reportMissingImports]
    from lerobot.async_inference.configs import RobotClientConfig  # pyright: ignore[reportMissingImports]

    robot = StandInRobot()
    monkeypatch.setattr(robot_client, "make_robot_from_config", lambda cfg: robot)
    client = robot_client.RobotClient(RobotClientConfig(
        policy_type="pi0", pretrained_name_or_path="eventsae/tiny-pi0", robot=SimpleNamespace(type="stand-in"),
        actions_per_chunk=2, task=TASK, server_address=addr["grpc"], fps=int(FPS), chunk_size_threshold=0.5,
        aggregate_fn_name="latest_only"))
    chunks = received_chunks(client)
    assert client.start()
    threads = [threading.Thread(target=client.receive_actions, daemon=True),
               threading.Thread(target=client.control_loop, args=(TASK,), daemon=True)]
    for t in threads:
        t.start()
    replies = []
    time.sleep(2.0)
    replies.append(intervene("--url", addr["ws"], "--api-key-file", addr["key"], "--site", LEROBOT_SITE, "--features", "0",
                             "--alpha", "0"))
    time.sleep(2.0)
    replies.append(intervene("--url", addr["ws"], "--api-key-file", addr["key"], "--off"))
    time.sleep(2.0)
    client.stop()
    for t in threads:
        t.join(10)
    layout = RunLayout(addr["run"])
    rows = [json.loads(x) for x in layout.serve_requests.read_text().splitlines()]
    return robot, chunks, rows, replies


@pytest.mark.slow
def test_lerobot_client_drives_a_lerobot_policy_with_a_live_zero_out(tmp_path, monkeypatch):
    python = lerobot_base_python()
    if python is None:
        pytest.skip("no LeRobot 0.7 environment under this one (scripts/lerobot_async_env.sh BASE_VENV)")
    monkeypatch.chdir(tmp_path)  # LeRobot's loggers write logs/ into the working directory
    with lerobot_server(python, tmp_path) as addr:
        robot, chunks, rows, replies = drive(addr, tmp_path, monkeypatch)
        grpc_conns = {r["connection"] for r in rows if r.get("kind") == "connection" and r.get("transport") == "lerobot-grpc"}
        infer = [r for r in rows if r.get("kind") == "infer" and r.get("connection") in grpc_conns
                 and r.get("status") in ("ok", "edited")]
        settled = [r for r in infer if r["switch"]["source_id"] == r["switch"]["target_id"]]
        refs = reference_chunks(addr["ws"], settled)
        interventions = [json.loads(x) for x in RunLayout(addr["run"]).serve_interventions.read_text().splitlines()]
    assert [r["intervention_id"] for r in replies] == [1, 2]
    # the chunks LeRobot's client received: in sequence, each action one 1/fps after the one before
    assert len(chunks) >= 6 and len(robot.sent) >= 20
    for chunk in chunks:
        assert [s for s, _ in chunk] == list(range(chunk[0][0], chunk[0][0] + len(chunk)))
        assert np.allclose(np.diff([ts for _, ts in chunk]), 1 / FPS, atol=1e-6)
    firsts = [c[0][0] for c in chunks]  # a must-go observation repeats its timestep while the client's queue is empty
    assert firsts == sorted(firsts) and firsts[-1] > firsts[0]
    # the serve log: every chunk under its intervention, the edit applied while on, the switches recorded
    assert {r["intervention_id"] for r in infer} == {0, 1, 2} and [r["t"] for r in infer] == sorted(r["t"] for r in infer)
    assert all(r["status"] == "edited" for r in infer if r["intervention_id"] == 1)
    assert [i.get("id") for i in interventions][-2:] == [1, 2]
    # the served actions, against the unedited chunk of the same observation, seed and t: changed while on, not after
    by_id: dict[int, list[float]] = {0: [], 1: [], 2: []}
    for r in settled:
        d = int(r["execute_from"])
        by_id[r["switch"]["target_id"]].append(float(np.abs(np.asarray(r["actions"])[d:] - refs[r["request"]][d:]).max()))
    assert by_id[1] and by_id[2] and by_id[0], by_id
    assert min(by_id[1]) > 1e-3 and max(by_id[0] + by_id[2]) < 1e-5, by_id
