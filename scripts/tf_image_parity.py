"""How far eventsae's OpenVLA-on-LIBERO image steps (PIL's JPEG and lanczos, the crop in numpy) are from TensorFlow's.

Upstream OpenVLA prepares each LIBERO frame in TensorFlow (``experiments/robot/libero/libero_utils.py``:
``tf.image.encode_jpeg`` / ``decode_image``, ``tf.image.resize(method="lanczos3", antialias=True)``, round, clip,
uint8; ``experiments/robot/openvla_utils.py``: a 0.9-area ``tf.image.crop_and_resize``, bilinear, in floats, back to
uint8 with ``convert_image_dtype(saturate=True)``). eventsae runs the same steps with PIL and numpy
(:func:`eventsae.envs.libero_protocol.policy_view`). This script measures the difference step by step and over the
whole chain, on simulator renders, in two parts (TensorFlow and MuJoCo need not share an environment):

    MUJOCO_GL=egl python scripts/tf_image_parity.py render runs/tf_parity/frames.npz --size 256 --frames 48
    /path/to/venv-with-tensorflow/bin/python scripts/tf_image_parity.py compare runs/tf_parity/frames.npz

``render`` writes upright uint8 [N, S, S, 3] Meta-World frames (random actions over the phase suite's tasks);
``compare`` needs only numpy, PIL, pydantic and TensorFlow, and prints, per step, the largest and mean absolute
difference in uint8 levels and the share of values that differ (docs/real_vlas.md has the measured table).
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
    resized = tf.image.resize(jpeg, (resize, resize), method="lanczos3", antialias=True)
    resized = tf.cast(tf.clip_by_value(tf.round(resized), 0, 255), tf.uint8)
    x = tf.image.convert_image_dtype(resized, tf.float32)
    side = float(np.sqrt(area))
    lo = (1.0 - side) / 2.0
    box = tf.constant([[lo, lo, lo + side, lo + side]], tf.float32)
    crop = tf.image.crop_and_resize(x[None], box, [0], (resize, resize))[0]
    crop = tf.image.convert_image_dtype(tf.clip_by_value(crop, 0.0, 1.0), tf.uint8, saturate=True)
    return jpeg.numpy(), resized.numpy(), crop.numpy()


def _row(name: str, ours: np.ndarray, theirs: np.ndarray) -> str:
    d = np.abs(ours.astype(np.int16) - theirs.astype(np.int16))
    return f"| {name} | {int(d.max())} | {d.mean():.3f} | {100.0 * (d > 0).mean():.2f}% | {100.0 * (d > 2).mean():.3f}% |"


def compare(path: Path, quality: int, resize: int, area: float) -> None:
    sys.path.insert(0, str(SRC))
    from eventsae.envs.libero_protocol import center_crop_resize, jpeg_round_trip, resize_uint8

    images = np.load(path)["images"]
    ours = {"jpeg": [], "resize": [], "crop": [], "chain": []}
    theirs = {"jpeg": [], "resize": [], "crop": []}
    for img in images:
        tj, tr, tc = _tf_steps(img, quality, resize, area)
        theirs["jpeg"].append(tj), theirs["resize"].append(tr), theirs["crop"].append(tc)
        ours["jpeg"].append(jpeg_round_trip(img, quality))
        ours["resize"].append(resize_uint8(tj, resize, "lanczos"))  # each step on TensorFlow's input to it
        ours["crop"].append(center_crop_resize(tr, area))
        ours["chain"].append(center_crop_resize(resize_uint8(jpeg_round_trip(img, quality), resize, "lanczos"), area))
    import tensorflow as tf

    print(f"{len(images)} frames {images.shape[1]} px, JPEG quality {quality}, resize {resize}, crop area {area}; "
          f"TensorFlow {tf.__version__}")
    print("| step (eventsae vs TensorFlow, the same input) | max abs | mean abs | values differing | differing by > 2 |")
    print("|---|---:|---:|---:|---:|")
    print(_row("JPEG round trip (PIL)", np.stack(ours["jpeg"]), np.stack(theirs["jpeg"])))
    print(_row("lanczos3 resize (PIL LANCZOS)", np.stack(ours["resize"]), np.stack(theirs["resize"])))
    print(_row("0.9-area centre crop (numpy)", np.stack(ours["crop"]), np.stack(theirs["crop"])))
    print(_row("whole chain", np.stack(ours["chain"]), np.stack(theirs["crop"])))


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
    args = ap.parse_args(argv)
    if args.cmd == "render":
        render(args.out, args.size, args.frames, args.seed)
    else:
        compare(args.frames, args.quality, args.resize, args.area)


if __name__ == "__main__":
    main()
