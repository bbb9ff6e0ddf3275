"""LeRobot's evaluation protocols (SmolVLA, pi0, pi0.5) as :class:`~eventsae.envs.libero_protocol.EvalProtocol` data,
and the observation -> LeRobot batch mapping. Nothing here imports LeRobot, so it is tested in the main environment.

LIBERO follows ``huggingface/lerobot``'s ``src/lerobot/envs/libero.py`` (``LiberoEnv``) and
``src/lerobot/processor/env_processor.py`` (``LiberoProcessorStep``):

* cameras: robosuite's ``agentview_image`` -> ``observation.images.image``, ``robot0_eye_in_hand_image`` ->
  ``observation.images.image2`` (``camera_name_mapping``), rendered at 256 x 256 (``observation_height/width``) and
  flipped in H and W (180 degrees) by the processor; no JPEG, resize or crop before the policy's own pre-processor;
* state: eef position (3), eef quaternion as axis-angle (3), gripper joint positions (2) = 8-d float32;
* actions: the policy's 7-d action sent to ``env.step`` as it is (no gripper conversion); the policy's own
  post-processor un-normalises (no un-normalisation key); ``n_action_steps`` actions of a chunk per inference;
* 10 no-op steps after the initial state (``num_steps_wait``).

Meta-World has no LeRobot evaluation: eventsae's own mapping (the first 4 action dimensions, every camera the env
image, ``proprio`` zero-padded to the state width) runs with a warning.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eventsae.envs.libero_protocol import LIBERO_STATE_DIM, EvalProtocol, ImagePipeline

UPSTREAM_LIBERO = ("huggingface/lerobot 0.7.1 src/lerobot/sim/integrations/libero.py (LiberoEnv; "
                   "src/lerobot/envs/libero.py before 0.7) + src/lerobot/processor/env_processor.py (LiberoProcessorStep)")
LIBERO_ACTION_DIM = 7
LIBERO_CAMERAS = {"image": "agentview", "image2": "robot0_eye_in_hand"}
"""LeRobot's camera names (after ``observation.images.``) -> the LIBERO scene's cameras."""
LIBERO_IMAGES = ImagePipeline(render_size=256, flip_180=True)
IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
LEROBOT_LIBERO_HORIZONS = {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
                           "libero_90": 400}
"""LeRobot's ``TASK_SUITE_MAX_STEPS`` (its LIBERO env's episode length per suite; 280 for libero_spatial where
OpenVLA's evaluation uses 220)."""


def libero_camera(key: str) -> str | None:
    """The LIBERO camera a LeRobot visual input reads (``observation.images.image`` -> ``agentview``,
    ``observation.images.image2`` -> ``robot0_eye_in_hand``), else None."""
    name = key[len(IMAGE_PREFIX):] if key.startswith(IMAGE_PREFIX) else key
    return LIBERO_CAMERAS.get(name)


def lerobot_protocol(world: str, *, policy_type: str, action_dim: int, n_action_steps: int,
                     visual_keys: Sequence[str], state_dim: int, name: str = "",
                     action_map: Sequence[int] | None = None) -> EvalProtocol:
    """The protocol a LeRobot ``policy_type`` policy (``smolvla``, ``pi0``, ``pi05``) is evaluated with in ``world``."""
    who = f"lerobot:{name}" if name else f"lerobot-{policy_type}"
    refusals: list[str] = []
    warnings: list[str] = []
    if world == "libero":
        amap = list(action_map) if action_map is not None else list(range(action_dim))
        if action_dim != LIBERO_ACTION_DIM:
            refusals.append(f"{who} has {action_dim}-d actions; LeRobot's LIBERO env steps with 7")
        elif amap != list(range(LIBERO_ACTION_DIM)):
            refusals.append(f"action_map {amap} on LIBERO; LeRobot sends the policy's 7 dimensions in order")
        cameras: dict[str, str] = {}
        for key in visual_keys:
            cam = libero_camera(key)
            if cam is None:
                refusals.append(f"{who} reads camera {key!r}; LeRobot's LIBERO env gives "
                                f"{', '.join(IMAGE_PREFIX + k for k in LIBERO_CAMERAS)}")
            else:
                cameras[key] = cam
        if state_dim not in (0, LIBERO_STATE_DIM):
            refusals.append(f"{who} reads a {state_dim}-d state; LeRobot's LIBERO state is 8-d (eef position, "
                            "axis-angle, gripper qpos)")
        return EvalProtocol(name=f"lerobot-{policy_type}-libero", world="libero", upstream=UPSTREAM_LIBERO,
                            model_action_dim=action_dim, action_dim=len(amap), action_map=tuple(amap),
                            images=LIBERO_IMAGES, cameras=cameras, unnorm_by="policy",
                            state="libero_eef_axisangle_gripper" if state_dim else "none",
                            actions_per_inference=int(n_action_steps), settle_steps=10,
                            horizons=dict(LEROBOT_LIBERO_HORIZONS), refusals=tuple(refusals))
    if world != "metaworld":
        raise ValueError(f"no LeRobot protocol for world {world!r} (metaworld, libero)")
    amap = list(action_map) if action_map is not None else list(range(min(4, action_dim)))
    warnings.append(f"{who}: LeRobot has no Meta-World evaluation; eventsae sends the first {len(amap)} action "
                    "dimensions, the env image to every camera and the proprio vector as the state")
    return EvalProtocol(name=f"lerobot-{policy_type}-metaworld", world="metaworld", model_action_dim=action_dim,
                        action_dim=len(amap), action_map=tuple(amap), state="proprio", unnorm_by="policy",
                        actions_per_inference=int(n_action_steps), settle_steps=0, refusals=tuple(refusals),
                        warnings=tuple(warnings))


