"""The configs of ``eventsae serve``: the server and its safety governor (checked before anything binds)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator

# The paper measured decoder steering at rho = ||alpha d_i|| / ||x|| = 1.54 destroying the policy (App. steering
# safety diagnostics); the default bound sits well below it.
DEFAULT_RHO_MAX = 0.5
# In a blend, the edit's share of the per-step change limit: the blend term moves an action by at most this fraction
# of max_delta per step, so that a policy whose own chunks move at most (1 - BLEND_SHARE) * max_delta per step keeps
# within the limit through a switch (eventsae.serve.switch).
BLEND_SHARE = 0.5
MAX_FRAME_BYTES = 16 * 1024 * 1024


class GovernorConfig(BaseModel):
    """The safety governor: always on; these are its bounds."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    rho_max: float = Field(default=DEFAULT_RHO_MAX, gt=0, description=(
        "bound on an edit's relative update ||x' - x|| / ||x|| at the site, per token"))
    edit_bound: Literal["refuse", "clip"] = Field(default="refuse", description=(
        "refuse: a chunk whose edit exceeds rho_max anywhere is computed unedited; clip: scale each token's update "
        "down to rho_max"))
    action_low: float | list[float] = Field(default=-1.0, description="lower action limit (one value, or one per dimension)")
    action_high: float | list[float] = Field(default=1.0, description="upper action limit (one value, or one per dimension)")
    max_delta: float | list[float] = Field(default=1.0, description=(
        "largest change of an action dimension from one step to the next (within a chunk, and from where the arm is "
        "in the last chunk it was sent, across errors, deadlines, episodes, reconnects and restarts)"))
    deadline_s: float = Field(default=1.0, gt=0, description="a request not answered within this many seconds gets an error")

    @field_validator("max_delta")
    @classmethod
    def _positive(cls, v: float | list[float]) -> float | list[float]:
        if any(x <= 0 for x in (v if isinstance(v, list) else [v])):
            raise ValueError("max_delta must be positive")
        return v


