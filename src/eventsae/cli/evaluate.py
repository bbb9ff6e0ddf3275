"""``eventsae codes``, ``eventsae rank`` and ``eventsae evaluate <experiment>``.

``evaluate`` has one sub-command per experiment of :mod:`eventsae.experiments.registry` (in its running order),
built on first use: the options every experiment shares (run, sites, world, engine, executor) and then the
experiment's own, one per field of its Config. Heavy imports happen inside the commands.
"""

from __future__ import annotations

import functools
import inspect
import json
import logging
import types
import typing
from pathlib import Path
from typing import Optional

import typer
from typer.core import TyperGroup

from eventsae.experiments.context import ensure_codes
from eventsae.ranking import DEFAULT_K, RANKINGS, RankOptions

log = logging.getLogger(__name__)

EVALUATE_HELP = (
    "Run one of the paper's closed-loop experiments into <run>/experiments/<name>/ and print its tables. "
    "Names take hyphens or underscores (zero-out = zero_out). Each experiment's own options are the fields of its "
    "Config; the engine options (episodes, batch size, ...) default to the study's `experiments` settings, so a run "
    "with no options repeats what `eventsae demo` runs. See `eventsae evaluate <name> --help`.")


def _aggregation(text: str):
    """The AggregationConfig of an ``--aggregation`` text (a usage error naming the option and the bad parts)."""
    from pydantic import ValidationError

    from eventsae.cli.options import config_error
    from eventsae.ranking.codes import AggregationConfig

    try:
        return AggregationConfig.parse(text)
    except ValidationError as exc:
        raise config_error(exc, option="--aggregation") from exc
    except ValueError as exc:
        raise typer.BadParameter(f"{text!r}: {exc}", param_hint=["--aggregation"]) from exc


def _csv_list(text: str | None) -> list[str] | None:
    return None if text is None else [x.strip() for x in text.split(",") if x.strip()]


def register(app: typer.Typer) -> None:
    app.command("codes")(codes_cmd)
    app.command("rank")(rank_cmd)
    evaluate_app = typer.Typer(cls=ExperimentCommands, help=EVALUATE_HELP, no_args_is_help=True)
    evaluate_app.callback()(lambda: None)
    app.add_typer(evaluate_app, name="evaluate")


_CODES_DEVICE_HELP = ("Where the SAE encodes the activations: cuda, cpu or auto (default: auto, CUDA when there is "
                      "one); codes already computed are read, not encoded again.")


def _check_device(device: str | None) -> None:
    """A usage error naming --device for a device torch cannot use here (cuda without a GPU, a bad name)."""
    from eventsae.devices import resolve_device

    try:
        resolve_device(device)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=["--device"]) from exc


