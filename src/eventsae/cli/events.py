"""Commands ``eventsae keyframes``, ``eventsae events``, ``eventsae annotate`` and ``eventsae event-stats``.

Each maps its flags onto the stage's typed config; ``--config FILE`` (YAML or JSON) gives
the whole config, and flags given on the command line override its fields.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import typer

from eventsae.layout import RunLayout


def _load(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    text = Path(path).read_text()
    if Path(path).suffix.lower() in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text) or {}
    else:
        data = json.loads(text)
    if not isinstance(data, dict):
        raise typer.BadParameter(f"{path} must hold a mapping of config fields")
    return data


def _set(d: dict[str, Any], dotted: str, value: Any) -> None:
    if value is None:
        return
    *head, last = dotted.split(".")
    for k in head:
        d = d.setdefault(k, {})
    d[last] = value


def _parse_value(v: str) -> Any:
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def keyframes_cmd(
    run: Path = typer.Option(..., "--run", "-r", help="Run directory with recorded rollouts."),
    eta: Optional[float] = typer.Option(None, help="AWE error budget in metres (default 0.05)."),
    metric: Optional[str] = typer.Option(None, help="geometric (distance to the segment, default) or time."),
    gripper_waypoints: Optional[bool] = typer.Option(None, "--gripper-waypoints/--no-gripper-waypoints",
                                                     help="Force waypoints where the gripper command flips (default off)."),
    strict: Optional[bool] = typer.Option(None, "--strict/--no-strict", help="Fail on any bad episode."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML/JSON KeyframesConfig."),
) -> None:
    """Exact AWE keyframes of every episode -> <run>/events/keyframes.parquet."""
    import pandas as pd

    from eventsae.events.keyframes import KeyframesConfig, run_keyframes

    d = _load(config)
    for k, v in (("eta", eta), ("metric", metric), ("gripper_waypoints", gripper_waypoints), ("strict", strict)):
        _set(d, k, v)
    out = run_keyframes(run, KeyframesConfig(**d))
    df = pd.read_parquet(out)
    typer.echo(f"{len(df)} keyframes over {df.episode.nunique()} episodes "
               f"({len(df) / max(df.episode.nunique(), 1):.2f} per rollout) -> {out}")



def events_cmd(
    run: Path = typer.Option(..., "--run", "-r", help="Run directory (after `eventsae keyframes`)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML/JSON EventsConfig."),
    encoder: Optional[str] = typer.Option(None, help="Visual encoder (efficientnet-lite0, hf-vision, pixels, ...)."),
    encoder_option: list[str] = typer.Option([], "--encoder-option", help="KEY=VALUE for the encoder (repeatable), "
                                              "e.g. image_size=128 or path=/models/siglip."),
    threshold: Optional[float] = typer.Option(None, help="Cosine distance threshold (default 0.18)."),
    coverage: Optional[float] = typer.Option(None, help="Recurring: fraction of the task's episodes (default 0.5)."),
    episodes: Optional[str] = typer.Option(None, help="all (default), success or failure rollouts."),
    bundles: Optional[bool] = typer.Option(None, "--bundles/--no-bundles", help="Write keyframe bundles (default on)."),
    batch_size: Optional[int] = typer.Option(None, help="Frames per encoder call."),
) -> None:
    """Keyframe bundles, descriptors and task-local event clusters; tab:event-stats and fig:cluster-space."""
    from eventsae.events.stage import EventsConfig, run_events

    d = _load(config)
    _set(d, "encoder.name", encoder)
    for opt in encoder_option:
        if "=" not in opt:
            raise typer.BadParameter(f"--encoder-option expects KEY=VALUE, got {opt!r}")
        k, v = opt.split("=", 1)
        _set(d, f"encoder.options.{k}", _parse_value(v))
    _set(d, "clustering.distance_threshold", threshold)
    _set(d, "clustering.coverage_threshold", coverage)
    _set(d, "episodes", episodes)
    _set(d, "write_bundles", bundles)
    _set(d, "batch_size", batch_size)
    s = run_events(run, EventsConfig(**d))
    typer.echo(f"{s['events']} events in {s['clusters']} clusters ({s['recurring']} recurring) "
               f"over {s['episodes']} episodes -> {RunLayout(run).events}")



def annotate_cmd(
    run: Path = typer.Option(..., "--run", "-r", help="Run directory (after `eventsae events`)."),
    backend: Optional[str] = typer.Option(None, help="kinematic (default, offline) or vlm."),
    base_url: Optional[str] = typer.Option(None, help="OpenAI-compatible endpoint, e.g. http://127.0.0.1:8000/v1."),
    model: Optional[str] = typer.Option(None, help="Model name for the vlm backend."),
    api_key_env: Optional[str] = typer.Option(None, help="Environment variable holding the API key (default OPENAI_API_KEY)."),
    only_recurring: Optional[bool] = typer.Option(None, "--only-recurring/--all-clusters", help="Label only recurring clusters."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML/JSON AnnotateConfig."),
) -> None:
    """A phrase and phase per event cluster -> <run>/events/labels.json."""
    from eventsae.events.labels import AnnotateConfig, run_annotate

    d = _load(config)
    _set(d, "backend", backend)
    _set(d, "vlm.base_url", base_url)
    _set(d, "vlm.model", model)
    _set(d, "vlm.api_key_env", api_key_env)
    _set(d, "only_recurring", only_recurring)
    s = run_annotate(run, AnnotateConfig(**d))
    typer.echo(f"labelled {s['labelled']} of {s['clusters']} clusters ({s['source']})"
               + (f"; {len(s['failed'])} failed, see {RunLayout(run).labels_failures}" if s["failed"] else ""))
    if s["failed"]:
        raise typer.Exit(code=1)



def event_stats_cmd(
    run: list[Path] = typer.Option(..., "--run", "-r", help="Run directories (one per policy; repeatable)."),
    out: Optional[Path] = typer.Option(None, help="Write the combined table here (.csv or .md)."),
) -> None:
    """tab:event-stats over several runs (source policy x suite rows)."""
    from eventsae.events.summary import combine_event_stats
    from eventsae.io import markdown_table
    from eventsae.rundir import atomic_write_text

    df = combine_event_stats(list(run))
    text = markdown_table(df, ".2f", right_align_numbers=True)
    if out is not None:
        atomic_write_text(out, df.to_csv(index=False) if out.suffix == ".csv" else text)
    typer.echo(text)


def register(app: typer.Typer) -> None:
    app.command("keyframes")(keyframes_cmd)
    app.command("events")(events_cmd)
    app.command("annotate")(annotate_cmd)
    app.command("event-stats")(event_stats_cmd)
