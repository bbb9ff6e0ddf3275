"""Simulator-alone speed: env steps per second with the scripted expert, rendering on.

Side by side in one run, per task of the suite (variants interleaved task by task, so
background load hits them alike):

* ``eventsae``            MetaWorldBatchEnv (batch of N, shared fast renderer, render-only
                          simplified meshes) + Meta-World scripted expert
* ``eventsae-fullmesh``   the same with the original meshes (mesh_max_faces=None)
* ``no-render``           physics + expert only (the floor rendering adds to)
* ``gymnasium`` baseline  Meta-World envs rendering through gymnasium's default path
                          (``render_mode="rgb_array"``, width = height = image size)

Steps/s counts env steps (one env advanced by one action, image rendered) over the
stepping loop only; construction and reset are reported apart.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_env.py [--suite default] [--n 8] [--steps 40] [--rounds 2]
    PYTHONPATH=src .venv/bin/python benchmarks/bench_env.py --info   # camera scale, triangle counts
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import numpy as np

import eventsae.envs  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from eventsae.envs import EVAL_VARIATIONS, get_suite
from eventsae.envs.metaworld import MetaWorldBatchEnv, variation_rng


def bench_ours(task: str, n: int, steps: int, size: int, **kw) -> tuple[float, float]:
    """(steps/s, construction + reset seconds)."""
    t0 = time.perf_counter()
    env = MetaWorldBatchEnv(task, n, image_size=size, max_steps=max(steps, 1), **kw)
    vs = list(EVAL_VARIATIONS[:n])
    env.reset(vs, vs)
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(env.expert_actions())
    dt = time.perf_counter() - t0
    env.close()
    return n * steps / dt, setup


def bench_gymnasium(task: str, n: int, steps: int, size: int) -> tuple[float, float]:
    """Meta-World through gymnasium's default rgb_array renderer (same placements, same expert)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP

    t0 = time.perf_counter()
    envs, obs = [], []
    for k in range(n):
        env = ALL_V3_ENVIRONMENTS[task](render_mode="rgb_array", width=size, height=size)
        env._set_task_called = True
        env._partially_observable = False
        env.__dict__.pop("sawyer_observation_space", None)
        env._freeze_rand_vec, env.seeded_rand_vec = False, True
        env.np_random = variation_rng(task, EVAL_VARIATIONS[k])
        o, _ = env.reset()
        env.render()
        envs.append(env)
        obs.append(o)
    expert = ENV_POLICY_MAP[task]()
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(steps):
            for k, env in enumerate(envs):
                obs[k], *_ = env.step(np.clip(expert.get_action(obs[k]), -1, 1))
                img = env.render()
    dt = time.perf_counter() - t0
    assert img.shape == (size, size, 3)
    for env in envs:
        env.close()
    return n * steps / dt, setup


def camera_and_mesh_info(size: int) -> None:
    """Apparent scale of the default free camera vs Meta-World's named cameras, and triangle counts."""
    from eventsae.envs import CameraConfig
    from eventsae.envs.render import render_model

    centre = np.array([0.0, 0.65, 0.02])  # a puck on the table
    pts = centre + np.array([[-0.05, 0, 0], [0.05, 0, 0], [0, -0.05, 0], [0, 0.05, 0]])
    print(f"pixels per 10 cm at {centre.tolist()} in a {size}x{size} image (x, y):")
    cams = [("free (default)", CameraConfig())] + [
        (name, CameraConfig(name=name)) for name in ("corner", "corner2", "corner3", "topview")]
    for label, cam in cams:
        with MetaWorldBatchEnv("push-v3", 1, image_size=size, camera=cam) as env:
            env.reset([0], [0])
            uv = env.project(pts)
            print(f"  {label:15s} {np.linalg.norm(uv[1] - uv[0]):.1f}, {np.linalg.norm(uv[3] - uv[2]):.1f}")
    print("projected end effector, fingers (5 cm below), object and goal over 8 expert episodes per task:")
    for task in get_suite("default"):
        with MetaWorldBatchEnv(task, 8, image_size=size) as env:
            obs = env.reset(list(EVAL_VARIATIONS[:8]), [0] * 8)
            pts = [obs.goal_pos]
            while True:
                pts += [obs.ee_pos, obs.ee_pos - np.float32([0, 0, 0.05]), obs.obj_pos]
                if obs.success.all() or obs.step >= env.max_steps:
                    break
                obs = env.step(env.expert_actions())
            uv = env.project(np.concatenate(pts).astype(np.float64))
            print(f"  {task:26s} columns {uv[:, 0].min():5.1f}-{uv[:, 0].max():5.1f}  "
                  f"rows {uv[:, 1].min():5.1f}-{uv[:, 1].max():5.1f}  (image {size}x{size})")
    with MetaWorldBatchEnv("push-v3", 1, render=False) as env:
        m = env._envs[0].model
        for faces in (None, 1000):
            rm = render_model(m, env._envs[0].model_name, faces, size)
            print(f"  triangles drawn, mesh_max_faces={faces}: {int(rm.mesh_facenum.sum())}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="default")
    ap.add_argument("--n", type=int, default=8, help="environments per batch")
    ap.add_argument("--steps", type=int, default=40, help="steps per batch (eventsae variants)")
    ap.add_argument("--baseline-n", type=int, default=1)
    ap.add_argument("--baseline-steps", type=int, default=15)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds over the suite")
    ap.add_argument("--info", action="store_true", help="only print camera scales and triangle counts")
    args = ap.parse_args()
    if args.info:
        camera_and_mesh_info(args.image_size)
        return

    tasks = get_suite(args.suite)
    names = ["eventsae", "eventsae-fullmesh", "no-render", "gymnasium"]
    rates: dict[str, list[float]] = {k: [] for k in names}
    setups: dict[str, list[float]] = {k: [] for k in names}
    for rnd in range(args.rounds):
        for task in tasks:
            for name in names:
                if name == "eventsae":
                    r, s = bench_ours(task, args.n, args.steps, args.image_size)
                elif name == "eventsae-fullmesh":
                    r, s = bench_ours(task, args.n, args.steps, args.image_size, mesh_max_faces=None)
                elif name == "no-render":
                    r, s = bench_ours(task, args.n, args.steps, args.image_size, render=False)
                else:
                    r, s = bench_gymnasium(task, args.baseline_n, args.baseline_steps, args.image_size)
                rates[name].append(r)
                setups[name].append(s)
            print(f"round {rnd} {task:26s} " + "  ".join(f"{k} {rates[k][-1]:7.1f}/s" for k in names), flush=True)

    base = np.asarray(rates["gymnasium"])
    print(f"\n{platform.node()} | {args.suite} suite ({len(tasks)} tasks) x {args.rounds} rounds | "
          f"{args.image_size}x{args.image_size} | batch {args.n} x {args.steps} steps "
          f"(baseline {args.baseline_n} x {args.baseline_steps})")
    print("Medians over (task, round); the ratio is taken per (task, round), back to back, then the median.")
    print("| variant | env steps/s median | min | max | x gymnasium default render (median) | setup s/batch |")
    print("|---|---|---|---|---|---|")
    for k in names:
        r = np.asarray(rates[k])
        print(f"| {k} | {np.median(r):.1f} | {r.min():.1f} | {r.max():.1f} | {np.median(r / base):.1f}x | "
              f"{np.median(setups[k]):.2f} |")


if __name__ == "__main__":
    main()
