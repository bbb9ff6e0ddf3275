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

Configs are typed (:class:`StudyConfig`); ``quick`` and ``paper`` are the two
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
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from eventsae import rundir

# the experiments stage (the pipeline's "experiments" entry and callers of eventsae.study use these names)
from eventsae.experiments.registry import InformedRankingNames, RankingNames, Seed
from eventsae.experiments.study_runner import choose_site, enabled_experiments, stage_experiments  # noqa: F401
from eventsae.io import atomic_write_json
from eventsae.layout import RunLayout
from eventsae.limits import MAX_BATCH, MAX_EPISODE_STEPS, MAX_EPISODES_PER_TASK, MAX_K
from eventsae.pipeline import POLICY_STAGES, STAGE_NAMES, get_stage
from eventsae.ranking import RankOptions
from eventsae.rundir import RunDirError

log = logging.getLogger(__name__)

STAGES = STAGE_NAMES  # the stage table is eventsae.pipeline.STAGES


# ---------------------------------------------------------------------------------------
# Config


class PolicyPlan(BaseModel):
    """One policy of the study and where it is probed."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    policy: str = Field(description="built-in policy name or checkpoint folder")
    label: str | None = Field(default=None, description="sub-run folder name (default: the policy's name)")
    sites: list[str] = Field(min_length=1, description=(
        "recorded sites with an SAE each, the paper's analogue first; the intervention site (zero-out, α sweep, "
        "target/off-target, steering) is the first listed that passes the Hooked SR gate of the fidelity experiment "
        "(refused: a Hooked SR interval wholly below the raw SR's); the others are secondary"))
    k: int = Field(gt=0, le=MAX_K, description="top-K features per ranking")
    aggregation: dict[str, str] = Field(default_factory=dict, description=(
        "site -> token aggregation of the per-step codes (eventsae codes --aggregation); default: kind_mean:action "
        "where the site has action-token rows, else mean over all tokens"))
    hook_sites: list[str] = Field(default_factory=list, description="two sites of one layer for the hook-site comparison")
    token_kind: Literal["image", "text", "state", "action", "predicts_action"] | None = Field(default=None, description=(
        "train the SAEs on rows of this token kind only and edit only these tokens in the experiments (None: all); "
        "the token VLA uses predicts_action (every row that predicts an action token: the prefix's last position and "
        "each autoregressive action forward), as the paper's OpenVLA SAEs were trained on action-token forwards"))
    sae: dict = Field(default_factory=dict, description="SAETrainConfig fields for this policy, over the demo's `sae`")
    train_seed: Seed | None = Field(default=None, description=(
        "train `policy`'s recipe (a built-in train config name such as token-vla, or a train config file) with this "
        "seed in the run first (the train stage writes <sub-run>/policy/; every later stage uses that checkpoint): "
        "another training seed of the same recipe, for replication (None: use `policy` as it is)"))
    train: dict = Field(default_factory=dict, description="TrainConfig fields over the recipe's (with train_seed only)")
    experiments: list[str] | None = Field(default=None, description=(
        "only these of the experiments the study switches on run for this policy (None: all of them); e.g. the "
        "standard profile's planted policy runs fidelity, zero_out and calibration alone"))

    @property
    def name(self) -> str:
        return self.label or Path(self.policy).name

    @property
    def main_site(self) -> str:
        return self.sites[0]

    @model_validator(mode="after")
    def _check(self):
        if len(set(self.sites)) != len(self.sites):
            raise ValueError(f"policy {self.policy}: sites repeat: {self.sites}")
        extra = [s for s in self.hook_sites if s not in self.sites]
        if extra:
            raise ValueError(f"policy {self.policy}: hook_sites {extra} are not among its sites {self.sites}")
        if self.hook_sites and len(self.hook_sites) != 2:
            raise ValueError(f"policy {self.policy}: hook_sites needs exactly two sites, got {self.hook_sites}")
        if self.experiments is not None:
            from eventsae.experiments.registry import EXPERIMENTS

            unknown = [e for e in self.experiments if e not in EXPERIMENTS]
            if unknown:
                raise ValueError(f"policy {self.policy}: unknown experiments {unknown}; experiments: {', '.join(EXPERIMENTS)}")
        if self.train and self.train_seed is None:
            raise ValueError(f"policy {self.name}: `train` fields need a train_seed")
        if self.train_seed is not None:
            self.train_config(threads=1)  # a recipe that is not there, or a bad field, is refused now
        return self

    def train_config(self, threads: int):
        """The TrainConfig of a plan with ``train_seed``: the recipe's fields, ``train`` over them, the seed."""
        from eventsae.policies.base import PolicyError
        from eventsae.policies.train import TrainConfig, load_train_config

        try:
            recipe = load_train_config(self.policy).model_dump()
        except (PolicyError, OSError) as exc:
            raise ValueError(f"policy {self.name}: train_seed needs a train recipe: {exc}") from exc
        fields = _deep_merge(recipe, self.train)
        fields.update(seed=self.train_seed, threads=threads)
        fields["policy"]["name"] = self.name  # the checkpoint is named after its label (e.g. token-vla-seed1)
        return TrainConfig(**fields)


class RecordSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    episodes_per_task: int = Field(default=50, gt=0, le=MAX_EPISODES_PER_TASK)
    batch_size: int = Field(default=10, gt=0, le=MAX_BATCH)
    image_size: int = Field(default=64, gt=0, le=1024)
    activation_dtype: Literal["float16", "float32"] = "float16"
    token_kinds: list[str] | None = None
    max_steps: int | None = Field(default=None, gt=0, le=MAX_EPISODE_STEPS)
    seed: Seed = 0


RankSettings = RankOptions  # the study's rank section is eventsae rank's options


class PrimaryContrast(BaseModel):
    """The one pre-registered test of a study, declared in the config before any trial runs (paper Section 4.3's
    claim: event-aligned features lower SR more than task-mean features at the analogue of the paper's site).
    Tested two-sided at ``alpha``; every other p-value of the run is exploratory and Holm-adjusted per policy."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    policy: str = Field(description="label of the policy it is tested on")
    site: str = Field(description="the declared site (must be among the policy's sites)")
    ranking: str = "event_aligned"
    against: str = "task_mean"
    alpha: float = Field(default=0.05, gt=0, lt=1)
    replicates: list[str] = Field(default_factory=list, description=(
        "labels of further policies (e.g. other training seeds of the same recipe) on which the same contrast runs; "
        "the report pools them with the declared policy, the replicate as a block"))

    @model_validator(mode="after")
    def _check(self):
        from eventsae.ranking import RANKINGS

        bad = [r for r in (self.ranking, self.against) if r not in RANKINGS]
        if bad or self.ranking == self.against:
            raise ValueError(f"primary contrast: need two different rankings of {', '.join(RANKINGS)}, got "
                             f"{self.ranking!r} and {self.against!r}")
        return self


class ExperimentSettings(BaseModel):
    """Closed-loop experiments; every condition runs on the same episode seeds as the baseline."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    episodes_per_task: int = Field(default=50, gt=0, le=MAX_EPISODES_PER_TASK,
                                   description="episode seeds per task, shared by every condition")
    tasks: list[str] | None = Field(default=None, description="tasks of the closed-loop trials (default: every recorded task)")
    seed_base: Seed = 0
    batch_size: int = Field(default=10, gt=0, le=MAX_BATCH, description="trials of one condition on one task per batch")
    group_rows: int | None = Field(default=None, gt=0, description=(
        "env rows stepped together: batches of several conditions on one task share the env thread and the policy's "
        "forwards (default: 2 x batch_size, run as two pipelined halves on two or more cores; docs/benchmarks.md "
        "'Closed-loop trials against the simulator alone')"))
    max_steps: int | None = Field(default=None, gt=0, le=MAX_EPISODE_STEPS)
    fidelity: bool = True
    zero_out: bool = True
    matched_controls: InformedRankingNames = Field(default_factory=lambda: ["event_aligned", "window_mean", "task_mean"],
                                                   description=(
        "informed rankings whose zero-out gets two controls of its own: features matched in code mass and firing rate, "
        "and the same edits turned to a random direction (empty: none)"))
    alphas: list[float] = Field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 1.0], description="α sweep (empty: no sweep)")
    alpha_rankings: RankingNames = Field(default_factory=lambda: ["event_aligned", "window_mean", "task_mean", "random_alive"])
    target_offtarget_clusters_per_task: int = Field(default=3, ge=0, description="0: no target/off-target probe")
    joint_dropout_features: int = Field(default=16, gt=0, description="features dropped together at every site (the paper's 16)")
    joint_dropout_sites: Literal["all", "intervention"] = Field(default="all", description=(
        "where the paper's 16-feature joint dropout runs: every recorded site (its depth trend) or the intervention "
        "site only"))
    joint_dropout_dose_fractions: list[Annotated[float, Field(gt=0, le=1)]] = Field(default_factory=list, description=(
        "further joint-dropout draws at the intervention site only, each of this fraction of its alive features: a "
        "dose response beyond the paper's probe (empty: none)"))
    joint_dropout_seeds: list[Seed] = Field(default_factory=lambda: [0, 1, 2], description="empty: no joint dropout")
    steering: bool = True
    steering_rho: float = Field(default=1.54, gt=0, description=(
        "α = rho × mean ‖x‖ at the site, so that the update is rho times the typical hidden-state norm (the paper's "
        "α = 150 gave rho = 1.54 on OpenVLA)"))
    steering_alpha: float | None = Field(default=None, description="a fixed α instead of steering_rho")
    steering_random_seeds: list[Seed] = Field(default_factory=lambda: [0])
    hook_sites: bool = False
    probes: bool = True
    probe_folds: int = Field(default=5, ge=2)
    gallery_features: int = Field(default=2, ge=0, description="paired baseline / zero-out rollouts for the strongest features")
    gallery_frames: int = Field(default=6, ge=2)
    seed: Seed = Field(default=0, description="seed of the bootstrap, permutation tests and samplings")
    primary: PrimaryContrast | None = Field(default=None, description=(
        "the pre-registered primary contrast (None: none; every p-value is then exploratory)"))

    @field_validator("group_rows")
    @classmethod
    def _rows_hold_a_batch(cls, v: int | None, info: ValidationInfo) -> int | None:
        batch = info.data.get("batch_size")
        if v is not None and batch is not None and v < batch:
            raise ValueError(f"group_rows = {v} is smaller than batch_size = {batch}")
        return v


