"""``eventsae demo``: the whole study end to end on the embedded default, and ``eventsae report``.

For each policy of the config (by default both built-in VLAs on the default suite)
the demo runs, in a sub-run ``<run>/<label>/``::

    record       rollouts/, activations/<site>/          eventsae.recording.record
    sae          sae/<site>/                               eventsae.sae.train_site
    keyframes    events/keyframes.parquet                  eventsae.events.keyframes.run_keyframes
    events       events/bundles/, clusters.parquet, ...    eventsae.events
    labels       events/labels.json                        eventsae.events (kinematic labeller by default)
    rank         codes/<site>/, rankings/<site>/           eventsae.ranking.codes.compute_codes, eventsae.ranking.scoring.rank
    experiments  experiments/trials.sqlite, experiments/<name>/   eventsae.experiments.definitions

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
import functools
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from eventsae import rundir
from eventsae.layout import RunLayout
from eventsae.pipeline import POLICY_STAGES, STAGE_NAMES, get_stage, plan_codes
from eventsae.rundir import RunDirError

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)

STAGES = STAGE_NAMES  # the stage table is eventsae.pipeline.STAGES
EXPERIMENTS = ("fidelity", "zero_out", "zero_out_streams", "alpha_sweep", "target_offtarget", "joint_dropout", "steering", "hook_sites", "probes",
               "gallery")


# ---------------------------------------------------------------------------------------
# Config


class PolicyPlan(BaseModel):
    """One policy of the study and where it is probed."""

    model_config = ConfigDict(extra="forbid")
    policy: str = Field(description="built-in policy name or checkpoint folder")
    label: str | None = Field(None, description="sub-run folder name (default: the policy's name)")
    sites: list[str] = Field(min_length=1, description=(
        "recorded sites with an SAE each; the intervention site (zero-out, α sweep, target/off-target, steering) is the "
        "one with the highest Hooked SR in the fidelity experiment (ties: higher FVE, then the first listed)"))
    k: int = Field(gt=0, description="top-K features per ranking")
    aggregation: dict[str, str] = Field(default_factory=dict, description=(
        "site -> token aggregation of the per-step codes (eventsae codes --aggregation); default: kind_mean:action "
        "where the site has action-token rows, else mean over all tokens"))
    hook_sites: list[str] = Field(default_factory=list, description="two sites of one layer for the hook-site comparison")
    token_kind: Literal["image", "text", "state", "action", "predicts_action"] | None = Field(None, description=(
        "train the SAEs on rows of this token kind only and edit only these tokens in the experiments (None: all); "
        "the token VLA uses action, as the paper's OpenVLA SAEs were trained on action-token forwards"))
    sae: dict = Field(default_factory=dict, description="SAETrainConfig fields for this policy, over the demo's `sae`")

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
        return self


class RecordSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    episodes_per_task: int = Field(50, gt=0)
    batch_size: int = Field(10, gt=0)
    image_size: int = 64
    activation_dtype: Literal["float16", "float32"] = "float16"
    token_kinds: list[str] | None = None
    max_steps: int | None = Field(None, gt=0)
    seed: int = 0


class RankSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    w: int = Field(5, gt=0, description="window radius")
    edge: Literal["clamp", "drop"] = "clamp"
    heatmap_features: int = Field(30, ge=0)
    seed: int = Field(0, description="seed of the random-alive draw")


class ExperimentSettings(BaseModel):
    """Closed-loop experiments; every condition runs on the same episode seeds as the baseline."""

    model_config = ConfigDict(extra="forbid")
    episodes_per_task: int = Field(50, gt=0, description="episode seeds per task, shared by every condition")
    tasks: list[str] | None = Field(None, description="tasks of the closed-loop trials (default: every recorded task)")
    seed_base: int = 0
    batch_size: int = Field(10, gt=0, description="trials of one condition on one task per batch")
    group_rows: int | None = Field(None, gt=0, description=(
        "env rows stepped together: batches of several conditions on one task share one policy forward per step "
        "(default: one batch at a time; on 2 CPU cores grouping the built-in policies is no faster, see "
        "docs/benchmarks.md 'Closed-loop trials')"))
    max_steps: int | None = Field(None, gt=0)
    fidelity: bool = True
    zero_out: bool = True
    alphas: list[float] = Field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 1.0], description="α sweep (empty: no sweep)")
    alpha_rankings: list[str] = Field(default_factory=lambda: ["event_aligned", "window_mean", "task_mean", "random_alive"])
    target_offtarget_clusters_per_task: int = Field(3, ge=0, description="0: no target/off-target probe")
    joint_dropout_features: int = Field(16, gt=0)
    joint_dropout_seeds: list[int] = Field(default_factory=lambda: [0, 1, 2], description="empty: no joint dropout")
    steering: bool = True
    steering_rho: float = Field(1.54, gt=0, description=(
        "α = rho × mean ‖x‖ at the site, so that the update is rho times the typical hidden-state norm (the paper's "
        "α = 150 gave rho = 1.54 on OpenVLA)"))
    steering_alpha: float | None = Field(None, description="a fixed α instead of steering_rho")
    steering_random_seeds: list[int] = Field(default_factory=lambda: [0])
    hook_sites: bool = False
    probes: bool = True
    probe_folds: int = Field(5, ge=2)
    gallery_features: int = Field(2, ge=0, description="paired baseline / zero-out rollouts for the strongest features")
    gallery_frames: int = Field(6, ge=2)
    seed: int = Field(0, description="seed of the bootstrap, permutation tests and samplings")


class StudyConfig(BaseModel):
    """Everything ``eventsae demo`` does. Sub-configs of stages are those stages' own typed configs."""

    model_config = ConfigDict(extra="forbid")
    profile: str = "quick"
    suite: str = "default"
    tasks: list[str] | None = Field(None, description="subset of the suite's tasks (default: all)")
    threads: int = Field(2, gt=0, description="torch CPU threads")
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
        from eventsae.events.labels import AnnotateConfig
        from eventsae.events.stage import EventsConfig
        from eventsae.events.keyframes import KeyframesConfig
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
        if self.tasks and self.experiments.tasks and not set(self.experiments.tasks) <= set(self.tasks):
            raise ValueError(f"experiments.tasks {self.experiments.tasks} must be among the recorded tasks {self.tasks}")
        return self


