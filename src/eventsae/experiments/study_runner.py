"""The study's ``experiments`` stage: the registered experiments a policy's config switches on, in registry order,
each into ``<sub-run>/experiments/<name>/`` with a COMPLETE marker (or SKIPPED.json with the reason).

The intervention site of the zero-out, α sweep, target/off-target and steering experiments is chosen by Hooked SR
once the fidelity experiment ran (:func:`choose_site`, ``experiments/site_choice.json``).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

from eventsae import rundir
from eventsae.experiments.registry import EXPERIMENTS, ExperimentSkipped, get_experiment
from eventsae.io import atomic_write_json
from eventsae.layout import RANKINGS_FILE, SCORES_FILE, SKIPPED_FILE, RunLayout
from eventsae.rundir import RunDirError

if TYPE_CHECKING:
    import pandas as pd

    from eventsae.config import PolicyPlan, StudyConfig

log = logging.getLogger(__name__)

SITE_RULE = ("the first recorded site in the config's order (the paper's analogue first: the last block of the stream) "
             "that passes the Hooked SR gate: a site is refused when its Hooked SR interval lies wholly below the raw "
             "SR's (Wilson 95%), i.e. the reconstruction hook alone measurably breaks the policy there")


def site_stream(site: str) -> str:
    """The stream a hook site belongs to: ``expert.blocks.3.hook_resid_post`` -> ``expert``."""
    return site.split(".", 1)[0]


def site_refusal(row) -> str | None:
    """Why a fidelity row's site fails the Hooked SR gate (None when it passes)."""
    hooked_hi, raw_lo = float(row["hooked_sr_hi"]), float(row["raw_sr_lo"])
    if hooked_hi < raw_lo:
        return (f"Hooked SR {100 * float(row['hooked_sr']):.1f}% [.., {100 * hooked_hi:.1f}] lies below the raw SR's "
                f"interval [{100 * raw_lo:.1f}, ..]: the reconstruction hook alone breaks the policy here")
    return None


def choose_site(fidelity: pd.DataFrame, sites: list[str]) -> dict:
    """The intervention site by :data:`SITE_RULE`: the config's order, gated by Hooked SR (paper Section 3.1).

    A one-trial difference in Hooked SR between two sites no longer decides; the gate only refuses a site whose
    reconstruction measurably breaks the policy. ``fidelity``: the fidelity table (columns site, hooked_sr,
    hooked_sr_hi, raw_sr_lo, fve). Returns the choice (``site`` None when every site is refused), the rule and
    every candidate's numbers with its refusal reason, as written to ``experiments/site_choice.json``.
    """
    t = fidelity.set_index("site")
    missing = [s for s in sites if s not in t.index]
    if missing:
        raise RunDirError(f"the fidelity table lacks sites {missing}")
    cands = [{"site": s, "hooked_sr": float(t.loc[s, "hooked_sr"]), "fve": float(t.loc[s, "fve"]),
              "refused": site_refusal(t.loc[s])} for s in sites]
    ok = [c["site"] for c in cands if c["refused"] is None]
    return {"site": ok[0] if ok else None, "rule": SITE_RULE, "candidates": cands,
            "secondary": ok[1:], "refused": {c["site"]: c["refused"] for c in cands if c["refused"]}}


