"""Evaluation protocols: how a policy family is evaluated in a world, as data the adapter carries and the world applies.

A real VLA acts as it was trained to only when the world hands it inputs prepared the way its authors' evaluation
prepared them, and steps the simulator with its actions converted the way that evaluation converts them. An
:class:`EvalProtocol` states every such choice:

* ``action_dim`` / ``action_map``: the width of the env's action and, per env dimension, the model dimension it takes
  (LIBERO: all 7, delta position, delta axis-angle rotation, gripper);
* ``gripper`` (:class:`GripperConvention`): the conversion of the model's gripper output to the env's sign
  (LIBERO: -1 opens, +1 closes);
* ``images`` (:class:`ImagePipeline`): the render size, the 180-degree flip, a JPEG round trip, the resize filter and
  a centre crop, in upstream's order;
* ``cameras``: the policy's image inputs and the env camera each one gets (agent view, wrist view);
* ``state``: the proprioceptive layout (``libero_eef_axisangle_gripper``: eef position (3), eef orientation as
  axis-angle (3), the two finger joint positions (2) = 8-d);
* ``unnorm_key`` / ``unnorm_fallback``: which dataset statistics un-normalise the actions, and the suffix tried when
  the suite's own key is missing (OpenVLA's ``<suite>_no_noops``);
* ``actions_per_inference`` (open-loop steps of a chunk) and ``settle_steps`` (no-op steps after the initial state);
* ``horizons``: the policy steps of an episode per suite, after the settle steps (OpenVLA's ``run_libero_eval.py``:
  220 / 280 / 300 / 520; LeRobot's ``TASK_SUITE_MAX_STEPS``: 280 for libero_spatial, the rest the same); a suite not
  named keeps the LIBERO table's (:data:`~eventsae.envs.libero_suites.LIBERO_MAX_STEPS`).

The world (:class:`~eventsae.envs.libero.LiberoBatchEnv`) applies the observation side (cameras, render size, flip,
image pipeline, state); the adapter the action side (map, gripper, un-normalisation key), so that a recorded action
is what the env executed. :func:`check_protocol` refuses a combination upstream never evaluated.

The image steps follow ``openvla/openvla``'s ``experiments/robot/libero/libero_utils.py`` (``get_libero_image``,
``resize_image``: 256 px render, flip, JPEG encode/decode, lanczos3 resize to 224) and
``experiments/robot/openvla_utils.py`` (``crop_and_resize``: a centre crop of 0.9 of the area, bilinear back to 224,
as TensorFlow's ``crop_and_resize`` samples). Upstream runs these in TensorFlow; here each is TensorFlow's
arithmetic without TensorFlow:

* the JPEG round trip (``jpeg_decode="fast"``) encodes with PIL (libjpeg-turbo at ``quality``, 4:2:0, as
  ``tf.image.encode_jpeg``'s defaults) and decodes with libjpeg-turbo's integer-fast IDCT and fancy upsampling
  (simplejpeg), as ``tf.io.decode_image`` does; PIL's decoder (``"accurate"``: the slow integer IDCT) cannot select
  that IDCT;
* the resize (``resize_filter="lanczos3"``) is ``tf.image.resize(method="lanczos3", antialias=True)``'s separable
  resampling (TensorFlow's ``scale_and_translate`` kernel weights in float32, rows then columns) then round, clip,
  uint8, written out in numpy;
* the crop is TensorFlow's ``crop_and_resize`` sampling formula written out in numpy.

On rendered frames (``scripts/tf_image_parity.py``, docs/real_vlas.md) the JPEG round trip equals TensorFlow's
exactly and the resize and the whole chain are within one uint8 level of it; PIL's lanczos and PIL's decode (kept as
``"lanczos"`` / ``"accurate"`` for other uses) are up to 29 and 18 levels away.
"""

from __future__ import annotations

import io
import math
from functools import lru_cache
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

LIBERO_STATE_DIM = 8
StateLayout = Literal["none", "proprio", "libero_eef_axisangle_gripper"]
ResizeFilter = Literal["lanczos3", "lanczos", "bicubic", "bilinear", "nearest"]
"""``lanczos3``: TensorFlow's antialiased lanczos3 (:func:`tf_lanczos3_resize`); the others PIL's filters."""
JpegDecode = Literal["accurate", "fast"]
"""``accurate``: PIL's decoder (libjpeg's slow integer IDCT); ``fast``: libjpeg's integer-fast IDCT with fancy
upsampling, as TensorFlow's ``decode_image`` decodes by default."""


