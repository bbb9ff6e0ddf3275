"""The closed-loop experiments by name: :data:`EXPERIMENTS` is the one list of them, in running order.

Each experiment is a module ``eventsae.experiments.defs.<name>`` that registers one :class:`ExperimentSpec` with
:func:`register_experiment`: its typed ``Config``, how it plans trials in a run (``plan``), turns the trial database
into tables (``tables``), draws its figure (``figure``), runs inside the study (``study``: the Config from the
study's settings) and from ``eventsae evaluate <name>`` (``cli``: the Config from the command's options, which are
generated from the Config's fields) and shows in the report (``report``: its :class:`ReportSection` rows, each
with its title, tables, figures and the hint shown when it did not run). ``settings`` is the model of its section
of the study config, ``experiments.<name>`` (e.g. ``alpha_sweep: {alphas: [0, 0.5, 1]}``), and ``study_config``
the Config the study builds from that section, the shared trial settings and the policy's plan.
:func:`get_experiment` imports the module on first use, so importing this registry (as the study and the CLI do)
stays cheap.

An experiment of another package registers its spec the same way (from its own module); its name is then listed
after the built-in ones (:data:`EXPERIMENTS`), and the CLI, the study (its config section too) and the report take
it up.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from pydantic import BaseModel

# the experiments' names and the field types their Configs share live with the study's config
from eventsae.config import (
    BUILTIN_EXPERIMENTS,
    EXPERIMENTS,
    FLAT_KEYS,
    ExperimentSettings,
    InformedRankingNames,
    NoSettings,
    RankingNames,
    Seed,
    TokenSet,
    add_experiment_name,
    remove_experiment_name,
    section_model,
    set_section_model,
)
from eventsae.refs import Ref

if TYPE_CHECKING:
    import pandas as pd

    from eventsae.config import PolicyPlan
    from eventsae.experiments.engine.trials import Condition, EngineConfig, Request
    from eventsae.experiments.run import TrialSetting
    from eventsae.experiments.study_runner import StudyExperiments

class ExperimentError(ValueError):
    """An experiment asked of data or options that cannot support it (named in the message)."""


class ExperimentSkipped(ExperimentError):
    """An experiment the recorded data cannot support; the study records the reason and goes on."""


@dataclass
class ExperimentPlan:
    """The trial requests of one experiment and the ``layout`` its tables read (one entry per table cell group,
    each with the ``condition`` id it reads and its labels)."""

    name: str
    requests: Sequence[Condition | Request]
    layout: list[dict]
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ReportSection:
    """One section of the report that an experiment fills (:func:`eventsae.report.build.build_sections`).

    ``id`` and ``title``: the section's anchor and heading; ``order``: where it stands among the report's sections
    (the built-in ones: 0 summary, 10 calibration, 20 fidelity, 30 events, 40 heatmaps, 50 ranking overlap, 60
    zero-out, ..., 140 gallery, 1000 timings; ties keep registration order). ``tables``: (table id, builder) pairs,
    a builder ``(run: RunData) -> ReportTable | None`` (a function or its ``"module:name"``; see
    :mod:`eventsae.report.tables`); ``figures``: builders ``(run) -> ReportFigure | list | None``; ``notes``:
    ``(run) -> list[str]``; ``not_run``: the hint when the section is empty and no sub-run recorded why (the reasons
    recorded for the experiments in ``skips``, default the spec's own name, come first); ``explain``: ``(run) ->
    str``, a note that replaces both when it says something. ``optional``: an empty section is left out of the report
    (for outputs only some runs have, such as a served run's monitor) instead of shown as not run.
    """

    id: str
    title: str
    order: float
    tables: Sequence[tuple[str, Ref]] = ()
    figures: Sequence[Ref] = ()
    not_run: str = ""
    notes: Ref | None = None
    skips: Sequence[str] = ()
    explain: Ref | None = None
    optional: bool = False


@dataclass(frozen=True)
class ExperimentSpec:
    """One experiment: what it is configured by, how it plans, tabulates and runs (see the module docstring).

    ``plan(run, cfg, engine)``: the plan in run directory ``run`` (reading its rankings, activations); None for an
    experiment without trials of its own. ``tables(db, plan, **table_kwargs)``: table name -> frame.
    ``figure(tables, out_dir)``: optional. ``study(ex)``: runs it in the study, returns a one-line result (raises
    :class:`ExperimentSkipped`). ``enabled(settings, policy_plan)``: whether the study's config switches it on.
    ``cli(setting, cfg)``: runs it from ``eventsae evaluate``, returns its tables (default: plan, trials, tables).
    ``cli_aliases``: field -> extra option names kept from earlier versions of the command. ``report``: the
    :class:`ReportSection` rows it fills. ``settings``: the model of its section of the study config,
    ``experiments.<name>`` (its Config where every field has a default, or a model of the study's own knobs; None: a
    section without fields), which ``enabled`` and ``study`` read as ``x.section(name)`` of the study's
    ExperimentSettings ``x``. ``study_config(ex)``: the Config ``study`` runs, built without running it.
    """

    name: str
    title: str
    Config: type[BaseModel]
    study: Callable[[StudyExperiments], str]
    enabled: Callable[[ExperimentSettings, PolicyPlan], bool]
    plan: Callable[[Path, Any, EngineConfig], ExperimentPlan] | None = None
    tables: Callable[..., dict[str, pd.DataFrame]] | None = None
    figure: Callable[[dict[str, pd.DataFrame], Path], None] | None = None
    table_titles: Mapping[str, str] = field(default_factory=dict)
    seeded_tables: bool = False  # the tables take the Config's seed (bootstrap and permutation tests)
    cli: Callable[[TrialSetting, Any], dict[str, pd.DataFrame]] | None = None
    needs_engine: bool = True  # False: `eventsae evaluate` runs it without an engine config (no SAE identities)
    cli_aliases: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    report: Sequence[ReportSection] = ()  # its sections of the report
    settings: type[BaseModel] | None = None  # its section of the study config (None: no fields)
    study_config: Callable[[StudyExperiments], BaseModel] | None = None  # the Config the study runs


_SPECS: dict[str, ExperimentSpec] = {}


def register_experiment(spec: ExperimentSpec) -> ExperimentSpec:
    """Add ``spec`` under its name. A built-in experiment is listed in :data:`~eventsae.config.BUILTIN_EXPERIMENTS`
    (and is its module's name); another name is an experiment of another package, listed after the built-in ones."""
    if spec.name in _SPECS and _SPECS[spec.name] is not spec:
        raise ExperimentError(f"experiment {spec.name!r} is registered twice")
    if spec.name == "parity":
        raise ExperimentError("experiment name 'parity' is taken by the parity checks' folder (experiments/parity/)")
    if spec.name not in BUILTIN_EXPERIMENTS:
        if not spec.name.isidentifier() or "__" in spec.name:
            raise ExperimentError(f"experiment name {spec.name!r}: an identifier without '__' (instance names use it)")
        if spec.name in ExperimentSettings.model_fields or spec.name in FLAT_KEYS:
            raise ExperimentError(f"experiment name {spec.name!r} is a key of the study's experiments settings")
        add_experiment_name(spec.name)
    set_section_model(spec.name, spec.settings or NoSettings)
    _SPECS[spec.name] = spec
    return spec


def unregister_experiment(name: str) -> None:
    """Take an experiment of another package off the registry again (a plugin's or a test's own experiment)."""
    if name in BUILTIN_EXPERIMENTS:
        raise ExperimentError(f"{name!r} is a built-in experiment")
    _SPECS.pop(name, None)
    remove_experiment_name(name)


def get_experiment(name: str) -> ExperimentSpec:
    """The spec of experiment ``name`` (underscore spelling), importing its module on first use."""
    if name not in EXPERIMENTS:
        raise ExperimentError(f"unknown experiment {name!r}; experiments: {', '.join(EXPERIMENTS)}")
    if name not in _SPECS:
        importlib.import_module(f"eventsae.experiments.defs.{name}")
    return _SPECS[name]


def experiment_kind(name: str) -> str:
    """The experiment an instance name runs: ``zero_out__expert`` (a zero-out at another stream's site) ->
    ``zero_out``."""
    return name.split("__", 1)[0]


def study_default(name: str, settings: type[BaseModel] | None = None):
    """The default of field ``name`` of ``settings`` (an experiment's section model), else of the study's shared
    :class:`~eventsae.config.ExperimentSettings` (a flat key of earlier configs: of its section).

    Experiment Configs take their defaults from there, so that ``eventsae evaluate`` and the study agree.
    """
    if settings is None and name in FLAT_KEYS:
        section, name = FLAT_KEYS[name]
        settings = section_model(section)
    return (settings or ExperimentSettings).model_fields[name].get_default(call_default_factory=True)


__all__ = ["RankingNames", "InformedRankingNames", "TokenSet", "Seed", "EXPERIMENTS", "ExperimentError", "ExperimentSkipped",
           "ExperimentPlan", "ExperimentSpec", "ReportSection", "register_experiment", "unregister_experiment", "get_experiment", "experiment_kind", "study_default"]