class StudyExperiments:
    """The closed-loop experiments of one sub-run, sharing one engine config and trial database.

    Each experiment's spec builds its Config from :attr:`x` (the study's ExperimentSettings: the shared trial
    settings and its section, ``x.section(name)``) and :attr:`plan` (the PolicyPlan) and runs it on :attr:`trials`.
    """

    def __init__(self, run_dir: Path, cfg: StudyConfig, plan: PolicyPlan):
        from eventsae.experiments.context import recorded_trials
        from eventsae.experiments.engine.executors import LocalExecutor
        from eventsae.experiments.engine.trials import EngineConfig, group_rows_for
        from eventsae.experiments.run import TrialSetting
        self.sub, self.cfg, self.plan, self.x = RunLayout(run_dir).sub_run(plan.name).root, cfg, plan, cfg.experiments
        rec = rundir.read_stage_config(RunLayout(self.sub).rollouts_config)["config"]
        size = int(rec.get("image_size", cfg.record.image_size))
        world = rec.get("world", "metaworld")
        seeds = list(range(self.x.seed_base, self.x.seed_base + self.x.episodes_per_task))
        # a real VLA's evaluation protocol (cameras, image pipeline, action map), read from its checkpoint's files
        got = recorded_trials(self.sub, plan.policy, plan.sites, seeds, world=world, image_size=size, device=cfg.device)
        self.factories = got["factories"]
        self.engine = EngineConfig(
            env=got["env"], policy=got["policy"], saes=got["saes"], tasks=list(self.x.tasks or cfg.task_list()),
            seeds=seeds, variations=got["variations"], max_steps=self.x.max_steps,
            batch_size=self.x.batch_size, group_rows=group_rows_for(self.x.batch_size, self.x.group_rows))
        self.executor = LocalExecutor()
        self.trials = TrialSetting(run=self.sub, engine=self.engine, factories=self.factories, executor=self.executor,
                                   device=cfg.device, parity=self.x.parity)

    @property
    def main_site(self) -> str:
        """The intervention site: chosen by Hooked SR once the fidelity experiment ran (see :func:`choose_site`)."""
        choice = RunLayout(self.sub).site_choice
        if choice.exists():
            got = rundir.read_json(choice)
            if got["site"] is None:
                raise ExperimentSkipped("every recorded site fails the Hooked SR gate: "
                                        + "; ".join(f"{s}: {r}" for s, r in got.get("refused", {}).items()))
            return got["site"]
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
    """The registered experiments the config switches on for a policy, in registry (running) order (only those of
    ``plan.experiments`` when it names some)."""
    chosen = [n for n in EXPERIMENTS if get_experiment(n).enabled(cfg.experiments, plan)]
    return chosen if plan.experiments is None else [n for n in chosen if n in plan.experiments]


def stage_experiments(run_dir: Path, cfg: StudyConfig, plan: PolicyPlan, console) -> str:
    ex = StudyExperiments(run_dir, cfg, plan)
    try:
        return run_study_experiments(ex, console)
    finally:
        ex.executor.close()  # the worker's envs, kept across the experiments


def _written(folder: Path) -> list[Path]:
    """The files an experiment wrote into its folder (its tables, plan and figures)."""
    if not folder.is_dir():  # an experiment that writes into other folders only (zero_out_streams)
        return []
    return sorted(p for p in folder.iterdir() if p.is_file() and p.name not in (rundir.COMPLETE_FILE, rundir.LOCK_FILE))


def run_study_experiments(ex: StudyExperiments, console) -> str:
    """Run every enabled experiment not yet complete; returns the stage's one-line result."""
    from eventsae.experiments.context import sae_files

    results = []
    lay = RunLayout(ex.sub)
    # what every experiment reads from the stages before it: a retrained SAE or new rankings make it run again
    inputs = [p for s in ex.plan.sites for p in (*sae_files(ex.sub, s), lay.rankings(s) / RANKINGS_FILE,
                                                 lay.rankings(s) / SCORES_FILE)]
    for s in ex.plan.sites:
        rundir.require_complete(lay.rankings(s), f"`eventsae rank --run {ex.sub} --site {s}`")
    for name in ex.enabled():
        d = lay.experiment(name)
        reopened = rundir.reopen_stage(d)
        if reopened:
            log.warning("%s: experiment %s runs again: %s", ex.plan.name, name, reopened)
        if rundir.is_complete(d):
            done = rundir.read_marker(d)
            result = f"not run ({done['skipped']})" if "skipped" in done else done.get("result", "done")
            results.append(f"{name}: {result}")
            continue
        console.print(f"    [bold]{ex.plan.name}[/] · experiment [cyan]{name}[/]")
        t0 = time.perf_counter()
        try:
            msg = ex.run(name)
        except ExperimentSkipped as skip:
            log.warning("%s: %s not run: %s", ex.plan.name, name, skip)
            atomic_write_json(d / SKIPPED_FILE, {"reason": str(skip)})
            rundir.mark_complete(d, {"skipped": str(skip)}, outputs=_written(d), inputs=inputs)
            results.append(f"{name}: not run ({skip})")
            continue
        (d / SKIPPED_FILE).unlink(missing_ok=True)
        rundir.mark_complete(d, {"result": msg, "seconds": round(time.perf_counter() - t0, 2)}, outputs=_written(d),
                             inputs=inputs)
        console.print(f"      {msg}  [dim]({time.perf_counter() - t0:.0f} s)[/]")
        results.append(f"{name}: {msg}")
    head = [r for r in results if r.startswith(("fidelity:", "zero_out:"))]
    skipped = [r.split(":")[0] for r in results if "not run (" in r]
    tail = f"; not run: {', '.join(skipped)}" if skipped else ""
    return f"{len(results)} experiments" + (f" ({'; '.join(head)})" if head else "") + tail


__all__ = ["SITE_RULE", "site_stream", "site_refusal", "choose_site", "StudyExperiments", "enabled_experiments", "stage_experiments",
           "run_study_experiments"]
