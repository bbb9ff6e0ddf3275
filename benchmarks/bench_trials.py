"""Closed-loop trials per second: the pipelined engine against one batch at a time, and both
against the simulator alone, side by side in one run.

A zero-out sweep of the kind ``eventsae evaluate zero-out`` runs: the baseline plus
``--conditions`` single-feature latent edits (alpha = 0) at one site, ``--seeds``
episode seeds per condition on each task, with a built-in policy. The SAE is random
(unit decoder rows, ReLU codes): it costs what a trained one of the same size costs, and
its encode/decode runs in every intervened forward.

Engine configurations, each on its own executor kept across repeats (as a study keeps its
worker across sweeps; the first repeat includes building the worker's policy and env batches):

* ``one batch at a time``: ``group_rows = batch_size``, no pipeline (the engine before pipelining);
* ``grouped, 2 batches``: two conditions' batches share one env batch and one forward per step;
* ``pipelined, 2 batches``: the same groups split in two halves on two env batches; the env thread
  steps one half while the policy acts on the other (the default on two or more cores).

The simulator alone: the same env batch size stepped with random actions (rendering on, no policy,
no SAE) on the env thread. Every configuration runs the same trials; their success tables must agree.

    MUJOCO_GL=egl python benchmarks/bench_trials.py [--policy token-vla] [--tasks reach-v3,push-v3]
        [--conditions 5] [--seeds 5] [--repeat 3]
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


def sweep(path: Path, engine, conds, factories, executor) -> tuple[float, object]:
    from eventsae.experiments.engine.db import TrialDB
    from eventsae.experiments.engine.runner import run_trials

    t0 = time.perf_counter()
    run_trials(path, engine, conds, progress=False, executor=executor, **factories)
    dt = time.perf_counter() - t0
    with TrialDB.open(path) as db:
        return dt, db.trials()


def simulator_alone(worker, tasks, n: int, variations, seeds, n_steps: int, max_steps: int) -> float:
    """Env steps/s of ``n``-row env batches of ``tasks`` stepped with random actions for ``n_steps`` env steps."""
    from eventsae.envs import make_env

    rng = np.random.default_rng(0)
    call = worker.env_thread.call
    envs = [call(make_env, t, n, image_size=64) for t in tasks]
    t0 = time.perf_counter()
    done = 0
    while done < n_steps:
        for env in envs:
            call(env.reset, variations, seeds)
            for _ in range(max_steps):
                call(env.step, rng.uniform(-1, 1, (n, env.action_dim)).astype(np.float32))
                done += n
    dt = time.perf_counter() - t0
    for env in envs:
        call(env.close)
    return done / dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="token-vla")
    ap.add_argument("--site", default=None, help="default: the policy's last backbone resid_post site")
    ap.add_argument("--tasks", default="reach-v3,push-v3")
    ap.add_argument("--conditions", type=int, default=5, help="zero-out conditions besides the baseline")
    ap.add_argument("--seeds", type=int, default=5, help="episode seeds per condition (= batch size)")
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=3, help="alternating repeats (the first includes building the workers)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from eventsae.envs import make_env
    from eventsae.envs.suites import EVAL_VARIATIONS
    from eventsae.experiments.engine.executors import LocalExecutor
    from eventsae.experiments.engine.trials import Condition, EngineConfig
    from eventsae.policies.base import load_policy

    tasks = args.tasks.split(",")
    policy = load_policy(args.policy)
    site = args.site or [s for s in policy.sites() if s.startswith("backbone") and s.endswith("resid_post")][-1]
    d = int(policy.site_dim(site))
    sae = random_sae(d, 8 * d, site)
    factories = {"env_factory": functools.partial(make_env, image_size=64),
                 "policy_factory": functools.partial(load_policy, args.policy),
                 "sae_factory": lambda s: sae}
    conds = [Condition(kind="latent_edit", site=site, features=(f,), alpha=0.0) for f in range(args.conditions)]
    seeds = list(range(args.seeds))
    variations = [int(EVAL_VARIATIONS[s]) for s in seeds]
    rows = (args.conditions + 1) * args.seeds * len(tasks)
    base = dict(env="metaworld:image_size=64", policy=args.policy, saes={site: "random"}, tasks=tasks, seeds=seeds,
                variations=variations, max_steps=args.max_steps, batch_size=args.seeds)
    configs = {
        "one batch at a time": (EngineConfig(**base), LocalExecutor(pipeline=False)),
        "grouped, 2 batches": (EngineConfig(**base, group_rows=2 * args.seeds), LocalExecutor(pipeline=False)),
        "pipelined, 2 batches": (EngineConfig(**base, group_rows=2 * args.seeds), LocalExecutor(pipeline=True)),
    }
    names = list(configs)
    print(f"{args.policy} at {site}, {','.join(tasks)}: baseline + {args.conditions} zero-out conditions x {args.seeds} seeds "
          f"= {rows} trials, <= {args.max_steps} steps, {args.threads} threads")
    times: dict[str, list[float]] = {k: [] for k in configs}
    tables, steps = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            for name, (eng, ex) in configs.items():
                dt, df = sweep(Path(tmp) / f"{r}-{names.index(name)}.sqlite", eng, conds, factories, ex)
                times[name].append(dt)
                tables[name] = df
                steps[name] = int(df["steps"].sum())
        worker = configs[names[-1]][1]._worker
        assert worker is not None
        sim_rate = max(simulator_alone(worker, tasks, args.seeds, variations, seeds, steps[names[0]], args.max_steps)
                       for _ in range(2))
        for _, ex in configs.values():
            ex.close()
    warm = {k: min(v[1:]) if len(v) > 1 else v[0] for k, v in times.items()}
    for k in names:
        print(f"  {k:>22}: warm {warm[k]:6.1f} s, first (with building) {times[k][0]:6.1f} s; "
              f"{rows / warm[k]:6.2f} trials/s, {steps[k] / warm[k]:7.1f} env steps/s")
    print(f"  {'simulator alone':>22}: {sim_rate:7.1f} env steps/s (batch {args.seeds}, random actions, rendering on)")
    for k in names:
        print(f"  {k} / one batch at a time: {warm[names[0]] / warm[k]:.2f}x;  engine / simulator alone: "
              f"{steps[k] / warm[k] / sim_rate:.2f}x")
    ref = tables[names[0]].sort_values(["condition", "task", "seed"]).reset_index(drop=True)
    for k in names[1:]:
        o = tables[k].sort_values(["condition", "task", "seed"]).reset_index(drop=True)
        same = bool((ref["success"].to_numpy() == o["success"].to_numpy()).all())
        print(f"  {k}: success per trial identical to one batch at a time: {same}; SR {o['success'].mean():.3f} vs "
              f"{ref['success'].mean():.3f}; steps identical in {np.mean(ref['steps'].to_numpy() == o['steps'].to_numpy()):.0%}")


if __name__ == "__main__":
    main()
