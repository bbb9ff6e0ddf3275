"""The safety governor of ``eventsae serve``: bounds on edits and on actions, and the fail-closed checks.

* :class:`EditGovernor` wraps an intervention (a :func:`eventsae.sites.patch` callable). Per batch row and token it
  measures the relative update rho = ||x' - x|| / ||x|| (as :mod:`eventsae.interventions` records it) and, above
  ``rho_max``, either refuses the edit for that row (``refuse``: the row's chunk is then computed unedited) or
  scales the token's update down to ``rho_max`` (``clip``). A row whose hidden state or edited hidden state holds
  NaN or Inf passes through unedited and is flagged (the engine then fails closed for it).
* :class:`ActionGovernor` bounds a chunk to the action limits and limits each dimension's change per step, within
  the chunk and from the arm's position.
* :class:`Arms` keeps, per arm, the last chunk actually sent to it, so that the position a new chunk starts from is
  the one the arm is at, whatever happened since: a request that got an error or missed its deadline (the arm
  holds), a new episode, a closed and reopened connection. The arm is at action k - 1 of its last chunk when the
  next request of the same motion (the same connection and client episode key, no ``end_episode`` between) comes
  k steps after it (before the chunk, k = 0, at the position it was sent from); at a new episode, after
  ``end_episode`` or on another connection it is at the chunk's last action (a client runs a chunk to its end, as
  openpi's ``ActionChunkBroker`` does, before it moves on). The first chunk an arm ever gets starts free.

  Which arm a connection drives: the one its observations name (key ``robot``), or, naming none, the server's
  default arm, so that one robot reconnecting keeps its arm; a second connection naming none while another open
  connection holds the default arm gets an arm of its own (several clients at once are several robots), which
  starts from the default arm's last action (a robot whose old connection is not yet seen closed, after a network
  drop, still ramps from where it was). One open connection drives an arm at a time: another connection naming
  an arm in use is refused, so that no other client (on loopback, any local process) can pull a robot's actions
  towards its own through the change limit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from eventsae import devices
from eventsae.serve.config import GovernorConfig
from eventsae.sites import ForwardInfo, Intervention


@dataclass
class RowEditReport:
    """What the governor saw of one batch row's edit over one chunk (all firings of the site)."""

    max_rho: float = 0.0
    refused: bool = False
    clipped_tokens: int = 0
    nonfinite: bool = False
    firings: int = 0


@dataclass
class EditGovernor:
    """``inner`` under the bound ``rho_max``: call it like the intervention it wraps (see the module docstring)."""

    inner: Intervention
    rho_max: float
    mode: str = "refuse"
    rows: dict[int, RowEditReport] = field(default_factory=dict)

    def report(self, row: int) -> RowEditReport:
        return self.rows.setdefault(int(row), RowEditReport())

    def __call__(self, hidden: torch.Tensor, info: ForwardInfo) -> torch.Tensor:
        with torch.no_grad():
            new = self.inner(hidden, info)
            slots = [int(s) for s in (info.batch_slots if info.batch_slots is not None else range(hidden.shape[0]))]
            for s in slots:
                self.report(s).firings += 1
            if new is hidden:
                return hidden
            x = hidden.float()
            dx = new.float() - x
            bad = ~(torch.isfinite(x).flatten(1).all(1) & torch.isfinite(dx).flatten(1).all(1))  # [B]
            rho = dx.norm(dim=-1) / x.norm(dim=-1).clamp_min(1e-12)  # [B, S]
            rho = torch.where(bad[:, None], torch.zeros_like(rho), rho)
            over = rho > self.rho_max  # [B, S]
            keep = devices.to_device(torch.ones(hidden.shape[0], dtype=torch.bool), devices.device_of(hidden))
            for i, s in enumerate(slots):
                rep = self.report(s)
                rep.max_rho = max(rep.max_rho, float(rho[i].max()) if rho.shape[1] else 0.0)
                if bool(bad[i]):
                    rep.nonfinite = True
                    keep[i] = False
                elif bool(over[i].any()):
                    if self.mode == "refuse":
                        rep.refused = True
                        keep[i] = False
                    else:
                        rep.clipped_tokens += int(over[i].sum())
            if self.mode == "clip":
                scale = torch.where(over, self.rho_max / rho.clamp_min(1e-12), torch.ones_like(rho))
                dx = dx * scale[..., None]
            dx = torch.where(keep[:, None, None], dx, torch.zeros_like(dx))
            out = (x + dx).to(hidden.dtype)
            # rows left unedited are bit-identical to the unedited hidden state
            return torch.where(keep[:, None, None], out, hidden)


@dataclass
class ActionReport:
    limited: int = 0  # action values moved into [low, high]
    rate_limited: int = 0  # action values whose step change was cut to max_delta


