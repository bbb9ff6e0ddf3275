"""The pipeline, written down once: the stage table from record to report.

Each :class:`Stage` names its CLI command, its config class, what it writes, how to run it on a
(sub-)run and how to tell that it is done. ``eventsae demo`` (:mod:`eventsae.study`) runs the table in
order for every policy of a study, skipping stages that are done; the per-stage commands
(``eventsae record``, ``eventsae keyframes``, ...) run one row; the report names the row that fills an
empty section.

==============  ===============  ==============================================================
stage           command          writes (in the policy's sub-run)
==============  ===============  ==============================================================
train           policy train     policy/ (only for a policy trained in the run: ``train_seed``)
record          record           rollouts/, activations/<site>/
sae             sae train        sae/<site>/
keyframes       keyframes        events/keyframes.parquet
events          events           events/bundles/, clusters.parquet, cluster_table.parquet, ...
annotate        annotate         events/labels.json
rank            codes, rank      codes/<site>/<agg>/, attribution/<site>/, rankings/<site>/
experiments     evaluate         experiments/trials.sqlite, experiments/<experiment>/
report          report           report/ (at the run's top level)
==============  ===============  ==============================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Literal

from pydantic import BaseModel, ConfigDict, Field

from eventsae import rundir
from eventsae.layout import RANKINGS_FILE, RunLayout
from eventsae.rundir import RunDirError

if TYPE_CHECKING:
    from eventsae.config import PolicyPlan, StudyConfig


@dataclass(frozen=True)
class StageResult:
    """What a stage reports: one line for the console and ``timings.json``."""

    summary: str


@dataclass(frozen=True)
class Stage:
    """One row of the stage table.

    ``configure(study, plan)`` builds the stage's config (an instance of :meth:`config_class`) from a study config
    and one policy's plan; ``run(layout, cfg, console)`` runs it on a sub-run; ``is_done(layout, cfg)`` says
    whether its outputs are all there (the study then skips it); ``applies(plan)`` whether the stage is part of a
    policy's pipeline at all (the train stage only for a policy trained in the run).
    """

    name: str
    command: str
    config_cls: str  # dotted path, imported on use (keeps `eventsae --help` fast)
    writes: str
    configure: Callable[[StudyConfig, PolicyPlan], Any]
    run: Callable[[RunLayout, Any, Any], StageResult]
    is_done: Callable[[RunLayout, Any], bool]
    scope: Literal["policy", "run"] = "policy"
    applies: Callable[[PolicyPlan], bool] = lambda plan: True

    def config_class(self) -> type:
        import importlib

        module, _, name = self.config_cls.rpartition(".")
        return getattr(importlib.import_module(module), name)


# ---------------------------------------------------------------------------------------
# train (a policy trained in the run: another training seed of a built-in recipe)


def _train_configure(study: StudyConfig, plan: PolicyPlan):
    return plan.train_config(threads=study.threads)


# fields that change how training runs, not what it makes
_TRAIN_RUN_KEYS = ("threads", "log_every", "demo_cache", "max_minutes")


def _train_run(layout: RunLayout, cfg, console) -> StageResult:
    from rich.progress import Progress

    from eventsae.policies.builtin.train import train_and_evaluate

    problem = trained_policy_problem(layout.trained_policy, cfg)
    used = [p for p in (layout.rollouts, layout.activations_root) if p.exists()]
    if problem and layout.trained_policy.exists() and used:
        # later stages ran on the checkpoint: training it again would leave their outputs from other weights
        raise RunDirError(f"{problem}; the stages after train already used it ({', '.join(map(str, used))}). "
                          f"Delete {layout.root} to train and run this policy again, or use a new run directory.")
    with Progress(console=console, transient=True) as progress:
        metrics = train_and_evaluate(cfg, layout.trained_policy, progress=progress)
    msg = f"{metrics['steps_done']} steps in {metrics['train_seconds']:.0f} s on {metrics['demo_steps']} demo steps"
    if "eval" in metrics:
        msg += f"; held-out SR {100 * metrics['eval']['mean_sr']:.0f}%"
    return StageResult(msg)


def trained_policy_problem(folder: Path, cfg) -> str | None:
    """Why ``folder`` is not the checkpoint ``cfg`` (a TrainConfig) trains, or None when it is: every file there,
    its recorded train config equal to ``cfg`` (but for how training ran), its weights readable and of its shapes."""
    from eventsae.policies.base import PolicyError, load_policy

    missing = [n for n in ("config.json", "tokenizer.json", "model.safetensors", "metrics.json") if not (folder / n).is_file()]
    if missing:
        return f"{folder}: missing {', '.join(missing)}"
    try:
        stored = rundir.read_json(folder / "config.json").get("train") or {}
    except (RunDirError, AttributeError) as exc:
        return f"{folder}/config.json: {exc}"
    want = {k: v for k, v in cfg.model_dump(mode="json").items() if k not in _TRAIN_RUN_KEYS}
    diff = rundir.diff_keys({k: v for k, v in stored.items() if k not in _TRAIN_RUN_KEYS}, want)
    if diff:
        return f"{folder} was trained with another config (keys differ: {', '.join(diff)})"
    try:
        load_policy(folder)
    except PolicyError as exc:
        return str(exc)
    return None


def _train_done(layout: RunLayout, cfg) -> bool:
    return trained_policy_problem(layout.trained_policy, cfg) is None


# ---------------------------------------------------------------------------------------
# record


def _record_configure(study: StudyConfig, plan: PolicyPlan):
    from eventsae.recording import RecordConfig

    r = study.record
    return RecordConfig(policy=plan.policy, suite=study.suite, tasks=study.tasks, episodes_per_task=r.episodes_per_task,
                        sites=list(plan.sites), token_kinds=r.token_kinds, activation_dtype=r.activation_dtype,
                        batch_size=r.batch_size, image_size=r.image_size, seed=r.seed, max_steps=r.max_steps,
                        threads=study.threads, device=study.device)


def _record_run(layout: RunLayout, cfg, console) -> StageResult:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from eventsae.recording import record
    from eventsae.rollouts import Rollouts

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task("recording", total=None)

        def cb(done, total, name):
            bar.update(task, completed=done, total=total, description=f"recording {name}")

        record(layout.root, cfg, progress=cb)
    eps = Rollouts.open(layout.root).episode_table()
    return StageResult(f"{len(eps)} episodes, SR {100 * eps['success'].mean():.0f}%")


def _record_done(layout: RunLayout, cfg) -> bool:
    from eventsae.recording import RECORD_RUN_KEYS, pinned_config

    # done only when recorded with this config (else the stage runs, and refuses naming the keys that differ)
    return rundir.is_complete(layout.rollouts) and not rundir.config_differs(
        layout.rollouts, pinned_config(cfg), ignore_keys=RECORD_RUN_KEYS + ("policy_name",))


# ---------------------------------------------------------------------------------------
# sae


class SAEStageConfig(BaseModel):
    """The SAE stage of a study: one SAE per recorded site, all with one training config."""

    model_config = ConfigDict(extra="forbid")
    sites: list[str] = Field(min_length=1)
    train: Any = Field(description="eventsae.sae.SAETrainConfig")


def sae_train_config(study: StudyConfig, plan: PolicyPlan):
    """The SAETrainConfig of a policy's sites: the study's ``sae``, the policy's token set, the policy's ``sae``."""
    from eventsae.sae.config import SAETrainConfig

    fields = {"threads": study.threads, **({"device": study.device} if study.device else {}), **study.sae}
    if plan.token_kind:
        fields["token_kind"] = plan.token_kind
    return SAETrainConfig(**{**fields, **plan.sae})


def _sae_configure(study: StudyConfig, plan: PolicyPlan) -> SAEStageConfig:
    return SAEStageConfig(sites=list(plan.sites), train=sae_train_config(study, plan))


def _sae_run(layout: RunLayout, cfg: SAEStageConfig, console) -> StageResult:
    from eventsae.sae.training import train_site

    parts = []
    for site in cfg.sites:
        d = train_site(layout.root, site, cfg.train, progress=True)
        parts.append(f"{site}: FVE {d['fve']:.3f}, L0 {d['l0_inference']:.1f}, alive {100 * d['alive_fraction']:.0f}%")
    return StageResult("; ".join(parts))


def _sae_done(layout: RunLayout, cfg: SAEStageConfig) -> bool:
    return all(rundir.is_complete(layout.sae(s)) for s in cfg.sites)


# ---------------------------------------------------------------------------------------
# keyframes, events, annotate


def _keyframes_configure(study: StudyConfig, plan: PolicyPlan):
    from eventsae.events.keyframes import KeyframesConfig

    return KeyframesConfig(**study.keyframes)


def _keyframes_run(layout: RunLayout, cfg, console) -> StageResult:
    import pandas as pd

    from eventsae.events.keyframes import run_keyframes

    kf = pd.read_parquet(run_keyframes(layout.root, cfg))
    n_eps = max(kf["episode"].nunique(), 1)
    inner = len(kf) - int(kf["endpoint"].to_numpy(dtype=bool).sum()) if "endpoint" in kf.columns else len(kf)
    return StageResult(f"{inner / n_eps:.2f} keyframes per rollout besides the episode's last step (the paper: 3.9-6.9), "
                       f"{len(kf) / n_eps:.2f} with it")


def _keyframes_done(layout: RunLayout, cfg) -> bool:
    stage = layout.events_stage("keyframes")
    return rundir.is_complete(stage) and layout.keyframes.exists() and not rundir.config_differs(stage, cfg.model_dump())


def _events_configure(study: StudyConfig, plan: PolicyPlan):
    from eventsae.events.stage import EventsConfig

    return EventsConfig(**study.events)


def _events_run(layout: RunLayout, cfg, console) -> StageResult:
    from eventsae.events.stage import run_events

    done = run_events(layout.root, cfg)
    return StageResult(", ".join(f"{k} {v}" for k, v in done.items()
                                 if isinstance(v, (int, float)) and not isinstance(v, bool)))


def _events_done(layout: RunLayout, cfg) -> bool:
    stage = layout.events_stage("events")
    return rundir.is_complete(stage) and not rundir.config_differs(stage, cfg.model_dump(), ignore_keys=("batch_size", "skip_damaged"))


def _annotate_configure(study: StudyConfig, plan: PolicyPlan):
    from eventsae.events.labels import AnnotateConfig

    return AnnotateConfig(**study.labels)


def _annotate_run(layout: RunLayout, cfg, console) -> StageResult:
    from eventsae.events.labels import run_annotate

    done = run_annotate(layout.root, cfg)
    msg = f"{done['labelled']} of {done['clusters']} clusters labelled ({done['source']})"
    if done.get("failed"):
        msg += f"; no label for {len(done['failed'])} (see events/labels_failures.json; re-run to retry)"
    return StageResult(msg)


def _annotate_done(layout: RunLayout, cfg) -> bool:
    from eventsae.events.labels import annotate_stage_dir

    return rundir.is_complete(annotate_stage_dir(layout.root, cfg)) and layout.labels.exists()


# ---------------------------------------------------------------------------------------
# rank


class RankStageConfig(BaseModel):
    """The rank stage of a study: codes, the action-space attribution (``attribution_rows`` > 0) and the rankings at
    every recorded site."""

    model_config = ConfigDict(extra="forbid")
    sites: list[str] = Field(min_length=1)
    k: int = Field(gt=0)
    w: int = Field(gt=0)
    edge: Literal["truncate", "clamp", "drop"]
    seed: int
    heatmap_features: int = Field(ge=0)
    aggregation: dict[str, str] = Field(default_factory=dict, description="site -> aggregation (default: by token set)")
    token_kind: str | None = None
    device: str | None = Field(default=None, description="where the SAE encodes the codes (not part of their config)")
    policy: str = Field(default="", description="the policy's spec (the action-space attribution re-runs it)")
    attribution_rows: int = Field(default=0, ge=0, description="rows of the action-space attribution (0: none)")
    attribution_sites: Literal["all", "first"] = Field(default="all", description="the sites it scores: all or the first")

    def attributed(self, site: str) -> bool:
        """Whether the rank stage scores the action-space attribution of ``site``."""
        return self.attribution_rows > 0 and (self.attribution_sites == "all" or site == self.sites[0])


def site_aggregation(layout: RunLayout, site: str, aggregation: dict[str, str], token_kind: str | None):
    """The token aggregation of a site's codes: the configured one, else the SAE's token set, else
    kind_mean:action when action rows exist, else the mean over all tokens."""
    from eventsae.ranking.codes import AggregationConfig
    from eventsae.store import ActivationStore

    if site in aggregation:
        return AggregationConfig.parse(aggregation[site])
    store = ActivationStore.open(layout.activations(site))
    eps = store.episodes()
    if not eps:
        raise RunDirError(f"{store.path}: no recorded episodes")
    if token_kind:
        return AggregationConfig(mode="kind_mean", token_kind=token_kind)
    kinds = set(store.index([eps[0]], ["token_kind"])["token_kind"].astype(str))
    if "action" in kinds:
        return AggregationConfig(mode="kind_mean", token_kind="action")
    return AggregationConfig(mode="mean", token_kind=None)


def _rank_configure(study: StudyConfig, plan: PolicyPlan) -> RankStageConfig:
    r = study.rank
    return RankStageConfig(sites=list(plan.sites), k=plan.k, w=r.w, edge=r.edge, seed=r.seed,
                           heatmap_features=r.heatmap_features, aggregation=dict(plan.aggregation),
                           token_kind=plan.token_kind, device=study.device, policy=plan.policy,
                           attribution_rows=r.attribution_rows, attribution_sites=r.attribution_sites)


def site_attribution(layout: RunLayout, site: str, codes, *, policy: str, rows: int, token_kind: str | None, seed: int,
                     policy_box: list | None = None, device: str | None = None) -> str:
    """Run the action-space attribution of ``site`` (eventsae.ranking.attribution: ``rows`` recorded steps, the edit
    on ``token_kind``, ``policy`` re-run offline, on ``device``) unless it is complete. The policy is opened when first
    needed, once for every site that shares ``policy_box``. Returns a line for the summary."""
    from eventsae.devices import open_policy_on
    from eventsae.experiments.context import load_site_sae, sae_files
    from eventsae.ranking.attribution import Attribution, AttributionConfig, run_attribution
    from eventsae.ranking.codes import CODES_OUTPUTS

    acfg = AttributionConfig(site=site, policy=policy, rows=rows, token_kind=token_kind, seed=seed)
    box = [] if policy_box is None else policy_box

    def opened():
        if not box:
            box.append(open_policy_on(policy, device))
        return box[0]

    inputs = [p for p in sae_files(layout.root, site) if p.exists()] + [codes.path / n for n in CODES_OUTPUTS]
    path = run_attribution(layout.root, acfg, opened, load_site_sae(str(layout.root), site), codes.alive, inputs=inputs)
    done = Attribution.open(path).summary
    return f"attribution {done['measure']} over {done['n_rows']} rows in {done['seconds']:.0f} s"


def _rank_run(layout: RunLayout, cfg: RankStageConfig, console) -> StageResult:
    from eventsae.experiments.context import ensure_codes
    from eventsae.ranking.scoring import RankConfig, rank

    out = []
    policy_box: list = []
    for site in cfg.sites:
        agg = site_aggregation(layout, site, cfg.aggregation, cfg.token_kind)
        codes = ensure_codes(layout.root, site, agg, device=cfg.device)
        attr = site_attribution(layout, site, codes, policy=cfg.policy, rows=cfg.attribution_rows, token_kind=cfg.token_kind,
                                seed=cfg.seed, policy_box=policy_box, device=cfg.device) if cfg.attributed(site) else ""
        path = rank(layout.root, RankConfig(site=site, k=cfg.k, w=cfg.w, aggregation=agg, edge=cfg.edge, seed=cfg.seed,
                                            heatmap_features=cfg.heatmap_features), codes=codes, progress=True)
        if site == cfg.sites[0]:
            done = rundir.read_marker(path)
            ranks = rundir.read_json(path / RANKINGS_FILE)
            out.append(f"{site}: {done.get('n_alive')} alive, event-aligned top-{cfg.k} {ranks['event_aligned']}"
                       + (f", {attr}" if attr else ""))
    return StageResult("; ".join(out))


def _rank_done(layout: RunLayout, cfg: RankStageConfig) -> bool:
    from eventsae.ranking.attribution import attribution_ready
    from eventsae.ranking.scoring import missing_outputs, read_attribution, stale_without_attribution

    def done(site: str) -> bool:
        out = layout.rankings(site)
        if not rundir.is_complete(out) or missing_outputs(out):
            return False
        if not cfg.attributed(site):
            return True
        return attribution_ready(layout.root, site) and stale_without_attribution(
            out, read_attribution(layout, site)) is None

    return all(done(s) for s in cfg.sites)


# ---------------------------------------------------------------------------------------
# experiments


@dataclass(frozen=True)
class ExperimentsStageConfig:
    """The experiments stage of a study: its settings and one policy's plan."""

    study: StudyConfig
    plan: PolicyPlan


