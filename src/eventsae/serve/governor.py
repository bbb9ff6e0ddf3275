"""The safety governor of ``eventsae serve``: bounds on edits and on actions, and the fail-closed checks.

* :class:`EditGovernor` wraps an intervention (a :func:`eventsae.sites.patch` callable). Per batch row and token it
  measures the relative update rho = ||x' - x|| / ||x|| (as :mod:`eventsae.interventions` records it) and, above
  ``rho_max``, either refuses the edit for that row (``refuse``: the row's chunk is then computed unedited) or
  scales the token's update down to ``rho_max`` (``clip``). A row whose hidden state or edited hidden state holds
  NaN or Inf passes through unedited and is flagged (the engine then fails closed for it).
* :class:`ActionGovernor` bounds a chunk to the action limits and limits each dimension's change per step, within
  the chunk and from the last action the episode was given.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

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
            keep = torch.ones(hidden.shape[0], dtype=torch.bool)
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
        """``chunk`` [H, A] (finite) bounded; ``previous`` [A]: the last action the episode was given, or None."""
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


__all__ = ["EditGovernor", "RowEditReport", "ActionGovernor", "ActionReport"]