class ActionGovernor:
    """Action limits and per-step change limits for chunks of ``action_dim`` actions."""

    def __init__(self, cfg: GovernorConfig, action_dim: int):
        def per_dim(v: float | list[float], name: str) -> np.ndarray:
            arr = np.broadcast_to(np.asarray(v, np.float64), (action_dim,)) if not isinstance(v, list) or len(v) in (
                1, action_dim) else None
            if arr is None:
                raise ValueError(f"governor {name}: {len(v)} values for {action_dim} action dimensions")  # type: ignore[arg-type]
            return np.array(arr, np.float64)

        self.low = per_dim(cfg.action_low, "action_low")
        self.high = per_dim(cfg.action_high, "action_high")
        self.max_delta = per_dim(cfg.max_delta, "max_delta")
        if (self.low >= self.high).any():
            raise ValueError(f"governor action limits: every low must be below its high (low {self.low.tolist()}, "
                             f"high {self.high.tolist()})")

    def describe(self) -> dict:
        return {"action_low": self.low.tolist(), "action_high": self.high.tolist(), "max_delta": self.max_delta.tolist()}

    def apply(self, chunk: np.ndarray, previous: np.ndarray | None) -> tuple[np.ndarray, ActionReport]:
        """``chunk`` [H, A] (finite) bounded; ``previous`` [A]: the arm's position (:meth:`Arms.position`), or None."""
        rep = ActionReport()
        out = np.clip(chunk.astype(np.float64), self.low, self.high)
        rep.limited = int((out != chunk).sum())
        prev = None if previous is None else np.asarray(previous, np.float64)
        for r in range(out.shape[0]):
            if prev is not None:
                lim = np.clip(out[r], prev - self.max_delta, prev + self.max_delta)
                rep.rate_limited += int((lim != out[r]).sum())
                out[r] = lim
            prev = out[r]
        return out.astype(np.float32), rep


@dataclass
class ArmState:
    """The last chunk sent to one arm: its actions, its step, its motion, and the position it started from."""

    chunk: np.ndarray  # float32 [H, A], as sent (after the governor)
    t: int
    motion: object  # what identifies the motion it belongs to (None: matches none)
    before: np.ndarray | None  # the arm's position the chunk was limited from
    switch: object = None  # the intervention each row is under (eventsae.serve.switch.ChunkSwitch); None: unknown


# A named arm's state is never dropped while the server runs (dropping it would free its next chunk from the change
# limit), so the number of names is bounded instead.
MAX_ARMS = 256
DEFAULT_ARM = "default"


class Arms:
    """The arms' last chunks and which connection drives each (see the module docstring); event loop only."""

    def __init__(self) -> None:
        self._last: dict[str, ArmState] = {}
        self.holders: dict[str, int] = {}  # arm -> the open connection driving it
        self._named: set[str] = set()

    def claim(self, conn: int, robot: str, alive=lambda conn: True) -> str:
        """The arm connection ``conn`` drives when it names ``robot`` ("" for none); ValueError when it is in use
        (by a connection ``alive(holder)`` says is still open)."""
        for holder in set(self.holders.values()):
            if holder != conn and not alive(holder):
                self.release(holder)
        if robot:
            arm = f"robot:{robot}"
            holder = self.holders.get(arm)
            if holder is not None and holder != conn:
                raise ValueError(f"observation key 'robot': {robot!r} is driven by another open connection "
                                 f"({holder}); one connection drives an arm at a time")
            if arm not in self._named and len(self._named) >= MAX_ARMS:
                raise ValueError(f"observation key 'robot': this server already drives {MAX_ARMS} named arms")
            self._named.add(arm)
        elif self.holders.get(DEFAULT_ARM, conn) == conn:
            arm = DEFAULT_ARM
        else:
            arm = f"connection:{conn}"
            last = self._last.get(DEFAULT_ARM)
            if last is not None and arm not in self._last:
                self._last[arm] = ArmState(last.chunk, last.t, None, last.before, last.switch)
        self.holders[arm] = conn
        return arm

    def release(self, conn: int) -> None:
        """Connection ``conn`` closed: its arms are free (an arm of its own is forgotten: nobody can name it)."""
        for arm in [a for a, c in self.holders.items() if c == conn]:
            del self.holders[arm]
            if arm.startswith("connection:"):
                self._last.pop(arm, None)

    def executed(self, arm: str, motion: object, step: int) -> tuple[ArmState | None, int]:
        """The arm's last chunk and how many of its actions the arm has executed when a request of ``motion`` at
        ``step`` comes (all of them for another motion; (None, 0) when the arm got none)."""
        last = self._last.get(arm)
        if last is None:
            return None, 0
        if motion is not None and last.motion == motion and step >= last.t:
            return last, min(step - last.t, len(last.chunk))
        return last, len(last.chunk)

    def position(self, arm: str, motion: object, step: int) -> np.ndarray | None:
        """Where ``arm`` is when a request of ``motion`` at ``step`` comes (None: not known)."""
        last, k = self.executed(arm, motion, step)
        if last is None:
            return None
        return last.before if k == 0 else last.chunk[k - 1]

    def sent(self, arm: str, chunk: np.ndarray, t: int, motion: object, before: np.ndarray | None,
             switch: object = None) -> None:
        if arm.startswith("robot:"):
            self._named.add(arm)
        self._last[arm] = ArmState(np.array(chunk, np.float32), int(t), motion,
                                   None if before is None else np.array(before), switch)


__all__ = ["EditGovernor", "RowEditReport", "ActionGovernor", "ActionReport", "Arms", "ArmState", "MAX_ARMS", "DEFAULT_ARM"]
