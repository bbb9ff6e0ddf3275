"""Trial specifications: conditions, the engine config, batches and results.

A *trial* is (condition, task, episode seed, variation) -> outcome. Every condition
runs on the same (seed, variation) list as the baseline (paired design): the engine
config fixes that list once per database, and :func:`plan_batches` crosses it with
every requested (condition, tasks) pair. Batches are a fixed partition of a
condition's trials on one task into chunks of ``batch_size`` seeds, so a resumed
sweep re-runs exactly the batches that never committed, with the same composition.

Batches of one task are run together in *groups* of up to ``group_rows`` env rows
(:func:`plan_groups`): one vectorised env and one batched policy forward per step for
several conditions, each condition's intervention applied to its own rows only
(:class:`eventsae.interventions.SlotRouter`). For small policies a forward costs about
the same for 4 rows as for 40, so grouping divides the policy's share of the time. The
partition into groups is a function of the sweep's plan alone and a group commits all
its batches at once, so a resumed sweep runs the same groups as an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Sequence, cast

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from eventsae.events.vlm import PHASES as EVENT_PHASES
from eventsae.store import TOKEN_SETS

if TYPE_CHECKING:
    from eventsae.interventions import EditMode, InterventionSpec

ConditionKind = Literal["baseline", "reconstruction", "latent_edit", "dropout", "steer", "steer_random", "redirect",
                        "inject"]
SET_KINDS = ("latent_edit", "dropout", "redirect", "inject")  # edits of a feature set, whose order does not matter


class Condition(BaseModel):
    """One intervention setting. Two conditions with equal fields are the same trials.

    kind          what to do at ``site``: nothing (baseline), Dec(Enc(x)) (reconstruction),
                  x + Dec(z') - Dec(z) with z'_S = alpha z_S (latent_edit; dropout is a
                  latent edit with alpha = 0 on features drawn with ``seed``), x + alpha d_i
                  (steer, one feature), norm-matched random unit vector (steer_random,
                  direction drawn with ``seed``), the latent edit's displacement per token
                  turned to a random unit direction drawn with ``seed`` (redirect: same tokens,
                  same ||x' - x||), another task's recorded activations at the row's matching phase (inject:
                  every edited token replaced by the source's vector, or with ``features`` only those features' SAE
                  codes swapped for the source's, error term kept; :class:`eventsae.interventions.InjectEdit`).
    token_kind    edit only tokens of this kind (None = all tokens).
    phase         a phase gate (one of the labeller's phases, :data:`eventsae.events.vlm.PHASES`): the edit acts on a
                  row only at the steps the online phase detector (:class:`eventsae.events.online_phase.
                  OnlinePhaseDetector`, run by the worker) puts that row in this phase; None = every step. Part of
                  ``id`` and ``spec`` only when set, so the ids of ungated conditions are those of before the gate.
    source        an inject condition's source file (``.npz`` written by :func:`eventsae.interventions.
                  write_injection_source`; its stem, which ends in a hash of its content, is part of ``id``); None
                  for every other kind (and then absent from ``spec``).

    The features of an edit of a feature set (latent_edit, dropout, redirect) are stored sorted: the edit is the
    same whatever order a ranking lists them in, so two rankings with the same top-K share one condition (and its
    trials) instead of running the same edit twice.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: ConditionKind
    site: str | None = None
    features: tuple[int, ...] = ()
    alpha: float = 1.0
    token_kind: str | None = None
    seed: int = 0
    phase: str | None = None
    source: str | None = None

    @field_validator("features")
    @classmethod
    def _feature_set_order(cls, v: tuple[int, ...], info: ValidationInfo) -> tuple[int, ...]:
        if info.data.get("kind") in SET_KINDS:
            return tuple(sorted(v))
        return v

    @field_validator("token_kind")
    @classmethod
    def _tk(cls, v):
        if v is not None and v not in TOKEN_SETS:
            raise ValueError(f"token_kind must be one of {TOKEN_SETS} or None, got {v!r}")
        return v

    @field_validator("phase")
    @classmethod
    def _phase(cls, v):
        if v is not None and v not in EVENT_PHASES:
            raise ValueError(f"phase gate {v!r} is not a phase of the labeller; phases: {', '.join(EVENT_PHASES)} "
                             "(or None: the edit acts at every step)")
        return v

    @model_validator(mode="after")
    def _check(self):
        if self.kind == "baseline":
            if self.site or self.features or self.token_kind or self.phase:
                raise ValueError("a baseline condition takes no site, features, token kind or phase gate")
            return self
        if not self.site:
            raise ValueError(f"condition {self.kind!r} needs a site")
        if self.kind in ("latent_edit", "dropout", "redirect") and not self.features:
            raise ValueError(f"condition {self.kind!r} needs features")
        if self.kind in ("steer", "steer_random") and len(self.features) != 1:
            raise ValueError(f"condition {self.kind!r} steers exactly one feature, got {list(self.features)}")
        if self.kind == "reconstruction" and self.features:
            raise ValueError("a reconstruction condition takes no features")
        if (self.kind == "inject") != (self.source is not None):
            raise ValueError("an inject condition needs its source file; no other kind takes one")
        if not np.isfinite(self.alpha):
            raise ValueError(f"alpha must be finite, got {self.alpha}")
        return self

    @property
    def id(self) -> str:
        """Stable, readable id (database key)."""
        if self.kind == "baseline":
            return "baseline"
        parts = [self.kind, self.site or ""]
        if self.features:
            feats = ",".join(map(str, self.features))
            if len(feats) > 60:
                feats = f"{len(self.features)}f-" + hashlib.sha1(feats.encode()).hexdigest()[:10]
            parts.append(f"f={feats}")
        if self.kind in ("latent_edit", "steer", "steer_random", "redirect"):
            parts.append(f"a={self.alpha:g}")
        if self.kind in ("dropout", "steer_random", "redirect"):
            parts.append(f"s={self.seed}")
        if self.source is not None:
            parts.append(f"src={Path(self.source).stem}")
        parts.append(f"tk={self.token_kind or 'all'}")
        if self.phase is not None:
            parts.append(f"ph={self.phase}")
        return "|".join(parts)

    def spec(self) -> str:
        """The condition as JSON (the database's record of its id); an ungated one without the ``phase`` key."""
        d = self.model_dump(mode="json")
        if self.phase is None:
            d.pop("phase")
        if self.source is None:
            d.pop("source")
        return json.dumps(d, sort_keys=True)

    def edit(self) -> InterventionSpec | None:
        """The edit this condition applies at its site (None: the baseline); a dropout is a latent edit at alpha = 0."""
        from eventsae.interventions import SEEDED_MODES, InterventionSpec

        if self.kind == "baseline":
            return None
        mode = cast("EditMode", {"latent_edit": "latent", "dropout": "latent"}.get(self.kind, self.kind))
        return InterventionSpec(site=str(self.site), features=list(self.features), mode=mode,
                                alpha=0.0 if self.kind == "dropout" else float(self.alpha), token_kind=self.token_kind,
                                seed=self.seed if mode in SEEDED_MODES else None, source=self.source)


BASELINE = Condition(kind="baseline")


class EngineConfig(BaseModel):
    """What every trial of one database shares. A database written under another
    engine config is refused (see :class:`eventsae.experiments.engine.db.TrialDB`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    env: str = Field(description="identity of the env factory, e.g. 'metaworld' or 'toy'")
    policy: str = Field(description="identity of the policy, e.g. a checkpoint name")
    saes: dict[str, str] = Field(default_factory=dict, description="site -> identity of the SAE used there")
    tasks: list[str]
    seeds: list[int] = Field(description="episode seeds, shared by every task and condition")
    variations: list[int] | None = Field(default=None, description="variation of each seed (default: 0 for all)")
    max_steps: int | None = Field(default=None, gt=0, description="cap on steps per episode (default and at most: the env's max_steps)")
    batch_size: int = Field(default=16, gt=0)
    group_rows: int | None = Field(default=None, gt=0, description=(
        "env rows stepped together: batches of one task (several conditions) share one vectorised env and one "
        "policy forward per step (default: batch_size, one batch at a time)"))

    @model_validator(mode="after")
    def _check(self):
        if self.group_rows is None:
            # one batch per group, stated: a database written before group_rows had a default opens under
            # an engine config that names group_rows = batch_size
            self.group_rows = self.batch_size
        if self.group_rows < self.batch_size:
            raise ValueError(f"group_rows = {self.group_rows} is smaller than batch_size = {self.batch_size}")
        if not self.tasks:
            raise ValueError("engine config needs at least one task")
        if not self.seeds:
            raise ValueError("engine config needs at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError("episode seeds must be distinct")
        if self.variations is not None and len(self.variations) != len(self.seeds):
            raise ValueError(f"{len(self.variations)} variations for {len(self.seeds)} seeds")
        return self

    def episodes(self) -> list[tuple[int, int]]:
        """(seed, variation) pairs, in order."""
        var = self.variations or [0] * len(self.seeds)
        return list(zip(self.seeds, var))


@dataclass(frozen=True)
class Batch:
    """Trials of one condition on one task, run together on one vectorised env."""

    condition: Condition
    task: str
    seeds: tuple[int, ...]
    variations: tuple[int, ...]
    index: int

    @property
    def key(self) -> str:
        return f"{self.condition.id}#{self.task}#{self.index}"

    def trial_keys(self) -> list[tuple[str, str, int, int]]:
        return [(self.condition.id, self.task, s, v) for s, v in zip(self.seeds, self.variations)]


@dataclass
class TrialResult:
    condition: str
    task: str
    seed: int
    variation: int
    success: bool
    steps: int  # env steps executed for this trial (until success, else max_steps)
    steps_to_success: int | None
    final_ee_goal_dist: float
    final_obj_goal_dist: float
    ee_path: np.ndarray  # float32 [steps + 1, 3]
    diagnostics: dict = field(default_factory=dict)
    actions: np.ndarray | None = None  # float32 [steps, action_dim], the actions executed
    batch: str = ""
    elapsed_s: float = 0.0
    # first step each phase (eventsae.envs.base.PHASES) was seen: phase -> step, None never; the whole field None:
    # unknown (the env reports no phases)
    phase_steps: dict[str, int | None] | None = None


Request = tuple[Condition, Sequence[str] | None]

# Batches per group when a sweep does not set group_rows: two conditions' batches on one task, which the
# pipelined worker runs as two halves (one stepped while the policy acts on the other; docs/benchmarks.md
# "Closed-loop trials against the simulator alone").
BATCHES_PER_GROUP = 2


def group_rows_for(batch_size: int, group_rows: int | None) -> int:
    """The env rows of a group: ``group_rows`` if set, else ``BATCHES_PER_GROUP`` batches."""
    return int(group_rows) if group_rows is not None else BATCHES_PER_GROUP * int(batch_size)


def normalise_requests(requests: Sequence[Condition | Request], engine: EngineConfig) -> list[tuple[Condition, tuple[str, ...]]]:
    """(condition, tasks) pairs with tasks merged per condition; the baseline always runs on every task used."""
    merged: dict[str, tuple[Condition, set[str]]] = {}
    for req in requests:
        cond, tasks = (req, None) if isinstance(req, Condition) else req
        tasks = list(engine.tasks) if tasks is None else list(tasks)
        unknown = sorted(set(tasks) - set(engine.tasks))
        if unknown:
            raise ValueError(f"condition {cond.id} asks for tasks {unknown} outside the engine's tasks {engine.tasks}")
        if cond.id in merged:
            merged[cond.id][1].update(tasks)
        else:
            merged[cond.id] = (cond, set(tasks))
    used = set().union(*(t for _, t in merged.values())) if merged else set(engine.tasks)
    base = merged.pop(BASELINE.id, (BASELINE, set()))
    out = [(BASELINE, tuple(t for t in engine.tasks if t in used | base[1]))]
    out += [(c, tuple(t for t in engine.tasks if t in ts)) for c, ts in merged.values()]
    return out


def plan_batches(engine: EngineConfig, requests: Sequence[Condition | Request]) -> list[Batch]:
    """Every (condition, task) crossed with the engine's episodes, chunked into batches."""
    eps = engine.episodes()
    out = []
    for cond, tasks in normalise_requests(requests, engine):
        for task in tasks:
            for i in range(0, len(eps), engine.batch_size):
                chunk = eps[i : i + engine.batch_size]
                out.append(Batch(cond, task, tuple(s for s, _ in chunk), tuple(v for _, v in chunk), i // engine.batch_size))
    return out


def plan_groups(engine: EngineConfig, batches: Sequence[Batch]) -> list[list[Batch]]:
    """Partition ``batches`` (a sweep's full plan) into groups run together: batches of one task,
    in plan order, up to ``engine.group_rows`` rows per group."""
    cap = engine.group_rows or engine.batch_size
    groups: list[list[Batch]] = []
    open_: dict[str, list[Batch]] = {}
    for b in batches:
        g = open_.get(b.task)
        if g is None or sum(len(x.seeds) for x in g) + len(b.seeds) > cap:
            g = []
            groups.append(g)
            open_[b.task] = g
        g.append(b)
    return groups


__all__ = ["Condition", "ConditionKind", "BASELINE", "BATCHES_PER_GROUP", "EngineConfig", "Batch", "TrialResult", "Request",
           "group_rows_for", "plan_batches", "plan_groups", "normalise_requests"]
