"""OpenVLA's evaluation protocols, as :class:`~eventsae.envs.libero_protocol.EvalProtocol` data.

LIBERO follows ``openvla/openvla``'s ``experiments/robot/libero/run_libero_eval.py`` (with ``libero_utils.py``,
``robot_utils.py`` and ``openvla_utils.py``):

* 7-d actions, all sent to the env; the gripper (last dimension, [0, 1] with 1 = open after the RLDS loader's flip)
  mapped to [-1, +1], binarised and inverted (``normalize_gripper_action(binarize=True)``,
  ``invert_gripper_action``);
* the agent view rendered at 256 px, flipped by 180 degrees, JPEG-encoded and decoded, lanczos3-resized to 224, then
  (``center_crop=True``, upstream's default and required for the ``image_aug`` fine-tunes) a centre crop of 0.9 of
  the area resized back to 224, each step as TensorFlow computes it (the decode with libjpeg's fast integer IDCT,
  TensorFlow's antialiased lanczos3 weights); the processor then resizes (bicubic, PIL) and normalises per tower;
* no proprioceptive state; one action per inference; 10 no-op steps after the initial state;
* un-normalisation with the suite's ``norm_stats`` key, else ``<suite>_no_noops``; ``dataset_statistics.json`` in the
  checkpoint folder replaces ``config.json``'s ``norm_stats`` when present (``get_vla``).

Meta-World has no upstream OpenVLA evaluation: eventsae's own mapping of a 7-d model to the 4-d action
(Δxyz, gripper: ``[0, 1, 2, 6]``, rotation dropped) runs with a warning saying so.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from eventsae.envs.libero_protocol import EvalProtocol, GripperConvention, ImagePipeline

OPENVLA_LIBERO_HORIZONS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
                           "libero_90": 400}
"""``max_steps`` per suite in ``experiments/robot/libero/run_libero_eval.py`` (policy steps after the 10 waits)."""

UPSTREAM_LIBERO = "openvla/openvla experiments/robot/libero/run_libero_eval.py"
LIBERO_ACTION_DIM = 7
CENTER_CROP_AREA = 0.9
METAWORLD_FROM_7D = (0, 1, 2, 6)  # Δx, Δy, Δz, gripper of a (Δxyz, Δrpy, gripper) action

LIBERO_IMAGES = ImagePipeline(render_size=256, flip_180=True, jpeg_quality=95, jpeg_decode="fast", resize=224,
                              resize_filter="lanczos3", center_crop_area=CENTER_CROP_AREA)
"""Upstream's LIBERO image steps before the processor, as TensorFlow computes them (``tf.image.encode_jpeg``'s
default quality is 95; ``tf.io.decode_image`` decodes with libjpeg's fast integer IDCT; ``tf.image.resize``'s
antialiased lanczos3)."""

OPENVLA_LIBERO_GRIPPER = GripperConvention(unit_to_signed=True, binarize=True, invert=True)


def default_action_map(model_dim: int) -> list[int]:
    """Meta-World's map of a ``model_dim``-d model: Δxyz + gripper of a 7-d model, else the identity."""
    return list(METAWORLD_FROM_7D) if model_dim == 7 else list(range(model_dim))


