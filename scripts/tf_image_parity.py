"""How far eventsae's OpenVLA-on-LIBERO image steps are from TensorFlow's, and the reference fixture of its tests.

Upstream OpenVLA prepares each LIBERO frame in TensorFlow (``experiments/robot/libero/libero_utils.py``:
``tf.image.encode_jpeg`` / ``decode_image``, ``tf.image.resize(method="lanczos3", antialias=True)``, round, clip,
uint8; ``experiments/robot/openvla_utils.py``: a 0.9-area ``tf.image.crop_and_resize``, bilinear, in floats, back to
uint8 with ``convert_image_dtype(saturate=True)``). eventsae runs the same steps without TensorFlow
(:func:`eventsae.envs.libero_protocol.policy_view`): the JPEG decode with libjpeg's integer-fast IDCT (simplejpeg),
TensorFlow's lanczos3 weights and its crop sampling in numpy; PIL's decode and PIL's LANCZOS remain as options. This
script measures the difference step by step and over the whole chain, on simulator renders, for PIL's steps and for
the TensorFlow-equivalent ones, in two parts (TensorFlow and MuJoCo need not share an environment):

    MUJOCO_GL=egl python scripts/tf_image_parity.py render runs/tf_parity/frames.npz --size 256 --frames 40
    /path/to/venv-with-tensorflow/bin/python scripts/tf_image_parity.py compare runs/tf_parity/frames.npz
    /path/to/venv-with-tensorflow/bin/python scripts/tf_image_parity.py fixture runs/tf_parity/frames.npz \
        tests/data/tf_image_reference.npz

``render`` writes upright uint8 [N, S, S, 3] Meta-World frames (random actions over the phase suite's tasks);
``compare`` needs only numpy, PIL, simplejpeg, pydantic and TensorFlow, and prints, per step, the largest and mean
absolute difference in uint8 levels and the share of values that differ (docs/real_vlas.md has the measured table);
``fixture`` writes the small TensorFlow reference that ``tests/envs/test_libero_protocol.py`` checks against (three of
the frames averaged down to 64 px and one synthetic image of sharp edges, resized to 56; the centre 128 px of one
256 px frame at full detail, resized to 112: the scale of 256 -> 224, a quarter of the bytes), so that the tests need
no TensorFlow.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

SRC = Path(__file__).resolve().parents[1] / "src"


def render(out: Path, size: int, frames: int, seed: int) -> None:
    from eventsae.envs.metaworld import MetaWorldBatchEnv
    from eventsae.envs.suites import SUITES

    tasks = list(SUITES["phase"])
    per_task = max(1, frames // len(tasks))
    rng = np.random.default_rng(seed)
    images = []
    for task in tasks:
        env = MetaWorldBatchEnv(task, 1, image_size=size)
        try:
            obs = env.reset([0], [seed])
            for _ in range(per_task):
                images.append(np.asarray(obs.image[0], np.uint8))
                for _ in range(5):
                    obs = env.step(rng.uniform(-1, 1, (1, env.action_dim)).astype(np.float32))
        finally:
            env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, images=np.stack(images))
    print(f"{len(images)} frames of {size} x {size} from {len(tasks)} tasks -> {out}")


def _tf_steps(img: np.ndarray, quality: int, resize: int, area: float):
    """Upstream's three steps in TensorFlow, each output uint8: (jpeg, resized, cropped)."""
    import tensorflow as tf

    jpeg = tf.io.decode_image(tf.image.encode_jpeg(img, quality=quality), expand_animations=False, dtype=tf.uint8)
    return (jpeg.numpy(), *_tf_resize_crop(jpeg, resize, area))


def _tf_resize_crop(img, resize: int, area: float):
    """``resize_image``'s lanczos3 resize then ``crop_and_resize``'s centre crop, in TensorFlow: (resized, cropped)."""
    import tensorflow as tf

    resized = tf.image.resize(img, (resize, resize), method="lanczos3", antialias=True)
    resized = tf.cast(tf.clip_by_value(tf.round(resized), 0, 255), tf.uint8)
    x = tf.image.convert_image_dtype(resized, tf.float32)
    side = float(np.sqrt(area))
    lo = (1.0 - side) / 2.0
    box = tf.constant([[lo, lo, lo + side, lo + side]], tf.float32)
    crop = tf.image.crop_and_resize(x[None], box, [0], (resize, resize))[0]
    crop = tf.image.convert_image_dtype(tf.clip_by_value(crop, 0.0, 1.0), tf.uint8, saturate=True)
    return resized.numpy(), crop.numpy()