class StudyConfig(BaseModel):
    """Everything ``eventsae demo`` does. Sub-configs of stages are those stages' own typed configs."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    profile: str = "quick"
    suite: str = Field(default="phase", description=(
        "the task suite (default: 'phase', the tasks that hinge on a grasp, contact or release, calibrated so that the "
        "built-in policies sit in 50-85% SR; 'default' is the first study's suite)"))
    tasks: list[str] | None = Field(default=None, description="subset of the suite's tasks (default: all)")
    threads: int = Field(default=2, gt=0, description="torch CPU threads")
    policies: list[PolicyPlan]
    record: RecordSettings = Field(default_factory=RecordSettings)
    sae: dict = Field(default_factory=dict, description="eventsae.sae.SAETrainConfig fields")
    keyframes: dict = Field(default_factory=dict, description="eventsae.events.keyframes.KeyframesConfig fields")
    events: dict = Field(default_factory=dict, description="eventsae.events.stage.EventsConfig fields")
    labels: dict = Field(default_factory=dict, description="eventsae.events.labels.AnnotateConfig fields (default: the "
                                                           "offline kinematic labeller)")
    rank: RankSettings = Field(default_factory=RankSettings)
    experiments: ExperimentSettings = Field(default_factory=ExperimentSettings)
    report: dict = Field(default_factory=dict, description="eventsae.report.ReportConfig fields")

    def task_list(self) -> list[str]:
        """The recorded tasks: ``tasks``, else every task of the suite."""
        from eventsae.envs.suites import get_suite

        return list(self.tasks or get_suite(self.suite))

    @model_validator(mode="after")
    def _check(self):
        from eventsae.events.keyframes import KeyframesConfig
        from eventsae.events.labels import AnnotateConfig
        from eventsae.events.stage import EventsConfig
        from eventsae.report import ReportConfig
        from eventsae.sae.config import SAETrainConfig

        SAETrainConfig(**self.sae)  # each raises naming the bad field
        for p in self.policies:
            SAETrainConfig(**{**self.sae, **p.sae})
        KeyframesConfig(**self.keyframes)
        EventsConfig(**self.events)
        AnnotateConfig(**self.labels)
        ReportConfig(**self.report)
        names = [p.name for p in self.policies]
        if len(set(names)) != len(names):
            raise ValueError(f"policy labels repeat: {names} (give each a distinct label)")
        bad = [n for n in names if n in ("demo", "report") or "/" in n]
        if bad:
            raise ValueError(f"policy labels {bad} are reserved or not folder names")
        from eventsae.envs.suites import get_suite

        suite = get_suite(self.suite)
        for what, tasks in (("tasks", self.tasks), ("experiments.tasks", self.experiments.tasks)):
            unknown = [t for t in tasks or [] if t not in suite]
            if unknown:
                raise ValueError(f"{what}: {unknown} are not tasks of suite {self.suite!r} ({', '.join(suite)})")
        prim = self.experiments.primary
        if prim is not None:
            plan = next((p for p in self.policies if p.name == prim.policy), None)
            if plan is None:
                raise ValueError(f"experiments.primary.policy {prim.policy!r} is not a policy label of the study "
                                 f"({', '.join(names)})")
            if prim.site not in plan.sites:
                raise ValueError(f"experiments.primary.site {prim.site!r} is not among {prim.policy}'s sites {plan.sites}")
            for label in prim.replicates:
                rep = next((p for p in self.policies if p.name == label), None)
                if rep is None or label == prim.policy or prim.site not in rep.sites:
                    raise ValueError(f"experiments.primary.replicates: {label!r} must be another policy label of the "
                                     f"study with the site {prim.site}")
        if self.tasks and self.experiments.tasks and not set(self.experiments.tasks) <= set(self.tasks):
            raise ValueError(f"experiments.tasks {self.experiments.tasks} must be among the recorded tasks {self.tasks}")
        return self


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
PLANTED = "planted:flow-vla"
PLANT_SITE = "expert.blocks.3.hook_resid_post"


def profile_config(name: str) -> StudyConfig:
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
    The primary contrast (:class:`PrimaryContrast`) is declared in every profile.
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
            rank=RankSettings(heatmap_features=20),
            # within 20 minutes: the α sweep on event-aligned alone (random-alive's α = 0 point is its zero-out), and
            # the joint dropout at the intervention site only (the standard profile has both sites and both curves)
            experiments=ExperimentSettings(episodes_per_task=6, batch_size=6, alphas=[0.0, 0.5, 1.0],
                                           alpha_rankings=["event_aligned"], matched_controls=["event_aligned", "task_mean"],
                                           target_offtarget_clusters_per_task=1, joint_dropout_seeds=[0],
                                           joint_dropout_sites="intervention", joint_dropout_dose_fractions=[0.25],
                                           probe_folds=3,
                                           gallery_features=1, primary=PRIMARY),
        )
    if name == "standard":
        return StudyConfig(
            profile="standard",
            policies=[PolicyPlan(policy="token-vla", sites=TOKEN_SITES, k=3, token_kind=TOKEN_SET),
                      PolicyPlan(policy="flow-vla", sites=FLOW_SITES, k=3),
                      # the calibration against the planted circuit (the control profile's first policy)
                      PolicyPlan(policy=PLANTED, label="flow-vla-planted", sites=[PLANT_SITE], k=3,
                                 experiments=["fidelity", "zero_out", "calibration"])],
            record=RecordSettings(episodes_per_task=16, batch_size=8),
            sae={"max_eval_rows": 100_000, "norm_sample_rows": 32_768, "epochs": 30},
            rank=RankSettings(heatmap_features=30),
            experiments=ExperimentSettings(episodes_per_task=10, batch_size=10, alphas=[0.0, 0.5, 1.0],
                                           alpha_rankings=["event_aligned", "random_alive"],
                                           target_offtarget_clusters_per_task=0, joint_dropout_seeds=[0, 1],
                                           joint_dropout_dose_fractions=[0.25],
                                           steering=False, probe_folds=3, gallery_features=0, primary=PRIMARY),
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
            experiments=ExperimentSettings(episodes_per_task=10, batch_size=10, alphas=[],
                                           matched_controls=["event_aligned", "task_mean"],
                                           target_offtarget_clusters_per_task=0, joint_dropout_seeds=[], steering=False,
                                           probes=False, gallery_features=0,
                                           primary=PRIMARY.model_copy(update={"replicates": labels})),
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
            experiments=ExperimentSettings(episodes_per_task=50, batch_size=10, hook_sites=True, primary=PRIMARY),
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
        experiments=ExperimentSettings(episodes_per_task=10, batch_size=10, matched_controls=[], alphas=[],
                                       target_offtarget_clusters_per_task=0, joint_dropout_seeds=[], steering=False,
                                       probes=False, gallery_features=0),
    )


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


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
    base = data.get("profile", profile)
    cfg = profile_config(base) if base in PROFILES else profile_config(profile)
    return StudyConfig(**_deep_merge(cfg.model_dump(mode="json"), data))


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
    rundir.prepare_stage(layout.study, cfg.model_dump(mode="json"), ignore_keys=("report", "threads"),
                         seeds={"record": cfg.record.seed, "rank": cfg.rank.seed, "experiments": cfg.experiments.seed},
                         data=written)


def run_demo(run_dir: Path, cfg: StudyConfig, *, stages: list[str] | None = None, policies: list[str] | None = None,
             console=None) -> dict:
    """Run the pipeline (all stages, or ``stages``) for every policy (or those labelled in ``policies``).

    Returns {"report": path or None, "timings": [...], "results": {(policy, stage): text}}.
    """
    import torch
    from rich.console import Console

    console = console or Console()
    run_dir = Path(run_dir)
    stages = list(stages or STAGES)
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


__all__ = ["StudyConfig", "PolicyPlan", "RecordSettings", "RankSettings", "ExperimentSettings", "PrimaryContrast", "STAGES",
           "profile_config", "load_config", "run_demo", "prepare_run", "stage_done", "summary_tables"]
