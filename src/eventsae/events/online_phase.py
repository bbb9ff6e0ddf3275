"""An online, causal phase detector: the kinematic labeller's phase vocabulary, step by step from the past only.

:func:`eventsae.events.labels.event_phases` labels a keyframe from the whole episode. :class:`OnlinePhaseDetector`
assigns the same phases (:data:`eventsae.events.vlm.PHASES`) to every step of B env rows at once, from what the
step table carries at and before step t: the end-effector position ``ee_x..`` [B, 3], the commanded gripper
``gripper_action`` [B] (positive closes; read with the keyframes' hysteresis, :func:`~eventsae.events.keyframes.
gripper_closed`) and the object position ``obj_x..`` [B, 3] (NaN or None: none). Row t pairs the observation at t
with the command taken from it, so a detector that must label before the policy acts passes the previous command.
Its per-row state (steps since the last close and open, whether each was near the object, the last contact, the
distances and speeds of the last w steps) is O(w) per row; :meth:`OnlinePhaseDetector.reset` restarts rows.

Rules at step t, in the offline labeller's order (w = ``KinematicConfig.window``, r = ``contact_radius``):

1. a close near the object began within the last w steps (t - c <= w)          -> immobilization
2. an open near the object began within the last w steps                       -> detach
3. the end effector is within r of the object (no object: the gripper closed)  -> contact
4. not yet engaged (no close near the object, no contact so far) and
   approaching (distance fell by > approach_eps since t - w; no object: moved) -> pre_grasp
5. after a release (the last open near the object, after the last such close;
   without one: after the last contact)                                        -> post_grasp
6. otherwise                                                                   -> transition

A gripper change at c counts as near the object when the end effector is within r of it at some step of
[c - w, c + w] (the offline rule). Online that is known at c when it was near in [c - w, c] or is reaching it (at
the speed of its last w steps it is within r in w steps, a linear extrapolation), else at the first step of
(c, c + w] where it is near: a close made before the object is reached, with the arm not heading for it, becomes
an immobilization only then.

Where it must differ from the offline labeller, which sees the future:

* immobilization and detach: offline they cover the w steps on both sides of the change, online only the change
  and the w steps after it (the steps before a close are pre_grasp or contact online);
* pre_grasp: "approaching" compares the distance now with w steps ago (offline: w steps ahead with w steps ago),
  and "not yet engaged" is the past's: no near close and no contact so far (offline: before the episode's first
  near close, or without one its first contact, which may lie ahead; a contact before the close ends it online);
* post_grasp: after any release not followed by a new close (offline: after the episode's *last* release, so the
  steps between a release and a re-grasp are transition offline and post_grasp online);
* the near-the-object test of a gripper change extrapolates, or waits, for the w steps after it (see above): an
  arm that closes heading for the object and then misses it reads immobilization online, not offline.

:func:`online_phases` runs it over one episode's step table; :func:`phase_agreement` measures its agreement with
``event_phases`` at keyframe times.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from eventsae.events.keyframes import GRIPPER_CLOSE_ABOVE, GRIPPER_OPEN_BELOW
from eventsae.events.labels import KinematicConfig, event_phases
from eventsae.events.vlm import PHASES

PRE_GRASP, IMMOBILIZATION, CONTACT, DETACH, POST_GRASP, TRANSITION = range(len(PHASES))
NEVER = -(10 ** 9)  # the step of an event that has not happened


class OnlinePhaseDetector:
    """Per-row phase state machine over B env rows; :meth:`update` takes one step of every row."""

    def __init__(self, n_rows: int, cfg: KinematicConfig | None = None, *, close_above: float = GRIPPER_CLOSE_ABOVE,
                 open_below: float = GRIPPER_OPEN_BELOW):
        self.cfg = cfg or KinematicConfig()
        self.n, self.close_above, self.open_below = int(n_rows), close_above, open_below
        n, w1 = self.n, self.cfg.window + 1
        self.t = np.zeros(n, np.int64)  # [B] each row's step since its reset
        self.closed, self.engaged = np.zeros(n, bool), np.zeros(n, bool)  # gripper closed; engaged so far
        self.prev_ee = np.zeros((n, 3))
        # [B] steps of the last close / open (any), of the last near-the-object close / open, of the last step near
        # the object and in contact; NEVER where none
        self.last_close, self.last_open = np.full(n, NEVER), np.full(n, NEVER)
        self.last_close_q, self.last_open_q = np.full(n, NEVER), np.full(n, NEVER)
        self.last_near, self.last_contact = np.full(n, NEVER), np.full(n, NEVER)
        self.close_near, self.open_near = np.zeros(n, bool), np.zeros(n, bool)  # the last close / open counts
        self.dist_hist = np.full((n, w1), np.nan)  # [B, w+1] distances of the last w+1 steps (slot t % (w+1))
        self.speed_hist = np.zeros((n, w1))  # [B, w+1] speeds of the last w+1 steps

    def reset(self, rows: np.ndarray | None = None) -> None:
        """Start rows ``rows`` (bool [B] or indices; None: all) at t = 0, as a new episode."""
        r = slice(None) if rows is None else np.asarray(rows)
        self.t[r], self.closed[r], self.engaged[r] = 0, False, False
        for a in (self.last_close, self.last_open, self.last_near, self.last_contact, self.last_close_q, self.last_open_q):
            a[r] = NEVER
        self.close_near[r], self.open_near[r] = False, False
        self.dist_hist[r], self.speed_hist[r] = np.nan, 0.0

    def update(self, ee: np.ndarray, gripper_action: np.ndarray, obj: np.ndarray | None = None) -> np.ndarray:
        """The phase index (into :data:`PHASES`) of every row at its current step -> int64 [B]; then t += 1.

        ``ee`` [B, 3], ``gripper_action`` [B], ``obj`` [B, 3] or None (rows with a non-finite object position use
        the rules without an object at this step).
        """
        cfg, w, t = self.cfg, self.cfg.window, self.t
        ee = np.asarray(ee, np.float64).reshape(self.n, 3)
        a = np.asarray(gripper_action, np.float64).reshape(self.n)
        first = t == 0
        flip = np.where(self.closed, a <= self.open_below, a >= self.close_above)
        closed = np.where(first, a >= self.close_above, self.closed ^ flip)
        closes, opens = ~first & flip & closed, ~first & flip & ~closed
        self.closed = closed
        o = np.full((self.n, 3), np.nan) if obj is None else np.asarray(obj, np.float64).reshape(self.n, 3)
        has_obj = np.isfinite(o).all(axis=1)
        dist = np.where(has_obj, np.linalg.norm(ee - np.nan_to_num(o), axis=1), np.nan)
        near = has_obj & (dist <= cfg.contact_radius)
        self.last_near = np.where(near, t, self.last_near)
        # the distance w steps ago (or at the row's first step) and the largest speed since then
        slot, back = t % (w + 1), np.where(t >= w, (t - w) % (w + 1), 0)
        rows = np.arange(self.n)
        self.dist_hist[rows, slot] = dist
        self.speed_hist[rows, slot] = np.where(first, 0.0, np.linalg.norm(ee - self.prev_ee, axis=1))
        self.prev_ee = ee
        fall = self.dist_hist[rows, back] - dist  # [B] NaN where either step had no object
        approaching = np.where(has_obj, fall > cfg.approach_eps, self.speed_hist.max(axis=1) > cfg.min_speed)
        # the object is reached within w steps at the speed of the last w steps (a linear extrapolation)
        reaching = has_obj & (dist - np.nan_to_num(fall) * w / np.maximum(np.minimum(t, w), 1) <= cfg.contact_radius)
        # a change counts when the end effector is near the object within w steps before it, is reaching it, or
        # reaches it within w steps after it (then it counts from that step); without an object: always
        for is_new, last, is_near, last_q in ((closes, self.last_close, self.close_near, self.last_close_q),
                                              (opens, self.last_open, self.open_near, self.last_open_q)):
            last[is_new] = t[is_new]
            is_near[is_new] = (~has_obj | reaching | (self.last_near >= t - w))[is_new]
            is_near |= near & (t - last <= w)
            last_q[is_near] = last[is_near]
        contact = np.where(has_obj, near, closed)
        self.last_contact = np.where(contact, t, self.last_contact)
        self.engaged |= contact | (self.last_close_q > NEVER)
        opened_last = self.last_open_q > NEVER
        release = np.where(opened_last, self.last_open_q, self.last_contact)
        released = (release > NEVER) & (t > release) & (~opened_last | (self.last_open_q >= self.last_close_q))
        phase = np.select(
            [t - self.last_close_q <= w, t - self.last_open_q <= w, contact, ~self.engaged & approaching, released],
            [IMMOBILIZATION, DETACH, CONTACT, PRE_GRASP, POST_GRASP], default=TRANSITION)
        self.t = t + 1
        return phase.astype(np.int64)


def _step_arrays(ep: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    ee = ep[["ee_x", "ee_y", "ee_z"]].to_numpy(np.float64)
    obj = ep[["obj_x", "obj_y", "obj_z"]].to_numpy(np.float64) if {"obj_x", "obj_y", "obj_z"} <= set(ep.columns) else None
    return ee, ep["gripper_action"].to_numpy(np.float64), obj


def online_phases(ep: pd.DataFrame, cfg: KinematicConfig | None = None) -> list[str]:
    """The online phase of every step of one episode's step table (sorted by t) -> [T]."""
    ee, g, obj = _step_arrays(ep)
    det = OnlinePhaseDetector(1, cfg)
    return [PHASES[int(det.update(ee[t], g[t:t + 1], None if obj is None else obj[t])[0])] for t in range(len(ep))]