def _row(name: str, ours: np.ndarray, theirs: np.ndarray) -> str:
    d = np.abs(ours.astype(np.int16) - theirs.astype(np.int16))
    return (f"| {name} | {int(d.max())} | {d.mean():.4f} | {100.0 * (d > 0).mean():.4f}% | "
            f"{100.0 * (d > 1).mean():.4f}% |")


def _pipelines(quality: int, resize: int, area: float):
    """(PIL's steps, the TensorFlow-equivalent ones: OpenVLA's LIBERO_IMAGES) as ImagePipelines."""
    from eventsae.envs.libero_protocol import ImagePipeline

    common = dict(render_size=None, flip_180=False, jpeg_quality=quality, resize=resize, center_crop_area=area)
    pil = ImagePipeline(jpeg_decode="accurate", resize_filter="lanczos", **common)
    tf_like = ImagePipeline(jpeg_decode="fast", resize_filter="lanczos3", **common)
    return pil, tf_like


def compare(path: Path, quality: int, resize: int, area: float) -> None:
    sys.path.insert(0, str(SRC))
    from eventsae.envs.libero_protocol import center_crop_resize, jpeg_round_trip, policy_view, resize_uint8

    images = np.load(path)["images"]
    pil, tf_like = _pipelines(quality, resize, area)
    keys = ("jpeg_pil", "jpeg_fast", "resize_pil", "resize_lanczos3", "crop", "chain_pil", "chain_tf")
    ours: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    theirs: dict[str, list[np.ndarray]] = {"jpeg": [], "resize": [], "crop": []}
    for img in images:
        tj, tr, tc = _tf_steps(img, quality, resize, area)
        theirs["jpeg"].append(tj), theirs["resize"].append(tr), theirs["crop"].append(tc)
        ours["jpeg_pil"].append(jpeg_round_trip(img, quality, "accurate"))
        ours["jpeg_fast"].append(jpeg_round_trip(img, quality, "fast"))
        ours["resize_pil"].append(resize_uint8(tj, resize, "lanczos"))  # each step on TensorFlow's input to it
        ours["resize_lanczos3"].append(resize_uint8(tj, resize, "lanczos3"))
        ours["crop"].append(center_crop_resize(tr, area))
        ours["chain_pil"].append(policy_view(img, pil))
        ours["chain_tf"].append(policy_view(img, tf_like))
    import tensorflow as tf

    o = {k: np.stack(v) for k, v in ours.items()}
    t = {k: np.stack(v) for k, v in theirs.items()}
    print(f"{len(images)} frames {images.shape[1]} px, JPEG quality {quality}, resize {resize}, crop area {area}; "
          f"TensorFlow {tf.__version__}")
    print("| step (eventsae vs TensorFlow, the same input) | max abs | mean abs | values differing | differing by > 1 |")
    print("|---|---:|---:|---:|---:|")
    print(_row("JPEG round trip, PIL decode (`jpeg_decode=\"accurate\"`)", o["jpeg_pil"], t["jpeg"]))
    print(_row("JPEG round trip, libjpeg fast IDCT decode (`\"fast\"`)", o["jpeg_fast"], t["jpeg"]))
    print(_row("resize, PIL LANCZOS (`resize_filter=\"lanczos\"`)", o["resize_pil"], t["resize"]))
    print(_row("resize, TensorFlow's lanczos3 in numpy (`\"lanczos3\"`)", o["resize_lanczos3"], t["resize"]))
    print(_row("0.9-area centre crop (numpy)", o["crop"], t["crop"]))
    print(_row("whole chain, PIL's steps", o["chain_pil"], t["crop"]))
    print(_row("whole chain, OpenVLA `LIBERO_IMAGES` (fast decode, lanczos3)", o["chain_tf"], t["crop"]))


