"""``eventsae demos``: scripted-expert demonstrations."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """``eventsae demos collect`` and ``eventsae demos expert-stats``."""
    demos_app = typer.Typer(help="Scripted-expert demonstrations.", no_args_is_help=True)

    @demos_app.command("collect")
    def collect_cmd(
        out: Path = typer.Argument(..., help="Output .npz file"),
        suite: str = typer.Option("default", help="Task suite"),
        episodes: int = typer.Option(40, help="Episodes per task (training variations 0..episodes-1)"),
        noise_std: float = typer.Option(0.3, help="Std of the Gaussian noise added to executed actions"),
        clean_fraction: float = typer.Option(0.25, help="Fraction of noise-free episodes"),
        image_size: int = typer.Option(64),
        seed: int = typer.Option(0, help="Episode seeds are seed + k"),
        cache: Path | None = typer.Option(None, help="Cache folder for per-task demo files"),
    ) -> None:
        from rich.progress import Progress

        from eventsae.cli.options import build
        from eventsae.policies.expert_demos import ExpertDemoConfig, suite_demos

        cfg = build(ExpertDemoConfig, {"suite": suite, "episodes": episodes, "noise_std": noise_std,
                                       "clean_fraction": clean_fraction, "image_size": image_size, "seed": seed})
        with Progress() as bar:
            job = bar.add_task("demos", total=cfg.episodes * len(cfg.task_list()))
            demos = suite_demos(cfg, cache, progress=lambda k: bar.advance(job, k))
        demos.save(out)
        typer.echo(f"{demos.n_episodes} episodes, {demos.n_steps} steps, "
                   f"success {demos.episode_success.mean():.1%} -> {out}")

    @demos_app.command("expert-stats")
    def stats_cmd(
        suite: str = typer.Option("default", help="Task suite"),
        episodes: int = typer.Option(100, help="Held-out variations per task", min=1),
        max_steps: int = typer.Option(500, help="Step limit while measuring", min=1),
    ) -> None:
        from eventsae.envs.suites import EVAL_VARIATIONS, get_suite, max_steps_for, task_spec
        from eventsae.policies.expert_demos import expert_stats

        try:
            tasks = get_suite(suite)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint=["--suite"]) from exc

        typer.echo("| task | expert success | steps to success: median | p95 | max | rule 1.5x max | max_steps |")
        typer.echo("|---|---|---|---|---|---|---|")
        for task in tasks:
            s = expert_stats(task, EVAL_VARIATIONS[:episodes], max_steps=max_steps).summary()
            rule = max_steps_for(s["steps_max"]) if s["successes"] else "-"
            typer.echo(f"| {task} | {s['successes']}/{s['episodes']} | {s['steps_median']:.0f} | "
                       f"{s['steps_p95']:.0f} | {s['steps_max']} | {rule} | {task_spec(task).max_steps} |")

    app.add_typer(demos_app, name="demos")
