"""``eventsae demo`` (the whole study) and ``eventsae report``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer

from eventsae import rundir
from eventsae.config import StudyConfig
from eventsae.layout import RunLayout
from eventsae.pipeline import STAGE_NAMES
from eventsae.study import PROFILES, load_config, run_demo, summary_tables

# ---------------------------------------------------------------------------------------
# CLI


def _study_config(profile: str, config: Path | None) -> StudyConfig:
    """The profile with the ``--config`` file merged over it; a file that does not parse, or a bad or unknown field
    in it, is a usage error naming the file."""
    from pydantic import ValidationError

    from eventsae.cli.options import config_error, read_config_file

    read_config_file(config, what="demo config fields")  # unreadable, not YAML/JSON, not a mapping: named here
    try:
        return load_config(profile, config)
    except ValidationError as exc:
        raise config_error(exc, config_file=config) from exc
    except (ValueError, OSError) as exc:
        msg = str(exc)
        raise typer.BadParameter(msg if str(config) in msg else f"{config}: {msg}", param_hint=["--config"]) from exc


def _with_device(cfg: StudyConfig, device: str | None, config: Path | None) -> StudyConfig:
    """``cfg`` with ``--device`` over its own device; a device torch cannot use here (cuda without a GPU, a bad name)
    is a usage error naming --device (or the config file that names it)."""
    from eventsae.devices import resolve_device

    try:
        resolve_device(device if device is not None else cfg.device)
    except ValueError as exc:
        hint = "--device" if device is not None or config is None else "--config"
        raise typer.BadParameter(str(exc), param_hint=[hint]) from exc
    return cfg if device is None else cfg.model_copy(update={"device": device.strip().lower()})


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo_cmd(
        run: Path = typer.Option(Path("runs/demo"), "--run", "-r", help="Run directory."),
        profile: str = typer.Option("quick", help="quick (2 CPU cores, < 20 min), standard (2 CPU cores, ~30 min, "
                                                  "50 pairs per condition, and the calibration), replicate (the primary contrast on three "
                                                  "training seeds of the token VLA, two trained in the run; about an "
                                                  "hour), control (the calibration panel: the flow VLA with a planted, "
                                                  "event-locked circuit and an inert decoy, and its phase-independent "
                                                  "twin, which is expected to fail) or paper (the paper's protocol "
                                                  "sizes)."),
        config: Path = typer.Option(None, "--config", help="YAML/JSON file of demo config fields, merged over the profile "
                                                           "(a saved <run>/demo/config.json reproduces a run)."),
        stage: list[str] = typer.Option([], "--stage", help=f"Run only these stages (repeatable): {', '.join(STAGE_NAMES)}."),
        policy: list[str] = typer.Option([], "--policy", help="Run only these policies (their labels; repeatable)."),
        print_config: bool = typer.Option(False, "--print-config", help="Print the resolved config as JSON and exit."),
        device: str = typer.Option(None, "--device", help=(
            "Where a real VLA (openvla:, lerobot:) and the SAEs run in every stage: cuda, cpu or auto (default: the "
            "config's device, else auto: CUDA when there is one); the built-in policies run on the CPU. Not part of "
            "any stage's identity.")),
    ) -> None:
        """The whole study end to end: [train ->] record -> SAE -> keyframes -> events -> labels -> rankings -> experiments -> report."""
        from rich.console import Console

        from eventsae.cli.options import choice

        choice(profile, PROFILES, "--profile")
        for name in stage:
            choice(name, STAGE_NAMES, "--stage")
        cfg = _with_device(_study_config(profile, config), device, config)
        unknown = sorted(set(policy) - {p.name for p in cfg.policies})
        if unknown:
            raise typer.BadParameter(f"{unknown} are not policies of the config ({', '.join(p.name for p in cfg.policies)})",
                                     param_hint=["--policy"])
        if print_config:
            typer.echo(json.dumps(cfg.model_dump(mode="json"), indent=2))
            return
        console = Console()
        console.print(f"[bold]eventsae demo[/] · profile [cyan]{cfg.profile}[/] · run {run} · policies "
                      f"{', '.join(p.name for p in cfg.policies)}")
        t0 = time.perf_counter()
        out = run_demo(run, cfg, stages=list(stage) or None, policies=list(policy) or None, console=console)
        stages_t, head_t = summary_tables(run, out["timings"])
        console.print(stages_t)
        console.print(head_t)
        console.print(f"this invocation: {time.perf_counter() - t0:.0f} s")
        if out["report"]:
            console.print(f"report: [bold]{out['report']}[/]")

    @app.command("report")
    def report_cmd(run: Path = typer.Option(..., "--run", "-r", help="Run directory.")) -> None:
        """Write <run>/report/: index.html (self-contained), tables as CSV and Markdown, figures as PNG and SVG."""
        from eventsae.cli.options import build
        from eventsae.report import ReportConfig, build_report

        if not run.is_dir():  # nothing to report on, and nothing is written
            why = "it is a file" if run.exists() else "it does not exist"
            raise typer.BadParameter(f"{run} is not a run directory ({why})", param_hint=["--run"])
        meta = RunLayout(run).study_config
        fields = rundir.read_json(meta)["config"].get("report", {}) if meta.exists() else {}
        cfg = build(ReportConfig, fields, config_file=meta, file_option=None)
        typer.echo(str(build_report(run, cfg)))