TOKEN_SITES = ["backbone.blocks.3.hook_resid_post", "backbone.blocks.0.hook_resid_post"]
FLOW_SITES = ["expert.blocks.3.hook_resid_post", "backbone.blocks.1.hook_resid_post"]
# The token VLA's SAEs and edits use every row that predicts an action token: the prefix's last position
# (action token 0) and each autoregressive action forward (the paper's OpenVLA rows). "action" rows alone
# would miss token 0, which no edit could then reach.
TOKEN_SET = "predicts_action"
PROFILES = ("quick", "standard", "paper")


def profile_config(name: str) -> StudyConfig:
    """A profile: ``quick`` (2 CPU cores, under 20 minutes), ``standard`` (2 CPU cores, at most 90 minutes, powered
    for a 15 pp drop) or ``paper`` (the paper's protocol sizes).

    Closed-loop trials run on every recorded task (the rankings are suite-level, so their features come from
    every task's clusters). Seeds per task: enough pairs that the exact McNemar test detects a 25 pp (quick) or
    15 pp (standard) drop with 80% power at one-sided 5% (:func:`eventsae.stats.pairs_for_drop`: 26 and 44
    pairs; 6 tasks x 5 and x 8 seeds give 30 and 48).
    """
    if name == "quick":
        return StudyConfig(
            profile="quick",
            policies=[PolicyPlan(policy="token-vla", sites=TOKEN_SITES, k=2, token_kind=TOKEN_SET),
                      PolicyPlan(policy="flow-vla", sites=FLOW_SITES, k=2)],
            record=RecordSettings(episodes_per_task=8, batch_size=8),
            # SAE sizes and batch from eventsae.sae.config's rules for a small store; 20 epochs instead of 10 (a 1k-row
            # batch store of ~14k rows at 10 epochs left 82% of the token VLA's dictionary dead)
            sae={"max_eval_rows": 50_000, "norm_sample_rows": 16_384, "epochs": 20},
            rank=RankSettings(heatmap_features=20),
            experiments=ExperimentSettings(episodes_per_task=5, batch_size=5, alphas=[0.0, 0.5, 1.0],
                                           alpha_rankings=["event_aligned", "random_alive"],
                                           target_offtarget_clusters_per_task=1, joint_dropout_seeds=[0], probe_folds=3,
                                           gallery_features=1),
        )
    if name == "standard":
        return StudyConfig(
            profile="standard",
            policies=[PolicyPlan(policy="token-vla", sites=TOKEN_SITES, k=3, token_kind=TOKEN_SET),
                      PolicyPlan(policy="flow-vla", sites=FLOW_SITES, k=3)],
            record=RecordSettings(episodes_per_task=16, batch_size=8),
            sae={"max_eval_rows": 100_000, "norm_sample_rows": 32_768, "epochs": 30},
            rank=RankSettings(heatmap_features=30),
            experiments=ExperimentSettings(episodes_per_task=8, batch_size=8, alphas=[0.0, 0.5, 1.0],
                                           alpha_rankings=["event_aligned", "random_alive"],
                                           target_offtarget_clusters_per_task=0, joint_dropout_seeds=[0, 1],
                                           steering=False, probe_folds=3, gallery_features=0),
        )
    if name == "paper":
        return StudyConfig(
            profile="paper",
            policies=[PolicyPlan(policy="token-vla", k=5, token_kind=TOKEN_SET, sites=[f"backbone.blocks.{i}.hook_resid_post" for i in (3, 0, 1, 2)]
                                 + ["backbone.blocks.3.hook_mlp_out"],
                                 hook_sites=["backbone.blocks.3.hook_resid_post", "backbone.blocks.3.hook_mlp_out"]),
                      PolicyPlan(policy="flow-vla", k=3, sites=[f"expert.blocks.{i}.hook_resid_post" for i in (3, 0, 1, 2)]
                                 + [f"backbone.blocks.{i}.hook_resid_post" for i in (0, 1, 2)])],
            record=RecordSettings(episodes_per_task=50, batch_size=10),
            experiments=ExperimentSettings(episodes_per_task=50, batch_size=10, hook_sites=True),
        )
    raise ValueError(f"unknown profile {name!r}; profiles: {', '.join(PROFILES)}")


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
        entry = {"policy": policy, "stage": stage, "status": status, "result": result,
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
        rundir.atomic_write_json(self.path, {"stages": stages, "seconds_ran_total": round(total, 2)})


# ---------------------------------------------------------------------------------------
# Stages


def sub_run(run_dir: Path, plan: PolicyPlan) -> Path:
    """A policy's sub-run folder in a study's run directory."""
    return RunLayout(run_dir).sub_run(plan.name).root


class Experiments:
    """The closed-loop experiments of one sub-run, sharing one engine config and trial database."""

    def __init__(self, run_dir: Path, cfg: StudyConfig, plan: PolicyPlan):
        from eventsae.envs import make_env
        from eventsae.envs.suites import EVAL_VARIATIONS
        from eventsae.experiments.context import EVALUATE_VARIATION_OFFSET, load_site_sae, sae_identity
        from eventsae.experiments.executors import LocalExecutor
        from eventsae.experiments.trials import EngineConfig
        from eventsae.policies.base import load_policy

        self.sub, self.cfg, self.plan, self.x = sub_run(run_dir, plan), cfg, plan, cfg.experiments
        rec = rundir.read_json(self.sub / "rollouts" / "config.json")["config"]
        size = int(rec.get("image_size", cfg.record.image_size))
        seeds = list(range(self.x.seed_base, self.x.seed_base + self.x.episodes_per_task))
        self.factories = {"env_factory": functools.partial(make_env, image_size=size),
                          "policy_factory": functools.partial(load_policy, plan.policy),
                          "sae_factory": functools.partial(load_site_sae, str(self.sub))}
        self.engine = EngineConfig(
            env=f"metaworld:image_size={size}", policy=str(plan.policy),
            saes={s: sae_identity(self.sub, s) for s in plan.sites}, tasks=list(self.x.tasks or cfg.task_list()), seeds=seeds,
            variations=[int(EVAL_VARIATIONS[(EVALUATE_VARIATION_OFFSET + s) % len(EVAL_VARIATIONS)]) for s in seeds],
            max_steps=self.x.max_steps, batch_size=self.x.batch_size, group_rows=self.x.group_rows)
        self.executor = LocalExecutor()

    @property
    def main_site(self) -> str:
        """The intervention site: chosen by Hooked SR once the fidelity experiment ran (see :func:`choose_site`)."""
        choice = self.sub / "experiments" / SITE_CHOICE_FILE
        if choice.exists():
            return rundir.read_json(choice)["site"]
        if len(self.plan.sites) == 1 or not self.x.fidelity:
            return self.plan.main_site
        raise RunDirError(f"{self.sub}: the intervention site is chosen by Hooked SR; run the fidelity experiment first")

    def rankings(self, site: str):
        from eventsae.ranking.scoring import RankingResult, rankings_dir

        return RankingResult.open(rankings_dir(self.sub, site))

    def _run(self, plan, offline=None, seeded: bool = True) -> dict:
        from eventsae.experiments import definitions as D

        return D.run_experiment(self.sub, plan, self.engine, executor=self.executor, progress=True, offline=offline,
                                table_kwargs={"seed": self.x.seed} if seeded else None, **self.factories)

    def steering_alpha(self, site: str) -> float:
        import numpy as np

        from eventsae.store import ActivationStore, site_dir

        if self.x.steering_alpha is not None:
            return float(self.x.steering_alpha)
        store = ActivationStore.open(site_dir(self.sub, site))
        from eventsae.store import token_set_columns, token_set_mask

        idx = store.index(columns=["row", *token_set_columns(self.plan.token_kind)])
        idx = idx[token_set_mask(idx, self.plan.token_kind, where=str(store.path))]
        if idx.empty:
            raise RunDirError(f"{store.path}: no rows of token kind {self.plan.token_kind!r} to scale the steering α by")
        pool = idx["row"].to_numpy()
        rows = np.sort(np.random.default_rng(self.x.seed).choice(pool, size=min(len(pool), 20_000), replace=False))
        x = store.read_rows(rows)
        return float(self.x.steering_rho * np.linalg.norm(x, axis=1).mean())

    def run(self, name: str) -> str:
        """Run one experiment; returns a one-line result. Raises _Skip when the data cannot support it."""
        from eventsae.experiments import definitions as D

        x, tk = self.x, self.plan.token_kind
        site = self.main_site if name != "fidelity" else self.plan.main_site
        if name == "fidelity":
            # offline metrics from the SAE stage's diagnostics: held-out episodes, the SAE's own token kind
            offline = {}
            for s in self.plan.sites:
                d = rundir.read_json(self.sub / "sae" / s / "diagnostics.json")
                offline[s] = {"fve": d["fve"], "alive_frac": d["alive_fraction"], "l0": d["l0_inference"]}
            t = self._run(D.plan_fidelity(D.FidelityConfig(sites=list(self.plan.sites), token_kind=tk, seed=x.seed), self.engine),
                          offline=offline, seeded=False)["fidelity"]
            choice = choose_site(t, list(self.plan.sites))
            streams = sorted({site_stream(s) for s in self.plan.sites})
            choice["per_stream"] = {st: choose_site(t, [s for s in self.plan.sites if site_stream(s) == st])["site"]
                                    for st in streams}
            rundir.atomic_write_json(self.sub / "experiments" / SITE_CHOICE_FILE, choice)
            r = t.iloc[0]
            return (f"raw SR {100 * r['raw_sr']:.0f}%; hooked SR " +
                    ", ".join(f"{s.split('.blocks.')[0]}.{s.split('.blocks.')[1].split('.')[0]} {100 * h:.0f}%"
                              for s, h in zip(t["site"], t["hooked_sr"])) + f"; intervention site {choice['site']}")
        if name == "zero_out":
            t = self._run(D.plan_zero_out(D.ZeroOutConfig(site=site, k=self.plan.k, token_kind=tk, seed=x.seed), self.engine,
                                          self.rankings(site)))["zero_out_summary"].set_index("ranking")
            return ", ".join(f"{n} ΔSR {100 * t.loc[n, 'delta_sr']:+.1f} pp" for n in t.index)
        if name == "zero_out_streams":
            # the paper reports each stream (pi0.5 PG and AE) at its own layer: a zero-out at every other stream's
            # best site by Hooked SR, into experiments/zero_out__<stream>/
            choice = rundir.read_json(self.sub / "experiments" / SITE_CHOICE_FILE)
            main_stream = site_stream(choice["site"])
            others = {st: s for st, s in choice.get("per_stream", {}).items() if st != main_stream}
            if not others:
                raise _Skip("every recorded site is in one stream")
            parts = []
            for stream, s in sorted(others.items()):
                p = D.plan_zero_out(D.ZeroOutConfig(site=s, k=self.plan.k, token_kind=tk, seed=x.seed), self.engine,
                                    self.rankings(s))
                p.name = f"zero_out__{stream}"
                t = self._run(p)["zero_out_summary"].set_index("ranking")
                parts.append(f"{s}: " + ", ".join(f"{n} ΔSR {100 * t.loc[n, 'delta_sr']:+.1f} pp" for n in t.index))
            return "; ".join(parts)
        if name == "alpha_sweep":
            t = self._run(D.plan_alpha_sweep(D.AlphaSweepConfig(site=site, k=self.plan.k, token_kind=tk, seed=x.seed,
                                                                alphas=list(x.alphas), rankings=list(x.alpha_rankings)),
                                             self.engine, self.rankings(site)))["alpha_sweep"]
            return f"{t['alpha'].nunique()} α values × {t['ranking'].nunique()} rankings"
        if name == "target_offtarget":
            if len(self.engine.tasks) < 2:
                raise _Skip("the target/off-target probe needs at least two tasks")
            t = self._run(D.plan_target_offtarget(D.TargetOffTargetConfig(
                site=site, clusters_per_task=x.target_offtarget_clusters_per_task, token_kind=tk, seed=x.seed),
                self.engine, self.rankings(site)), seeded=False)["target_offtarget"].iloc[0]
            return f"{int(t['event_clusters'])} clusters: target SR {100 * t['target_sr']:.0f}%, off-target {100 * t['offtarget_sr']:.0f}%"
        if name == "joint_dropout":
            sites = list(self.plan.sites)
            t = self._run(D.plan_joint_dropout(D.JointDropoutConfig(sites=sites, n_features=x.joint_dropout_features,
                                                                    seeds=list(x.joint_dropout_seeds), token_kind=tk),
                                               self.engine, {s: self._alive_for_dropout(s) for s in sites}))["joint_dropout"]
            return ", ".join(f"{s}: ΔSR {100 * d:+.1f} pp" for s, d in zip(t["site"], t["delta_sr"]))
        if name == "steering":
            alpha = self.steering_alpha(site)
            t = self._run(D.plan_steering(D.SteeringConfig(site=site, alpha=alpha, random_seeds=list(x.steering_random_seeds),
                                                           token_kind=tk), self.engine, self.rankings(site)))["steering"]
            return f"α = {alpha:.3g}: " + ", ".join(f"{i} SR {100 * s:.0f}%" for i, s in zip(t["intervention"], t["sr"]))
        if name == "hook_sites":
            hs = list(self.plan.hook_sites)
            t = self._run(D.plan_hook_sites(D.HookSitesConfig(sites=hs, k=self.plan.k, token_kind=tk), self.engine,
                                            {s: self.rankings(s) for s in hs}), seeded=False)["hook_sites"]
            return ", ".join(f"{s}: top-K SR {100 * v:.0f}%" for s, v in zip(t["site"], t["topk_sr_mean"]))
        if name == "probes":
            return self._probes()
        if name == "gallery":
            from eventsae.report.gallery import GalleryConfig, build_gallery

            out = build_gallery(self.sub, self.engine, GalleryConfig(n_features=x.gallery_features, n_frames=x.gallery_frames),
                                **self.factories)
            g = rundir.read_json(out / "gallery.json")
            return f"{len(g['items'])} paired rollouts" + (f" ({g['note']})" if g.get("note") else "")
        raise ValueError(f"unknown experiment {name!r}; experiments: {', '.join(EXPERIMENTS)}")

    def _alive_for_dropout(self, site: str):
        return self.rankings(site).alive

    def _probes(self) -> str:
        from eventsae.ranking.codes import CodesConfig, CodesStore, RawActivations, codes_dir, compute_codes
        from eventsae.experiments import definitions as D
        from eventsae.rollouts import Rollouts
        from eventsae.store import ActivationStore, site_dir

        episodes = Rollouts.open(self.sub).episode_table()
        n_ok, n_fail = int(episodes["success"].sum()), int((~episodes["success"].astype(bool)).sum())
        folds = self.x.probe_folds
        if min(n_ok, n_fail) < folds:
            raise _Skip(f"{n_ok} successful and {n_fail} failed recorded rollouts; {folds}-fold stratified probes need "
                        f"at least {folds} of each (record more episodes)")
        out = []
        for site in self.plan.sites:
            codes, agg = plan_codes(RunLayout(self.sub), self.plan, site)
            raw_dir = codes_dir(self.sub, site, agg).parent / f"raw-{agg.tag}"
            if not rundir.is_complete(raw_dir):
                dim = ActivationStore.open(site_dir(self.sub, site)).dim
                compute_codes(self.sub, RawActivations(dim, site), CodesConfig(site=site, aggregation=agg), out=raw_dir, progress=True)
            df = D.run_probes(self.sub, site, codes, CodesStore(raw_dir), episodes,
                              D.ProbesConfig(folds=folds, seed=self.x.seed)).set_index("input")
            out.append(f"{site}: SAE {df.loc['SAE', 'balanced_accuracy']:.2f} vs raw {df.loc['Raw hidden', 'balanced_accuracy']:.2f}")
        return "; ".join(out)

    def enabled(self) -> list[str]:
        return enabled_experiments(self.cfg, self.plan)


SITE_CHOICE_FILE = "site_choice.json"
SITE_RULE = ("the recorded site with the highest Hooked SR (SR under the reconstruction hook); ties go to the higher "
             "offline FVE, then to the site listed first in the config")


def site_stream(site: str) -> str:
    return site.split(".", 1)[0]


def choose_site(fidelity: "pd.DataFrame", sites: list[str]) -> dict:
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
            "candidates": [{"site": s, "hooked_sr": float(t.loc[s, "hooked_sr"]), "fve": float(t.loc[s, "fve"])} for s in sites]}


