"""Closed-loop success rates of a policy on a suite's held-out variations."""

from __future__ import annotations

import time

import numpy as np

from eventsae.protocols import PolicyLike, RolloutEnv, RolloutEnvFactory
from eventsae.rollout_loop import run_episodes
from eventsae.stats import wilson_interval


def eval_seeds(task_index: int, n_episodes: int, base_seed: int = 10_000) -> list[int]:
    """Episode seeds of held-out evaluation: distinct per task and per episode."""
    return [base_seed + 1000 * task_index + i for i in range(n_episodes)]


def evaluate_policy(policy: PolicyLike, tasks: list[str], n_episodes: int, *, batch_size: int = 10,
                    image_size: int = 64, progress=None, env_factory: RolloutEnvFactory | None = None) -> dict:
    """Success per task over ``n_episodes`` held-out episodes -> {"tasks": {task: {...}}, "mean_sr": ...}.

    ``env_factory(task, n)`` builds the batch envs; default: Meta-World rendering ``image_size`` frames.
    """
    from eventsae.envs.base import meta_world_env_factory
    from eventsae.envs.suites import EVAL_VARIATIONS

    env_factory = env_factory or meta_world_env_factory(image_size)
    out: dict = {"tasks": {}}
    t0 = time.time()
    env_steps = 0
    for ti, task in enumerate(tasks):
        seeds = eval_seeds(ti, n_episodes)
        variations = [EVAL_VARIATIONS[(ti * 7919 + i) % len(EVAL_VARIATIONS)] for i in range(n_episodes)]
        results = []
        envs: dict[int, RolloutEnv] = {}
        try:
            for b0 in range(0, n_episodes, batch_size):
                vs, ss = variations[b0:b0 + batch_size], seeds[b0:b0 + batch_size]
                if len(vs) not in envs:  # building envs costs seconds: reuse per batch size
                    envs[len(vs)] = env_factory(task, len(vs))
                results += run_episodes(envs[len(vs)], policy, vs, ss)
                if progress is not None:
                    progress(task, len(results), n_episodes)
        finally:
            for e in envs.values():
                e.close()
        succ = np.array([r.success for r in results])
        env_steps += sum(r.steps for r in results)
        ci = wilson_interval(int(succ.sum()), len(succ))
        out["tasks"][task] = {"episodes": len(succ), "successes": int(succ.sum()), "sr": ci.estimate,
                              "sr_lo": ci.low, "sr_hi": ci.high,
                              "mean_steps": float(np.mean([r.steps for r in results]))}
    out["mean_sr"] = float(np.mean([v["sr"] for v in out["tasks"].values()]))
    out["seconds"] = time.time() - t0
    out["env_steps"] = int(env_steps)
    return out


def policies_markdown(name: str, metrics: dict, command: str) -> str:
    lines = [f"### {name}", "", f"Measured with `{command}`.", "",
             "| task | episodes | SR | 95% Wilson interval |", "|---|---:|---:|---|"]
    for task, m in metrics["tasks"].items():
        lines.append(f"| {task} | {m['episodes']} | {100 * m['sr']:.0f}% | [{100 * m['sr_lo']:.0f}%, {100 * m['sr_hi']:.0f}%] |")
    lines.append(f"| **mean** | | **{100 * metrics['mean_sr']:.1f}%** | |")
    return "\n".join(lines) + "\n"
