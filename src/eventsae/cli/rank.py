"""``eventsae codes`` and ``eventsae rank``: the rank stage's commands.

``codes`` encodes the recorded activations with a site's SAE; ``rank`` scores every alive feature against the
recurring events (codes computed first where they are missing). Heavy imports happen inside the commands.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from eventsae.cli.options import check_device
from eventsae.experiments.context import ensure_codes
from eventsae.layout import OVERLAP_MD, PHASE_RANKINGS_FILE, RANKINGS_FILE
from eventsae.ranking import DEFAULT_K, RANKINGS, RankOptions


def register(app: typer.Typer) -> None:
    app.command("codes")(codes_cmd)
    app.command("rank")(rank_cmd)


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


_CODES_DEVICE_HELP = ("Where the SAE encodes the activations: cuda, cpu or auto (default: auto, CUDA when there is "
                      "one); codes already computed are read, not encoded again.")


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
    check_device(device)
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
    device: Optional[str] = typer.Option(None, "--device", help=(
        "Where the SAE encodes the activations and the policy --attribution-rows re-runs loads: cuda, cpu or auto "
        "(default: auto, CUDA when there is one); codes already computed are read, not encoded again.")),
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
    check_device(device)
    codes = ensure_codes(run, site, agg, progress=progress, device=device)
    if attribution_rows > 0:
        from eventsae.experiments.context import recorded_config
        from eventsae.layout import RunLayout
        from eventsae.pipeline import site_attribution

        spec = policy or str(recorded_config(run).get("policy") or "")
        if not spec:
            raise typer.BadParameter("the run records no policy: name the one to re-run", param_hint="--policy")
        typer.echo(site_attribution(RunLayout(run), site, codes, policy=spec, rows=attribution_rows,
                                    token_kind=token_kind, seed=seed, device=device))
    out = rank(run, cfg, codes=codes, progress=progress)
    ranks = json.loads((out / RANKINGS_FILE).read_text())
    for name in RANKINGS:
        if name in ranks:  # an optional ranking (the attribution) is there only when it was computed
            typer.echo(f"{name:14s} {ranks[name]}")
    typer.echo((out / OVERLAP_MD).read_text())
    phased = json.loads((out / PHASE_RANKINGS_FILE).read_text())  # the event-aligned top-K per phase
    for p in phased["order"]:
        typer.echo(f"event_aligned@{p} {phased['phases'][p]['top_k']} ({phased['phases'][p]['n_clusters']} clusters)")
    if phased["skipped"]:
        typer.echo(f"phase-aware rankings skipped: {phased['skipped']}")
