"""How an intervention switch reaches an arm that is executing a chunk (``--edit-switch``), and real-time chunking.

A client executes each chunk open-loop (openpi's ``ActionChunkBroker``), so an intervention switched on, changed or
off while a chunk runs must not make the arm's actions jump where the next chunk takes over. Per arm the server
keeps, for every row of the last chunk it sent, which intervention the row is under: a *source* and a *target*
intervention and a weight w (the row is ``source + w (target - source)``, the two chunks computed for the same
observation with the same noise; w = 1: the target alone). A request's chunk is composed from the arm's state at
the step where that chunk takes over:

* ``blend`` (the default): a switch starts a blend from the intervention the arm is under to the current one; per
  executed step w rises by at most ``1 / edit_blend_steps`` and by at most ``BLEND_SHARE * max_delta / |target -
  source|`` (per action dimension), across as many chunks as it needs. The blend term then moves an action by at most
  half the governor's per-step change limit per step: a policy whose own chunks move at most the other half keeps
  within the limit through the switch, and the governor has nothing to clip. A switch back to the blend's source
  reverses it from where it is (w -> 1 - w, no jump); a switch to a third intervention waits until the blend ends.
* ``boundary``: the rows of the new chunk at steps the arm's last chunk still covers are computed under the
  intervention that chunk was under; the new intervention takes over at the step that chunk ends (a client asking
  for a chunk when the last one has run out, as the broker does, gets the new intervention at once).
* ``immediate``: the current intervention from the next chunk computed (what a closed-loop client asking every step
  gets); a jump is left to the governor's change limit.

Real-time chunking (the next chunk computed while the current one runs): the request carries ``inference_delay`` d,
the number of the last chunk's leftover actions the arm executes while this request is answered, and may carry
``leftover_actions``, the client's copy of those leftovers, which must equal what the server sent the arm. Rows
0..d-1 of the answer repeat the leftovers (already executed when the answer comes), the arm executes rows d.. from
the step t + d, and the blend or boundary and the governor run over those rows from the arm's position at t + d - 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eventsae.serve.config import BLEND_SHARE
from eventsae.serve.control import ActiveIntervention
from eventsae.serve.governor import ArmState
from eventsae.serve.protocol import ParsedRequest, RequestError

SWITCH_MODES = ("blend", "boundary", "immediate")
LEFTOVER_ATOL = 1e-5


@dataclass(frozen=True)
class ChunkSwitch:
    """The intervention each row of a sent chunk is under: ``source + weights[r] (target - source)``."""

    source: ActiveIntervention
    target: ActiveIntervention
    weights: np.ndarray  # float64 [H]
    before: float  # the weight at the position the chunk started from

    def weight_at(self, k: int) -> float:
        """The weight of the last of the first ``k`` rows executed (``before`` for none)."""
        return self.before if k == 0 else float(self.weights[min(k, len(self.weights)) - 1])

    def describe(self) -> dict:
        return {"source_id": self.source.id, "target_id": self.target.id, "weight": float(self.weights[-1])
                if len(self.weights) else self.before}


def live_key(a: ActiveIntervention) -> int | None:
    """What decides the actions a live answer sends: the intervention id, or None where it sends the unedited chunk
    (no edit, or shadow mode)."""
    return None if a.spec is None or a.spec.shadow else a.id


@dataclass
class SwitchPlan:
    """What one request's chunk is computed and composed from (made by :func:`plan`)."""

    source: ActiveIntervention  # the target itself when no switch is under way
    target: ActiveIntervention
    weight: float  # at the step the chunk takes over (1: the target alone)
    delay: int  # rows 0..delay-1 repeat the leftovers
    leftover: np.ndarray  # float32 [n, A]: the arm's last chunk's actions from the request's step on (n may be 0)
    leftover_weights: np.ndarray  # float64 [n]: their weights towards ``target``

    @property
    def switching(self) -> bool:
        return self.weight < 1.0


def _stance(last: ArmState | None, k: int, current: ActiveIntervention
            ) -> tuple[ActiveIntervention, ActiveIntervention, float, np.ndarray | None]:
    """(source, target, weight at row k, the last chunk's weights) of an arm; the current intervention alone where
    the server has no record of it (the arm's first chunk, a restarted server)."""
    sw = None if last is None else last.switch
    if not isinstance(sw, ChunkSwitch):
        return current, current, 1.0, None
    return sw.source, sw.target, sw.weight_at(k), sw.weights


