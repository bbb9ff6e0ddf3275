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


EPISODE_SETS = ("policy", "study", "hidden")
HIDDEN_VARIATION_OFFSET = 20_000  # held-out variations no stage of the study uses (record: 50_000, trials: 80_000)
HIDDEN_SEED_BASE = 700_000


def episode_set(which: str, task_index: int, n_episodes: int) -> tuple[list[int], list[int]]:
    """(variations, seeds) of ``n_episodes`` held-out episodes of the task at ``task_index`` of its suite.

    ``policy``: the policies' own evaluation (metrics.json); ``study``: the closed-loop trials' episodes (the
    baseline arm of every experiment, the study's default ``seed_base`` 0: seeds 0..n-1 on every task, variations
    :func:`eventsae.experiments.context.evaluation_variations`); ``hidden``: variations and seeds that no stage of the
    study and no policy evaluation uses, to check a calibration on episodes it was not chosen on.
    """
    from eventsae.envs.suites import EVAL_VARIATIONS

    if which == "policy":
        seeds = eval_seeds(task_index, n_episodes)
        return [EVAL_VARIATIONS[(task_index * 7919 + i) % len(EVAL_VARIATIONS)] for i in range(n_episodes)], seeds
    if which == "study":
        from eventsae.experiments.context import evaluation_variations

        seeds = list(range(n_episodes))
        return evaluation_variations(seeds), seeds
    if which == "hidden":
        seeds = eval_seeds(task_index, n_episodes, base_seed=HIDDEN_SEED_BASE)
        return [EVAL_VARIATIONS[(HIDDEN_VARIATION_OFFSET + task_index * 997 + i) % len(EVAL_VARIATIONS)]
                for i in range(n_episodes)], seeds
    raise ValueError(f"unknown episode set {which!r}; valid: {', '.join(EPISODE_SETS)}")


def phase_summary(task: str, results) -> dict:
    """{phase: {"rate", "mean_step"}} over ``results`` (EpisodeResult) for the phases the task's success hinges on
    (``TaskSpec.phases``); {} when the env reported none."""
    from eventsae.envs.base import PHASES
    from eventsae.envs.suites import task_spec

    steps = [r.phase_steps for r in results if r.phase_steps is not None]
    if not steps or len(steps) != len(results):
        return {}
    arr = np.stack(steps)  # [episodes, len(PHASES)]
    out = {}
    for phase in task_spec(task).phases:
        col = arr[:, PHASES.index(phase)]
        seen = col >= 0
        out[phase] = {"rate": float(seen.mean()), "mean_step": float(col[seen].mean()) if seen.any() else None}
    return out


def evaluate_policy(policy: PolicyLike, tasks: list[str], n_episodes: int, *, batch_size: int = 10,
                    image_size: int = 64, progress=None, env_factory: RolloutEnvFactory | None = None,
                    episodes_from: str = "policy") -> dict:
    """Success per task over ``n_episodes`` held-out episodes -> {"tasks": {task: {...}}, "mean_sr": ...}.

    ``env_factory(task, n)`` builds the batch envs; default: Meta-World rendering ``image_size`` frames.
    ``episodes_from``: which held-out episodes (:func:`episode_set`). Each task's entry carries its phases' rates
    (:func:`phase_summary`).
    """
    from eventsae.envs.base import meta_world_env_factory

    env_factory = env_factory or meta_world_env_factory(image_size)
    out: dict = {"tasks": {}, "episodes_from": episodes_from}
    t0 = time.time()
    env_steps = 0
    for ti, task in enumerate(tasks):
        variations, seeds = episode_set(episodes_from, ti, n_episodes)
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
                              "mean_steps": float(np.mean([r.steps for r in results])),
                              "phases": phase_summary(task, results)}
    out["mean_sr"] = float(np.mean([v["sr"] for v in out["tasks"].values()]))
    out["seconds"] = time.time() - t0
    out["env_steps"] = int(env_steps)
    return out


def in_band(metrics: dict, band: tuple[float, float]) -> dict[str, bool]:
    """{task: its SR lies in [band[0], band[1]]} (the point estimate; the table gives its interval beside it)."""
    lo, hi = band
    return {task: bool(lo <= m["sr"] <= hi) for task, m in metrics["tasks"].items()}


def policies_markdown(name: str, metrics: dict, command: str, band: tuple[float, float] | None = None) -> str:
    """The per-task table of :func:`evaluate_policy`'s metrics: SR with its Wilson interval, each phase's rate
    (``grasped 80%``) and, with ``band``, whether the SR lies in it."""
    phases = [ph for m in metrics["tasks"].values() for ph in m.get("phases", {})]
    names = list(dict.fromkeys(phases))
    head = ["task", "episodes", "SR", "95% Wilson interval", *[f"{ph} (%)" for ph in names]]
    if band is not None:
        head.append(f"in {100 * band[0]:.0f}-{100 * band[1]:.0f}%")
    verdict = in_band(metrics, band) if band is not None else {}
    lines = [f"### {name}", "", f"Measured with `{command}` ({metrics.get('episodes_from', 'policy')} episodes).", "",
             "| " + " | ".join(head) + " |", "|---|" + "---:|" * 2 + "---|" + "---:|" * len(names)
             + ("---|" if band is not None else "")]
    for task, m in metrics["tasks"].items():
        cells = [task, str(m["episodes"]), f"{100 * m['sr']:.0f}%", f"[{100 * m['sr_lo']:.0f}%, {100 * m['sr_hi']:.0f}%]"]
        for ph in names:
            r = m.get("phases", {}).get(ph)
            cells.append("—" if r is None else f"{100 * r['rate']:.0f}")
        if band is not None:
            cells.append("yes" if verdict[task] else "**no**")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append(f"| **mean** | | **{100 * metrics['mean_sr']:.1f}%** | |" + " |" * len(names) + (" |" if band else ""))
    return "\n".join(lines) + "\n"
