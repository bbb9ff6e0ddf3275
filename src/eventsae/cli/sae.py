"""``eventsae sae train`` and ``eventsae sae eval``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from eventsae.layout import RunLayout
from eventsae.sae.files import SAELENS_CFG

sae_app = typer.Typer(help="BatchTopK SAEs per hook site: train, evaluate.", no_args_is_help=True)


def load_config_file(path: Path | None) -> dict:
    """A YAML or JSON mapping of SAETrainConfig fields (empty without a file); a usage error naming a file that
    does not parse."""
    from eventsae.cli.options import read_config_file

    return read_config_file(path, what="SAE config fields")


def _sites(run: Path, sites: list[str] | None) -> list[str]:
    from eventsae.store import list_sites

    if sites:
        return sites
    found = list_sites(run)
    if not found:
        raise typer.BadParameter(f"{run} has no activation stores (run `eventsae record` first)", param_hint=["--run"])
    return found


@sae_app.command("train")
def train_cmd(
    run: Path = typer.Option(..., "--run", help="Run directory."),
    site: Optional[list[str]] = typer.Option(None, "--site", help="Hook site (repeatable; default: every recorded site)."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML/JSON file of SAE config fields."),
    steps: Optional[int] = typer.Option(None, "--steps"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size"),
    d_sae: Optional[int] = typer.Option(None, "--d-sae", help="Dictionary size m."),
    k: Optional[int] = typer.Option(None, "--k", help="Active budget (mean L0)."),
    lr: Optional[float] = typer.Option(None, "--lr"),
    token_kind: Optional[str] = typer.Option(None, "--token-kind", help="Train on rows of this token kind only."),
    preset: Optional[str] = typer.Option(None, "--preset", help="auto | openvla | pi05_backbone | pi05_expert"),
    aux_coef: Optional[float] = typer.Option(None, "--aux-coef", help="lambda_aux (0 switches AuxK off)."),
    seed: Optional[int] = typer.Option(None, "--seed"),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads."),
    device: Optional[str] = typer.Option(None, "--device", help=(
        "Where the SAE trains, calibrates its threshold and computes its diagnostics: cuda, cpu or auto (default: auto, "
        "CUDA when there is one); a checkpoint resumes on any device, and the device is not part of the SAE's "
        "identity.")),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Train (resume, or skip when complete) the BatchTopK SAE of each site."""
    from eventsae.cli.options import build, option_name
    from eventsae.devices import resolve_device
    from eventsae.sae.config import SAETrainConfig
    from eventsae.sae.training import train_site

    fields = load_config_file(config)
    overrides = {"steps": steps, "batch_size": batch_size, "d_sae": d_sae, "k": k, "lr": lr, "token_kind": token_kind,
                 "preset": preset, "aux_coef": aux_coef, "seed": seed, "threads": threads, "device": device}
    given = {key: v for key, v in overrides.items() if v is not None}
    fields.update(given)
    cfg = build(SAETrainConfig, fields, {key: option_name(key) for key in given}, config_file=config)
    try:
        resolve_device(cfg.device)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=["--device"]) from exc
    for s in _sites(run, site):
        diag = train_site(run, s, cfg, progress=progress)
        typer.echo(json.dumps({key: diag[key] for key in ("site", "d_in", "d_sae", "k", "fve", "alive_fraction", "l0_train",
                                                          "l0_inference", "dead_fraction")}))


@sae_app.command("eval")
def eval_cmd(
    run: Path = typer.Option(..., "--run", help="Run directory."),
    site: Optional[list[str]] = typer.Option(None, "--site", help="Hook site (repeatable; default: every trained site)."),
    device: str = typer.Option("cpu", "--device", help=(
        "Where the diagnostics are computed: cpu (default), cuda or auto (CUDA when there is one); the numbers are "
        "the same up to float rounding.")),
) -> None:
    """Recompute the diagnostics of trained SAEs (writes diagnostics.json) and print them."""
    from eventsae.devices import resolve_device
    from eventsae.sae.training import evaluate_site

    try:
        resolve_device(device)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=["--device"]) from exc

    sae_root = RunLayout(run).sae_root
    trained = sorted(p.name for p in sae_root.iterdir() if (p / SAELENS_CFG).exists()) if sae_root.is_dir() else []
    sites = site or trained
    if not sites:
        raise typer.BadParameter(f"{run} has no trained SAEs (run `eventsae sae train` first)", param_hint=["--run"])
    untrained = [s for s in sites if s not in trained]
    if untrained:
        raise typer.BadParameter(f"{untrained} have no trained SAE in {run} (trained: {', '.join(trained) or 'none'})",
                                 param_hint=["--site"])
    for s in sites:
        typer.echo(json.dumps(evaluate_site(run, s, device=device)))


def register(app: typer.Typer) -> None:
    app.add_typer(sae_app, name="sae")
