"""Keyframe bundles: the five-frame strip, a short clip and the metadata of one keyframe.

Layout: ``<run>/events/bundles/<task>/ep<episode>_t<t>/`` holding ``strip.png`` (frames
at offsets -4, -2, 0, 2, 4 around the keyframe, clamped at the episode's ends, side by
side), ``clip.gif`` (frames t - r .. t + r, clamped) and ``meta.json`` (task, instruction,
episode, success, waypoint rank, timestep, the strip's frame indices). ``meta.json`` is
written last, so a bundle is complete exactly when it exists.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from eventsae.io import atomic_write_bytes, atomic_write_json
from eventsae.layout import RunLayout

STRIP_OFFSETS = (-4, -2, 0, 2, 4)


def strip_indices(t: int, T: int, offsets: Sequence[int] | np.ndarray = STRIP_OFFSETS) -> np.ndarray:
    """Frame indices of the strip around t, clamped to [0, T-1] -> int [len(offsets)]."""
    if T < 1:
        raise ValueError(f"episode has no frames (T = {T})")
    return np.clip(int(t) + np.asarray(offsets, dtype=np.int64), 0, T - 1)


def clip_indices(t: int, T: int, radius: int) -> np.ndarray:
    """Frame indices t - radius .. t + radius, clamped (the clamped ends repeat)."""
    return np.clip(np.arange(int(t) - radius, int(t) + radius + 1), 0, T - 1)


def upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour upscaling of [..., H, W, C] by an integer factor."""
    if scale <= 1:
        return frames
    return frames.repeat(scale, axis=-3).repeat(scale, axis=-2)


def make_strip(frames: np.ndarray, gap: int = 2, background: int = 255) -> np.ndarray:
    """Frames [n, H, W, 3] side by side with ``gap`` pixels between -> uint8 [H, n*W + (n-1)*gap, 3]."""
    n, H, W, C = frames.shape
    out = np.full((H, n * W + (n - 1) * gap, C), background, dtype=np.uint8)
    for i, f in enumerate(frames):
        out[:, i * (W + gap) : i * (W + gap) + W] = f
    return out


def encode_png(image: np.ndarray) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", np.ascontiguousarray(image), extension=".png")


def encode_gif(frames: np.ndarray, fps: float) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", np.ascontiguousarray(frames), extension=".gif", duration=1000.0 / fps, loop=0)


_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def bundle_dir(run_dir: Path, task: str, episode: int, t: int) -> Path:
    return RunLayout(run_dir).bundles / _SAFE.sub("_", task) / f"ep{int(episode):06d}_t{int(t):04d}"


def write_bundle(
    path: Path, frames: np.ndarray, t: int, meta: dict[str, Any], *,
    offsets: Sequence[int] = STRIP_OFFSETS, clip_radius: int = 8, fps: float = 8.0, scale: int = 2,
) -> dict[str, Any]:
    """Write one keyframe bundle from the episode's frames [T, H, W, 3]; returns the metadata written."""
    path = Path(path)
    T = len(frames)
    idx = strip_indices(t, T, offsets)
    strip = make_strip(upscale(frames[idx], scale))
    clip = upscale(frames[clip_indices(t, T, clip_radius)], scale)
    atomic_write_bytes(path / "strip.png", encode_png(strip))
    atomic_write_bytes(path / "clip.gif", encode_gif(clip, fps))
    full = dict(meta)
    full.update(t=int(t), T=int(T), strip_frames=idx.tolist(), strip_offsets=list(offsets),
                clamped=bool((idx != int(t) + np.asarray(offsets)).any()), strip="strip.png", clip="clip.gif")
    atomic_write_json(path / "meta.json", full)
    return full


def bundle_complete(path: Path) -> bool:
    return (Path(path) / "meta.json").exists()
