"""Overlap of the simulator and the policy: two env batches stepped on one env thread, side by side.

Two batches of ``--rows`` envs of ``--task`` live on one env thread (as in the trial engine's
``worker.EnvThread``); the policy acts on this thread. Three timings of ``--steps`` env steps each,
in one run:

* in turn: act on half 0, step it, act on half 1, step it (nothing overlaps);
* pipelined: the env thread steps one half while the policy acts on the other;
* simulator alone: the same two batches stepped with random actions, no policy.

    MUJOCO_GL=egl python benchmarks/bench_env_overlap.py --policy token-vla --threads 1
    MUJOCO_GL=egl python benchmarks/bench_env_overlap.py --policy token-vla --threads 2

Prints the pipelined / in-turn speed-up and both against the simulator alone.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="token-vla")
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--rows", type=int, default=5, help="envs per half")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the policy")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from eventsae.envs import make_env
    from eventsae.policies.base import load_policy

    pol = load_policy(args.policy)
    n, T = args.rows, args.steps
    ex = ThreadPoolExecutor(1)
    envs = ex.submit(lambda: [make_env(args.task, n, image_size=64) for _ in range(2)]).result()
    slots = [np.arange(n), np.arange(n, 2 * n)]

    def reset():
        pol.reset(2 * n, seeds=list(range(2 * n)))
        return [ex.submit(e.reset, list(range(n)), list(range(n))).result() for e in envs]

    obs = reset()
    t0 = time.perf_counter()
    for _ in range(T):
        for h in (0, 1):
            obs[h] = ex.submit(envs[h].step, pol.act(obs[h], slots=slots[h])).result()
    in_turn = time.perf_counter() - t0

    obs = reset()
    t0 = time.perf_counter()
    fut = ex.submit(envs[0].step, pol.act(obs[0], slots=slots[0]))
    for t in range(T):
        a1 = pol.act(obs[1], slots=slots[1])  # while half 0 steps
        obs[0] = fut.result()
        fut = ex.submit(envs[1].step, a1)
        if t + 1 < T:
            a0 = pol.act(obs[0], slots=slots[0])  # while half 1 steps
            obs[1] = fut.result()
            fut = ex.submit(envs[0].step, a0)
        else:
            obs[1] = fut.result()
    pipelined = time.perf_counter() - t0

    reset()
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(T):
        for h in (0, 1):
            ex.submit(envs[h].step, rng.uniform(-1, 1, (n, envs[h].action_dim)).astype(np.float32)).result()
    sim = time.perf_counter() - t0
    for e in envs:
        ex.submit(e.close).result()
    ex.shutdown()
    print(f"{args.policy}, {args.task}, 2 x {n} rows, {T} steps, {args.threads} torch thread(s): in turn {in_turn:.2f} s, "
          f"pipelined {pipelined:.2f} s ({in_turn / pipelined:.2f}x), simulator alone {sim:.2f} s; "
          f"engine / simulator: in turn {sim / in_turn:.2f}x, pipelined {sim / pipelined:.2f}x")


if __name__ == "__main__":
    main()