class ProtocolError(ValueError):
    """A policy / world combination its authors never evaluated (a ValueError: the CLI prints it as one line)."""


class GripperConvention(BaseModel):
    """The model's gripper output -> the env's gripper command (the last env action dimension)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    unit_to_signed: bool = Field(default=False, description="map [0, 1] to [-1, +1]: y = 2 x - 1")
    binarize: bool = Field(default=False, description="then sign(y) (0 stays 0, as numpy's sign)")
    invert: bool = Field(default=False, description="then -y (OpenVLA's RLDS loader stored 0 = close, 1 = open)")

    def describe(self) -> str:
        steps = [s for s, on in (("[0,1]->[-1,+1]", self.unit_to_signed), ("binarised", self.binarize),
                                 ("sign inverted", self.invert)) if on]
        return ", ".join(steps) or "as the model outputs it"


class ImagePipeline(BaseModel):
    """What happens to a rendered camera image before the policy's own processor, in this order."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    render_size: int | None = Field(default=None, gt=0, description=(
        "render each camera at this size (None: the env's image size)"))
    flip_180: bool = Field(default=True, description=(
        "rotate robosuite's frame by 180 degrees (LIBERO's policies see it so)"))
    jpeg_quality: int | None = Field(default=None, ge=1, le=100, description="JPEG encode + decode at this quality")
    jpeg_decode: JpegDecode = Field(default="accurate", description=(
        "accurate: PIL's decoder; fast: libjpeg's integer-fast IDCT with fancy upsampling (TensorFlow's decode_image)"))
    resize: int | None = Field(default=None, gt=0, description="resize to resize x resize with resize_filter")
    resize_filter: ResizeFilter = Field(default="lanczos", description=(
        "lanczos3: TensorFlow's antialiased lanczos3 (numpy); lanczos, bicubic, bilinear, nearest: PIL's"))
    center_crop_area: float | None = Field(default=None, gt=0, le=1, description=(
        "centre crop of this fraction of the area (side sqrt(area)), resized back bilinearly"))

    def describe(self) -> str:
        steps = [f"render {self.render_size} px" if self.render_size else "render at the env's size"]
        if self.flip_180:
            steps.append("180-degree flip")
        if self.jpeg_quality is not None:
            decoder = ("libjpeg's fast integer IDCT decode, as TensorFlow's" if self.jpeg_decode == "fast"
                       else "PIL's decode")
            steps.append(f"JPEG round trip (quality {self.jpeg_quality}, {decoder})")
        if self.resize is not None:
            how = ("TensorFlow's antialiased lanczos3" if self.resize_filter == "lanczos3"
                   else f"PIL {self.resize_filter}")
            steps.append(f"{how} resize to {self.resize}")
        steps.append(f"centre crop {self.center_crop_area:g} of the area" if self.center_crop_area else "no centre crop")
        return ", ".join(steps)