def codes_cmd(
    run: Path = typer.Option(..., "--run", help="Run directory."),
    site: list[str] = typer.Option(..., "--site", help="Hook site (repeatable)."),
    aggregation: str = typer.Option("kind_mean:action",
                                    help="kind_mean:<kind> | mean | last [,align=step,denoise=last,missing=error]"),
    dtype: str = typer.Option("float32", help="float32 | float16"),
    device: Optional[str] = typer.Option(None, "--device", help=_CODES_DEVICE_HELP),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Per-timestep SAE codes z[episode, t, feature] from the recorded activations."""
    from eventsae.cli.options import build
    from eventsae.ranking.codes import CodesConfig

    agg = _aggregation(aggregation)
    for s in site:  # every value is checked before the first site's codes are computed
        build(CodesConfig, {"site": s, "aggregation": agg, "dtype": dtype, "device": device},
              {"site": "--site", "device": "--device"})
    _check_device(device)
    for s in site:
        store = ensure_codes(run, s, agg, dtype, progress, device=device)
        typer.echo(f"{s}: {store.n_steps} steps x {store.n_features} features ({int(store.alive.sum())} alive) "
                   f"-> {store.path}")


_RANK_DEFAULTS = RankOptions().model_dump()  # the study's rank section and this command share one set of defaults


def rank_cmd(
    run: Path = typer.Option(..., "--run", help="Run directory."),
    site: str = typer.Option(..., "--site", help="Hook site."),
    k: int = typer.Option(DEFAULT_K, "--k", help="Top-K features per ranking."),
    w: int = typer.Option(_RANK_DEFAULTS["w"], "--w", help="Window radius."),
    aggregation: str = typer.Option("kind_mean:action", help="Token aggregation of the codes (see `eventsae codes`)."),
    edge: str = typer.Option(_RANK_DEFAULTS["edge"], help="Events near an episode edge: truncate (in-episode steps only, "
                                                              "default) | clamp | drop."),
    seed: int = typer.Option(_RANK_DEFAULTS["seed"], help="Seed of the random-alive draw."),
    heatmap_features: int = typer.Option(_RANK_DEFAULTS["heatmap_features"], help="Columns of the heatmap."),
    device: Optional[str] = typer.Option(None, "--device", help=_CODES_DEVICE_HELP),
    attribution_rows: int = typer.Option(0, "--attribution-rows", min=0, help=(
        "Also rank by action-space attribution: re-run the policy offline on this many recorded steps and score each "
        "alive feature by the change of its action when the feature is zeroed (0: not; a study's rank stage uses "
        f"{_RANK_DEFAULTS['attribution_rows']})."), show_default=True),
    policy: Optional[str] = typer.Option(None, "--policy", help=(
        "The policy the attribution re-runs (default: the recorded one)."), show_default=False),
    token_kind: Optional[str] = typer.Option(None, "--token-kind", help=(
        "Token set the attribution's zero-out edits (the zero-out's --token-kind; default: all tokens)."),
        show_default=False),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Score every alive feature against the recurring events: the rankings (the attribution one with
    --attribution-rows), overlaps, heatmap."""
    from eventsae.cli.options import build
    from eventsae.ranking.scoring import RankConfig, rank

    agg = _aggregation(aggregation)
    # RankConfig checks every value (the --edge text: truncate | clamp | drop) before the codes are computed
    cfg = build(RankConfig, {"site": site, "k": k, "w": w, "aggregation": agg, "edge": edge, "seed": seed,
                             "heatmap_features": heatmap_features})
    _check_device(device)
    codes = ensure_codes(run, site, agg, progress=progress, device=device)
    if attribution_rows > 0:
        from eventsae.experiments.context import recorded_config
        from eventsae.layout import RunLayout
        from eventsae.pipeline import site_attribution

        spec = policy or str(recorded_config(run).get("policy") or "")
        if not spec:
            raise typer.BadParameter("the run records no policy: name the one to re-run", param_hint="--policy")
        typer.echo(site_attribution(RunLayout(run), site, codes, policy=spec, rows=attribution_rows,
                                    token_kind=token_kind, seed=seed))
    out = rank(run, cfg, codes=codes, progress=progress)
    ranks = json.loads((out / "rankings.json").read_text())
    for name in RANKINGS:
        if name in ranks:  # an optional ranking (the attribution) is there only when it was computed
            typer.echo(f"{name:14s} {ranks[name]}")
    typer.echo((out / "overlap.md").read_text())
    phased = json.loads((out / "phase_rankings.json").read_text())  # the event-aligned top-K per phase
    for p in phased["order"]:
        typer.echo(f"event_aligned@{p} {phased['phases'][p]['top_k']} ({phased['phases'][p]['n_clusters']} clusters)")
    if phased["skipped"]:
        typer.echo(f"phase-aware rankings skipped: {phased['skipped']}")


# ---------------------------------------------------------------------------------------
# evaluate: one sub-command per registered experiment


def command_name(name: str) -> str:
    """The CLI spelling of an experiment name: ``zero_out`` -> ``zero-out``."""
    return name.replace("_", "-")


class ExperimentCommands(TyperGroup):
    """``evaluate``'s sub-commands: the registry's experiments, each built on first use (hyphens or underscores)."""

    def list_commands(self, ctx) -> list[str]:
        from eventsae.experiments.registry import EXPERIMENTS

        return [command_name(n) for n in EXPERIMENTS]

    def get_command(self, ctx, cmd_name: str):
        from eventsae.experiments.registry import EXPERIMENTS

        name = cmd_name.replace("-", "_")
        return experiment_command(name) if name in EXPERIMENTS else None

    def resolve_command(self, ctx, args):
        cmd = self.get_command(ctx, args[0])
        if cmd is None:
            names = ", ".join(self.list_commands(ctx))
            typer.echo(f"error: unknown experiment {args[0]!r}; experiments: {names}", err=True)
            raise typer.Exit(2)
        return cmd.name, cmd, args[1:]


@functools.cache
def experiment_command(name: str):
    """The ``evaluate`` sub-command of experiment ``name`` (underscore spelling), built once."""
    from eventsae.experiments.registry import get_experiment

    spec = get_experiment(name)
    params = _shared_options(spec) + _config_options(spec)

    def command(**values) -> None:
        _run_experiment_command(spec, values)

    command.__signature__ = inspect.Signature(params)
    command.__annotations__ = {p.name: p.annotation for p in params}
    app = typer.Typer(add_completion=False)
    app.command(name=command_name(spec.name), help=(
        f"{spec.title}\n\nOptions under 'Run and engine' are shared by every experiment; those under "
        f"'{command_name(spec.name)}' are this experiment's own (the fields of {spec.Config.__name__}).")
    )(command)
    return typer.main.get_command(app)


SITE_FIELDS = ("site", "sites")
ENGINE_PANEL = "Run and engine"


def _option(name: str, annotation, default, *decls: str, help: str, panel: str = ENGINE_PANEL,
            **kw) -> inspect.Parameter:
    """A keyword parameter of a generated command, with its typer option (shown under ``panel``)."""
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation,
                             default=typer.Option(default, *decls, help=help, rich_help_panel=panel, **kw))