def openvla_protocol(world: str, *, model_action_dim: int, name: str = "", center_crop: bool = True,
                     action_map: Sequence[int] | None = None, unnorm_key: str | None = None,
                     trained_with_image_aug: bool = False) -> EvalProtocol:
    """The protocol an OpenVLA checkpoint is evaluated with in ``world``.

    ``center_crop`` / ``action_map`` / ``unnorm_key``: the checkpoint's ``eventsae_adapter.json`` overrides.
    ``trained_with_image_aug``: the folder name says ``image_aug`` (upstream then asserts ``center_crop``).
    Combinations upstream never ran are kept as the protocol's ``refusals`` or ``warnings``.
    """
    who = f"openvla:{name}" if name else "openvla"
    refusals: list[str] = []
    warnings: list[str] = []
    if world == "libero":
        amap = list(action_map) if action_map is not None else list(range(model_action_dim))
        if model_action_dim != LIBERO_ACTION_DIM:
            refusals.append(f"{who} has {model_action_dim}-d actions; LIBERO's OpenVLA evaluation sends all 7 "
                            "(Δxyz, Δaxis-angle, gripper)")
        elif amap != list(range(LIBERO_ACTION_DIM)):
            refusals.append(f"action_map {amap} on LIBERO; upstream steps the env with the model's 7 dimensions "
                            "in order ([0, 1, 2, 3, 4, 5, 6])")
        if not center_crop:
            if trained_with_image_aug:
                refusals.append(f"{who} was fine-tuned with image augmentation (image_aug) and center_crop is off; "
                                "upstream asserts center_crop=True for such checkpoints")
            else:
                warnings.append(f"{who}: center_crop is off; upstream's LIBERO evaluation crops by default and its "
                                "README calls the crop important for the LIBERO fine-tunes")
        images = LIBERO_IMAGES if center_crop else LIBERO_IMAGES.model_copy(update={"center_crop_area": None})
        return EvalProtocol(name="openvla-libero", world="libero", upstream=UPSTREAM_LIBERO,
                            model_action_dim=model_action_dim, action_dim=len(amap), action_map=tuple(amap),
                            gripper=OPENVLA_LIBERO_GRIPPER, images=images, cameras={"image": "agentview"},
                            state="none", unnorm_key=unnorm_key, unnorm_fallback="_no_noops",
                            actions_per_inference=1, settle_steps=10, horizons=dict(OPENVLA_LIBERO_HORIZONS),
                            refusals=tuple(refusals), warnings=tuple(warnings))
    if world != "metaworld":
        raise ValueError(f"no OpenVLA protocol for world {world!r} (metaworld, libero)")
    amap = list(action_map) if action_map is not None else default_action_map(model_action_dim)
    if model_action_dim == 7 and amap == list(METAWORLD_FROM_7D):
        warnings.append(f"{who}: upstream never evaluated OpenVLA on Meta-World; its 7-d actions are mapped to "
                        "Meta-World's 4 with map [0, 1, 2, 6] (rotation dropped, gripper as output)")
    return EvalProtocol(name="openvla-metaworld", world="metaworld", upstream="", model_action_dim=model_action_dim,
                        action_dim=len(amap), action_map=tuple(amap), unnorm_key=unnorm_key, settle_steps=0,
                        refusals=tuple(refusals), warnings=tuple(warnings))


def folder_protocol(folder: str | Path, world: str) -> EvalProtocol:
    """The protocol of the checkpoint folder ``folder`` in ``world``, from its files alone (no weights read):
    ``config.json``'s ``norm_stats`` (or ``dataset_statistics.json``) for the action width, ``eventsae_adapter.json``
    for the overrides. The same protocol :meth:`OpenVLAPolicy.eval_protocol` gives once the folder is loaded."""
    folder = Path(folder)

    def read(name: str) -> dict:
        path = folder / name
        if not path.exists():
            return {}
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: cannot be read as JSON ({exc})") from exc
        return data if isinstance(data, dict) else {}

    stats = read("dataset_statistics.json") or read("config.json").get("norm_stats") or {}
    if not stats:
        raise ValueError(f"openvla:{folder}: no norm_stats in config.json nor dataset_statistics.json")
    dims = {len(v["action"]["q01"]) for v in stats.values()}
    if len(dims) != 1:
        raise ValueError(f"openvla:{folder}: its statistics disagree on the action width ({sorted(dims)})")
    extra = read("eventsae_adapter.json")
    model_dim = dims.pop()
    amap = extra.get("action_map")
    if world != "libero" and amap is None:
        amap = default_action_map(model_dim)
    return openvla_protocol(world, model_action_dim=model_dim, name=folder.name,
                            center_crop=bool(extra.get("center_crop", True)), action_map=amap,
                            unnorm_key=extra.get("unnorm_key"), trained_with_image_aug="image_aug" in str(folder))


__all__ = ["CENTER_CROP_AREA", "LIBERO_IMAGES", "METAWORLD_FROM_7D", "OPENVLA_LIBERO_GRIPPER", "OPENVLA_LIBERO_HORIZONS",
           "UPSTREAM_LIBERO", "default_action_map", "folder_protocol", "openvla_protocol"]