class EvalProtocol(BaseModel):
    """How one policy family is evaluated in one world (module docstring)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    name: str
    world: Literal["metaworld", "libero"]
    upstream: str = Field(default="", description="the evaluation script this follows ('' when upstream has none)")
    model_action_dim: int = Field(gt=0)
    action_dim: int = Field(gt=0)
    action_map: tuple[int, ...]
    gripper: GripperConvention = GripperConvention()
    images: ImagePipeline = ImagePipeline(flip_180=False)
    cameras: dict[str, str] = Field(default_factory=dict, description="policy image input -> env camera (ordered)")
    state: StateLayout = "none"
    unnorm_by: Literal["statistics", "policy"] = Field(default="statistics", description=(
        "statistics: the adapter un-normalises with a key of the checkpoint's statistics; policy: the policy's own "
        "post-processor does"))
    unnorm_key: str | None = None
    unnorm_fallback: str | None = None
    actions_per_inference: int = Field(default=1, gt=0)
    settle_steps: int = Field(default=10, ge=0)
    horizons: dict[str, int] = Field(default_factory=dict, description=(
        "suite -> policy steps per episode after the settle steps (a suite not named: the world's table)"))
    refusals: tuple[str, ...] = Field(default=(), description="why this combination is refused (empty: it runs)")
    warnings: tuple[str, ...] = ()

    @model_validator(mode="after")
    def _map_fits(self) -> "EvalProtocol":
        if len(self.action_map) != self.action_dim:
            raise ValueError(f"{self.name}: action_map {list(self.action_map)} has {len(self.action_map)} entries "
                             f"for a {self.action_dim}-d env action")
        bad = [i for i in self.action_map if not 0 <= i < self.model_action_dim]
        if bad:
            raise ValueError(f"{self.name}: action_map {list(self.action_map)} must index the model's "
                             f"{self.model_action_dim} action dimensions")
        return self

    def horizon(self, suite: str, default: int) -> int:
        """The episode length (policy steps) upstream gives a task of ``suite``; ``default`` where it names none."""
        return int(self.horizons.get(suite, default))

    def describe(self) -> str:
        """One paragraph: every choice of the protocol, for the log before a run."""
        if self.unnorm_by == "policy":
            unnorm = "the policy's own post-processor"
        elif self.unnorm_key:
            unnorm = f"statistics {self.unnorm_key!r}"
        elif self.world == "libero":
            unnorm = "the suite's statistics" + (f" (else <suite>{self.unnorm_fallback})" if self.unnorm_fallback else "")
        else:
            unnorm = "the checkpoint's only statistics"
        cams = ", ".join(f"{k} <- {v}" for k, v in self.cameras.items()) or "the env image"
        return (f"protocol {self.name} ({self.upstream or 'no upstream evaluation'}): {self.model_action_dim}-d model "
                f"actions -> {self.action_dim}-d env actions via map {list(self.action_map)}; gripper "
                f"{self.gripper.describe()}; images: {self.images.describe()}; cameras: {cams}; state: {self.state}; "
                f"un-normalisation: {unnorm}; {self.actions_per_inference} action(s) per inference; "
                f"{self.settle_steps} settle steps"
                + ("; horizons " + ", ".join(f"{k} {v}" for k, v in self.horizons.items()) if self.horizons else ""))


def episode_steps(protocol: EvalProtocol | None, suite: str, default: int, max_steps: int | None = None) -> int:
    """An episode's policy steps: ``max_steps`` when given (the user's cap), else the protocol's horizon for
    ``suite`` (upstream's), else ``default`` (the world's table)."""
    if max_steps is not None:
        return int(max_steps)
    return protocol.horizon(suite, default) if protocol is not None else int(default)


# ---------------------------------------------------------------------------------------------------- actions


def env_actions(raw: np.ndarray, protocol: EvalProtocol) -> np.ndarray:
    """Un-normalised model actions float [B, model_action_dim] -> the env's float32 [B, action_dim] in [-1, 1].

    ``raw[:, action_map]``, then the gripper convention on the last env dimension (OpenVLA's LIBERO evaluation:
    ``normalize_gripper_action(binarize=True)`` then ``invert_gripper_action``, ``experiments/robot/robot_utils.py``),
    then clipped to [-1, 1].
    """
    a = np.asarray(raw, np.float64)
    if a.ndim != 2 or a.shape[1] != protocol.model_action_dim:
        raise ValueError(f"{protocol.name}: model actions must have shape (B, {protocol.model_action_dim}), got {a.shape}")
    out = a[:, list(protocol.action_map)].copy()
    g, conv = out[:, -1], protocol.gripper
    if conv.unit_to_signed:
        g = 2.0 * g - 1.0
    if conv.binarize:
        g = np.sign(g)
    if conv.invert:
        g = -g
    out[:, -1] = g
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def resolve_unnorm_key(available: list[str], protocol: EvalProtocol | None, suite: str | None,
                       explicit: str | None, where: str) -> str:
    """The statistics key that un-normalises actions (``run_libero_eval.py``'s rule).

    An explicit key wins. On LIBERO: the suite's key (``suite``), else ``suite + unnorm_fallback``
    (``libero_spatial_no_noops``), else a ValueError (upstream asserts the key is there: a fine-tune is per suite).
    Elsewhere: the only key. A ValueError naming ``where`` and the keys otherwise.
    """
    keys = sorted(available)
    if explicit is not None:
        if explicit not in available:
            raise ValueError(f"{where}: unnorm_key {explicit!r} is not in its statistics ({', '.join(keys)})")
        return explicit
    if protocol is not None and protocol.world == "libero" and suite is not None:
        tried = [suite] + ([suite + protocol.unnorm_fallback] if protocol.unnorm_fallback else [])
        for key in tried:
            if key in available:
                return key
        raise ValueError(f"{where}: no action statistics for suite {suite} ({' or '.join(tried)}; keys: "
                         f"{', '.join(keys)}); set unnorm_key in eventsae_adapter.json to evaluate it anyway")
    if len(available) == 1:
        return keys[0]
    raise ValueError(f"{where} was trained on {len(available)} datasets; set unnorm_key to one of "
                     f"{', '.join(keys)} (eventsae_adapter.json)")


# ---------------------------------------------------------------------------------------------------- state


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Unit quaternions float [B, 4] (x, y, z, w) -> axis-angle float64 [B, 3] (axis times angle in radians).

    robosuite's ``transform_utils.quat2axisangle`` row by row: w clipped to [-1, 1], zero where the rotation is (close
    to) none."""
    q = np.asarray(quat, np.float64).reshape(-1, 4)
    w = np.clip(q[:, 3], -1.0, 1.0)
    den = np.sqrt(1.0 - w * w)
    out = np.zeros((q.shape[0], 3))
    for i in range(q.shape[0]):
        if not math.isclose(den[i], 0.0):
            out[i] = q[i, :3] * 2.0 * math.acos(w[i]) / den[i]
    return out


def libero_state(eef_pos: np.ndarray, eef_quat_xyzw: np.ndarray, gripper_qpos: np.ndarray) -> np.ndarray:
    """float [B, 3], [B, 4], [B, 2] -> LeRobot's LIBERO state float32 [B, 8]: eef position, axis-angle, finger qpos
    (``LiberoProcessorStep``, ``src/lerobot/processor/env_processor.py``; the same vector OpenVLA's script builds)."""
    pos = np.asarray(eef_pos, np.float64).reshape(-1, 3)
    qpos = np.asarray(gripper_qpos, np.float64).reshape(-1, 2)
    return np.concatenate([pos, quat_to_axis_angle(eef_quat_xyzw), qpos], axis=1).astype(np.float32)


# ---------------------------------------------------------------------------------------------------- images

_PIL_FILTERS = {"lanczos": "LANCZOS", "bicubic": "BICUBIC", "bilinear": "BILINEAR", "nearest": "NEAREST"}


def pil_filter(name: str):
    """The PIL resampling filter called ``name`` (lanczos, bicubic, bilinear, nearest)."""
    from PIL import Image

    if name not in _PIL_FILTERS:
        raise ValueError(f"resize filter {name!r}; valid: {', '.join(_PIL_FILTERS)}")
    return getattr(Image.Resampling, _PIL_FILTERS[name])


def jpeg_round_trip(image: np.ndarray, quality: int = 95, decode: JpegDecode = "accurate") -> np.ndarray:
    """uint8 [H, W, 3] -> the same image JPEG-encoded at ``quality`` and decoded (uint8 [H, W, 3]).

    Encoded by PIL (libjpeg-turbo, 4:2:0 chroma, as ``tf.image.encode_jpeg``'s defaults).
    ``decode="accurate"``: PIL's decoder (slow integer IDCT, fancy upsampling); ``"fast"``: libjpeg-turbo's
    integer-fast IDCT with fancy upsampling (simplejpeg), as ``tf.io.decode_image`` decodes, which equals
    TensorFlow's round trip exactly on rendered frames (``scripts/tf_image_parity.py``).
    """
    from PIL import Image

    if decode not in ("accurate", "fast"):
        raise ValueError(f"JPEG decode {decode!r}; valid: accurate, fast")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="JPEG", quality=int(quality))
    if decode == "fast":
        import simplejpeg

        return np.asarray(simplejpeg.decode_jpeg(buf.getvalue(), colorspace="RGB", fastdct=True, fastupsample=False))
    buf.seek(0)
    with Image.open(buf) as im:
        return np.asarray(im.convert("RGB")).copy()