def _site_help(spec) -> str:
    fields = spec.Config.model_fields
    if not spec.needs_engine:
        return "Hook site (repeatable): the sites of the experiment."
    if "sites" in fields:
        return "Hook site (repeatable): the sites of the experiment, each with its SAE in the engine."
    if "site" in fields:
        return ("Hook site (repeatable): the experiment's site is the first; all are the engine's SAEs (experiments "
                "sharing one trial database name the same sites).")
    return "Hook site (repeatable): the engine's SAEs, as in the experiments whose trials this one reads."


def _world_help() -> str:
    from eventsae.envs.worlds import WORLDS, get_world

    rows = [f"{w} ({get_world(w).summary})" if get_world(w).summary else w for w in WORLDS]
    return ("Simulated world: " + " | ".join(rows) + ". A world whose runs are recorded must be the run's; a "
            "self-contained one (toy) brings its own policy and SAEs.")


_EVALUATE_DEVICE_HELP = (
    "Where a real VLA (openvla:, lerobot:) runs with its SAE edits, and where the experiment's own SAE work runs (its "
    "codes, the offline FVE): cuda, cpu or auto (default: auto, CUDA when there is one); the built-in policies run on "
    "the CPU. Not part of the trials' identity: a resumed experiment may run on another device.")


def _shared_options(spec) -> list[inspect.Parameter]:
    """The options every experiment command has; the engine's defaults are the study's ExperimentSettings'."""
    from eventsae.experiments.registry import study_default

    head = [_option("run", Path, ..., "--run", help="Run directory."),
            _option("site", list[str], ..., "--site", help=_site_help(spec))]
    tail = [_option("device", Optional[str], None, "--device", help=_EVALUATE_DEVICE_HELP),
            _option("progress", bool, True, "--progress/--no-progress", help="Progress bars.")]
    if not spec.needs_engine:
        return head + tail
    engine = [
        _option("world", str, "metaworld", "--world", help=_world_help()),
        _option("policy", Optional[str], None, "--policy", help="Policy (default: the one the run recorded with)."),
        _option("tasks", Optional[str], None, "--tasks", help="Comma-separated tasks (default: the recorded ones)."),
        _option("episodes", int, study_default("episodes_per_task"), "--episodes",
                help="Episodes (seeds) per task, shared by every condition."),
        _option("seed_base", int, study_default("seed_base"), "--seed-base", help="First episode seed."),
        _option("batch_size", int, study_default("batch_size"), "--batch-size",
                help="Envs per batch (trials of one condition on one task)."),
        _option("group_rows", Optional[int], study_default("group_rows"), "--group-rows", help=(
            "Env rows stepped together: batches of several conditions on one task share the env thread and the "
            "policy's forwards (default: 2 x --batch-size).")),
        _option("pipeline", bool, True, "--pipeline/--no-pipeline", help=(
            "Split each group in two halves and step one while the policy acts on the other (on two or more cores; "
            "the policy then uses one torch thread less). Same trials either way.")),
        _option("max_steps", Optional[int], study_default("max_steps"), "--max-steps", help="Cap on episode length."),
        _option("parity_tolerance", float, study_default("parity").tolerance, "--parity-tolerance", help=(
            "Largest |action difference| allowed between the unhooked policy and the policy hooked with the identity "
            "edit (reconstruction plus the SAE error term) at each edited site, checked before the trials "
            "(eventsae.experiments.parity); a larger one refuses the sweep.")),
        _option("skip_parity", bool, False, "--skip-parity", help=(
            "Skip that parity check (recorded in <run>/experiments/parity/ and the report as skipped).")),
        _option("image_size", Optional[int], None, "--image-size", help="Image size (default: the recorded one).",
                min=1),
        _option("executor", str, "local", "--executor", help="local | ray"),
        _option("ray_address", Optional[str], None, "--ray-address", help=(
            "Connect to an existing Ray cluster that you run and secure (auto, HOST:PORT or ray://HOST:PORT; Ray's own "
            "TLS or network isolation, see the README). Default: a private local Ray reachable on 127.0.0.1 only, "
            "stopped afterwards (RAY_ADDRESS is not used).")),
        _option("ray_dashboard", bool, False, "--ray-dashboard/--no-ray-dashboard", help=(
            "Start Ray's dashboard for the private local Ray, on 127.0.0.1 (needs pip install 'ray\\[default]').")),
        _option("ray_allow_nonloopback", bool, False, "--ray-allow-nonloopback", help=(
            "Run even if a service of the private local Ray listens beyond 127.0.0.1, i.e. is reachable from the "
            "network without authentication, so anyone who reaches it can run code as you (default: eventsae names "
            "the service, stops Ray and refuses).")),
        _option("workers", int, 2, "--workers", help="Ray workers (one policy each).", min=1),
    ]
    return head + engine + tail


