"""Input maps of ``eventsae serve --inputs``: openpi's example clients' observations as the served policy's.

openpi's robot-side examples each send their own keys (LIBERO ``observation/image``, DROID
``observation/exterior_image_1_left``, ALOHA an ``images`` map, ...). The server is started with one map
(:data:`INPUT_MAPS`), and :func:`translate` turns each observation the client sends into the server's own format
(:data:`eventsae.serve.protocol.OBSERVATION_KEYS`), which :func:`~eventsae.serve.protocol.parse_observation` then
checks as it checks any observation (and resizes the image to the policy's size):

* the map's camera image becomes ``image`` (ALOHA's channels-first [3, H, W] images are transposed); its other
  cameras are accepted and not used (the built-ins see one camera);
* its state layout becomes ``proprio`` (end-effector xyz and gripper opening in [0, 1]): LIBERO's eef position and
  finger positions, DROID's Panda joint angles through forward kinematics (or its ``cartesian_position`` when sent),
  ALOHA's left arm through the ViperX 300s' forward kinematics; a state of another width is refused naming the width
  expected and the one sent;
* ``prompt`` stays ``prompt`` (ALOHA's client sends none: the server's ``--default-prompt`` fills in);
* the server's own optional keys (``step``, ``episode``, ``reset``, ``obj_pos``, ``goal_pos``, ``ee_path``, ...) keep
  their names in every map.

The ``eventsae`` map is the server's own format, unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from eventsae.serve.kinematics import panda_flange_position, vx300s_gripper_position
from eventsae.serve.protocol import OBSERVATION_KEYS, RequestError

# robosuite's Panda gripper: each finger joint travels 0.04 m (finger 1 in [0, 0.04], finger 2 in [-0.04, 0]).
PANDA_FINGER_SPAN = 0.08
# The server's own keys every map passes on under their own names (all optional).
OWN_KEYS = tuple(k for k in OBSERVATION_KEYS if k not in ("image", "prompt", "proprio"))


@dataclass(frozen=True)
class StateKey:
    key: str
    width: int
    meaning: str


@dataclass(frozen=True)
class InputMap:
    """One client convention: where its camera image and state are, and how its state becomes ``proprio``."""

    name: str
    image: tuple[str, ...]  # the key path of the policy's camera image
    other_images: tuple[str, ...]  # the client's other camera keys under image[:-1], accepted and not used
    state: tuple[StateKey, ...]
    optional_state: tuple[StateKey, ...]
    to_proprio: Callable[[dict[str, np.ndarray]], np.ndarray]
    state_note: str

    def keys(self) -> dict[str, str]:
        """The map's keys and what each means (the metadata's ``observation_keys``)."""
        out = {"/".join(self.image) if len(self.image) == 1 else f"{self.image[0]}[{self.image[1]!r}]":
               "uint8 [H, W, 3] (or [3, H, W]) of any size: the policy's camera (resized and centre-cropped)"}
        for other in self.other_images:
            out[other if len(self.image) == 1 else f"{self.image[0]}[{other!r}]"] = "accepted, not used"
        for s in self.state:
            out[s.key] = f"float [{s.width}]: {s.meaning}"
        for s in self.optional_state:
            out[s.key] = f"float [{s.width}], optional: {s.meaning}"
        out["prompt"] = "str, the instruction (default: the server's --default-prompt)"
        out.update({k: OBSERVATION_KEYS[k] for k in OWN_KEYS})
        return out


def _libero(state: dict[str, np.ndarray]) -> np.ndarray:
    s = state["observation/state"]
    opening = np.clip((s[6] - s[7]) / PANDA_FINGER_SPAN, 0.0, 1.0)
    return np.array([s[0], s[1], s[2], opening])


def _droid(state: dict[str, np.ndarray]) -> np.ndarray:
    cart = state.get("observation/cartesian_position")
    xyz = cart[:3] if cart is not None else panda_flange_position(state["observation/joint_position"])
    closed = float(state["observation/gripper_position"][0])
    return np.array([xyz[0], xyz[1], xyz[2], np.clip(1.0 - closed, 0.0, 1.0)])


def _aloha(state: dict[str, np.ndarray]) -> np.ndarray:
    s = state["state"]
    xyz = vx300s_gripper_position(s[:6])
    return np.array([xyz[0], xyz[1], xyz[2], np.clip(s[6], 0.0, 1.0)])


INPUT_MAPS: dict[str, InputMap | None] = {
    "eventsae": None,
    "libero": InputMap(
        "libero", ("observation/image",), ("observation/wrist_image",),
        (StateKey("observation/state", 8, "eef xyz (m), eef axis-angle (3), gripper finger positions (2)"),), (),
        _libero, "proprio = (eef xyz, (finger 1 - finger 2) / 0.08 clipped to [0, 1])"),
    "droid": InputMap(
        "droid", ("observation/exterior_image_1_left",),
        ("observation/wrist_image_left", "observation/exterior_image_2_left"),
        (StateKey("observation/joint_position", 7, "Franka Panda joint angles (rad)"),
         StateKey("observation/gripper_position", 1, "gripper position, 0 open .. 1 closed")),
        (StateKey("observation/cartesian_position", 6, "eef xyz (m) and orientation (3): its xyz is used"),),
        _droid, "proprio = (Panda flange xyz by forward kinematics, or cartesian_position[:3]; 1 - gripper_position)"),
    "aloha": InputMap(
        "aloha", ("images", "cam_high"), ("cam_low", "cam_left_wrist", "cam_right_wrist"),
        (StateKey("state", 14, "left arm joints (6), left gripper (0 closed .. 1 open), right arm joints (6), "
                               "right gripper"),), (),
        _aloha, "proprio = (left ViperX 300s gripper-link xyz by forward kinematics, left gripper); the right arm "
                "is not used"),
}


def input_map(name: str) -> InputMap | None:
    """The map called ``name`` (None: the server's own format); ValueError naming the maps for another name."""
    if name not in INPUT_MAPS:
        raise ValueError(f"unknown input map {name!r}; known: {', '.join(INPUT_MAPS)}")
    return INPUT_MAPS[name]


def _state_value(msg: dict, s: StateKey, name: str) -> np.ndarray:
    v = msg[s.key]
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v]
    try:
        arr = np.asarray(v, dtype=np.float64) if isinstance(v, (list, np.ndarray)) else None
    except (TypeError, ValueError):
        arr = None
    if arr is None:
        raise RequestError(f"observation key {s.key!r}: expected a float array of {s.width} values "
                           f"({s.meaning}), got {type(v).__name__}")
    if arr.ndim != 1 or arr.shape[0] != s.width:
        raise RequestError(f"observation key {s.key!r}: --inputs {name} expects {s.width} values ({s.meaning}), "
                           f"got shape {tuple(arr.shape)}")
    if not np.isfinite(arr).all():
        raise RequestError(f"observation key {s.key!r}: holds NaN or Inf")
    return arr