_PI32 = np.float32(3.14159265359)  # TensorFlow's kernel's pi (sampling_kernels.h), in float32
_LANCZOS_RADIUS = 3


@lru_cache(maxsize=32)
def lanczos3_weights(n_in: int, n_out: int) -> np.ndarray:
    """float32 [n_out, n_in]: TensorFlow's antialiased lanczos3 weights resampling ``n_in`` samples to ``n_out``
    (``scale_and_translate``'s ``ComputeSpansCore`` with ``LanczosKernelFunc(3)``), read-only and cached.

    Output ``x`` samples ``s = (x + 0.5) / scale`` (``scale = n_out / n_in``) with the kernel widened by
    ``ks = max(1 / scale, 1)`` (antialiasing when shrinking) over inputs ``ceil(s - 3 ks - 0.5)`` to
    ``floor(s + 3 ks - 0.5)`` clamped to the image; input ``j`` weighs ``lanczos3(|j + 0.5 - s| / ks)``
    (``0`` beyond 3, ``1`` at ``<= 1e-3``, else ``3 sin(pi t) sin(pi t / 3) / (pi^2 t^2)``), the weights of a row
    summed in order and multiplied by the sum's inverse; all in float32, as TensorFlow computes them.
    """
    f32 = np.float32
    radius = f32(_LANCZOS_RADIUS)
    scale = f32(n_out) / f32(n_in)
    inv = f32(1.0) / scale
    ks = max(inv, f32(1.0))
    inv_ks = f32(1.0) / ks
    s = (np.arange(n_out, dtype=np.float32) + f32(0.5)) * inv
    lo = np.clip(np.ceil(s - radius * ks - f32(0.5)).astype(np.int64), 0, n_in - 1)
    hi = np.clip(np.floor(s + radius * ks - f32(0.5)).astype(np.int64), 0, n_in - 1) + 1
    width = int((hi - lo).max())
    src = lo[:, None] + np.arange(width)[None, :]  # [n_out, width]: the span, padded past hi
    inside = src < hi[:, None]
    t = np.abs((src.astype(np.float32) + f32(0.5) - s[:, None]) * inv_ks).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        lz = (radius * np.sin(_PI32 * t) * np.sin(_PI32 * t / radius) / (_PI32 * _PI32 * t * t)).astype(np.float32)
    w = np.where(t > radius, f32(0.0), np.where(t <= f32(1e-3), f32(1.0), lz)).astype(np.float32)
    w = np.where(inside, w, f32(0.0))
    total = np.zeros(n_out, np.float32)
    for k in range(width):  # summed in span order, as TensorFlow's loop sums
        total = (total + w[:, k]).astype(np.float32)
    scale_w = np.where(np.abs(total) > 0, f32(1.0) / np.where(total == 0, f32(1.0), total), f32(0.0)).astype(np.float32)
    w = (w * scale_w[:, None]).astype(np.float32)
    out = np.zeros((n_out, n_in), np.float32)
    rows = np.broadcast_to(np.arange(n_out)[:, None], src.shape)
    out[rows[inside], src[inside]] = w[inside]
    out.setflags(write=False)
    return out