def config_protocol(cfg: dict[str, Any], world: str, name: str = "") -> EvalProtocol:
    """:func:`lerobot_protocol` from a LeRobot ``config.json`` (``type``, ``input_features``, ``output_features``,
    ``n_action_steps``)."""
    feats = cfg.get("input_features") or {}
    visual = [k for k, f in feats.items() if str(f.get("type")) in ("VISUAL", "FeatureType.VISUAL")]
    state = feats.get(STATE_KEY)
    try:
        action_dim = int(cfg["output_features"]["action"]["shape"][0])
    except (KeyError, IndexError, TypeError) as exc:
        raise ValueError(f"lerobot:{name}: config.json has no output_features.action.shape ({exc!r})") from exc
    return lerobot_protocol(world, policy_type=str(cfg.get("type", "")), action_dim=action_dim,
                            n_action_steps=int(cfg.get("n_action_steps", 1)), visual_keys=visual,
                            state_dim=int(state["shape"][0]) if state else 0, name=name)


def folder_protocol(folder: str | Path, world: str) -> EvalProtocol:
    """The protocol of a LeRobot checkpoint folder, from its ``config.json`` alone."""
    folder = Path(folder)
    try:
        cfg = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"lerobot:{folder}: config.json cannot be read ({exc})") from exc
    return config_protocol(cfg, world, folder.name)


def lerobot_inputs(obs, protocol: EvalProtocol, visual_keys: Sequence[str], state_width: int
                   ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """(visual key -> float32 [B, 3, H, W] in [0, 1], state float32 [B, state_width] or None) of an Observation.

    LIBERO: each key gets its camera's view from the env (``obs.views`` by ``obs.view_keys``; a ValueError naming
    the missing camera otherwise) and the state is the env's 8-d ``obs.state``. Elsewhere every key gets
    ``obs.image`` and the state is ``obs.proprio`` zero-padded or cut to ``state_width``."""
    images: dict[str, np.ndarray] = {}
    if protocol.world == "libero":
        have = list(getattr(obs, "view_keys", ()))
        views = getattr(obs, "views", None)
        for key in visual_keys:
            if key not in have or views is None:
                raise ValueError(f"{protocol.name}: the observation has no view for {key!r} "
                                 f"(camera {protocol.cameras.get(key)}; views {have}); build the LIBERO env with the "
                                 "policy's protocol")
            images[key] = np.asarray(views)[:, have.index(key)].transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        state = None
        if state_width:
            st = np.asarray(getattr(obs, "state", np.zeros((len(obs.instruction), 0))), np.float32)
            if st.shape[1] != state_width:
                raise ValueError(f"{protocol.name}: the env's state is {st.shape[1]}-d, the policy reads {state_width}")
            state = st
        return images, state
    img = np.asarray(obs.image).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    images = {k: img for k in visual_keys}
    state = None
    if state_width:
        prop = np.asarray(obs.proprio, np.float32)
        state = np.zeros((prop.shape[0], state_width), np.float32)
        w = min(state_width, prop.shape[1])
        state[:, :w] = prop[:, :w]
    return images, state


__all__ = ["IMAGE_PREFIX", "LEROBOT_LIBERO_HORIZONS", "LIBERO_CAMERAS", "LIBERO_IMAGES", "STATE_KEY", "UPSTREAM_LIBERO", "config_protocol",
           "folder_protocol", "lerobot_inputs", "lerobot_protocol", "libero_camera"]
