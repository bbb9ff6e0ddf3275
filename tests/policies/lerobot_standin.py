"""The stand-in robot of the LeRobot async-inference tests and its one observation, shared by the test (in the LeRobot
async environment, LeRobot 0.4.4's client) and tests/policies/lerobot_grpc_setup.py (in the LeRobot 0.7 environment,
where the served ``lerobot:`` policy runs): the same image, state and task on both sides. Imports numpy only."""

from __future__ import annotations

import numpy as np

SITE = "backbone.blocks.1.hook_resid_post"
TASK = "reach the red goal"
STATE_NAMES = ["x.pos", "y.pos", "z.pos", "gripper.pos"]  # a policy whose state is `proprio` (4): LeRobot's order
STATE = [0.02, 0.6, 0.15, 1.0]
CAMERA = "front"
CAMERA_SHAPE = (96, 128, 3)


def camera_image() -> np.ndarray:
    """The stand-in camera's frame: the same every step (so the served chunks depend on the step's noise only)."""
    return np.random.default_rng(11).integers(0, 255, CAMERA_SHAPE, dtype=np.uint8)


def ws_observation(**extra) -> dict:
    """The robot's observation as a websocket client sends it to `eventsae serve` (what the gRPC endpoint makes of it)."""
    return {"image": camera_image(), "prompt": TASK, "proprio": np.asarray(STATE, np.float32), **extra}


class StandInRobot:
    """What LeRobot's client asks of a robot: features, connect/disconnect, get_observation, send_action."""

    def __init__(self, names: list[str] | None = None, values: list[float] | None = None, action_dim: int = 4,
                 fixed_image: bool = True):
        self.names = list(STATE_NAMES if names is None else names)
        self.values = list(STATE if values is None else values)
        self.observation_features = {**{n: float for n in self.names}, CAMERA: CAMERA_SHAPE}
        self.action_features = {f"a{i}": float for i in range(action_dim)}
        self.sent: list[list[float]] = []
        self.fixed_image = fixed_image
        self.rng = np.random.default_rng(0)

    def connect(self):
        pass

    def disconnect(self):
        pass

    def get_observation(self) -> dict:
        obs: dict = {n: float(v) for n, v in zip(self.names, self.values)}
        obs[CAMERA] = (camera_image() if self.fixed_image
                       else self.rng.integers(0, 255, CAMERA_SHAPE, dtype=np.uint8))
        return obs

    def send_action(self, action: dict) -> dict:
        self.sent.append([action[k] for k in self.action_features])
        return action
