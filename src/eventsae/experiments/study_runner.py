"""The study's ``experiments`` stage: the registered experiments a policy's config switches on, in registry order,
each into ``<sub-run>/experiments/<name>/`` with a COMPLETE marker (or SKIPPED.json with the reason).

The intervention site of the zero-out, α sweep, target/off-target and steering experiments is chosen by Hooked SR
once the fidelity experiment ran (:func:`choose_site`, ``experiments/site_choice.json``).
"""

from __future__ import annotations

import functools
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from eventsae import rundir
from eventsae.experiments.registry import EXPERIMENTS, ExperimentSkipped, get_experiment
from eventsae.io import atomic_write_json
from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError

if TYPE_CHECKING:
    import pandas as pd

    from eventsae.study import PolicyPlan, StudyConfig

log = logging.getLogger(__name__)

SITE_RULE = ("the recorded site with the highest Hooked SR (SR under the reconstruction hook); ties go to the higher "
             "offline FVE, then to the site listed first in the config")


def site_stream(site: str) -> str:
    """The stream a hook site belongs to: ``expert.blocks.3.hook_resid_post`` -> ``expert``."""
    return site.split(".", 1)[0]


def choose_site(fidelity: pd.DataFrame, sites: list[str]) -> dict:
    """The intervention site by Hooked SR (paper Section 3.1), with the tie rule of :data:`SITE_RULE`.

    ``fidelity``: the fidelity table (columns site, hooked_sr, fve). Returns the choice, the rule
    and every candidate's numbers, as written to ``experiments/site_choice.json``.
    """
    t = fidelity.set_index("site")
    missing = [s for s in sites if s not in t.index]
    if missing:
        raise RunDirError(f"the fidelity table lacks sites {missing}")
    order = {s: i for i, s in enumerate(sites)}
    fve = lambda s: float(t.loc[s, "fve"]) if np.isfinite(t.loc[s, "fve"]) else -np.inf  # noqa: E731
    best = sorted(sites, key=lambda s: (-float(t.loc[s, "hooked_sr"]), -fve(s), order[s]))[0]
    return {"site": best, "rule": SITE_RULE,
            "candidates": [{"site": s, "hooked_sr": float(t.loc[s, "hooked_sr"]), "fve": float(t.loc[s, "fve"])}
                           for s in sites]}


class StudyExperiments:
    """The closed-loop experiments of one sub-run, sharing one engine config and trial database.

    Each experiment's spec builds its Config from :attr:`x` (the study's ExperimentSettings) and :attr:`plan`
    (the PolicyPlan) and runs it on :attr:`trials`.
    """

    def __init__(self, run_dir: Path, cfg: StudyConfig, plan: PolicyPlan):
        from eventsae.envs.worlds import env_identity, world_env_factory
        from eventsae.experiments.context import evaluation_variations, load_site_sae, sae_identity
        from eventsae.experiments.executors import LocalExecutor
        from eventsae.experiments.run import TrialSetting
        from eventsae.experiments.trials import EngineConfig, group_rows_for
        from eventsae.policies.resolve import open_policy
        from eventsae.study import sub_run

        self.sub, self.cfg, self.plan, self.x = sub_run(run_dir, plan), cfg, plan, cfg.experiments
        rec = rundir.read_json(RunLayout(self.sub).rollouts_config)["config"]
        size = int(rec.get("image_size", cfg.record.image_size))
        world = rec.get("world", "metaworld")
        seeds = list(range(self.x.seed_base, self.x.seed_base + self.x.episodes_per_task))
        self.factories = {"env_factory": world_env_factory(world, image_size=size),
                          "policy_factory": functools.partial(open_policy, plan.policy),
                          "sae_factory": functools.partial(load_site_sae, str(self.sub))}
        self.engine = EngineConfig(
            env=env_identity(world, size), policy=str(plan.policy),
            saes={s: sae_identity(self.sub, s) for s in plan.sites}, tasks=list(self.x.tasks or cfg.task_list()),
            seeds=seeds, variations=evaluation_variations(seeds), max_steps=self.x.max_steps,
            batch_size=self.x.batch_size, group_rows=group_rows_for(self.x.batch_size, self.x.group_rows))
        self.executor = LocalExecutor()
        self.trials = TrialSetting(run=self.sub, engine=self.engine, factories=self.factories, executor=self.executor)

    @property
    def main_site(self) -> str:
        """The intervention site: chosen by Hooked SR once the fidelity experiment ran (see :func:`choose_site`)."""
        choice = RunLayout(self.sub).site_choice
        if choice.exists():
            return rundir.read_json(choice)["site"]
        if len(self.plan.sites) == 1 or not self.x.fidelity:
            return self.plan.main_site
        raise RunDirError(f"{self.sub}: the intervention site is chosen by Hooked SR; run the fidelity experiment "
                          "first")

    def run(self, name: str) -> str:
        """Run one experiment; returns a one-line result. Raises ExperimentSkipped when the data cannot support it."""
        return get_experiment(name).study(self)

    def enabled(self) -> list[str]:
        return enabled_experiments(self.cfg, self.plan)


def enabled_experiments(cfg: StudyConfig, plan: PolicyPlan) -> list[str]:
    """The registered experiments the config switches on for a policy, in registry (running) order."""
    return [n for n in EXPERIMENTS if get_experiment(n).enabled(cfg.experiments, plan)]


def stage_experiments(run_dir: Path, cfg: StudyConfig, plan: PolicyPlan, console) -> str:
    ex = StudyExperiments(run_dir, cfg, plan)
    try:
        return run_study_experiments(ex, console)
    finally:
        ex.executor.close()  # the worker's envs, kept across the experiments


def run_study_experiments(ex: StudyExperiments, console) -> str:
    """Run every enabled experiment not yet complete; returns the stage's one-line result."""
    results = []
    for name in ex.enabled():
        d = RunLayout(ex.sub).experiment(name)
        if rundir.is_complete(d):
            done = rundir.read_json(d / "COMPLETE.json")
            result = f"not run ({done['skipped']})" if "skipped" in done else done.get("result", "done")
            results.append(f"{name}: {result}")
            continue
        console.print(f"    [bold]{ex.plan.name}[/] · experiment [cyan]{name}[/]")
        t0 = time.perf_counter()
        try:
            msg = ex.run(name)
        except ExperimentSkipped as skip:
            log.warning("%s: %s not run: %s", ex.plan.name, name, skip)
            atomic_write_json(d / "SKIPPED.json", {"reason": str(skip)})
            rundir.mark_complete(d, {"skipped": str(skip)})
            results.append(f"{name}: not run ({skip})")
            continue
        (d / "SKIPPED.json").unlink(missing_ok=True)
        rundir.mark_complete(d, {"result": msg, "seconds": round(time.perf_counter() - t0, 2)})
        console.print(f"      {msg}  [dim]({time.perf_counter() - t0:.0f} s)[/]")
        results.append(f"{name}: {msg}")
    head = [r for r in results if r.startswith(("fidelity:", "zero_out:"))]
    skipped = [r.split(":")[0] for r in results if "not run (" in r]
    tail = f"; not run: {', '.join(skipped)}" if skipped else ""
    return f"{len(results)} experiments" + (f" ({'; '.join(head)})" if head else "") + tail


__all__ = ["SITE_RULE", "site_stream", "choose_site", "StudyExperiments", "enabled_experiments", "stage_experiments",
           "run_study_experiments"]