def _unwrap_optional(tp):
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return tp


def _is_list(field) -> bool:
    return typing.get_origin(_unwrap_optional(field.annotation)) is list


def _config_options(spec) -> list[inspect.Parameter]:
    """One option per field of the spec's Config (but its site(s)): ``--field-name``, lists comma-separated.

    Options left out are left to the Config, so its defaults (shown in the help) apply.
    """
    from eventsae.experiments.registry import ExperimentError

    shared = {p.name for p in _shared_options(spec)}
    out = []
    for name, field in spec.Config.model_fields.items():
        if name in SITE_FIELDS:
            continue
        if name in shared:
            raise ExperimentError(f"{spec.Config.__name__}.{name} clashes with a shared option of `eventsae evaluate`")
        tp = _unwrap_optional(field.annotation)
        flag = name.replace("_", "-").lower()
        decls = [f"--{flag}/--no-{flag}"] if tp is bool else [f"--{flag}", *spec.cli_aliases.get(name, ())]
        annotation = Optional[tp] if tp in (int, float, str, bool) else Optional[str]
        default = None if field.is_required() else field.get_default(call_default_factory=True)
        shown = ",".join(map(str, default)) if isinstance(default, list) else default
        help = (field.description or name.replace("_", " ")) + (" (comma-separated)" if _is_list(field) else "")
        help += "" if shown is None else f" \\[default: {shown}]"  # escaped: rich would read [..] as markup
        out.append(_option(name, annotation, ... if field.is_required() else None, *decls, help=help,
                           panel=command_name(spec.name), show_default=False))
    return out


