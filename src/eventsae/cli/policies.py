"""``eventsae policy``: train, evaluate and list the built-in VLAs."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import typer

log = logging.getLogger(__name__)

policy_app = typer.Typer(help="Train, evaluate and list VLA policies.", no_args_is_help=True)


@policy_app.command("train")
def train_cmd(
    config: str = typer.Option(..., "--config", "-c", help="Train-config file (JSON/YAML) or built-in name: token-vla, flow-vla."),
    out: Path = typer.Option(..., "--out", "-o", help="Checkpoint folder to write."),
    steps: int = typer.Option(None, help="Override the number of optimiser steps."),
    demos_per_task: int = typer.Option(None, help="Override demonstrations per task."),
    eval_episodes: int = typer.Option(None, help="Held-out episodes per task for the success rates (0 = skip)."),
    demo_cache: Path = typer.Option(Path(".cache/eventsae/demos"), help="Folder caching collected demonstrations."),
) -> None:
    """Collect expert demonstrations, train a policy and measure its success rates."""
    from rich.progress import Progress

    from eventsae.cli.options import build, option_name, read_config_file
    from eventsae.policies.base import PolicyError
    from eventsae.policies.builtin.train import TrainConfig, train_and_evaluate, train_config_path

    try:
        path = train_config_path(config)
    except PolicyError as exc:
        raise typer.BadParameter(str(exc).removeprefix("--config: "), param_hint=["--config"]) from exc
    updates = {k: v for k, v in {"steps": steps, "demos_per_task": demos_per_task, "eval_episodes": eval_episodes}.items() if v is not None}
    # the file's fields with the options over them, every value checked before anything is collected or written
    cfg = build(TrainConfig, {**read_config_file(path, what="TrainConfig fields"), **updates},
                {k: option_name(k) for k in updates}, config_file=path)
    with Progress() as progress:
        metrics = train_and_evaluate(cfg, out, demo_cache=demo_cache, progress=progress)
    typer.echo(json.dumps({k: v for k, v in metrics.items() if k != "history"}, indent=2))


@policy_app.command("eval")
def eval_cmd(
    policy: str = typer.Option(..., "--policy", "-p", help="Built-in policy name, checkpoint folder, openvla:<folder> or lerobot:<folder-or-type>."),
    episodes: int = typer.Option(20, help="Held-out episodes per task.", min=1),
    suite: str = typer.Option(None, help="Suite (default: the policy's own)."),
    batch_size: int = typer.Option(10, help="Environments stepped together.", min=1),
    write: bool = typer.Option(False, help="Store the rates in the checkpoint's metrics.json."),
    episodes_from: str = typer.Option("policy", help="Which held-out episodes: policy (the policies' own evaluation), "
                                      "study (the closed-loop trials' baseline episodes) or hidden (episodes no stage "
                                      "uses, to check a calibration on episodes it was not chosen on)."),
    band: str = typer.Option(None, help="LO,HI: mark each task whose SR lies in [LO, HI] (fractions, e.g. 0.5,0.85); "
                             "exit 1 when one does not."),
    out: Path = typer.Option(None, help="Also write the metrics as JSON here."),
    device: str = typer.Option(None, "--device", help=(
        "Where a real VLA (openvla:, lerobot:) runs: cuda, cpu or auto (default: auto, CUDA when there is one).")),
) -> None:
    """Measure per-task success rates (95% Wilson intervals) and phase rates on held-out variations."""
    from rich.progress import Progress

    from eventsae.envs.suites import get_suite
    from eventsae.io import atomic_write_json
    from eventsae.policies.base import resolve_policy_path
    from eventsae.policies.evaluate import evaluate_policy, policies_markdown
    from eventsae.policies.resolve import policy_label, policy_suite, split_policy_spec

    if suite is not None:
        try:
            get_suite(suite)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint=["--suite"]) from exc
    from eventsae.policies.evaluate import EPISODE_SETS, in_band

    if episodes_from not in EPISODE_SETS:
        raise typer.BadParameter(f"{episodes_from!r} is not one of {', '.join(EPISODE_SETS)}", param_hint=["--episodes-from"])
    band_range = _parse_band(band)
    from eventsae.devices import open_policy_on, resolve_device

    try:
        resolve_device(device)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=["--device"]) from exc
    pol = open_policy_on(policy, device)
    tasks = get_suite(suite or policy_suite(pol))
    with Progress() as progress:
        bar = progress.add_task("evaluating", total=len(tasks) * episodes)
        done = {}

        def cb(task, n, total):
            done[task] = n
            progress.update(bar, completed=sum(done.values()), description=f"{task} {n}/{total}")

        metrics = evaluate_policy(pol, tasks, episodes, batch_size=batch_size, progress=cb, episodes_from=episodes_from)
    command = f"eventsae policy eval --policy {policy} --episodes {episodes} --episodes-from {episodes_from}"
    typer.echo(policies_markdown(policy_label(pol, policy), metrics, command, band=band_range))
    if out is not None:
        atomic_write_json(out, metrics)
    if write:
        family, target = split_policy_spec(policy)
        folder = resolve_policy_path(policy) if family is None else Path(target)
        old = json.loads((folder / "metrics.json").read_text()) if (folder / "metrics.json").exists() else {}
        old["eval"] = metrics
        atomic_write_json(folder / "metrics.json", old)
    if band_range is not None and not all(in_band(metrics, band_range).values()):
        raise typer.Exit(1)


def _parse_band(text: str | None) -> tuple[float, float] | None:
    """``LO,HI`` -> (lo, hi) with 0 <= lo <= hi <= 1; a BadParameter otherwise."""
    if text is None:
        return None
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"{text!r}: give two fractions LO,HI such as 0.5,0.85", param_hint=["--band"]) from None
    if not 0.0 <= lo <= hi <= 1.0:
        raise typer.BadParameter(f"{text!r}: need 0 <= LO <= HI <= 1", param_hint=["--band"])
    return lo, hi


@policy_app.command("list")
def list_cmd() -> None:
    """List the built-in policies with their measured mean success."""
    from eventsae.policies.base import ASSETS, builtin_policy_names

    for name in builtin_policy_names():
        m = ASSETS / name / "metrics.json"
        sr = json.loads(m.read_text()).get("eval", {}).get("mean_sr") if m.exists() else None
        typer.echo(f"{name}\t{'mean SR %.1f%%' % (100 * sr) if sr is not None else 'not evaluated'}")


def register(app: typer.Typer) -> None:
    app.add_typer(policy_app, name="policy")