def tf_lanczos3_resize(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """uint8 [H, W, C] -> uint8 [height, width, C] as upstream's ``tf.image.resize(img, (height, width),
    method="lanczos3", antialias=True)`` then ``tf.cast(tf.clip_by_value(tf.round(x), 0, 255), tf.uint8)``:
    :func:`lanczos3_weights` applied in float32 to the rows, then the columns (two float32 matrix products: the sums'
    order is BLAS's, not TensorFlow's), rounded half to even as ``tf.round``. On 40 rendered 256 px frames resized
    to 224: 0.0009% of the values one level off TensorFlow 2.22's, none more (``scripts/tf_image_parity.py``)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    H, W, C = img.shape
    h, w = int(height), int(width)
    rows = lanczos3_weights(H, h) @ img.astype(np.float32).reshape(H, W * C)  # [h, W * C]
    out = np.matmul(lanczos3_weights(W, w), rows.reshape(h, W, C))  # [h, w, C]
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)
    return out[..., 0] if np.asarray(image).ndim == 2 else out


def resize_uint8(image: np.ndarray, size: int, filter_name: str = "lanczos") -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [size, size, 3], resized with the named filter (a copy when already that size):
    ``lanczos3`` TensorFlow's antialiased lanczos3 (:func:`tf_lanczos3_resize`), the others by PIL."""
    from PIL import Image

    img = np.ascontiguousarray(image)
    if img.shape[:2] == (size, size):
        return img.copy()
    if filter_name == "lanczos3":
        return tf_lanczos3_resize(img, size, size)
    return np.asarray(Image.fromarray(img).resize((size, size), pil_filter(filter_name))).copy()


def center_crop_resize(image: np.ndarray, area: float) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [H, W, 3]: the centre crop of ``area`` of the image (side ``sqrt(area)`` of each
    side), resized back to [H, W] by bilinear sampling as TensorFlow's ``crop_and_resize`` samples.

    In [0, 1] floats (x / 255) the box is ``y1 = (1 - sqrt(area)) / 2``, ``y2 = y1 + sqrt(area)`` (the same for x);
    output row i samples input row ``y1 (H - 1) + i (y2 - y1) (H - 1) / (H - 1)`` between its two neighbours;
    back to uint8 as ``convert_image_dtype(saturate=True)`` does: ``trunc(clip(v * 255.5, 0, 255))``.
    """
    img = np.asarray(image, np.float64) / 255.0
    H, W = img.shape[:2]
    side = min(max(math.sqrt(area), 0.0), 1.0)
    lo = (1.0 - side) / 2.0

    def coords(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = lo * (n - 1) + np.arange(n) * (side * (n - 1) / (n - 1) if n > 1 else 0.0)
        c0 = np.floor(c).astype(np.int64)
        c1 = np.minimum(np.ceil(c).astype(np.int64), n - 1)
        return c0, c1, c - c0

    y0, y1, fy = coords(H)
    x0, x1, fx = coords(W)
    top = img[y0][:, x0] * (1 - fx)[None, :, None] + img[y0][:, x1] * fx[None, :, None]
    bottom = img[y1][:, x0] * (1 - fx)[None, :, None] + img[y1][:, x1] * fx[None, :, None]
    out = top * (1 - fy)[:, None, None] + bottom * fy[:, None, None]
    return np.trunc(np.clip(np.clip(out, 0.0, 1.0) * 255.5, 0, 255)).astype(np.uint8)


def policy_view(render: np.ndarray, pipeline: ImagePipeline) -> np.ndarray:
    """A rendered camera image uint8 [R, R, 3], already upright as the env's frames are, -> what the policy's
    processor gets: JPEG round trip, resize, centre crop, as ``pipeline`` says (uint8 [S, S, 3])."""
    img = np.ascontiguousarray(render)
    if pipeline.jpeg_quality is not None:
        img = jpeg_round_trip(img, pipeline.jpeg_quality, pipeline.jpeg_decode)
    if pipeline.resize is not None:
        img = resize_uint8(img, pipeline.resize, pipeline.resize_filter)
    if pipeline.center_crop_area is not None:
        img = center_crop_resize(img, pipeline.center_crop_area)
    return img


def view_size(pipeline: ImagePipeline, image_size: int) -> int:
    """The side of :func:`policy_view`'s output for an env rendering ``image_size`` frames."""
    return int(pipeline.resize or pipeline.render_size or image_size)


# ---------------------------------------------------------------------------------------------------- the check


def check_protocol(protocol: EvalProtocol, *, world: str, env_action_dim: int | None = None,
                   has_views: bool = True) -> list[str]:
    """Refuse (ProtocolError) a combination upstream never evaluated; return the warnings to log.

    Refused: the protocol's own refusals (e.g. an ``image_aug`` LIBERO fine-tune without its centre crop), a protocol
    of another world, an env whose action width is not the protocol's (a 4-d world for a 7-d policy), and a LIBERO
    protocol on an env that does not render its cameras.
    """
    problems = list(protocol.refusals)
    if protocol.world != world:
        problems.append(f"the protocol is for the {protocol.world} world, the env is {world}'s")
    if env_action_dim is not None and env_action_dim != protocol.action_dim:
        problems.append(f"the env takes {env_action_dim}-d actions but the protocol sends {protocol.action_dim}-d "
                        f"ones (a {protocol.model_action_dim}-d policy)")
    if world == "libero" and protocol.cameras and not has_views:
        problems.append(f"the env does not render the policy's cameras ({', '.join(protocol.cameras.values())}) at "
                        f"{protocol.images.render_size} px; build it with the protocol (world_env_factory(protocol=...))")
    if problems:
        raise ProtocolError(f"{protocol.name}: refused, upstream never evaluated this: " + "; ".join(problems))
    return list(protocol.warnings)


__all__ = ["EvalProtocol", "GripperConvention", "ImagePipeline", "JpegDecode", "LIBERO_STATE_DIM", "ProtocolError",
           "ResizeFilter", "StateLayout", "center_crop_resize", "check_protocol", "env_actions", "episode_steps",
           "jpeg_round_trip", "lanczos3_weights", "libero_state", "pil_filter", "policy_view", "quat_to_axis_angle",
           "resize_uint8", "resolve_unnorm_key", "tf_lanczos3_resize", "view_size"]
