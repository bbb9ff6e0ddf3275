"""LIBERO world speed: build, reset and env steps per second, rendering on, against LIBERO's own env.

Side by side in one run, for LIBERO task 0 of each suite (variants interleaved task by task, so
background load hits them alike):

* ``eventsae``        LiberoBatchEnv (batch of N, one shared renderer for the batch, agentview at
                      the image size, shadows off), 4-d actions mapped to LIBERO's 7
* ``eventsae-n1``     the same with a batch of 1
* ``no-render``       LiberoBatchEnv with rendering off (physics, OSC controller, success check)
* ``libero`` baseline LIBERO's ``OffScreenRenderEnv`` as OpenVLA's and openpi's evaluations build it
                      (robosuite's renderer, agentview + wrist cameras at ``--baseline-size``,
                      hard reset), one env

Steps/s counts env steps (one env advanced by one action, its image rendered) over the stepping
loop only; building and reset are reported apart: ``build`` is the first batch of the task (the
scene's MJCF compiled: textures decoded), ``build/env cached`` the per-env cost of a second batch
of N (the compiled model copied), ``reset/env`` one episode start (LIBERO initial state and 10
settle steps; the baseline: its hard reset, which rebuilds the scene, then the initial state).

    PYTHONPATH=src .venv/bin/python benchmarks/bench_libero.py [--n 4] [--steps 30] [--image-size 64]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import platform
import time

import numpy as np

import eventsae.envs  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from eventsae.envs.libero import LiberoBatchEnv, libero_task_files
from eventsae.envs.libero_suites import LIBERO_SUITES


def _actions(rng: np.random.Generator, steps: int, n: int) -> np.ndarray:
    return (0.5 * rng.uniform(-1, 1, (steps, n, 4))).astype(np.float32)


def _rate(env: LiberoBatchEnv, acts: np.ndarray) -> float:
    t0 = time.perf_counter()
    for a in acts:
        env.step(a)
    return acts.shape[0] * acts.shape[1] / (time.perf_counter() - t0)


def bench_eventsae(task: str, n: int, steps: int, size: int, render: bool, rng) -> dict:
    t0 = time.perf_counter()
    env = LiberoBatchEnv(task, n, image_size=size, action_dim=4, render=render)
    build = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        env.reset(list(range(n)), list(range(n)))
        reset = (time.perf_counter() - t0) / n
        rate = _rate(env, _actions(rng, steps, n))
    finally:
        env.close()
    return {"build_s": build, "reset_s": reset, "steps_per_s": rate}


def bench_libero_baseline(task: str, steps: int, size: int, rng) -> dict:
    from libero.libero.envs import OffScreenRenderEnv

    bddl, init = libero_task_files(task)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        env = OffScreenRenderEnv(bddl_file_name=str(bddl), camera_heights=size, camera_widths=size)
    build = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        env.seed(0)
        env.reset()
        env.set_init_state(init[0])
        reset = time.perf_counter() - t0
        acts = _actions(rng, steps, 1)[:, 0]
        t0 = time.perf_counter()
        for a in acts:
            env.step(np.r_[a[:3], 0.0, 0.0, 0.0, a[3]])
        rate = steps / (time.perf_counter() - t0)
    finally:
        env.close()
    return {"build_s": build, "reset_s": reset, "steps_per_s": rate}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=4)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--baseline-size", type=int, default=128)
    p.add_argument("--suites", default=",".join(LIBERO_SUITES))
    args = p.parse_args()
    rng = np.random.default_rng(0)
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}, {time.strftime('%Y-%m-%d %H:%M')}")
    print(f"# image {args.image_size}, batch N={args.n}, {args.steps} steps per variant; baseline "
          f"{args.baseline_size}x{args.baseline_size}, 2 cameras")
    print("| suite | variant | build (s) | build/env cached (s) | reset/env (s) | env steps/s |")
    print("|---|---|---|---|---|---|")
    for suite in args.suites.split(","):
        task = LIBERO_SUITES[suite][0]
        first = bench_eventsae(task, args.n, args.steps, args.image_size, True, rng)
        cached = bench_eventsae(task, args.n, args.steps, args.image_size, True, rng)
        one = bench_eventsae(task, 1, args.steps, args.image_size, True, rng)
        dark = bench_eventsae(task, args.n, args.steps, args.image_size, False, rng)
        base = bench_libero_baseline(task, max(args.steps // 2, 5), args.baseline_size, rng)
        rows = [("eventsae", first["build_s"], cached["build_s"] / args.n, cached["reset_s"],
                 (first["steps_per_s"] + cached["steps_per_s"]) / 2),
                ("eventsae-n1", one["build_s"], None, one["reset_s"], one["steps_per_s"]),
                ("no-render", dark["build_s"], None, dark["reset_s"], dark["steps_per_s"]),
                ("libero (baseline)", base["build_s"], None, base["reset_s"], base["steps_per_s"])]
        for name, build, per_env, reset, rate in rows:
            pe = "-" if per_env is None else f"{per_env:.2f}"
            print(f"| {suite} | {name} | {build:.1f} | {pe} | {reset:.2f} | {rate:.1f} |", flush=True)
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
