"""``eventsae record``."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("record")
    def record_cmd(
        run: Path = typer.Option(..., "--run", "-r", help="Run directory."),
        policy: str = typer.Option("token-vla", help="Built-in policy name, checkpoint folder, openvla:<folder> or lerobot:<folder-or-type>."),
        world: str = typer.Option("metaworld", help=(
            "Simulated world: metaworld, libero (the libero extra), or another row of eventsae.envs.worlds.")),
        suite: str = typer.Option(None, help=(
            "Task suite (default: the policy's own; a built-in's is the suite it was trained on): phase, default or "
            "mt10 (metaworld); libero_spatial, libero_object, libero_goal or libero_10 (libero).")),
        tasks: str = typer.Option(None, help="Comma-separated subset of the suite's tasks."),
        episodes: int = typer.Option(10, "--episodes", "-n", help="Episodes per task."),
        site: list[str] = typer.Option([], "--site", "-s", help="Hook site to capture (repeatable); see `eventsae sites`."),
        token_kind: list[str] = typer.Option([], "--token-kind", help="Store only rows of these token sets (repeatable): image, text, state, action, pad, predicts_action."),
        dtype: str = typer.Option("float16", help="Activation dtype on disk: float16 or float32."),
        batch_size: int = typer.Option(10, help="Environments stepped together."),
        seed: int = typer.Option(0, help="Seed of the episode plan."),
        max_steps: int = typer.Option(None, "--max-steps", help="Cap on episode length (default: the task's).",
                                      min=1),
        device: str = typer.Option(None, "--device", help=(
            "Where a real VLA (openvla:, lerobot:) runs: cuda, cpu or auto (default: auto, CUDA when there is one).")),
    ) -> None:
        """Run episodes with a policy and record rollouts and per-token activations."""
        from rich.progress import Progress

        from eventsae.cli.options import build
        from eventsae.recording import RecordConfig, record

        # RecordConfig checks every value (and the tasks against the suite) before anything is written
        cfg = build(RecordConfig, {"policy": policy, "world": world, "suite": suite, "tasks": tasks.split(",") if tasks else None,
                                   "episodes_per_task": episodes, "sites": list(site),
                                   "token_kinds": list(token_kind) or None, "activation_dtype": dtype,
                                   "batch_size": batch_size, "seed": seed, "max_steps": max_steps, "device": device},
                    {"episodes_per_task": "--episodes", "sites": "--site", "token_kinds": "--token-kind",
                     "activation_dtype": "--dtype", "max_steps": "--max-steps", "device": "--device"})
        with Progress() as prog:
            bar = prog.add_task("recording", total=None)

            def cb(done, total, task):
                prog.update(bar, completed=done, total=total, description=f"recording {task}")

            summary = record(run, cfg, progress=cb)
        typer.echo(f"recorded {summary['episodes']} episodes into {run} ({summary['new_episodes']} new)")

    @app.command("sites")
    def sites_cmd(policy: str = typer.Option("token-vla", help="Built-in policy name, checkpoint folder, openvla:<folder> or lerobot:<folder-or-type>."),
                  device: str = typer.Option(None, "--device", help="Where a real VLA loads: cuda, cpu or auto (default).")
                  ) -> None:
        """List a policy's hook sites with their dimensions."""
        from eventsae.devices import open_policy_on, resolve_device

        try:
            resolve_device(device)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint=["--device"]) from exc
        pol = open_policy_on(policy, device)
        for s in pol.sites():
            typer.echo(f"{s}\td={pol.site_dim(s)}\t{pol.site_module_path(s)}")