class _Skip(Exception):
    """An experiment the recorded data cannot support; the reason goes to SKIPPED.json and the report."""


def stage_experiments(run_dir: Path, cfg: StudyConfig, plan: PolicyPlan, console) -> str:
    ex = Experiments(run_dir, cfg, plan)
    try:
        return _run_experiments(ex, console)
    finally:
        ex.executor.close()  # the worker's envs, kept across the experiments


def _run_experiments(ex: "Experiments", console) -> str:
    from eventsae.experiments.definitions import experiment_dir

    plan = ex.plan
    results = []
    for name in ex.enabled():
        d = experiment_dir(ex.sub, name)
        if rundir.is_complete(d):
            done = rundir.read_json(d / "COMPLETE.json")
            results.append(f"{name}: " + (f"not run ({done['skipped']})" if "skipped" in done else done.get("result", "done")))
            continue
        console.print(f"    [bold]{plan.name}[/] · experiment [cyan]{name}[/]")
        t0 = time.perf_counter()
        try:
            msg = ex.run(name)
        except _Skip as skip:
            log.warning("%s: %s not run: %s", plan.name, name, skip)
            rundir.atomic_write_json(d / "SKIPPED.json", {"reason": str(skip)})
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


def enabled_experiments(cfg: StudyConfig, plan: PolicyPlan) -> list[str]:
    """The experiments the config switches on for a policy, in running order."""
    x = cfg.experiments
    streams = {site_stream(s) for s in plan.sites}
    on = {"fidelity": x.fidelity, "zero_out": x.zero_out, "zero_out_streams": x.zero_out and x.fidelity and len(streams) > 1,
          "alpha_sweep": bool(x.alphas),
          "target_offtarget": x.target_offtarget_clusters_per_task > 0, "joint_dropout": bool(x.joint_dropout_seeds),
          "steering": x.steering, "hook_sites": x.hook_sites and len(plan.hook_sites) == 2, "probes": x.probes,
          "gallery": x.zero_out and x.gallery_features > 0}
    return [n for n in EXPERIMENTS if on[n]]


