"""The study's configuration models, on the ground floor: they import no stage at module level.

:class:`StudyConfig` is everything ``eventsae demo`` does (``eventsae.study`` runs it); :class:`PolicyPlan` one policy
of it; :class:`ExperimentSettings` its closed-loop experiments: the shared trial settings and one section per
experiment, validated by the settings model its spec declares (:func:`section_model`); :class:`ReportConfig` what
the report shows.
:data:`EXPERIMENTS` names the experiments in running order, and the annotated name types (:data:`RankingNames`, ...)
check names against the rankings and token sets when a config is read.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Optional

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from eventsae.limits import MAX_BATCH, MAX_EPISODE_STEPS, MAX_EPISODES_PER_TASK, MAX_K, Seed
from eventsae.ranking import RankOptions
from eventsae.refs import LiveNames, resolve_ref

# Running order in the study; ``eventsae evaluate`` lists them in this order too (with hyphens: zero-out).
BUILTIN_EXPERIMENTS = ("fidelity", "zero_out", "primary_contrast", "calibration", "zero_out_streams", "alpha_sweep",
                       "target_offtarget", "phase_gated", "inject", "joint_dropout", "steering", "hook_sites", "probes",
                       "gallery")
_ADDED_EXPERIMENTS: list[str] = []  # experiments registered from outside the package, in registration order
# the settings model of each experiment's section of the study config, by name (ExperimentSpec.settings)
_SECTION_MODELS: dict[str, type[BaseModel]] = {}


# the experiments' names in running order: the built-in ones, then those registered from outside the package
# (eventsae.experiments.registry.register_experiment); a live view
EXPERIMENTS: Sequence[str] = LiveNames(lambda: BUILTIN_EXPERIMENTS + tuple(_ADDED_EXPERIMENTS))


def add_experiment_name(name: str) -> None:
    """List experiment ``name`` after the others (the registry calls this for an experiment of another package)."""
    if name not in EXPERIMENTS:
        _ADDED_EXPERIMENTS.append(name)


def remove_experiment_name(name: str) -> None:
    """Take a name :func:`add_experiment_name` listed off the list again (built-in names stay)."""
    if name in _ADDED_EXPERIMENTS:
        _ADDED_EXPERIMENTS.remove(name)
        _SECTION_MODELS.pop(name, None)


def _known_rankings(names: list[str]) -> list[str]:
    from eventsae.ranking import RANKINGS

    unknown = [n for n in names if n not in RANKINGS]
    if unknown:
        raise ValueError(f"{unknown} are not rankings; rankings: {', '.join(RANKINGS)}")
    return names


def _informed_rankings(names: list[str]) -> list[str]:
    from eventsae.ranking import INFORMED_RANKINGS

    unknown = [n for n in names if n not in INFORMED_RANKINGS]
    if unknown:
        raise ValueError(f"{unknown} are not informed rankings; informed rankings: {', '.join(INFORMED_RANKINGS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"rankings {names} repeat")
    return names


def _known_token_set(kind: str | None) -> str | None:
    if kind is None:
        return None
    from eventsae.store import TOKEN_SETS

    if kind not in TOKEN_SETS:
        raise ValueError(f"{kind!r} is not a token set; token sets: {', '.join(TOKEN_SETS)}")
    return kind


# Field types the experiments' Configs (and the study's settings) share, each checking its values
RankingNames = Annotated[list[str], AfterValidator(_known_rankings)]  # names of eventsae.ranking.RANKINGS
InformedRankingNames = Annotated[list[str], AfterValidator(_informed_rankings)]  # of eventsae.ranking.INFORMED_RANKINGS
TokenSet = Annotated[Optional[str], AfterValidator(_known_token_set)]  # a token kind, predicts_action, or None (all)


def deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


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
        from eventsae.policies.builtin.train import TrainConfig, load_train_config

        try:
            recipe = load_train_config(self.policy).model_dump()
        except (PolicyError, OSError) as exc:
            raise ValueError(f"policy {self.name}: train_seed needs a train recipe: {exc}") from exc
        fields = deep_merge(recipe, self.train)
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


# The parity check's tolerance on the largest |action difference| between the unhooked policy and the policy hooked
# with the identity edit (eventsae.experiments.parity), in the policy's action units ([-1, 1]; for a token policy also
# its action-bin probabilities). Measured on the built-ins (3 seeds x 5 steps of pick-place-v3, every hook_resid_post
# site, random and trained SAEs; benchmarks/parity_builtins.py, numbers in docs/reliability.md "Parity check"): the
# float32 rounding of Dec(Enc(x)) + (x - Dec(Enc(x))) moves the flow policy's denoised chunk and the token policy's bin
# probabilities by at most 3.8e-7 and leaves the token policy's action tokens unchanged. 1e-4 sits ~250x above that
# rounding, with room for a real VLA's nondeterministic GPU kernels, and far below one flipped action token (a 2/256
# bin) or the reconstruction hook without its error term (0.14 to 1.6).
PARITY_TOLERANCE = 1e-4


class ParitySettings(BaseModel):
    """The open-loop parity check every sweep runs first at each site it edits (:mod:`eventsae.experiments.parity`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    tolerance: float = Field(default=PARITY_TOLERANCE, gt=0, description=(
        "largest |action difference| allowed between the unhooked policy and the policy hooked with the identity edit "
        "(reconstruction plus the SAE error term), in action units"))
    skip: bool = Field(default=False, description=(
        "skip the parity check (explicit, and recorded in the report as skipped); default: the check runs"))
    seeds: int = Field(default=3, gt=0, le=MAX_BATCH, description="episode seeds of the check (the engine's first)")
    steps: int = Field(default=5, gt=0, le=MAX_EPISODE_STEPS, description="env steps of the check per seed")


class NoSettings(BaseModel):
    """The section of an experiment whose spec declares no settings: no fields."""

    model_config = ConfigDict(extra="forbid")


# Flat keys of earlier configs, each read as a field of an experiment's section: key -> (section, field)
FLAT_KEYS: dict[str, tuple[str, str]] = {
    "fidelity": ("fidelity", "enabled"), "zero_out": ("zero_out", "enabled"),
    "matched_controls": ("zero_out", "matched_controls"),
    "alphas": ("alpha_sweep", "alphas"), "alpha_rankings": ("alpha_sweep", "rankings"),
    "target_offtarget_clusters_per_task": ("target_offtarget", "clusters_per_task"),
    "joint_dropout_features": ("joint_dropout", "features"), "joint_dropout_sites": ("joint_dropout", "sites"),
    "joint_dropout_dose_fractions": ("joint_dropout", "dose_fractions"), "joint_dropout_seeds": ("joint_dropout", "seeds"),
    "steering": ("steering", "enabled"), "steering_rho": ("steering", "rho"), "steering_alpha": ("steering", "alpha"),
    "steering_random_seeds": ("steering", "random_seeds"),
    "hook_sites": ("hook_sites", "enabled"),
    "probes": ("probes", "enabled"), "probe_folds": ("probes", "folds"),
    "gallery_features": ("gallery", "features"), "gallery_frames": ("gallery", "frames"),
}


def set_section_model(name: str, model: type[BaseModel]) -> None:
    """Validate section ``experiments.<name>`` by ``model`` (the registry calls this for every experiment)."""
    _SECTION_MODELS[name] = model


def section_model(name: str) -> type[BaseModel]:
    """The model of experiment ``name``'s section (a built-in experiment's module is imported on first use)."""
    if name not in _SECTION_MODELS and name in BUILTIN_EXPERIMENTS:
        resolve_ref(f"eventsae.experiments.defs.{name}:SPEC")  # registering its spec sets its model
    if name not in _SECTION_MODELS:
        raise ValueError(f"unknown experiment {name!r}; experiments: {', '.join(EXPERIMENTS)}")
    return _SECTION_MODELS[name]


def nest_flat_keys(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` (an experiments section) with its flat keys of earlier configs moved into their sections
    (:data:`FLAT_KEYS`); a key set both flat and in its section is refused, naming both."""
    out = {k: v for k, v in data.items() if not _is_flat(k, v)}
    for key, value in data.items():
        if not _is_flat(key, value):
            continue
        name, field = FLAT_KEYS[key]
        section = out.get(name)
        if isinstance(section, BaseModel):
            given = field in section.model_fields_set
            section = section.model_dump(exclude_unset=True)
        else:
            section = dict(section or {})
            given = field in section
        if given:
            raise ValueError(f"experiments.{key} and experiments.{name}.{field} are both set (the flat key of earlier "
                             f"configs and its section's field): set only experiments.{name}.{field}")
        out[name] = {**section, field: value}
    return out


def _is_flat(key: str, value: Any) -> bool:
    # zero_out, steering, ... are both a flat switch (a bool) and a section (a mapping)
    return key in FLAT_KEYS and not isinstance(value, (Mapping, BaseModel))


def _validate_section(name: str, value: Any) -> BaseModel:
    model = section_model(name)
    if isinstance(value, model):
        return value
    if isinstance(value, BaseModel):
        value = value.model_dump(exclude_unset=True)
    if not isinstance(value, Mapping):
        raise ValueError(f"experiments.{name} must be a mapping of its fields, got {value!r}")
    unknown = [k for k in value if k not in model.model_fields]
    if unknown:
        raise ValueError(f"experiments.{name}: unknown fields {unknown}; its fields: "
                         f"{', '.join(model.model_fields) or '(none)'}")
    try:
        return model.model_validate(dict(value))
    except ValidationError as exc:
        raise ValueError(f"experiments.{name}: " + "; ".join(
            f"{'.'.join(map(str, e['loc'])) or 'value'}: {e['msg']}" for e in exc.errors())) from None


class ExperimentSettings(BaseModel):
    """Closed-loop experiments; every condition runs on the same episode seeds as the baseline.

    The trial settings every experiment shares, then one section per registered experiment (``experiments.<name>``,
    :data:`EXPERIMENTS`), validated by the settings its spec declares (``ExperimentSpec.settings``) and read with
    :meth:`section`. The flat keys of earlier configs (:data:`FLAT_KEYS`: ``alphas``, ``joint_dropout_seeds``, ...)
    are read into their sections, and read back as attributes (``x.alphas``, ``x.zero_out``: the switch).
    """

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)  # the extra keys are the sections, checked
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
    seed: Seed = Field(default=0, description="seed of the bootstrap, permutation tests and samplings")
    primary: PrimaryContrast | None = Field(default=None, description=(
        "the pre-registered primary contrast (None: none; every p-value is then exploratory)"))
    parity: ParitySettings = Field(default_factory=ParitySettings, description=(
        "the open-loop parity check each sweep runs first at every site it edits (a sweep whose hook does not "
        "reproduce the unhooked policy within the tolerance is refused)"))

    @model_validator(mode="before")
    @classmethod
    def _sections(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        data = nest_flat_keys(data)
        unknown = [k for k in data if k not in cls.model_fields and k not in EXPERIMENTS]
        if unknown:
            raise ValueError(f"experiments: unknown keys {unknown}; shared settings: {', '.join(cls.model_fields)}; "
                             f"sections: {', '.join(EXPERIMENTS)}")
        shared = {k: v for k, v in data.items() if k in cls.model_fields}
        return shared | {name: _validate_section(name, data.get(name, {})) for name in EXPERIMENTS}

    @field_validator("group_rows")
    @classmethod
    def _rows_hold_a_batch(cls, v: int | None, info: ValidationInfo) -> int | None:
        batch = info.data.get("batch_size")
        if v is not None and batch is not None and v < batch:
            raise ValueError(f"group_rows = {v} is smaller than batch_size = {batch}")
        return v

    def section(self, name: str) -> Any:
        """Experiment ``name``'s section: an instance of its spec's settings model (its defaults for an experiment
        registered after these settings were read)."""
        sections = self.__pydantic_extra__ or {}
        return sections[name] if name in sections else section_model(name)()

    def __getattr__(self, name: str) -> Any:
        flat = FLAT_KEYS.get(name)
        if flat is not None:  # a flat key of earlier configs: its section's field
            return getattr(self.section(flat[0]), flat[1])
        return super().__getattr__(name)  # pyright: ignore[reportAttributeAccessIssue]


class StudyConfig(BaseModel):
    """Everything ``eventsae demo`` does. Sub-configs of stages are those stages' own typed configs."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    profile: str = "quick"
    suite: str = Field(default="phase", description=(
        "the task suite (default: 'phase', the tasks that hinge on a grasp, contact or release, calibrated so that the "
        "built-in policies sit in 50-85% SR; 'default' is the first study's suite)"))
    tasks: list[str] | None = Field(default=None, description="subset of the suite's tasks (default: all)")
    threads: int = Field(default=2, gt=0, description="torch CPU threads")
    device: str | None = Field(default=None, pattern=r"^(auto|cpu|cuda(:\d+)?)$", description=(
        "where a real VLA (openvla:, lerobot:) and the SAEs run in every stage: recording, SAE training (unless the "
        "sae fields name a device), codes, and the experiments' trials, SAE edits and codes; cuda, cuda:<i>, cpu or "
        "auto (None: auto, CUDA when torch sees one). The built-in policies run on the CPU. Not part of any stage's "
        "identity: a study resumes on another device"))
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


class ReportConfig(BaseModel):
    """What the report shows."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    title: str = "eventsae report"
    bundle_rows: int = Field(default=6, ge=1, description="recurring clusters shown as keyframe-bundle strips, per policy")
    heatmap_sites: list[str] | None = Field(default=None, description="sites with heatmaps (default: each policy's main site)")


__all__ = ["EXPERIMENTS", "BUILTIN_EXPERIMENTS", "add_experiment_name", "remove_experiment_name", "RankingNames", "InformedRankingNames", "TokenSet", "Seed", "PolicyPlan",
           "RecordSettings", "RankSettings", "PrimaryContrast", "NoSettings", "FLAT_KEYS", "set_section_model",
           "section_model", "nest_flat_keys", "ExperimentSettings", "StudyConfig", "ReportConfig"]