def _camera(msg: dict, m: InputMap) -> Any:
    if m.image[0] not in msg:
        raise RequestError(f"observation lacks {m.image[0]!r} (--inputs {m.name})")
    img = msg[m.image[0]]
    if len(m.image) == 2:
        known = (m.image[1], *m.other_images)
        if not isinstance(img, dict) or m.image[1] not in img:
            raise RequestError(f"observation key {m.image[0]!r}: expected a map with the camera {m.image[1]!r}")
        unknown = sorted(str(k) for k in img if k not in known)
        if unknown:
            raise RequestError(f"observation key {m.image[0]!r}: unknown cameras {unknown[:5]}; known: "
                               f"{', '.join(known)}")
        img = img[m.image[1]]
    if isinstance(img, np.ndarray) and img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = np.ascontiguousarray(img.transpose(1, 2, 0))  # channels first, as ALOHA's client sends them
    return img


def translate(msg: dict, m: InputMap | None, default_prompt: str | None = None) -> dict:
    """The observation ``msg`` (sent in map ``m``'s keys) in the server's own keys; RequestError naming the key."""
    if m is None:
        out = dict(msg)
    else:
        known = {m.image[0], *(m.other_images if len(m.image) == 1 else ()), *(s.key for s in m.state),
                 *(s.key for s in m.optional_state), "prompt", *OWN_KEYS}
        unknown = sorted(str(k) for k in msg if k not in known)
        if unknown:
            raise RequestError(f"unknown observation keys {unknown[:5]} for --inputs {m.name}; known: "
                               f"{', '.join(sorted(known))}")
        missing = [s.key for s in m.state if s.key not in msg]
        if missing:
            raise RequestError(f"observation lacks {missing} (--inputs {m.name}: {m.state_note})")
        state = {s.key: _state_value(msg, s, m.name) for s in (*m.state, *m.optional_state) if s.key in msg}
        out = {k: msg[k] for k in OWN_KEYS if k in msg}
        out["image"] = _camera(msg, m)
        out["proprio"] = m.to_proprio(state).astype(np.float64)
        if "prompt" in msg:
            out["prompt"] = msg["prompt"]
    if default_prompt and out.get("prompt", out.get("instruction")) is None:
        out["prompt"] = default_prompt
    return out


__all__ = ["INPUT_MAPS", "InputMap", "StateKey", "input_map", "translate", "OWN_KEYS", "PANDA_FINGER_SPAN"]