def stage_done(run_dir: Path, cfg: StudyConfig, plan: PolicyPlan, stage: str) -> bool:
    """Whether a policy stage's outputs are all there (so the study skips it)."""
    st = get_stage(stage)
    return st.is_done(RunLayout(sub_run(run_dir, plan)), st.configure(cfg, plan))


# ---------------------------------------------------------------------------------------
# Orchestration


def prepare_run(run_dir: Path, cfg: StudyConfig) -> None:
    """Create or validate ``<run>/demo/config.json`` (a different config is refused, naming the keys)."""
    rundir.prepare_stage(RunLayout(run_dir).study, cfg.model_dump(mode="json"), ignore_keys=("report", "threads"),
                         seeds={"record": cfg.record.seed, "rank": cfg.rank.seed, "experiments": cfg.experiments.seed})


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
    todo = [s for s in POLICY_STAGES if s.name in stages]
    for pi, plan in enumerate(plans):
        layout = RunLayout(sub_run(run_dir, plan))
        for si, st in enumerate(todo):
            stage = st.name
            stage_cfg = st.configure(cfg, plan)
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
        report = Path(st.run(RunLayout(run_dir), st.configure(cfg, None), console).summary)
        timings.record("", "report", time.perf_counter() - t0, "ran", str(report))
    return {"report": report, "timings": [timings.entries[k] for k in timings.order], "results": results}