def _check_leftover(parsed: ParsedRequest, leftover: np.ndarray, horizon: int) -> None:
    d, t = parsed.inference_delay, parsed.step
    if d >= horizon:
        raise RequestError(f"observation key 'inference_delay': {d} leaves none of the chunk's {horizon} actions to "
                           "execute")
    if d > len(leftover):
        raise RequestError(f"observation key 'inference_delay': {d}, but the arm has {len(leftover)} actions of its "
                           f"last chunk left at step {t} (the leftovers it executes while this request is answered)")
    sent = parsed.leftover
    if sent is not None and (sent.shape != leftover.shape
                             or not np.allclose(sent, leftover, rtol=0.0, atol=LEFTOVER_ATOL)):
        raise RequestError(f"observation key 'leftover_actions': {sent.shape[0]} actions that are not the "
                           f"{len(leftover)} the arm was sent for steps {t}.. (send the rows of the last answer from "
                           "this step on, or leave the key out)")


def plan(mode: str, current: ActiveIntervention, last: ArmState | None, k0: int, parsed: ParsedRequest,
         horizon: int) -> SwitchPlan:
    """The plan of a request at step ``parsed.step`` whose arm has executed ``k0`` actions of its last chunk
    ``last`` (:meth:`~eventsae.serve.governor.Arms.executed`: all of them for another motion); RequestError for
    inconsistent real-time chunking fields."""
    if last is not None:
        leftover = np.asarray(last.chunk[k0:], np.float32)
    else:
        leftover = np.zeros((0, 0), np.float32)
    _check_leftover(parsed, leftover, horizon)
    d = parsed.inference_delay
    source, target, w, weights = _stance(last, k0 + d, current)
    n = len(leftover)
    lw = np.ones(n) if weights is None else np.asarray(weights[k0:k0 + n], np.float64)
    if mode == "immediate" or (w >= 1.0 and live_key(target) == live_key(current)):
        return SwitchPlan(current, current, 1.0, d, leftover, np.ones(n))
    if w >= 1.0:  # a new switch: from the intervention the arm is under
        return SwitchPlan(target, current, 0.0, d, leftover, np.zeros(n))
    if live_key(current) == live_key(source) and current.id != target.id:  # back to the source: reverse in place
        return SwitchPlan(target, current, 1.0 - w, d, leftover, 1.0 - lw)
    return SwitchPlan(source, target, w, d, leftover, lw)


def compose(mode: str, p: SwitchPlan, target: np.ndarray, source: np.ndarray | None, *, blend_steps: int,
            max_delta: np.ndarray) -> tuple[np.ndarray, ChunkSwitch]:
    """The chunk to put through the action governor (float32 [H, A]; rows before ``p.delay`` are the leftovers,
    which the governor leaves as they are) and each row's weight; ``target`` / ``source``: the live chunks computed
    under ``p.target`` / ``p.source`` (``source`` None: not computed or not finite, the target alone)."""
    H = len(target)
    out = np.array(target, np.float64)
    weights = np.ones(H)
    d = p.delay
    if d:
        out[:d], weights[:d] = p.leftover[:d], p.leftover_weights[:d]
    w = p.weight
    if p.switching and source is not None:
        src = np.asarray(source, np.float64)
        for r in range(d, H):
            if mode == "boundary":
                w = 0.0 if r < len(p.leftover) else 1.0
            elif w < 1.0:
                diff = np.abs(out[r] - src[r])
                cap = np.min(np.where(diff > 0, BLEND_SHARE * max_delta / np.maximum(diff, 1e-12), np.inf))
                w = min(1.0, w + min(1.0 / blend_steps, float(cap)))
            out[r] = src[r] + w * (out[r] - src[r])
            weights[r] = w
    before = p.weight if d == 0 else float(weights[d - 1])
    return out.astype(np.float32), ChunkSwitch(p.source, p.target, weights, before)


__all__ = ["ChunkSwitch", "SwitchPlan", "SWITCH_MODES", "compose", "live_key", "plan"]
