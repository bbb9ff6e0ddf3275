"""Commands ``eventsae keyframes``, ``eventsae events``, ``eventsae annotate`` and ``eventsae event-stats``.

Each maps its flags onto the stage's typed config; ``--config FILE`` (YAML or JSON) gives
the whole config, and flags given on the command line override its fields.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import typer

from eventsae.cli.options import ConfigFields
from eventsae.layout import RunLayout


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
                                                     help="Force waypoints where the gripper command changes, read with hysteresis "
                                                          "(default on)."),
    strict: Optional[bool] = typer.Option(None, "--strict/--no-strict", help="Fail on any bad episode."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML/JSON KeyframesConfig."),
) -> None:
    """Exact AWE keyframes of every episode -> <run>/events/keyframes.parquet."""
    import pandas as pd

    from eventsae.events.keyframes import KeyframesConfig, run_keyframes

    d = ConfigFields(config, what="KeyframesConfig fields")
    d.set("eta", eta)
    d.set("metric", metric)
    d.set("gripper_waypoints", gripper_waypoints, "--gripper-waypoints/--no-gripper-waypoints")
    d.set("strict", strict, "--strict/--no-strict")
    out = run_keyframes(run, d.build(KeyframesConfig))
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
    skip_damaged: Optional[bool] = typer.Option(None, "--skip-damaged/--no-skip-damaged", help=(
        "Leave out episodes whose frames cannot be read, listing them (default: refuse, naming the file).")),
) -> None:
    """Keyframe bundles, descriptors and task-local event clusters; tab:event-stats and fig:cluster-space."""
    from eventsae.events.encoders import available_encoders
    from eventsae.events.stage import EventsConfig, run_events

    d = ConfigFields(config, what="EventsConfig fields")
    d.set("encoder.name", encoder, "--encoder")
    for opt in encoder_option:
        if "=" not in opt:
            raise typer.BadParameter(f"expects KEY=VALUE, got {opt!r}", param_hint=["--encoder-option"])
        k, v = opt.split("=", 1)
        d.set(f"encoder.options.{k}", _parse_value(v), "--encoder-option")
    d.set("clustering.distance_threshold", threshold, "--threshold")
    d.set("clustering.coverage_threshold", coverage, "--coverage")
    d.set("episodes", episodes)
    d.set("write_bundles", bundles, "--bundles/--no-bundles")
    d.set("batch_size", batch_size)
    d.set("skip_damaged", skip_damaged, "--skip-damaged/--no-skip-damaged")
    cfg = d.build(EventsConfig)
    if cfg.encoder.name not in available_encoders():  # checked before the stage writes anything
        msg = f"unknown visual encoder {cfg.encoder.name!r}; registered: {', '.join(available_encoders())}"
        raise typer.BadParameter(msg if encoder is not None else f"{config}: encoder.name: {msg}",
                                 param_hint=["--encoder" if encoder is not None else "--config"])
    s = run_events(run, cfg)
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

    d = ConfigFields(config, what="AnnotateConfig fields")
    d.set("backend", backend)
    d.set("vlm.base_url", base_url, "--base-url")
    d.set("vlm.model", model, "--model")
    d.set("vlm.api_key_env", api_key_env, "--api-key-env")
    d.set("only_recurring", only_recurring, "--only-recurring/--all-clusters")
    s = run_annotate(run, d.build(AnnotateConfig))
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
    from eventsae.io import atomic_write_text, markdown_table

    if out is not None and out.suffix not in (".csv", ".md"):
        raise typer.BadParameter(f"{out}: the table is written as .csv or .md", param_hint=["--out"])
    missing = [str(r) for r in run if not r.is_dir()]
    if missing:
        raise typer.BadParameter(f"{', '.join(missing)}: no such run directory", param_hint=["--run"])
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
