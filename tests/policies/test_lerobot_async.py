"""LeRobot's own async-inference RobotClient (lerobot.async_inference, LeRobot 0.3-0.4) drives `eventsae serve
--grpc-port`: its threads, its pickles, its gRPC stub, its action queue. Runs only where that package is importable
(the LeRobot async environment, scripts/lerobot_async_env.sh; LeRobot 0.5+ replaced this client, so the LeRobot 0.7
environment alone skips it). The robot is a stand-in (no hardware): LeRobot's client is given it in place of the one
its config would build; everything else is LeRobot's code as released."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("grpc")
pytest.importorskip("lerobot.async_inference.robot_client", reason="LeRobot's async-inference client (LeRobot <= 0.4)")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "serve"))
from serve_helpers import SITE, aligned_sae, config, control_key, obs_msg  # noqa: E402  # pyright: ignore[reportMissingImports]

from eventsae.policies.base import load_policy  # noqa: E402
from eventsae.serve import BackgroundServer  # noqa: E402
from eventsae.serve.control import send_control  # noqa: E402

MAX_DELTA = 0.2
NAMES = ["x.pos", "y.pos", "z.pos", "gripper.pos", "obj_x", "obj_y", "obj_z", "goal_x", "goal_y", "goal_z"]


class StandInRobot:
    """What LeRobot's client asks of a robot: features, connect/disconnect, get_observation, send_action."""

    def __init__(self):
        self.observation_features = {**{n: float for n in NAMES}, "front": (96, 128, 3)}
        self.action_features = {f"a{i}": float for i in range(4)}
        self.sent: list[list[float]] = []
        self.rng = np.random.default_rng(0)

    def connect(self):
        pass

    def disconnect(self):
        pass

    def get_observation(self) -> dict:
        vals = [0.0, 0.6, 0.15, 1.0, 0.0, 0.65, 0.02, 0.05, 0.85, 0.2]
        obs: dict = {n: float(v) for n, v in zip(NAMES, vals)}
        obs["front"] = self.rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)
        return obs

    def send_action(self, action: dict) -> dict:
        self.sent.append([action[k] for k in self.action_features])
        return action


def test_lerobot_robot_client_drives_the_grpc_endpoint(tmp_path, monkeypatch):
    from lerobot.async_inference import robot_client  # pyright: ignore[reportMissingImports]
    from lerobot.async_inference.configs import RobotClientConfig  # pyright: ignore[reportMissingImports]

    monkeypatch.chdir(tmp_path)  # LeRobot's loggers write logs/ into the working directory
    policy = load_policy("flow-vla-default")
    saes = {SITE: aligned_sae(policy, obs_msg(0), 0.3)}
    robot = StandInRobot()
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
