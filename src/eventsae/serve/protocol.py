"""The messages of ``eventsae serve`` (openpi-compatible) and the checks on what a client sends.

A connection gets one binary metadata frame (:func:`metadata`), then sends binary msgpack-numpy frames:

* an **observation** (a map without the key ``"eventsae"``), answered by a map with ``actions`` (the chunk,
  float32 [H, action_dim]) and ``intervention_id``; keys in :data:`OBSERVATION_KEYS`;
* a **control message** ``{"eventsae": {"op": ...}}`` (see :mod:`eventsae.serve.control`), answered by a map.

An error is answered by a text frame (what openpi_client raises on). :func:`parse_observation` turns an observation
into a one-row :class:`~eventsae.envs.base.Observation` and the logging fields around it, or raises
:class:`RequestError` naming the key that is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from eventsae.envs.base import Observation
from eventsae.protocols import config_field, policy_action_dim, policy_name

PROTOCOL = "eventsae-serve/1"
CONTROL_KEY = "eventsae"
MAX_PROMPT = 1000
MAX_PATH_STEPS = 10_000
# t_env of an observation: the rollout format stores t as int32, and a step beyond any real episode is a client bug.
MAX_STEP = 1 << 30
MAX_ROBOT_NAME = 100
MAX_IMAGE_SIDE = 4096
MAX_INFERENCE_DELAY = 1024

OBSERVATION_KEYS = {
    "image": "uint8 [H, W, 3], upright, of any size: centre-cropped to a square and resized to the policy's image_size",
    "prompt": "str, the instruction (alias: instruction)",
    "proprio": "float [4]: end-effector xyz (m) and gripper opening in [0, 1] (alias: state)",
    "obj_pos": "float [3], when the policy's state_inputs use it",
    "goal_pos": "float [3], when the policy's state_inputs use it",
    "step": f"int in [0, {MAX_STEP}), optional: t_env of this observation (default: the previous one plus the previous "
            "chunk's length); at most the previous chunk's length after the previous request of the episode",
    "episode": "int, optional: the client's episode key; a new value starts a new episode",
    "reset": "bool, optional: true on the first observation of an episode (starts a new one at t = 0)",
    "robot": "str, optional: the arm this connection drives (default: the server's one arm); the per-step change "
             "limit runs from the last action sent to that arm, across episodes, errors and reconnects",
    "ee_pos": "float [3], optional: end-effector position from forward kinematics (default proprio[:3])",
    "gripper": "float, optional (default proprio[3])",
    "ee_path": "float [n, 3], optional: end-effector positions at the n steps executed since the previous request "
               "after its first one (t_prev + 1 .. t - 1)",
    "gripper_path": "float [n], optional: gripper openings at those steps",
    "success": "bool, optional: the task has succeeded (latched in the log)",
    "task": "str, optional: task name in the log",
    "seed": "int, optional: episode seed (seeds a sampling policy's noise, per chunk)",
    "variation": "int, optional: logged as is",
    "inference_delay": f"int in [0, {MAX_INFERENCE_DELAY}], optional (real-time chunking): how many of the previous "
                       "chunk's leftover actions the arm executes before this request's chunk takes over; the answer's "
                       "rows before it repeat those actions, and the arm executes its rows from this index on "
                       "(default 0)",
    "leftover_actions": "float [n, action_dim], optional (real-time chunking): the previous chunk's actions not yet "
                        "executed at this observation, as the client holds them; checked against the chunk the arm "
                        "was sent (the server uses its own record)",
}


class RequestError(ValueError):
    """An observation or control message the server cannot use (names the key and what is wrong)."""


@dataclass
class ObservationSpec:
    """What the served policy needs from an observation."""

    image_size: int
    state_inputs: tuple[str, ...]
    action_dim: int


@dataclass
class ParsedRequest:
    """One checked observation: the policy's one-row input and the per-step log fields."""

    obs: Observation
    step: int | None
    episode_key: int | None
    ee_pos: np.ndarray  # float64 [3] (NaN when unknown)
    gripper: float
    proprio: np.ndarray  # float64 [P]
    obj_pos: np.ndarray  # float64 [3] as sent (NaN when not sent)
    goal_pos: np.ndarray  # float64 [3] as sent (NaN when not sent)
    ee_path: np.ndarray | None  # float32 [n, 3] (kept until the episode ends: cut to the steps it covers)
    gripper_path: np.ndarray | None  # float32 [n]
    success: bool | None
    task: str
    seed: int | None
    variation: int | None
    robot: str = ""
    reset: bool = False  # the client marked this observation as the first of a new episode
    inference_delay: int = 0  # real-time chunking: leftover actions the arm executes before this chunk takes over
    leftover: np.ndarray | None = None  # float64 [n, A]: the client's leftover actions (real-time chunking)