def _config(spec, given: dict, sites: list[str]):
    """The spec's Config from the options given (others keep the Config's defaults) and ``--site``; a bad value is
    a usage error naming its option (with its earlier names)."""
    from eventsae.cli.options import build

    fields = spec.Config.model_fields
    values = {k: _csv_list(v) if _is_list(fields[k]) else v for k, v in given.items() if v is not None}
    options: dict[str, str | list[str]] = {k: [f"--{k.replace('_', '-').lower()}", *spec.cli_aliases.get(k, ())]
                                           for k in values}
    if "sites" in fields:
        values["sites"], options["sites"] = list(sites), "--site"
    elif "site" in fields:
        values["site"], options["site"] = sites[0], "--site"
    return build(spec.Config, values, options)


EXECUTORS = ("local", "ray")
# the engine options that are fields of the study's ExperimentSettings (which checks them)
ENGINE_SETTINGS = {"episodes_per_task": "episodes", "seed_base": "seed_base", "batch_size": "batch_size",
                   "group_rows": "group_rows", "max_steps": "max_steps"}


def _check_engine_options(o: dict) -> None:
    """Every engine option's value, checked before the run is read or anything is written."""
    from eventsae.cli.options import build, choice, option_name
    from eventsae.config import ExperimentSettings
    from eventsae.envs.worlds import WORLDS, world_tasks

    choice(o["world"], WORLDS, "--world")
    choice(o["executor"], EXECUTORS, "--executor")
    build(ExperimentSettings, {f: o[name] for f, name in ENGINE_SETTINGS.items()},
          {f: option_name(name) for f, name in ENGINE_SETTINGS.items()})
    tasks = _csv_list(o["tasks"])
    if tasks is not None:
        known = world_tasks(o["world"])
        unknown = [t for t in tasks if t not in known]
        if unknown or not tasks:
            raise typer.BadParameter(f"{unknown or 'no task'}: not tasks of the {o['world']} world "
                                     f"({', '.join(sorted(known))})", param_hint=["--tasks"])
    from eventsae.config import ParitySettings

    build(ParitySettings, {"tolerance": o["parity_tolerance"], "skip": o["skip_parity"]},
          {"tolerance": "--parity-tolerance", "skip": "--skip-parity"})
    if o["ray_address"] and o["ray_dashboard"]:
        raise typer.BadParameter("is for the private local Ray; a cluster has its own", param_hint=["--ray-dashboard"])


