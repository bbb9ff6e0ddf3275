"""``eventsae serve`` (the policy server) and ``eventsae intervene`` (its control messages)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer

API_KEY_ENV = "EVENTSAE_API_KEY"


def _read_key(key_file: Path | None, option: str) -> str | None:
    """The API key from ``key_file`` or, without one, from $EVENTSAE_API_KEY (never from the command line, where
    other users of the machine could read it)."""
    if key_file is not None:
        try:
            key = key_file.read_text().strip()
        except OSError as exc:
            raise typer.BadParameter(f"cannot read {key_file}: {exc.strerror or exc}", param_hint=[option]) from exc
        if not key:
            raise typer.BadParameter(f"{key_file} is empty", param_hint=[option])
        return key
    return os.environ.get(API_KEY_ENV) or None


def _floats(text: str | None, option: str) -> float | list[float] | None:
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise typer.BadParameter(f"expected a number or comma-separated numbers, got {text!r}",
                                 param_hint=[option]) from exc
    return vals[0] if len(vals) == 1 else vals


def register(app: typer.Typer) -> None:  # long: two commands, each with its options declared inline as typer needs
    @app.command("serve")
    def serve_cmd(
        policy: str = typer.Option("token-vla", "--policy", help="Built-in policy name, checkpoint folder, openvla:<folder> or lerobot:<folder-or-type>."),
        device: Optional[str] = typer.Option(None, "--device", help=(
            "Where a real VLA loads: cuda, cpu or auto (default: auto, CUDA when there is one); the --sae SAEs, their "
            "edits and the --monitor run on the policy's device. The built-in policies run on the CPU.")),
        run: Path = typer.Option(..., "--run", "-r", help="Run directory for the per-step logs (rollouts/, serve/)."),
        sae: list[Path] = typer.Option([], "--sae", help="SAE folder, e.g. RUN/sae/SITE (repeatable, one per site)."),
        host: str = typer.Option("127.0.0.1", help="Address to listen on; anything but loopback needs an API key."),
        port: int = typer.Option(8000, help="Port (0: any free port)."),
        grpc_port: Optional[int] = typer.Option(None, "--grpc-port", help=(
            "Also serve LeRobot's async-inference gRPC service (its RobotClient) on this port of --host "
            "(0: any free port; docs/serve.md).")),
        lerobot_fps: float = typer.Option(30.0, "--lerobot-fps", help=(
            "The gRPC endpoint's control rate: chunk timestamps step by 1/fps (LeRobot's --fps).")),
        api_key_file: Optional[Path] = typer.Option(None, "--api-key-file", help=(
            f"File holding the API key every connection must send (default: ${API_KEY_ENV}; without either, "
            "a key for control messages is generated into RUN/serve/api_key).")),
        rho_max: Optional[float] = typer.Option(None, "--rho-max", help="Bound on ||x'-x||/||x|| of an edit (default 0.5)."),
        edit_bound: Optional[str] = typer.Option(None, "--edit-bound", help="refuse | clip an edit over --rho-max "
                                                                           "(default refuse)."),
        action_low: Optional[str] = typer.Option(None, "--action-low", help="Lower action limit(s), comma-separated "
                                                                           "(default -1)."),
        action_high: Optional[str] = typer.Option(None, "--action-high", help="Upper action limit(s) (default 1)."),
        max_delta: Optional[str] = typer.Option(None, "--max-delta", help="Largest per-step action change(s) (default 1)."),
        deadline_ms: Optional[float] = typer.Option(None, "--deadline-ms", help="Answer deadline per request (default 1000)."),
        edit_switch: str = typer.Option("blend", "--edit-switch", help=(
            "How a switched intervention reaches an arm executing a chunk: blend (default; from the previous "
            "intervention's actions to the new one's within half the per-step change limit), boundary (at the end "
            "of the chunk being executed) or immediate (docs/serve.md).")),
        edit_blend_steps: int = typer.Option(4, "--edit-blend-steps", help="Executed steps a blend takes at least."),
        monitor: Optional[Path] = typer.Option(None, "--monitor", help=(
            "Failure monitor folder (eventsae monitor train: RUN/monitor/SITE) scored on every request; its site's "
            "SAE must be a --sae.")),
        monitor_action: str = typer.Option("log", "--monitor-action", help=(
            "When the monitor fires: log, hold (error frame: the arm holds) or edit-off (switch the edit off).")),
        max_batch: int = typer.Option(8, help="Requests batched into one forward at most."),
        batch_window_ms: float = typer.Option(2.0, help="How long a batch waits for more requests (while other connections that send observations are open)."),
        max_frame_mb: float = typer.Option(16.0, help="Largest frame accepted (MiB)."),
        max_connections: int = typer.Option(16, help="Connections open at once at most."),
        max_connections_per_client: int = typer.Option(16, help="Connections open at once from one address at most."),
        idle_timeout_s: float = typer.Option(300.0, help="Close a connection that sends no frame for this long (s)."),
        evict_idle_s: float = typer.Option(5.0, help="At a connection limit, close the connection idle longest if "
                                                     "idle this long (s), to admit a new one."),
        max_episode_mb: float = typer.Option(64.0, help="Cut an open episode that keeps more than this (MiB)."),
        threads: int = typer.Option(1, help="torch threads of the inference worker."),
        inputs: str = typer.Option("eventsae", "--inputs", help=(
            "The clients' observation keys: eventsae (the server's own), or libero, droid, aloha (those of openpi's "
            "example clients; docs/serve.md).")),
        default_prompt: Optional[str] = typer.Option(None, "--default-prompt", help=(
            "Instruction for observations that carry none (openpi's ALOHA client sends none).")),
        episode_gap_s: float = typer.Option(0.0, "--episode-gap-s", help=(
            "A request without 'step' this long after the previous answer starts a new episode (0: never).")),
        episode_jump: float = typer.Option(0.0, "--episode-jump", help=(
            "A request without 'step' whose end-effector position is more than this many metres from where the last "
            "chunk could have taken the arm starts a new episode (0: never); for clients whose reset() sends nothing.")),
        action_path_scale: float = typer.Option(0.01, "--action-path-scale", help=(
            "Metres per unit of the actions' delta xyz, for positions the client did not send (0: leave them NaN).")),
    ) -> None:
        """Serve a policy over the openpi websocket protocol, with live interventions and a safety governor."""
        from eventsae.cli.options import ConfigFields, check_device, choice
        from eventsae.serve.config import ServeConfig
        from eventsae.serve.inputs import INPUT_MAPS
        from eventsae.serve.monitor import MONITOR_ACTIONS
        from eventsae.serve.server import serve_forever
        from eventsae.serve.switch import SWITCH_MODES

        choice(inputs, INPUT_MAPS, "--inputs")
        choice(edit_switch, SWITCH_MODES, "--edit-switch")
        choice(monitor_action, MONITOR_ACTIONS, "--monitor-action")
        check_device(device)

        fields = ConfigFields()
        for dotted, value, option in (
                ("policy", policy, "--policy"), ("device", None if device is None else device.strip().lower(), "--device"),
                ("run", str(run), "--run"), ("saes", [str(p) for p in sae], "--sae"),
                ("host", host, "--host"), ("port", port, "--port"), ("grpc_port", grpc_port, "--grpc-port"),
                ("lerobot_fps", lerobot_fps, "--lerobot-fps"),
                ("api_key", _read_key(api_key_file, "--api-key-file"), "--api-key-file"),
                ("max_batch", max_batch, "--max-batch"), ("batch_window_ms", batch_window_ms, "--batch-window-ms"),
                ("max_frame_bytes", int(max_frame_mb * 1024 * 1024), "--max-frame-mb"), ("threads", threads, "--threads"),
                ("max_connections", max_connections, "--max-connections"),
                ("max_connections_per_client", max_connections_per_client, "--max-connections-per-client"),
                ("idle_timeout_s", idle_timeout_s, "--idle-timeout-s"), ("evict_idle_s", evict_idle_s, "--evict-idle-s"),
                ("max_episode_mb", max_episode_mb, "--max-episode-mb"), ("inputs", inputs, "--inputs"),
                ("default_prompt", default_prompt, "--default-prompt"), ("episode_gap_s", episode_gap_s, "--episode-gap-s"),
                ("episode_jump_m", episode_jump, "--episode-jump"),
                ("action_path_scale", action_path_scale, "--action-path-scale"),
                ("edit_switch", edit_switch, "--edit-switch"), ("edit_blend_steps", edit_blend_steps, "--edit-blend-steps"),
                ("monitor", None if monitor is None else str(monitor), "--monitor"),
                ("monitor_action", monitor_action, "--monitor-action"),
                ("governor.rho_max", rho_max, "--rho-max"), ("governor.edit_bound", edit_bound, "--edit-bound"),
                ("governor.action_low", _floats(action_low, "--action-low"), "--action-low"),
                ("governor.action_high", _floats(action_high, "--action-high"), "--action-high"),
                ("governor.max_delta", _floats(max_delta, "--max-delta"), "--max-delta"),
                ("governor.deadline_s", None if deadline_ms is None else deadline_ms / 1000, "--deadline-ms")):
            fields.set(dotted, value, option)
        cfg = fields.build(ServeConfig)

        def ready(server) -> None:
            host_, port_ = server.address[:2]
            typer.echo(f"serving {server.metadata()['policy']} on ws://{host_}:{port_} (logs in {run})")
            if server.grpc is not None:
                typer.echo(f"LeRobot async inference (gRPC) on {host_}:{server.grpc.port}")
            if server.key_file is not None:
                typer.echo(f"control messages need the key in {server.key_file}")

        serve_forever(cfg, on_ready=ready)

    @app.command("intervene")
    def intervene_cmd(
        url: str = typer.Option("ws://127.0.0.1:8000", help="The server's address."),
        api_key_file: Optional[Path] = typer.Option(None, "--api-key-file", help=(
            f"File holding the API key (e.g. RUN/serve/api_key; default: ${API_KEY_ENV}).")),
        site: Optional[str] = typer.Option(None, help="Hook site of a --sae the server loaded."),
        features: Optional[str] = typer.Option(None, help="Comma-separated SAE feature indices."),
        alpha: float = typer.Option(0.0, help="latent: z'_S = alpha z_S (0: zero-out); steer: steering strength."),
        mode: str = typer.Option("latent", help="latent | steer."),
        token_kind: Optional[str] = typer.Option(None, "--token-kind", help="Edit only this token set."),
        shadow: bool = typer.Option(False, "--shadow", help="Compute the edit beside the unedited chunk, return the "
                                                            "unedited, log the difference."),
        off: bool = typer.Option(False, "--off", help="Switch the current edit off."),
        status: bool = typer.Option(False, "--status", help="Print the current intervention."),
    ) -> None:
        """Switch a running server's intervention (reaches the arm as its --edit-switch says) and print its new id."""
        from eventsae.serve.control import send_control

        if sum([off, status, site is not None]) != 1:
            raise typer.BadParameter("give exactly one of --site (with --features), --off or --status",
                                     param_hint=["--site"])
        if off or status:
            message: dict = {"op": "off" if off else "status"}
        else:
            if not features:
                raise typer.BadParameter("--site needs --features", param_hint=["--features"])
            try:
                feats = [int(f) for f in features.split(",")]
            except ValueError as exc:
                raise typer.BadParameter(f"not integers: {features!r}", param_hint=["--features"]) from exc
            message = {"op": "set", "site": site, "features": feats, "alpha": alpha, "mode": mode,
                       "token_kind": token_kind, "shadow": shadow}
        reply = send_control(url, message, api_key=_read_key(api_key_file, "--api-key-file"))
        typer.echo(json.dumps(reply, default=str))