def _float_array(msg: dict, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    v = msg[key]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v]
    if isinstance(v, list):
        try:
            v = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise RequestError(f"observation key {key!r}: not a list of numbers") from exc
    if not isinstance(v, np.ndarray) or v.dtype.kind not in "iuf":
        raise RequestError(f"observation key {key!r}: expected a float array of shape {shape}, got {type(v).__name__}")
    if v.ndim != len(shape) or any(s is not None and n != s for n, s in zip(v.shape, shape)):
        raise RequestError(f"observation key {key!r}: expected shape {shape}, got {tuple(v.shape)}")
    out = v.astype(np.float64)
    if not np.isfinite(out).all():
        raise RequestError(f"observation key {key!r}: holds NaN or Inf")
    return out


def _int(msg: dict, key: str, *, low: int = 0, high: int = 2**62) -> int | None:
    if key not in msg:
        return None
    v = msg[key]
    if isinstance(v, np.generic) and v.dtype.kind in "iu":
        v = int(v)
    if not isinstance(v, int) or isinstance(v, bool) or not low <= v < high:
        raise RequestError(f"observation key {key!r}: expected an integer in [{low}, {high}), got {v!r}")
    return v


def _text(msg: dict, key: str, default: str) -> str:
    v = msg.get(key, default)
    if not isinstance(v, str) or len(v) > MAX_PROMPT:
        raise RequestError(f"observation key {key!r}: expected a string of at most {MAX_PROMPT} characters")
    return v


def fit_image(img: np.ndarray, size: int) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [size, size, 3]: the centred square crop (the longer side cut evenly), resized with
    PIL's bilinear filter (which widens its support when shrinking, so a 224-pixel image is averaged, not aliased)."""
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    from PIL import Image

    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    square = np.ascontiguousarray(img[top:top + side, left:left + side])
    return np.asarray(Image.fromarray(square).resize((size, size), Image.Resampling.BILINEAR), np.uint8)


def _image(msg: dict, size: int) -> np.ndarray:
    if "image" not in msg:
        raise RequestError("observation lacks 'image' (uint8 [H, W, 3])")
    img = msg["image"]
    if (not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3
            or min(img.shape[:2]) < 1 or max(img.shape[:2]) > MAX_IMAGE_SIDE):
        got = f"{img.dtype} {tuple(img.shape)}" if isinstance(img, np.ndarray) else type(img).__name__
        raise RequestError(f"observation key 'image': expected uint8 [H, W, 3] with sides of 1 to {MAX_IMAGE_SIDE} "
                           f"pixels, got {got}")
    return fit_image(img, size)


def _flag(msg: dict, key: str) -> bool | None:
    v = msg.get(key)
    if isinstance(v, np.generic):
        v = v.item()
    if v is not None and not isinstance(v, bool):
        raise RequestError(f"observation key {key!r}: expected a bool, got {v!r}")
    return v


def _alias(msg: dict, key: str, alias: str) -> Any:
    return msg[key] if key in msg else msg.get(alias)


