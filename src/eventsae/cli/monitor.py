"""``eventsae monitor train``: a site's per-step failure monitor on a run's SAE codes (``eventsae.monitor``)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

monitor_app = typer.Typer(help="Per-step failure monitors on a site's SAE codes: train.", no_args_is_help=True)


@monitor_app.command("train")
def train_cmd(
    run: Path = typer.Option(..., "--run", "-r", help="Run directory with rollouts, activations and the site's SAE."),
    site: str = typer.Option(..., "--site", "-s", help="Hook site whose SAE codes the monitor reads."),
    false_alarm: float = typer.Option(0.05, "--false-alarm", help=(
        "Target rate of steps of successful episodes on which it fires (split conformal).")),
    calibrate: str = typer.Option("episode", "--calibrate", help=(
        "What --false-alarm counts: successful episodes with an alarm at some step (episode) or their steps (step).")),
    aggregation: str = typer.Option("kind_mean:action", "--aggregation", help="Token aggregation of the codes."),
    C: float = typer.Option(1.0, "--C", help="Inverse L2 strength of the logistic regressions."),
    seed: int = typer.Option(0, "--seed", help="Seed of the episode split."),
    calibration: float = typer.Option(0.25, "--calibration", help="Share of episodes calibrating the threshold."),
    test: float = typer.Option(0.25, "--test", help="Share of episodes held out for the metrics."),
    tasks: Optional[str] = typer.Option(None, "--tasks", help="Comma-separated tasks whose episodes are used "
                                                              "(default: all)."),
    device: Optional[str] = typer.Option(None, "--device", help=(
        "Where the SAE encodes the codes not yet computed: cuda, cpu or auto (default: auto, CUDA when there is one); "
        "codes already computed are read.")),
) -> None:
    """Fit the monitor into RUN/monitor/SITE and print its held-out metrics against the raw-activation and App. L
    probes."""
    from eventsae.cli.options import ConfigFields, check_device
    from eventsae.monitor.stage import MonitorConfig, train_monitor

    fields = ConfigFields()
    for dotted, value, option in (("site", site, "--site"), ("false_alarm", false_alarm, "--false-alarm"),
                                  ("calibrate", calibrate, "--calibrate"),
                                  ("aggregation", aggregation, "--aggregation"), ("C", C, "--C"),
                                  ("seed", seed, "--seed"), ("calibration", calibration, "--calibration"),
                                  ("test", test, "--test"),
                                  ("tasks", None if tasks is None else tasks.split(","), "--tasks")):
        fields.set(dotted, value, option)
    cfg = fields.build(MonitorConfig)
    check_device(device)
    out = train_monitor(run, cfg, device=device)
    typer.echo((out / "metrics.md").read_text())
    typer.echo(f"monitor written to {out} (serve it with: eventsae serve --monitor {out} --sae RUN/sae/{site})")


def register(app: typer.Typer) -> None:
    app.add_typer(monitor_app, name="monitor")