def _experiments_configure(study: StudyConfig, plan: PolicyPlan) -> ExperimentsStageConfig:
    return ExperimentsStageConfig(study, plan)


def _experiments_run(layout: RunLayout, cfg: ExperimentsStageConfig, console) -> StageResult:
    from eventsae.experiments.study_runner import stage_experiments

    return StageResult(stage_experiments(layout.root.parent, cfg.study, cfg.plan, console))


def _experiments_done(layout: RunLayout, cfg: ExperimentsStageConfig) -> bool:
    from eventsae.experiments.study_runner import enabled_experiments

    return all(rundir.is_complete(layout.experiment(n)) for n in enabled_experiments(cfg.study, cfg.plan))


# ---------------------------------------------------------------------------------------
# report


def _report_configure(study: StudyConfig, plan: PolicyPlan | None):
    from eventsae.report import ReportConfig

    return ReportConfig(**study.report)


def _report_run(layout: RunLayout, cfg, console) -> StageResult:
    from eventsae.report import build_report

    return StageResult(str(build_report(layout.root, cfg)))


def _report_done(layout: RunLayout, cfg) -> bool:
    return False  # cheap, and it reads every other stage: always rebuilt


STAGES: tuple[Stage, ...] = (
    Stage("train", "policy train", "eventsae.policies.builtin.train.TrainConfig", "policy/", _train_configure,
          _train_run, _train_done, applies=lambda plan: plan.train_seed is not None),
    Stage("record", "record", "eventsae.recording.RecordConfig",
          "rollouts/, activations/<site>/", _record_configure, _record_run, _record_done),
    Stage("sae", "sae train", f"{__name__}.SAEStageConfig", "sae/<site>/", _sae_configure, _sae_run, _sae_done),
    Stage("keyframes", "keyframes", "eventsae.events.keyframes.KeyframesConfig",
          "events/keyframes.parquet", _keyframes_configure, _keyframes_run, _keyframes_done),
    Stage("events", "events", "eventsae.events.stage.EventsConfig",
          "events/bundles/, clusters.parquet, cluster_table.parquet, event_stats.csv",
          _events_configure, _events_run, _events_done),
    Stage("annotate", "annotate", "eventsae.events.labels.AnnotateConfig",
          "events/labels.json", _annotate_configure, _annotate_run, _annotate_done),
    Stage("rank", "rank", f"{__name__}.RankStageConfig", "codes/<site>/<agg>/, attribution/<site>/, rankings/<site>/",
          _rank_configure, _rank_run, _rank_done),
    Stage("experiments", "evaluate", f"{__name__}.ExperimentsStageConfig", "experiments/trials.sqlite, experiments/<experiment>/",
          _experiments_configure, _experiments_run, _experiments_done),
    Stage("report", "report", "eventsae.report.ReportConfig",
          "report/", _report_configure, _report_run, _report_done, scope="run"),
)
STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)
POLICY_STAGES: tuple[Stage, ...] = tuple(s for s in STAGES if s.scope == "policy")


def get_stage(name: str) -> Stage:
    """The stage of this name (a ``ValueError`` naming the stages otherwise)."""
    for s in STAGES:
        if s.name == name:
            return s
    raise ValueError(f"unknown stage {name!r}; stages: {', '.join(STAGE_NAMES)}")


def stage_hint(name: str, run: Path | str) -> str:
    """The command that runs a stage on ``run`` (for messages that name what to run next)."""
    return f"`eventsae {get_stage(name).command} --run {run}`"
