"""A LeRobot async-inference client built from eventsae's own message schema (eventsae.serve.lerobot_grpc and
eventsae.serve.pickles), for the gRPC endpoint's tests where LeRobot is not installed: it pickles classes with
LeRobot's module and field names, as LeRobot's RobotClient does."""

from __future__ import annotations

import pickle
import sys
import types
from dataclasses import dataclass, field

import numpy as np

from eventsae.serve.lerobot_grpc import SERVICE, TRANSFER_END, decode_message, encode_message
from eventsae.serve.pickles import load_timed_actions

HELPERS = "lerobot.async_inference.helpers"
STATE_NAMES = {"proprio": ["x.pos", "y.pos", "z.pos", "gripper.pos"], "obj_pos": ["obj_x", "obj_y", "obj_z"],
               "goal_pos": ["goal_x", "goal_y", "goal_z"]}


def features(policy) -> dict:
    """The lerobot_features a robot built for ``policy`` reports: its state entries in the endpoint's layout."""
    from eventsae.serve.lerobot_grpc import state_layout
    from eventsae.serve.protocol import observation_spec

    names = [n for k, _ in state_layout(observation_spec(policy).state_inputs) for n in STATE_NAMES[k]]
    return {"observation.state": {"dtype": "float32", "shape": (len(names),), "names": names},
            "observation.images.front": {"dtype": "image", "shape": (96, 128, 3),
                                         "names": ["height", "width", "channels"]}}


@dataclass
class TimedObservation:
    timestamp: float
    timestep: int
    observation: dict
    must_go: bool = False


@dataclass
class RemotePolicyConfig:
    policy_type: str
    pretrained_name_or_path: str
    lerobot_features: dict
    actions_per_chunk: int
    device: str = "cpu"
    rename_map: dict = field(default_factory=dict)


TimedObservation.__module__ = RemotePolicyConfig.__module__ = HELPERS


def lerobot_names() -> None:
    """Make the classes picklable under LeRobot's module name (a stand-in module, where LeRobot is not installed)."""
    if HELPERS in sys.modules:
        return
    mod = types.ModuleType(HELPERS)
    mod.TimedObservation, mod.RemotePolicyConfig = TimedObservation, RemotePolicyConfig  # type: ignore[attr-defined]
    for name in ("lerobot", "lerobot.async_inference"):
        sys.modules.setdefault(name, types.ModuleType(name))
    sys.modules[HELPERS] = mod


def raw_observation(k: int, task: str = "reach the red goal") -> dict:
    """A robot's raw observation as LeRobot's robots give it: one float per state name, a camera frame, the task."""
    rng = np.random.default_rng(k)
    values = [rng.uniform(-0.1, 0.1), rng.uniform(0.5, 0.7), 0.15, 1.0, 0.0, 0.65, 0.02, rng.uniform(-0.1, 0.1), 0.85,
              0.2]
    obs: dict = {n: float(v) for n, v in zip([n for k in STATE_NAMES.values() for n in k], values)}
    obs["front"] = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)
    obs["task"] = task
    return obs


class SchemaClient:
    """The four calls of transport.AsyncInference over a plain gRPC channel (bytes in, bytes out)."""

    def __init__(self, target: str, policy, api_key: str | None = None):
        import grpc

        self.features = features(policy)
        lerobot_names()
        self.channel = grpc.insecure_channel(target)
        self.metadata = None if api_key is None else (("authorization", f"Api-Key {api_key}"),)
        self._ready = self.channel.unary_unary(f"/{SERVICE}/Ready")
        self._setup = self.channel.unary_unary(f"/{SERVICE}/SendPolicyInstructions")
        self._obs = self.channel.stream_unary(f"/{SERVICE}/SendObservations")
        self._actions = self.channel.unary_unary(f"/{SERVICE}/GetActions")

    def ready(self) -> None:
        self._ready(b"", metadata=self.metadata, timeout=10)

    def setup(self, actions_per_chunk: int = 50, features: dict | None = None) -> None:
        cfg = RemotePolicyConfig("act", "eventsae", self.features if features is None else features, actions_per_chunk)
        self._setup(encode_message({1: pickle.dumps(cfg)}), metadata=self.metadata, timeout=10)

    def send(self, obs: TimedObservation | bytes, parts: int = 1) -> None:
        data = obs if isinstance(obs, bytes) else pickle.dumps(obs)
        n = -(-len(data) // parts)
        pieces = [data[i:i + n] for i in range(0, len(data), n)]
        states = [1] + [2] * (len(pieces) - 2) + [TRANSFER_END] if len(pieces) > 1 else [TRANSFER_END]
        self._obs(iter([encode_message({1: s, 2: p}) for s, p in zip(states, pieces)]), metadata=self.metadata,
                  timeout=10)

    def actions(self) -> list:
        data = decode_message(self._actions(b"", metadata=self.metadata, timeout=30)).get(1, b"")
        assert isinstance(data, bytes)
        return load_timed_actions(data, 1 << 24) if data else []

    def close(self) -> None:
        self.channel.close()