def summary_tables(run_dir: Path, timings: list[dict]):
    """Rich tables: stage by stage (status, wall time, result) and the headline numbers."""
    from rich.table import Table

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
    h = Table(title="headline numbers (95% intervals)")
    for c in ("policy", "raw SR", "hooked SR per site", "zero-out ΔSR per ranking (main site)"):
        h.add_column(c, overflow="fold")

    def pct(v):
        return f"{100 * v[0]:.1f}% [{100 * v[1]:.1f}, {100 * v[2]:.1f}]"

    def pp(v):
        return f"{100 * v[0]:+.1f} pp [{100 * v[1]:+.1f}, {100 * v[2]:+.1f}]"

    try:
        heads = headline(RunData.open(run_dir))
    except RunDirError:
        heads = []
    for it in heads:
        h.add_row(it["policy"], pct(it["raw_sr"]) if "raw_sr" in it else "not run",
                  "\n".join(f"{x['site']}: {pct(x['sr'])}" for x in it["hooked"]) or "not run",
                  "\n".join(f"{RANKING_TITLES.get(z['ranking'], z['ranking'])}: {pp(z['delta_sr'])}" for z in it["zero_out"])
                  or "not run")
    return t, h


__all__ = ["StudyConfig", "PolicyPlan", "RecordSettings", "RankSettings", "ExperimentSettings", "STAGES",
           "profile_config", "load_config", "run_demo", "prepare_run", "stage_done", "summary_tables"]