class ServeConfig(BaseModel):
    """What ``eventsae serve`` serves, where, and under which limits."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    policy: str = Field(default="token-vla", description="built-in policy name or checkpoint folder")
    device: str | None = Field(default=None, pattern=r"^(auto|cpu|cuda(:\d+)?)$", description=(
        "where a real VLA loads (cuda, cuda:<i>, cpu; None or auto: CUDA when torch sees one); the served SAEs, their "
        "edits and the monitor run on the policy's device. Built-ins run on the CPU"))
    run: Path = Field(description="run directory the per-step logs go to")
    saes: list[Path] = Field(default_factory=list, description="SAE folders (e.g. RUN/sae/SITE), one per site")
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535, description="0: any free port")
    grpc_port: int | None = Field(default=None, ge=0, le=65535, description=(
        "also serve LeRobot's async-inference gRPC service (transport.AsyncInference) on this port of the same host "
        "(0: any free port; None: not)"))
    lerobot_fps: float = Field(default=30.0, gt=0, le=10_000, description=(
        "the gRPC endpoint's control rate: an action chunk's timestamps are the observation's plus i / lerobot_fps "
        "(LeRobot's policy server's fps)"))
    lerobot_obs_wait_s: float = Field(default=2.0, gt=0, le=60, description=(
        "GetActions waits this long for an observation before it answers an empty message (LeRobot's "
        "obs_queue_timeout)"))
    api_key: SecretStr | None = Field(default=None, exclude=True, description=(
        "required on every connection when given (and to bind anything but loopback)"))
    max_frame_bytes: int = Field(default=MAX_FRAME_BYTES, gt=0, le=1 << 30)
    max_connections: int = Field(default=16, gt=0, le=1024, description="connections open at once at most")
    max_connections_per_client: int = Field(default=16, gt=0, le=1024, description=(
        "connections open at once from one peer address at most (on loopback every client is one address)"))
    idle_timeout_s: float = Field(default=300.0, gt=0, le=86_400, description=(
        "a connection that sends no frame for this long is closed (pings do not count)"))
    evict_idle_s: float = Field(default=5.0, gt=0, le=86_400, description=(
        "when a connection limit is reached, the connection idle longest (at least this long; connections without "
        "the API key first) is closed to admit the new one, so that idle sockets cannot lock a robot out"))
    max_episode_mb: float = Field(default=64.0, gt=0, le=4096, description=(
        "an open episode keeps at most about this much (images included) before it is cut, one per connection"))
    max_batch: int = Field(default=8, gt=0, description="requests run in one forward pass at most")
    batch_window_ms: float = Field(default=2.0, ge=0, le=1000, description=(
        "how long the first request of a batch waits for others to arrive (only while other connections that send "
        "observations are open)"))
    # One thread: on 2 shared cores, two OpenMP threads stalled forwards of the built-ins for up to a second when
    # another process took a core (docs/benchmarks.md, `eventsae serve`).
    threads: int = Field(default=1, gt=0, description="torch threads of the inference worker")
    governor: GovernorConfig = Field(default_factory=GovernorConfig)
    inputs: Literal["eventsae", "libero", "droid", "aloha"] = Field(default="eventsae", description=(
        "the clients' observation keys and state layout: the server's own, or those of openpi's LIBERO, DROID or "
        "ALOHA example clients (eventsae.serve.inputs)"))
    default_prompt: str | None = Field(default=None, min_length=1, max_length=1000, description=(
        "the instruction of observations that carry none (openpi's ALOHA client sends none)"))
    episode_gap_s: float = Field(default=0.0, ge=0, le=86_400, description=(
        "a request without 'step' that comes this long after its connection's previous answer starts a new "
        "episode (0: never); for clients whose reset() sends nothing, such as openpi's"))
    episode_jump_m: float = Field(default=0.0, ge=0, le=10, description=(
        "a request without 'step' whose end-effector position is farther than this (metres) from every position "
        "the arm could have reached by executing 1 to all of the last chunk's actions (integrated with "
        "action_path_scale; the last observed position when that is 0) starts a new episode (0: never); for "
        "clients whose reset() sends nothing, such as openpi's: a reset moves the arm back to its start"))
    edit_switch: Literal["blend", "boundary", "immediate"] = Field(default="blend", description=(
        "how an intervention switched on, changed or off reaches an arm that is executing a chunk: blend (from the "
        "actions under the previous intervention to those under the new one, at most 1/edit_blend_steps and at most "
        "half the per-step change limit per step, across chunks if need be), boundary (the chunk being executed runs "
        "to its end under the previous intervention, the new one takes over where it ends), immediate (the new one "
        "from the next chunk computed, leftover actions replaced; the governor then limits any jump)"))
    edit_blend_steps: int = Field(default=4, ge=1, le=1024, description=(
        "a blend takes at least this many executed steps (more where the edit changes the actions by more than "
        "half the per-step change limit times this)"))
    monitor: Path | None = Field(default=None, description=(
        "a failure monitor folder (eventsae monitor train: RUN/monitor/SITE) scored on every request; its site's SAE "
        "must be among saes"))
    monitor_action: Literal["log", "hold", "edit-off"] = Field(default="log", description=(
        "when the monitor fires: log only; hold (answer an error frame, the arm holds, while it fires); edit-off "
        "(switch the intervention off, as --edit-switch says)"))
    action_path_scale: float = Field(default=0.01, ge=0, le=1, description=(
        "metres of end-effector motion per unit of the actions' first three (delta xyz) dimensions; steps whose "
        "position the client did not send get the position integrated from the chunk's actions (0: left NaN)"))

    @field_validator("max_connections_per_client")
    @classmethod
    def _per_client(cls, v: int, info) -> int:
        total = info.data.get("max_connections")
        if total is not None and v > total:
            raise ValueError(f"max_connections_per_client ({v}) above max_connections ({total})")
        return v

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        if not v or any(c.isspace() for c in v):
            raise ValueError(f"not a host address: {v!r}")
        return v


__all__ = ["GovernorConfig", "ServeConfig", "DEFAULT_RHO_MAX", "MAX_FRAME_BYTES", "BLEND_SHARE"]
