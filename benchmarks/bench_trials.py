"""Closed-loop trials per second: grouped batches against one batch at a time, side by side.

A zero-out sweep of the kind ``eventsae evaluate zero-out`` runs: the baseline plus
``--conditions`` single-feature latent edits (alpha = 0) at one site, ``--seeds``
episode seeds per condition on one task, with a built-in policy. The SAE is random
(unit decoder rows, ReLU codes): it costs what a trained one of the same size costs.

Baseline: ``group_rows = batch_size`` (each condition's batch stepped alone, the
runner's default). Then ``group_rows = rows of the whole sweep``: every condition's
rows share one vectorised env and one policy forward per step. Both sweeps run the
same trials into separate databases; the outcomes must agree.

    MUJOCO_GL=egl python benchmarks/bench_trials.py [--policy token-vla] [--task reach-v3]
        [--conditions 8] [--seeds 4] [--repeat 2]

Prints trials/s and env steps/s of each, the ratio, whether the success table matches, and
both against the simulator alone (the same env batch stepped with random actions, rendering on, no
policy and no SAE) measured in the same run.
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def random_sae(d_in: int, d_sae: int, site: str, seed: int = 0):
    from eventsae.sae import BatchTopKSAE

    g = torch.Generator().manual_seed(seed)
    sae = BatchTopKSAE(d_in, d_sae, k=8, activation="relu", metadata={"site": site})
    W = torch.randn(d_sae, d_in, generator=g)
    sae.W_dec.copy_(W / W.norm(dim=1, keepdim=True))
    sae.W_enc.copy_(sae.W_dec.T)
    sae.b_enc.fill_(-0.5)
    return sae


def sweep(path: Path, engine, conds, factories) -> tuple[float, object]:
    from eventsae.experiments.db import TrialDB
    from eventsae.experiments.runner import run_trials

    t0 = time.perf_counter()
    run_trials(path, engine, conds, progress=False, **factories)
    dt = time.perf_counter() - t0
    with TrialDB.open(path) as db:
        return dt, db.trials()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="token-vla")
    ap.add_argument("--site", default=None, help="default: the policy's last backbone resid_post site")
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--conditions", type=int, default=8, help="zero-out conditions besides the baseline")
    ap.add_argument("--seeds", type=int, default=4, help="episode seeds per condition (= batch size)")
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=2, help="alternating repeats of the pair")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from eventsae.envs import make_env
    from eventsae.envs.suites import EVAL_VARIATIONS
    from eventsae.experiments.trials import Condition, EngineConfig
    from eventsae.policies.base import load_policy

    policy = load_policy(args.policy)
    site = args.site or [s for s in policy.sites() if s.startswith("backbone") and s.endswith("resid_post")][-1]
    d = int(policy.site_dim(site))
    sae = random_sae(d, 8 * d, site)
    factories = {"env_factory": functools.partial(make_env, image_size=64),
                 "policy_factory": functools.partial(load_policy, args.policy),
                 "sae_factory": lambda s: sae}
    conds = [Condition(kind="latent_edit", site=site, features=(f,), alpha=0.0) for f in range(args.conditions)]
    seeds = list(range(args.seeds))
    rows = (args.conditions + 1) * args.seeds
    base = dict(env="metaworld:image_size=64", policy=args.policy, saes={site: "random"}, tasks=[args.task], seeds=seeds,
                variations=[int(EVAL_VARIATIONS[s]) for s in seeds], max_steps=args.max_steps, batch_size=args.seeds)
    engines = {"one batch at a time": EngineConfig(**base), f"grouped ({rows} rows)": EngineConfig(**base, group_rows=rows)}
    print(f"{args.policy} at {site}, {args.task}: baseline + {args.conditions} zero-out conditions x {args.seeds} seeds "
          f"= {rows} trials, <= {args.max_steps} steps, {args.threads} threads")
    times = {k: [] for k in engines}
    tables = {}
    steps = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            for name, eng in engines.items():
                dt, df = sweep(Path(tmp) / f"{r}-{len(times[name])}-{eng.group_rows}.sqlite", eng, conds, factories)
                times[name].append(dt)
                tables[name] = df
                steps[name] = int(df["steps"].sum())
    # Simulator alone, side by side: the same env rows stepped for the same number of env steps with
    # random actions (rendering on, no policy, no SAE), built once as the engine's cached workers are.
    from eventsae.envs import make_env as _make_env

    n_env_steps = steps[names[0]] if (names := list(engines)) else 0
    env = _make_env(args.task, args.seeds, image_size=64)
    rng = np.random.default_rng(0)
    sim_times = []
    for _ in range(args.repeat):
        env.reset([int(EVAL_VARIATIONS[s]) for s in seeds], seeds)
        t0 = time.perf_counter()
        done = 0
        while done < n_env_steps:
            env.step(rng.uniform(-1, 1, (args.seeds, env.action_dim)).astype(np.float32))
            done += args.seeds
            if done % (args.seeds * args.max_steps) == 0:
                env.reset([int(EVAL_VARIATIONS[s]) for s in seeds], seeds)
        sim_times.append(time.perf_counter() - t0)
    env.close()
    sim_rate = n_env_steps / min(sim_times)
    best = {k: min(v) for k, v in times.items()}
    for k in names:
        print(f"  {k:>24}: {best[k]:7.1f} s (runs: {', '.join(f'{t:.1f}' for t in times[k])})  "
              f"{rows / best[k]:6.2f} trials/s  {steps[k] / best[k]:7.1f} trial steps/s")
    print(f"  grouped / one batch at a time: {best[names[0]] / best[names[1]]:.2f}x")
    print(f"  {'simulator alone':>24}: {sim_rate:7.1f} env steps/s (batch {args.seeds}, random actions, {n_env_steps} steps)")
    for k in names:
        print(f"  engine ({k}) / simulator alone: {steps[k] / best[k] / sim_rate:.2f}x")
    a, b = (tables[k].sort_values(["condition", "task", "seed"]).reset_index(drop=True) for k in names)
    same = bool((a["success"].to_numpy() == b["success"].to_numpy()).all())
    print(f"  success per trial identical: {same}; SR {a['success'].mean():.3f} vs {b['success'].mean():.3f}; "
          f"steps identical in {np.mean(a['steps'].to_numpy() == b['steps'].to_numpy()):.0%} of trials")


if __name__ == "__main__":
    main()