def phase_agreement(steps: pd.DataFrame, events: pd.DataFrame, cfg: KinematicConfig | None = None) -> pd.DataFrame:
    """The offline and online phase of every keyframe event (episode, t) of ``events`` from the step table ``steps``
    -> events' episode, t with columns ``offline``, ``online``, ``agree``; the agreement is ``agree.mean()``.

    The episodes run together as the rows of one detector (padded with their last step after their end), as an
    env batch would."""
    cfg = cfg or KinematicConfig()
    by_ep = {e: g.sort_values("t") for e, g in steps.groupby("episode")}  # keys compare equal to ints
    eps = sorted(int(e) for e in events["episode"].unique())
    T = max(len(by_ep[e]) for e in eps)
    arrays = [_step_arrays(by_ep[e]) for e in eps]
    det = OnlinePhaseDetector(len(eps), cfg)
    online = np.empty((len(eps), T), np.int64)
    for t in range(T):
        ee = np.stack([x[0][min(t, len(x[0]) - 1)] for x in arrays])
        g = np.array([x[1][min(t, len(x[1]) - 1)] for x in arrays])
        obj = np.stack([x[2][min(t, len(x[2]) - 1)] if x[2] is not None else np.full(3, np.nan) for x in arrays])
        online[:, t] = det.update(ee, g, obj)
    out = []
    for i, e in enumerate(eps):
        times = np.sort(events.loc[events["episode"] == e, "t"].to_numpy(np.int64))
        off = event_phases(by_ep[e], times, cfg)
        out.append(pd.DataFrame({"episode": e, "t": times, "offline": off, "online": [PHASES[p] for p in online[i, times]]}))
    df = pd.concat(out, ignore_index=True)
    return df.assign(agree=df["offline"] == df["online"])


__all__ = ["OnlinePhaseDetector", "online_phases", "phase_agreement", "PRE_GRASP", "IMMOBILIZATION", "CONTACT",
           "DETACH", "POST_GRASP", "TRANSITION"]