def _sharp_edges(size: int) -> np.ndarray:
    """A synthetic uint8 image of hard edges at full contrast (lanczos rings and clips there): saturated 8 px
    blocks, a one-pixel grid, a diagonal and a disc."""
    y, x = np.mgrid[0:size, 0:size]
    img = np.zeros((size, size, 3), np.uint8)
    blocks = ((x // 8 + y // 8) % 2).astype(bool)
    img[blocks] = (255, 32, 0)
    img[~blocks] = (0, 200, 255)
    img[(x % 11 == 0) | (y % 13 == 0)] = (255, 255, 255)
    img[np.abs(x - y) <= 1] = (0, 0, 0)
    img[(x - size * 0.65) ** 2 + (y - size * 0.35) ** 2 < (size * 0.18) ** 2] = (250, 250, 5)
    return img


def fixture(frames: Path, out: Path, quality: int, area: float) -> None:
    """Write TensorFlow's outputs for a few small images (module docstring): for each set (``small``: 64 -> 56,
    ``frame``: 128 -> 112), the inputs, TensorFlow's JPEG round trip, its lanczos3 resize of the input, and its
    whole chain (JPEG, resize, crop)."""
    import tensorflow as tf

    images = np.load(frames)["images"]
    n = len(images)
    picks = [0, n // 3, (2 * n) // 3]
    small = [images[i].reshape(64, images.shape[1] // 64, 64, images.shape[2] // 64, 3).mean(axis=(1, 3))
             for i in picks]  # block means: smooth, as a 64 px render is
    small = np.stack([np.round(s).astype(np.uint8) for s in small] + [_sharp_edges(64)])
    c = images.shape[1] // 2
    frame = images[[n - 1], c - 64:c + 64, c - 64:c + 64]  # full-detail pixels, the 256 -> 224 scale at 128 -> 112
    arrays: dict[str, np.ndarray] = {}
    for name, inputs, size in (("small", small, 56), ("frame", frame, 112)):
        jpeg, lanczos, chain = [], [], []
        for img in inputs:
            j = tf.io.decode_image(tf.image.encode_jpeg(img, quality=quality), expand_animations=False, dtype=tf.uint8)
            jpeg.append(j.numpy())
            lanczos.append(_tf_resize_crop(tf.constant(img), size, area)[0])
            chain.append(_tf_resize_crop(j, size, area)[1])
        arrays |= {f"{name}_input": inputs, f"{name}_jpeg": np.stack(jpeg), f"{name}_lanczos3": np.stack(lanczos),
                   f"{name}_chain": np.stack(chain), f"{name}_size": np.array(size)}
    arrays |= {"quality": np.array(quality), "area": np.array(area), "tensorflow": np.array(tf.__version__),
               "source": np.array(f"{frames.name} frames {picks} (block means to 64 px) + sharp edges; frame {n - 1}'s centre 128 px")}
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    print(f"{out}: {out.stat().st_size / 1024:.0f} KiB, TensorFlow {tf.__version__}; "
          + ", ".join(f"{k} {v.shape}" for k, v in arrays.items() if v.ndim == 4))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="write Meta-World frames to an .npz")
    r.add_argument("out", type=Path)
    r.add_argument("--size", type=int, default=256)
    r.add_argument("--frames", type=int, default=48)
    r.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("compare", help="compare eventsae's image steps with TensorFlow's on those frames")
    c.add_argument("frames", type=Path)
    c.add_argument("--quality", type=int, default=95)
    c.add_argument("--resize", type=int, default=224)
    c.add_argument("--area", type=float, default=0.9)
    f = sub.add_parser("fixture", help="write the TensorFlow reference fixture of tests/envs/test_libero_protocol.py")
    f.add_argument("frames", type=Path, help="frames written by render (256 px)")
    f.add_argument("out", type=Path)
    f.add_argument("--quality", type=int, default=95)
    f.add_argument("--area", type=float, default=0.9)
    args = ap.parse_args(argv)
    if args.cmd == "render":
        render(args.out, args.size, args.frames, args.seed)
    elif args.cmd == "compare":
        compare(args.frames, args.quality, args.resize, args.area)
    else:
        fixture(args.frames, args.out, args.quality, args.area)


if __name__ == "__main__":
    main()