def parse_observation(msg: dict, spec: ObservationSpec) -> ParsedRequest:
    """Check one observation map against ``spec``; RequestError naming the first bad key."""
    unknown = sorted(str(k) for k in msg if k not in OBSERVATION_KEYS and k not in ("state", "instruction"))
    if unknown:
        raise RequestError(f"unknown observation keys {unknown[:5]}; known: {', '.join(OBSERVATION_KEYS)}")
    image = _image(msg, spec.image_size)
    prompt = _alias(msg, "prompt", "instruction")
    if not isinstance(prompt, str) or not prompt or len(prompt) > MAX_PROMPT:
        raise RequestError(f"observation needs 'prompt': a non-empty string of at most {MAX_PROMPT} characters")
    fields: dict[str, np.ndarray] = {}
    proprio_key = "proprio" if "proprio" in msg else "state"
    if proprio_key in msg:
        fields["proprio"] = _float_array(msg, proprio_key, (4,))
    for key in ("obj_pos", "goal_pos", "ee_pos"):
        if key in msg:
            fields[key] = _float_array(msg, key, (3,))
    missing = [k for k in spec.state_inputs if k not in fields]
    if missing:
        raise RequestError(f"observation lacks {missing} (the policy's state inputs: {', '.join(spec.state_inputs)})")
    proprio = fields.get("proprio", np.full(4, math.nan))
    ee_pos = fields.get("ee_pos", proprio[:3])
    gripper = float(_float_array(msg, "gripper", (1,))[0]) if "gripper" in msg else float(proprio[3])
    ee_path = _float_array(msg, "ee_path", (None, 3)) if "ee_path" in msg else None
    gripper_path = _float_array(msg, "gripper_path", (None,)) if "gripper_path" in msg else None
    for name, path in (("ee_path", ee_path), ("gripper_path", gripper_path)):
        if path is not None and len(path) > MAX_PATH_STEPS:
            raise RequestError(f"observation key {name!r}: more than {MAX_PATH_STEPS} steps")
    if ee_path is not None and gripper_path is not None and len(ee_path) != len(gripper_path):
        raise RequestError(f"'ee_path' has {len(ee_path)} steps, 'gripper_path' {len(gripper_path)}")
    success, reset = _flag(msg, "success"), bool(_flag(msg, "reset"))
    task = _text(msg, "task", "serve")
    step = _int(msg, "step", high=MAX_STEP)
    robot = msg.get("robot", "")
    if not isinstance(robot, str) or len(robot) > MAX_ROBOT_NAME:
        raise RequestError(f"observation key 'robot': expected a string of at most {MAX_ROBOT_NAME} characters")

    def row(key: str, n: int) -> np.ndarray:
        return np.asarray(fields.get(key, np.zeros(n)), np.float32)[None]

    leftover = _float_array(msg, "leftover_actions", (None, spec.action_dim)) if "leftover_actions" in msg else None
    if leftover is not None and len(leftover) > MAX_PATH_STEPS:
        raise RequestError(f"observation key 'leftover_actions': more than {MAX_PATH_STEPS} steps")
    delay = _int(msg, "inference_delay", high=MAX_INFERENCE_DELAY + 1) or 0

    obs = Observation(image=np.ascontiguousarray(image)[None].copy(), proprio=row("proprio", 4),
                      ee_pos=np.asarray(ee_pos, np.float32)[None], gripper=np.asarray([gripper], np.float32),
                      obj_pos=row("obj_pos", 3), goal_pos=row("goal_pos", 3), success=np.asarray([bool(success)]),
                      step=step or 0, instruction=[prompt], task=task)
    return ParsedRequest(obs=obs, step=step, episode_key=_int(msg, "episode"), ee_pos=np.asarray(ee_pos, np.float64),
                         gripper=gripper, proprio=np.asarray(proprio, np.float64),
                         obj_pos=fields.get("obj_pos", np.full(3, math.nan)),
                         goal_pos=fields.get("goal_pos", np.full(3, math.nan)),
                         ee_path=None if ee_path is None else ee_path.astype(np.float32),
                         gripper_path=None if gripper_path is None else gripper_path.astype(np.float32),
                         success=success, task=task, seed=_int(msg, "seed"), variation=_int(msg, "variation"),
                         robot=robot, reset=reset, inference_delay=delay, leftover=leftover)


def observation_spec(policy: Any) -> ObservationSpec:
    """The served policy's observation needs (from its config, as the built-ins and checkpoints carry it). The
    action width is the policy's declared ``action_dim`` (:func:`~eventsae.protocols.policy_action_dim`: a LeRobot
    policy's chunks keep its width, 7 on LIBERO), else its config's, else 4 (Meta-World)."""
    width = policy_action_dim(policy)
    return ObservationSpec(image_size=int(config_field(policy, "image_size", 64)),
                           state_inputs=tuple(config_field(policy, "state_inputs", ("proprio",))),
                           action_dim=4 if width is None else width)


def metadata(policy: Any, *, horizon: int, governor: dict, sites: list[str], intervention_id: int,
             inputs: str = "eventsae", observation_keys: dict[str, str] | None = None) -> dict:
    """The metadata frame every connection gets first (``observation_keys``: the input map's, default the server's
    own)."""
    spec = observation_spec(policy)
    return {
        "protocol": PROTOCOL,
        "policy": policy_name(policy),
        "kind": str(config_field(policy, "kind", "")),
        "action_dim": spec.action_dim,
        "action_horizon": horizon,
        "image_size": spec.image_size,
        "state_inputs": list(spec.state_inputs),
        "inputs": inputs,
        "observation_keys": OBSERVATION_KEYS if observation_keys is None else observation_keys,
        "sae_sites": sites,
        "intervention_id": intervention_id,
        "governor": governor,
        "control": f"send {{'{CONTROL_KEY}': {{'op': 'set' | 'off' | 'status' | 'end_episode', ...}}}} on a "
                   "connection that presented the API key",
    }


__all__ = ["PROTOCOL", "CONTROL_KEY", "MAX_STEP", "MAX_PATH_STEPS", "OBSERVATION_KEYS", "RequestError", "ObservationSpec", "ParsedRequest",
           "parse_observation", "observation_spec", "metadata", "fit_image", "MAX_IMAGE_SIDE",
           "MAX_INFERENCE_DELAY"]