def _trial_setting(run: Path, sites: list[str], o: dict):
    """Engine config, factories and executor from the shared options ``o`` (world, policy, tasks, episodes, ...)."""
    from eventsae.cli.options import build
    from eventsae.config import ParitySettings
    from eventsae.envs.worlds import env_identity, get_world, suite_tasks
    from eventsae.experiments.context import recorded_config, recorded_trials
    from eventsae.experiments.executors import LocalExecutor, RayExecutor
    from eventsae.experiments.run import TrialSetting
    from eventsae.experiments.trials import EngineConfig, group_rows_for
    from eventsae.refs import resolve_ref

    seeds = list(range(o["seed_base"], o["seed_base"] + o["episodes"]))
    world = get_world(o["world"])
    if world.kit is not None:  # a self-contained world: its own policy and SAEs, no recorded activations
        kit = resolve_ref(world.kit)()
        facts, env_id, policy_id = kit.factories, env_identity(world.name, 0), kit.policy
        task_list = _csv_list(o["tasks"]) or kit.tasks
        saes = {s: kit.sae for s in sites}
        variations = None
    else:
        rec = recorded_config(run)
        recorded_world = rec.get("world", "metaworld") if rec else o["world"]
        if recorded_world != o["world"]:
            raise typer.BadParameter(f"{o['world']!r}, but {run} was recorded in the {recorded_world} world "
                                     f"(pass --world {recorded_world})", param_hint=["--world"])
        pol = o["policy"] or rec.get("policy") or "token-vla"
        size = o["image_size"] or int(rec.get("image_size", 64))
        got = recorded_trials(run, pol, sites, seeds, world=o["world"], image_size=size, device=o.get("device"))
        facts, env_id, policy_id, saes, variations = (got[k] for k in ("factories", "env", "policy", "saes", "variations"))
        task_list = _csv_list(o["tasks"]) or rec.get("tasks") or suite_tasks(rec.get("suite", "default"))
    engine = build(EngineConfig, {"env": env_id, "policy": policy_id, "saes": saes, "tasks": list(task_list),
                                  "seeds": seeds, "variations": variations, "max_steps": o["max_steps"],
                                  "batch_size": o["batch_size"],
                                  "group_rows": group_rows_for(o["batch_size"], o["group_rows"])},
                   {"seeds": ["--seed-base", "--episodes"], "tasks": "--tasks", "env": "--world", "policy": "--policy",
                    "saes": "--site"})
    if o["executor"] == "ray":
        ex = RayExecutor(o["workers"], address=o["ray_address"], dashboard=o["ray_dashboard"],
                         allow_nonloopback=o["ray_allow_nonloopback"])
    elif o["executor"] == "local":
        ex = LocalExecutor(pipeline=None if o["pipeline"] else False)
    else:
        raise typer.BadParameter(f"must be one of {', '.join(EXECUTORS)}, got {o['executor']!r}",
                                 param_hint=["--executor"])
    parity = build(ParitySettings, {"tolerance": o["parity_tolerance"], "skip": o["skip_parity"]},
                   {"tolerance": "--parity-tolerance", "skip": "--skip-parity"})
    return TrialSetting(run=run, engine=engine, factories=facts, executor=ex, progress=o["progress"], world=o["world"],
                        device=o.get("device"), parity=parity)


def _run_experiment_command(spec, values: dict) -> None:
    """Build the Config and the trial setting, run the experiment, print its tables."""
    from eventsae.experiments.run import TrialSetting, run_planned
    from eventsae.experiments.tables import formatted
    from eventsae.io import markdown_table
    from eventsae.layout import RunLayout

    run, sites = values.pop("run"), list(values.pop("site"))
    _check_device(values["device"])
    if spec.needs_engine:
        _check_engine_options(values)
    cfg = _config(spec, {k: values.pop(k) for k in list(values) if k in spec.Config.model_fields}, sites)
    if spec.needs_engine:
        setting = _trial_setting(run, sites, values)
    else:
        setting = TrialSetting(run=run, engine=None, progress=values["progress"], device=values["device"])
    try:
        tables = spec.cli(setting, cfg) if spec.cli is not None else run_planned(spec, setting, cfg)[1]
    finally:
        if setting.executor is not None:
            setting.executor.close()
    for name, df in tables.items():
        typer.echo(f"\n{spec.table_titles.get(name, name)}\n")
        typer.echo(markdown_table(formatted(df), floatfmt=".3g"))
    if spec.needs_engine:
        from eventsae.experiments.parity import read_parity

        for r in read_parity(run):
            typer.echo(f"parity at {r['site']}: {r['status']} (max |action difference| {r['max_abs_diff']}, "
                       f"tolerance {r['tolerance']:g})")
    layout = RunLayout(run)
    typer.echo(f"tables in {layout.experiment(spec.name) if spec.plan is not None else layout.experiments}")
