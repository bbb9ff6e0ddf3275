"""``eventsae demo``: the whole study end to end on the embedded default, and ``eventsae report``.

For each policy of the config (by default both built-in VLAs on the phase suite, :data:`eventsae.envs.suites.SUITES`)
the demo runs, in a sub-run ``<run>/<label>/``::

    record       rollouts/, activations/<site>/          eventsae.recording.record
    sae          sae/<site>/                               eventsae.sae.train_site
    keyframes    events/keyframes.parquet                  eventsae.events.keyframes.run_keyframes
    events       events/bundles/, clusters.parquet, ...    eventsae.events
    labels       events/labels.json                        eventsae.events (kinematic labeller by default)
    rank         codes/<site>/, rankings/<site>/           eventsae.ranking.codes.compute_codes, eventsae.ranking.scoring.rank
    experiments  experiments/trials.sqlite, experiments/<name>/   eventsae.experiments.registry

and then ``report`` writes ``<run>/report/`` (:mod:`eventsae.report`). Every stage
is a function call in this process; each one skips when its COMPLETE marker is
there, so re-running the demo resumes where it stopped. ``--stage`` runs chosen
stages only, with the same config.

Configs are typed (:class:`eventsae.config.StudyConfig`); ``quick`` and ``paper`` are the two
profiles (:func:`profile_config`). The resolved config is saved to
``<run>/demo/config.json``; a later run of the same directory must use the same
config (else it is refused, naming the keys that differ). Wall time per stage goes to
``<run>/demo/timings.json``.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import time
from pathlib import Path

from eventsae import rundir
from eventsae.config import (
    EXPERIMENTS,
    ExperimentSettings,
    PolicyPlan,
    PrimaryContrast,
    RankSettings,
    RecordSettings,
    StudyConfig,
    deep_merge,
    nest_flat_keys,
)
from eventsae.io import atomic_write_json
from eventsae.layout import RunLayout
from eventsae.pipeline import POLICY_STAGES, STAGE_NAMES, get_stage
from eventsae.rundir import RunDirError

log = logging.getLogger(__name__)



# ---------------------------------------------------------------------------------------
# Config


TOKEN_SITES = ["backbone.blocks.3.hook_resid_post", "backbone.blocks.0.hook_resid_post"]
FLOW_SITES = ["expert.blocks.3.hook_resid_post", "backbone.blocks.1.hook_resid_post"]
# The token VLA's SAEs and edits use every row that predicts an action token: the prefix's last position
# (action token 0) and each autoregressive action forward (the paper's OpenVLA rows). "action" rows alone
# would miss token 0, which no edit could then reach.
TOKEN_SET = "predicts_action"
PROFILES = ("quick", "standard", "replicate", "control", "paper")
# The replicate profile: the shipped token VLA (training seed 0) and two more training seeds of its recipe.
REPLICATE_SEEDS = (1, 2)
# The paper's claim at the analogue of its site (OpenVLA layer 31: the token VLA's last block), declared up front.
PRIMARY = PrimaryContrast(policy="token-vla", site=TOKEN_SITES[0], ranking="event_aligned", against="task_mean")
# The control profile: the flow VLA with a planted, event-locked circuit (eventsae.policies.planted) and its
# phase-independent twin, at the plant's site.
# The first phase-suite flow VLA, on which the approach-window construction was made (docs/policies.md). The standard
# profile's closing-window plant (below) failed at this profile's sizes (8 recorded rollouts per task: event-aligned
# rank 4, decoy cos 0.95 and its zero-out -24 pp; docs/results.md, 2026-12-25), so the control profile keeps this one.
PLANTED = "planted:flow-vla-v1"
PLANT_SITE = "expert.blocks.3.hook_resid_post"
# The standard profile's calibration: on the study's own flow VLA, the plant on at the gripper-change events of every
# task (the closing window) and the decoy at half amplitude: the calibration passed on 3 of 3 SAE seeds at these sizes
# (docs/results.md, "The plant's window against the suite-level score"), where the approach window's plant ranked
# 3rd to 5th event-aligned over bases and seeds.
STANDARD_PLANTED = "planted:flow-vla?window=closing&closing_low=0.7&closing_high=0.97&amplitude=0.6&decoy_amplitude=1.0"


def profile_config(name: str) -> StudyConfig:  # long: one table of five profiles, each a literal config
    """A profile: ``quick`` (2 CPU cores, under 20 minutes), ``standard`` (2 CPU cores, 30 minutes on the phase suite;
    with the planted flow VLA's calibration as its third policy),
    ``replicate`` (the primary contrast on three training seeds of the token VLA, two of them trained in the run;
    2 CPU cores, about an hour), ``control`` (the calibration against a planted circuit: the flow VLA with an
    event-locked plant and an inert decoy, and its phase-independent twin, which the check is expected to fail;
    quick sizes at the plant's site) or ``paper`` (the paper's protocol sizes).

    Closed-loop trials run on every recorded task (the rankings are suite-level, so their features come from
    every task's clusters). The profiles run the phase suite (5 tasks). Power, for the two-sided exact McNemar test
    the tables report, at a baseline SR of 50% to 100% and the 10% reverse-flip rate the zero-out trials show
    (:func:`eventsae.stats.detectable_drop`): 5 tasks x 6 seeds (quick, 30 pairs) detect a single feature's drop of
    25-31 pp with 80% power, x 10 seeds (standard and control, 50 pairs) 15-22 pp, x 50 (paper, 250 pairs) 3-7 pp.
    The primary contrast (:class:`PrimaryContrast`) is declared in every profile; the phase-gated zero-out runs in
    standard (2 phases x 3 features x 2 arms x 50 episodes: up to 600 trials per policy) and paper.
    """
    if name == "quick":
        return StudyConfig(
            profile="quick",
            policies=[PolicyPlan(policy="token-vla", sites=TOKEN_SITES, k=2, token_kind=TOKEN_SET),
                      PolicyPlan(policy="flow-vla", sites=FLOW_SITES, k=2)],
            record=RecordSettings(episodes_per_task=8, batch_size=8),
            # SAE sizes and batch from eventsae.sae.config's rules for a small store; 40 epochs instead of 10 (on the
            # demo's token VLA blocks.3 store, 15.7k rows: dead 0.76 at 20 epochs, 0.10 at 40; see docs/sae.md)
            sae={"max_eval_rows": 50_000, "norm_sample_rows": 16_384, "epochs": 40},
            # the action-space attribution at each policy's first site only: at the flow VLA's backbone.blocks.1 (1,005
            # alive features, 256 rows) it took 241 s of a 28-minute run (2026-12-25), 4 minutes of the 20
            rank=RankSettings(heatmap_features=20, attribution_sites="first"),
            # within 20 minutes: the α sweep on event-aligned alone (random-alive's α = 0 point is its zero-out), the
            # joint dropout at the intervention site only (the standard profile has both sites and both curves), no
            # phase-gated zero-out (2 phases x 2 features x 2 arms x 30 episodes would add up to 240 trials a policy)
            experiments=ExperimentSettings.model_validate({
                "episodes_per_task": 6, "batch_size": 6, "primary": PRIMARY,
                "zero_out": {"matched_controls": ["event_aligned", "task_mean"]},
                "alpha_sweep": {"alphas": [0.0, 0.5, 1.0], "rankings": ["event_aligned"]},
                "target_offtarget": {"clusters_per_task": 1}, "phase_gated": {"enabled": False},
                # no matched controls at the flow VLA's other stream, as in standard (the largest sweep, 216 s of a
                # 20 min 21 s run on idle cores, 2026-12-25)
                "zero_out_streams": {"matched_controls": []},
                "joint_dropout": {"seeds": [0], "sites": "intervention", "dose_fractions": [0.25]},
                "probes": {"folds": 3}, "gallery": {"features": 1}}),
        )
    if name == "standard":
        return StudyConfig(
            profile="standard",
            policies=[PolicyPlan(policy="token-vla", sites=TOKEN_SITES, k=3, token_kind=TOKEN_SET),
                      PolicyPlan(policy="flow-vla", sites=FLOW_SITES, k=3),
                      # the calibration against a planted circuit (STANDARD_PLANTED; the control profile keeps PLANTED)
                      # (the calibration runs the event-aligned and task-mean top-K zero-outs itself; the planted
                      # policy's full zero-out table, 1,300 trials, most of its 661 s of experiments at 3426fd2, gives no verdict)
                      PolicyPlan(policy=STANDARD_PLANTED, label="flow-vla-planted", sites=[PLANT_SITE], k=3,
                                 experiments=["fidelity", "calibration"])],
            record=RecordSettings(episodes_per_task=16, batch_size=8),
            sae={"max_eval_rows": 100_000, "norm_sample_rows": 32_768, "epochs": 30},
            rank=RankSettings(heatmap_features=30),
            experiments=ExperimentSettings.model_validate({
                "episodes_per_task": 10, "batch_size": 10, "primary": PRIMARY,
                "alpha_sweep": {"alphas": [0.0, 0.5, 1.0], "rankings": ["event_aligned", "random_alive"]},
                "target_offtarget": {"clusters_per_task": 0},
                "joint_dropout": {"seeds": [0, 1], "dose_fractions": [0.25]},
                "steering": {"enabled": False}, "probes": {"folds": 3}, "gallery": {"features": 0},
                # no matched controls at the flow VLA's other stream, where no ranking's zero-out moves SR: they were
                # 750 of its 1,500 trials there, the largest sweep of the profile (2026-12-25)
                "zero_out_streams": {"matched_controls": []},
                "phase_gated": {"phases": 1}}),  # one phase: 3 features x 2 arms x 50 pairs, <= 300 trials a policy
        )
    if name == "replicate":
        # the primary contrast on three training seeds of the token VLA's recipe (the shipped checkpoint is seed 0),
        # at the standard profile's sizes, with only what the contrast and its controls need
        labels = [f"token-vla-seed{s}" for s in REPLICATE_SEEDS]
        plans = [PolicyPlan(policy="token-vla", sites=TOKEN_SITES, k=3, token_kind=TOKEN_SET)]
        plans += [PolicyPlan(policy="token-vla", label=lab, train_seed=s, train={"eval_episodes": 10},
                             sites=TOKEN_SITES, k=3, token_kind=TOKEN_SET) for lab, s in zip(labels, REPLICATE_SEEDS)]
        return StudyConfig(
            profile="replicate", policies=plans,
            record=RecordSettings(episodes_per_task=16, batch_size=8),
            sae={"max_eval_rows": 100_000, "norm_sample_rows": 32_768, "epochs": 30},
            rank=RankSettings(heatmap_features=30),
            experiments=ExperimentSettings.model_validate({
                "episodes_per_task": 10, "batch_size": 10, "primary": PRIMARY.model_copy(update={"replicates": labels}),
                "zero_out": {"matched_controls": ["event_aligned", "task_mean"]}, "alpha_sweep": {"alphas": []},
                "target_offtarget": {"clusters_per_task": 0}, "phase_gated": {"enabled": False}, "joint_dropout": {"seeds": []},
                "steering": {"enabled": False}, "probes": {"enabled": False}, "gallery": {"features": 0}}),
        )
    if name == "control":
        return _control_profile()
    if name == "paper":
        return StudyConfig(
            profile="paper",
            policies=[PolicyPlan(policy="token-vla", k=5, token_kind=TOKEN_SET, sites=[f"backbone.blocks.{i}.hook_resid_post" for i in (3, 0, 1, 2)]
                                 + ["backbone.blocks.3.hook_mlp_out"],
                                 hook_sites=["backbone.blocks.3.hook_resid_post", "backbone.blocks.3.hook_mlp_out"]),
                      PolicyPlan(policy="flow-vla", k=3, sites=[f"expert.blocks.{i}.hook_resid_post" for i in (3, 0, 1, 2)]
                                 + [f"backbone.blocks.{i}.hook_resid_post" for i in (0, 1, 2)])],
            record=RecordSettings(episodes_per_task=50, batch_size=10),
            # the cross-task injection only here: off elsewhere for time (each task pair and mode runs its target's
            # episodes again)
            experiments=ExperimentSettings.model_validate({"episodes_per_task": 50, "batch_size": 10, "primary": PRIMARY,
                                                           "hook_sites": {"enabled": True}, "inject": {"enabled": True}}),
        )
    raise ValueError(f"unknown profile {name!r}; profiles: {', '.join(PROFILES)}")


def _control_profile() -> StudyConfig:
    """The control profile: the calibration experiment (eventsae.experiments.defs.calibration) on the planted flow VLA
    and on its twin whose plant is active at every step; the zero-out gives the rankings' own top-K beside the plant."""
    plans = [PolicyPlan(policy=PLANTED, label="flow-vla-planted", sites=[PLANT_SITE], k=3),
             PolicyPlan(policy=f"{PLANTED}?phase=always", label="flow-vla-planted-always", sites=[PLANT_SITE], k=3)]
    return StudyConfig(
        profile="control", policies=plans,
        record=RecordSettings(episodes_per_task=8, batch_size=8),
        sae={"max_eval_rows": 50_000, "norm_sample_rows": 16_384, "epochs": 40},
        rank=RankSettings(heatmap_features=20),
        # 10 seeds per task (50 pairs, as standard)
        experiments=ExperimentSettings.model_validate({
            "episodes_per_task": 10, "batch_size": 10, "zero_out": {"matched_controls": []}, "alpha_sweep": {"alphas": []},
            "target_offtarget": {"clusters_per_task": 0}, "phase_gated": {"enabled": False}, "joint_dropout": {"seeds": []},
            "steering": {"enabled": False}, "probes": {"enabled": False}, "gallery": {"features": 0}}),
    )


def load_config(profile: str = "quick", path: Path | None = None) -> StudyConfig:
    """A profile, with the fields of a YAML/JSON file (``--config``) merged over it.

    A file that names its own ``profile`` is merged over that profile instead, so a
    saved config (``--print-config``, ``<run>/demo/config.json``) reproduces itself.
    """
    if path is None:
        return profile_config(profile)
    path = Path(path)
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    if isinstance(data, dict) and "config" in data and "format_version" in data:
        data = data["config"]  # a saved <run>/demo/config.json
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a mapping of demo config fields")
    if isinstance(data.get("experiments"), dict):  # flat keys of earlier configs into their sections, then merged
        data = {**data, "experiments": nest_flat_keys(data["experiments"])}
    base = data.get("profile", profile)
    cfg = profile_config(base) if base in PROFILES else profile_config(profile)
    return StudyConfig(**deep_merge(cfg.model_dump(mode="json"), data))


# ---------------------------------------------------------------------------------------
# Timings


class Timings:
    """``<run>/demo/timings.json``: the latest wall time and status of every (policy, stage)."""

    def __init__(self, run_dir: Path):
        self.path = RunLayout(run_dir).study_timings
        old = rundir.read_json(self.path) if self.path.exists() else {}
        self.entries: dict[tuple[str, str], dict] = {(e["policy"], e["stage"]): e for e in old.get("stages", [])}
        self.order = [(e["policy"], e["stage"]) for e in old.get("stages", [])]

    def record(self, policy: str, stage: str, seconds: float, status: str, result: str = "") -> None:
        key = (policy, stage)
        prev = self.entries.get(key)
        entry: dict = {"policy": policy, "stage": stage, "status": status, "result": result,
                 "at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
        if status == "skipped" and prev and prev.get("status") in ("ran", "skipped"):
            entry["seconds"] = prev.get("seconds")  # the time it took when it ran
        else:
            entry["seconds"] = round(float(seconds), 2)
        self.entries[key] = entry
        if key not in self.order:
            self.order.append(key)
        self.save()

    def save(self) -> None:
        stages = [self.entries[k] for k in self.order]
        total = sum(e["seconds"] or 0 for e in stages if e["status"] == "ran")
        atomic_write_json(self.path, {"stages": stages, "seconds_ran_total": round(total, 2)})


# ---------------------------------------------------------------------------------------
# Stages


def sub_run(run_dir: Path, plan: PolicyPlan) -> Path:
    """A policy's sub-run folder in a study's run directory."""
    return RunLayout(run_dir).sub_run(plan.name).root


def stage_plan(run_dir: Path, plan: PolicyPlan, stage: str) -> PolicyPlan:
    """The plan a stage sees: a policy trained in the run (``train_seed``) is its checkpoint in the sub-run for every
    stage after ``train``."""
    if plan.train_seed is None or stage == "train":
        return plan
    return plan.model_copy(update={"policy": str(RunLayout(sub_run(run_dir, plan)).trained_policy)})


def stage_done(run_dir: Path, cfg: StudyConfig, plan: PolicyPlan, stage: str) -> bool:
    """Whether a policy stage's outputs are all there (so the study skips it)."""
    st = get_stage(stage)
    if not st.applies(plan):
        return True
    return st.is_done(RunLayout(sub_run(run_dir, plan)), st.configure(cfg, stage_plan(run_dir, plan, stage)))


# ---------------------------------------------------------------------------------------
# Orchestration


def prepare_run(run_dir: Path, cfg: StudyConfig) -> None:
    """Create or validate ``<run>/demo/config.json``: a different config is refused, naming the keys, once a stage
    has written anything into the run (before that, the new config replaces it)."""
    layout = RunLayout(run_dir)
    written = [p for p in layout.root.iterdir() if p != layout.study] if layout.root.is_dir() else []
    rundir.prepare_stage(layout.study, cfg.model_dump(mode="json"), ignore_keys=("report", "threads", "device"),
                         seeds={"record": cfg.record.seed, "rank": cfg.rank.seed, "experiments": cfg.experiments.seed},
                         data=written, upgrade=read_saved_experiments)


def read_saved_experiments(config: dict) -> dict:
    """A saved study config with its experiments section in this version's shape: the flat keys of earlier configs
    in their sections, and a section it lacks wholly (an experiment registered since) as its profile sets it (at its
    defaults for a config of no known profile), so that an unchanged study resumes. The fields it has are compared as
    written."""
    x = config.get("experiments")
    if not isinstance(x, dict):
        return config
    try:
        x = nest_flat_keys(x)
    except ValueError:  # set both ways: compared as written, and the keys that differ are named
        return config
    profile = config.get("profile")
    base = profile_config(profile).experiments if profile in PROFILES else ExperimentSettings()
    missing = {name: base.section(name).model_dump(mode="json") for name in EXPERIMENTS if name not in x}
    return {**config, "experiments": {**x, **missing}}


def run_demo(run_dir: Path, cfg: StudyConfig, *, stages: list[str] | None = None, policies: list[str] | None = None,
             console=None) -> dict:
    """Run the pipeline (all stages, or ``stages``) for every policy (or those labelled in ``policies``).

    Returns {"report": path or None, "timings": [...], "results": {(policy, stage): text}}.
    """
    import torch
    from rich.console import Console

    console = console or Console()
    run_dir = Path(run_dir)
    stages = list(stages or STAGE_NAMES)
    for name in stages:
        get_stage(name)  # a ValueError naming the stages
    plans = cfg.policies
    if policies:
        unknown = sorted(set(policies) - {p.name for p in plans})
        if unknown:
            raise ValueError(f"policies {unknown} are not in the config ({', '.join(p.name for p in plans)})")
        plans = [p for p in plans if p.name in policies]
    prepare_run(run_dir, cfg)
    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)
    timings = Timings(run_dir)
    results: dict[tuple[str, str], str] = {}
    for pi, plan in enumerate(plans):
        layout = RunLayout(sub_run(run_dir, plan))
        todo = [s for s in POLICY_STAGES if s.name in stages and s.applies(plan)]
        for si, st in enumerate(todo):
            stage = st.name
            stage_cfg = st.configure(cfg, stage_plan(run_dir, plan, stage))
            head = f"[{pi + 1}/{len(plans)}] [bold]{plan.name}[/] · stage {si + 1}/{len(todo)} [cyan]{stage}[/]"
            if st.is_done(layout, stage_cfg):
                console.print(f"{head}  [dim]complete, skipped[/]")
                timings.record(plan.name, stage, 0.0, "skipped", timings.entries.get((plan.name, stage), {}).get("result", ""))
                results[(plan.name, stage)] = "complete (skipped)"
                continue
            console.rule(head, align="left")
            t0 = time.perf_counter()
            try:
                msg = st.run(layout, stage_cfg, console).summary
            except BaseException:
                timings.record(plan.name, stage, time.perf_counter() - t0, "failed")
                raise
            dt = time.perf_counter() - t0
            timings.record(plan.name, stage, dt, "ran", msg)
            results[(plan.name, stage)] = msg
            console.print(f"  [green]done[/] in {dt:.1f} s: {msg}")
    report = None
    if "report" in stages:
        st = get_stage("report")
        console.rule("[bold]report[/]", align="left")
        t0 = time.perf_counter()
        # the run-scoped report stage is configured without a policy
        report = Path(st.run(RunLayout(run_dir), st.configure(cfg, None), console).summary)  # pyright: ignore[reportArgumentType]
        timings.record("", "report", time.perf_counter() - t0, "ran", str(report))
    return {"report": report, "timings": [timings.entries[k] for k in timings.order], "results": results}


def summary_tables(run_dir: Path, timings: list[dict]):
    """Rich tables: stage by stage (status, wall time, result) and the headline numbers."""
    from rich.table import Table

    from eventsae.io import format_interval
    from eventsae.report.collect import RunData
    from eventsae.report.tables import RANKING_TITLES, headline

    t = Table(title="eventsae demo: stages", show_lines=False)
    for c in ("policy", "stage", "status", "wall time", "result"):
        t.add_column(c, overflow="fold", justify="right" if c == "wall time" else "left")
    total = 0.0
    for e in timings:
        sec = e.get("seconds")
        if e["status"] == "ran" and sec:
            total += sec
        t.add_row(e["policy"] or "(run)", e["stage"], e["status"], "" if sec is None else f"{sec:.1f} s", e.get("result", ""))
    t.caption = f"wall time of the stages run (this and earlier invocations): {total:.0f} s"
    try:
        heads = headline(RunData.open(run_dir))
    except RunDirError:
        heads = []
    calibrated = any(it.get("calibration") for it in heads)
    h = Table(title="headline numbers (95% intervals)")
    for c in ("policy", "raw SR", "hooked SR per site", "primary contrast (pre-registered)",
              "zero-out ΔSR per ranking (main site, exploratory)", *(["calibration (planted circuit)"] * calibrated)):
        h.add_column(c, overflow="fold")

    def pct(v):
        return format_interval(*v, unit="%")

    def pp(v):
        return format_interval(*v, delta=True, unit=" pp")

    for it in heads:
        h.add_row(it["policy"], pct(it["raw_sr"]) if "raw_sr" in it else "not run",
                  "\n".join(f"{x['site']}: {pct(x['sr'])}" for x in it["hooked"]) or "not run",
                  it["primary"]["text"] if it.get("primary") else "none declared",
                  "\n".join(f"{RANKING_TITLES.get(z['ranking'], z['ranking'])}: {pp(z['delta_sr'])}" for z in it["zero_out"])
                  or "not run", *([it["calibration"]["text"] if it.get("calibration") else "not run"] * calibrated))
    return t, h


__all__ = ["PROFILES", "profile_config", "load_config", "run_demo", "prepare_run", "read_saved_experiments", "stage_done", "summary_tables"]
