"""``eventsae sae train`` and ``eventsae sae eval``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from eventsae.layout import RunLayout

sae_app = typer.Typer(help="BatchTopK SAEs per hook site: train, evaluate.", no_args_is_help=True)


def load_config_file(path: Path | None) -> dict:
    """A YAML or JSON mapping of SAETrainConfig fields (empty without a file)."""
    if path is None:
        return {}
    text = Path(path).read_text()
    if Path(path).suffix.lower() in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    if not isinstance(data, dict):
        raise typer.BadParameter(f"{path} must hold a mapping of SAE config fields")
    return data


def _sites(run: Path, sites: list[str] | None) -> list[str]:
    from eventsae.store import list_sites

    if sites:
        return sites
    found = list_sites(run)
    if not found:
        raise typer.BadParameter(f"{run} has no activation stores (run `eventsae record` first)")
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
    progress: bool = typer.Option(True, "--progress/--no-progress"),
) -> None:
    """Train (resume, or skip when complete) the BatchTopK SAE of each site."""
    from eventsae.sae.config import SAETrainConfig
    from eventsae.sae.training import train_site

    fields = load_config_file(config)
    overrides = {"steps": steps, "batch_size": batch_size, "d_sae": d_sae, "k": k, "lr": lr, "token_kind": token_kind,
                 "preset": preset, "aux_coef": aux_coef, "seed": seed, "threads": threads}
    fields.update({key: v for key, v in overrides.items() if v is not None})
    cfg = SAETrainConfig(**fields)
    for s in _sites(run, site):
        diag = train_site(run, s, cfg, progress=progress)
        typer.echo(json.dumps({key: diag[key] for key in ("site", "d_in", "d_sae", "k", "fve", "alive_fraction", "l0_train",
                                                          "l0_inference", "dead_fraction")}))


@sae_app.command("eval")
def eval_cmd(
    run: Path = typer.Option(..., "--run", help="Run directory."),
    site: Optional[list[str]] = typer.Option(None, "--site", help="Hook site (repeatable; default: every trained site)."),
) -> None:
    """Recompute the diagnostics of trained SAEs (writes diagnostics.json) and print them."""
    from eventsae.sae.training import evaluate_site

    sites = site
    sae_root = RunLayout(run).sae_root
    if not sites and sae_root.exists():
        sites = sorted(p.name for p in sae_root.iterdir() if (p / "cfg.json").exists())
    if not sites:
        raise typer.BadParameter(f"{run} has no trained SAEs (run `eventsae sae train` first)")
    for s in sites:
        typer.echo(json.dumps(evaluate_site(run, s)))


def register(app: typer.Typer) -> None:
    app.add_typer(sae_app, name="sae")
