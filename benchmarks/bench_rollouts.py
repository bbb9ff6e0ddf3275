"""Env steps per second of closed-loop rollouts, side by side in one run.

Baseline: the simulator alone driven by Meta-World's scripted expert. Then each
built-in policy without capture, and with capture at two sites (the recording
stage's real sink: rows converted to float16 numpy and buffered per episode).

    python benchmarks/bench_rollouts.py [--task reach-v3] [--envs 10] [--steps 60]

Prints steps/s and the ratio to the simulator-alone rate. Targets: policy rollouts
>= 0.5x the simulator alone; capture costs at most 30% on top of the policy.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def _policy(name: str):
    from eventsae.envs.suites import all_instructions, get_suite
    from eventsae.policies.base import build_policy, builtin_policy_names, load_policy
    from eventsae.policies.builtin.common import StateScaler, build_instruction_tokenizer
    from eventsae.policies.builtin.train import load_train_config

    if name in builtin_policy_names():
        return load_policy(name), "trained checkpoint"
    cfg = load_train_config(name).policy
    instr = sorted({s for v in all_instructions(get_suite(cfg.suite)).values() for s in v})
    pol = build_policy(cfg, build_instruction_tokenizer(instr), StateScaler(np.full(cfg.state_dim, -1), np.ones(cfg.state_dim)), instr)
    return pol.eval(), "random init (no checkpoint yet)"


def run(env, steps: int, act, seeds) -> float:
    obs = env.reset(list(range(100_000, 100_000 + env.n)), seeds)
    t0 = time.perf_counter()
    for _ in range(steps):
        obs = env.step(act(obs))
    return env.n * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--envs", type=int, default=10)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    from eventsae.envs.metaworld import MetaWorldBatchEnv
    from eventsae.recording import SiteBuffers
    from eventsae.sites import capture

    env = MetaWorldBatchEnv(args.task, args.envs)
    seeds = list(range(args.envs))
    rows = []
    sim = run(env, args.steps, lambda obs: env.expert_actions(), seeds)
    rows.append(("simulator + scripted expert", sim, "baseline"))
    for name, sites in [("token-vla", ["backbone.blocks.1.hook_resid_post", "backbone.blocks.3.hook_resid_post"]),
                        ("flow-vla", ["backbone.blocks.1.hook_resid_post", "expert.blocks.3.hook_resid_post"])]:
        pol, origin = _policy(name)
        pol.reset(args.envs, seeds)
        plain = run(env, args.steps, pol.act, seeds)
        rows.append((f"{name} ({origin})", plain, "policy"))
        pol.reset(args.envs, seeds)
        bufs = SiteBuffers(sites, None, np.dtype("float16"))
        with capture(pol, sites, bufs):
            cap = run(env, args.steps, pol.act, seeds)
        rows.append((f"{name} + capture at 2 sites", cap, f"capture cost {100 * (plain / cap - 1):.0f}% over the policy alone"))
    env.close()
    print(f"{'configuration':45s} {'steps/s':>9s} {'x simulator':>12s}  note")
    for label, rate, note in rows:
        print(f"{label:45s} {rate:9.1f} {rate / sim:12.2f}  {note}")
    print(json.dumps({label: round(rate, 1) for label, rate, _ in rows}))


if __name__ == "__main__":
    main()
