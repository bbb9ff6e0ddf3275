"""Kinematic keyframes: exact AWE waypoints of end-effector trajectories (paper Sec. 3.2).

``awe_waypoints(positions, eta)`` returns the *smallest* set of waypoints such that
every frame between two consecutive waypoints (the start, index 0, being implicit) lies
within ``eta`` of the reconstruction between them:

* ``metric="geometric"`` (default, the original AWE position-only metric): the distance
  from the frame's position to the straight segment joining the two waypoints;
* ``metric="time"``: the distance to the time-linear interpolation between them
  (frame k of a segment (i, j) is compared with p_i + (k - i) / (j - i) (p_j - p_i)).

A waypoint set is a path 0 -> w_1 -> ... -> T-1 in the graph whose edges (i, j) are the
feasible shortcuts, so the smallest set is a shortest path. It is found by breadth-first
search, layer by layer; among shortest paths, every index takes the *earliest*
predecessor of the previous layer ("ties go to the earliest predecessor"), which is the
same tie rule as the plain O(T^3) dynamic programme ``awe_waypoints_bruteforce``.

Testing every candidate edge exactly would cost O(T^3). Two things keep it cheap:

1. A sound horizon per start index i. A feasible segment (i, j) passes within eta of
   every frame k in between, so (geometric) the direction of p_j - p_i lies in the cone
   around p_k - p_i of half-angle asin(eta / |p_k - p_i|); (time) the mean velocity
   (p_j - p_i) / (j - i) lies in the ball around (p_k - p_i) / (k - i) of radius
   eta / (k - i). Once two such cones are disjoint (geometric; the tightest cone so far
   is compared with each new one) or the bounding boxes of the balls have an empty
   intersection (time), no later j is feasible from i and the scan from i stops. These
   rules only prune, with a small slack so that rounding can never prune a feasible edge.
2. Cheap exact rejection before full checks: each candidate edge is first tested at a few
   frames (the tightest-cone frame, the farthest frame from p_i, the middle frame) with
   the same error kernel that the full check uses; for each unreached j only the earliest
   surviving predecessor is checked in full, then the next, and so on.

Feasibility is always decided by ``_segment_errors``, one elementwise kernel shared
with the brute-force reference, so both agree bit for bit at ties (err == eta counts as
within).

The stage ``run_keyframes`` applies this to every recorded episode and writes
``<run>/events/keyframes.parquet``; its bookkeeping lives in
``<run>/events/stages/keyframes/`` (config.json, failures.json, COMPLETE.json).

Two kinds of waypoint are not kinematic findings, and the table says which:

* ``forced``: a step where the commanded gripper flips open <-> closed (a grasp or a
  release). With ``gripper_waypoints`` (on by default) these are forced into the AWE set,
  so grasp and release moments are keyframes even where the end effector moves smoothly
  through them. The command is read with hysteresis (:func:`gripper_changes`): it closes
  when it rises to ``gripper_close_above`` (0.5) and opens when it falls to
  ``gripper_open_below`` (0.25), which splits both conventions in use (the Meta-World
  experts' 0 = open .. 1 = full grasp effort, LIBERO's -1 / +1) and keeps a learnt
  policy's command hovering about one level from flickering into a keyframe per step.
* ``endpoint``: the episode's last step, t = T - 1, which AWE always returns (the path
  must end there). Episodes end at success or at the step limit, so it marks where the
  recording stopped, not an event of the behaviour; its window cannot see past it. The
  ``events`` stage leaves endpoints out before bundling and clustering
  (:class:`eventsae.events.stage.EventsConfig` ``terminal``), so the terminal step is never
  an event. The stage's COMPLETE.json gives keyframes per rollout with and without it.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from eventsae.io import atomic_write_parquet
from eventsae.layout import FAILURES_FILE, RunLayout

log = logging.getLogger(__name__)

Metric = Literal["geometric", "time"]
_METRICS = ("geometric", "time")



# --------------------------------------------------------------------------- kernel


def _segment_errors(cols: tuple[np.ndarray, ...], i: np.ndarray, j: np.ndarray, k: np.ndarray, metric: str) -> np.ndarray:
    """Reconstruction error of frames k for segments (i, j); i, j, k int arrays of one shape.

    ``cols`` holds the trajectory one coordinate per array ([T] each). Only elementwise
    IEEE operations are used (no reductions whose order could depend on the array
    shape), so a value does not depend on how the calls are batched.
    """
    if metric == "time":
        s = (k - i) / (j - i)
        acc: Any = None  # None until the first coordinate
        for c in cols:
            a = c[i]
            e = c[k] - (a + s * (c[j] - a))
            acc = e * e if acc is None else acc + e * e
        return np.sqrt(acc)
    us, ws = [], []
    den: Any = None  # None until the first coordinate
    num: Any = None
    for c in cols:
        a = c[i]
        u = c[j] - a
        w = c[k] - a
        us.append(u)
        ws.append(w)
        den = u * u if den is None else den + u * u
        num = w * u if num is None else num + w * u
    t = np.zeros(np.broadcast_shapes(np.shape(num), np.shape(den)))
    np.divide(num, den, out=t, where=den > 0)
    np.clip(t, 0.0, 1.0, out=t)
    acc: Any = None
    for u, w in zip(us, ws):
        e = w - t * u
        acc = e * e if acc is None else acc + e * e
    return np.sqrt(acc)


def _validate(positions: np.ndarray, eta: float, metric: str) -> np.ndarray:
    P = np.asarray(positions, dtype=np.float64)
    if P.ndim == 1:
        P = P[:, None]
    if P.ndim != 2:
        raise ValueError(f"positions must be (T, D), got shape {np.shape(positions)}")
    if metric not in _METRICS:
        raise ValueError(f"metric must be one of {_METRICS}, got {metric!r}")
    if not np.isfinite(eta) or eta < 0:
        raise ValueError(f"eta must be a finite number >= 0, got {eta!r}")
    bad = ~np.isfinite(P).all(axis=1)
    if bad.any():
        steps = np.flatnonzero(bad)
        raise ValueError(
            f"positions hold NaN or infinite values at {steps.size} of {len(P)} steps (first: {steps[:5].tolist()})"
        )
    return P


def _backtrack(pred: np.ndarray) -> np.ndarray:
    out = []
    j = len(pred) - 1
    while j > 0:
        out.append(j)
        j = int(pred[j])
    return np.asarray(out[::-1], dtype=np.int64)


# --------------------------------------------------------------------------- reference


def feasibility_matrix(positions: np.ndarray, eta: float, metric: Metric = "geometric") -> np.ndarray:
    """bool [T, T]: entry (i, j), i < j, says whether every frame strictly between is within
    eta of the reconstruction between i and j. O(T^3) work (reference for tests)."""
    P = _validate(positions, eta, metric)
    T = len(P)
    cols = tuple(np.ascontiguousarray(P[:, d]) for d in range(P.shape[1]))
    feas = np.zeros((T, T), dtype=bool)
    for i in range(T - 1):
        j = np.arange(i + 1, T)[:, None]
        k = np.arange(i + 1, T)[None, :]
        err = _segment_errors(cols, np.full((1, 1), i), j, k, metric)
        err = np.where(k < j, err, -np.inf)
        feas[i, i + 1 :] = err.max(axis=1) <= eta
    return feas


def awe_waypoints_bruteforce(positions: np.ndarray, eta: float, metric: Metric = "geometric") -> np.ndarray:
    """Exact minimal waypoints by the plain dynamic programme over all O(T^2) segments,
    each checked on all its frames (O(T^3); reference for tests and benchmarks).

    dist[j] = min over feasible i < j of dist[i] + 1, with the smallest such i as
    predecessor; the waypoints are the path back from T-1 (index 0 excluded).
    """
    P = _validate(positions, eta, metric)
    T = len(P)
    if T <= 1:
        return np.empty(0, dtype=np.int64)
    feas = feasibility_matrix(P, eta, metric)
    dist = np.zeros(T, dtype=np.int64)
    pred = np.full(T, -1, dtype=np.int64)
    for j in range(1, T):
        i = np.flatnonzero(feas[:j, j])
        best = dist[i].min()
        pred[j] = i[np.argmax(dist[i] == best)]  # smallest i among the ties
        dist[j] = best + 1
    return _backtrack(pred)


def max_reconstruction_error(positions: np.ndarray, waypoints: Sequence[int], metric: Metric = "geometric") -> float:
    """Largest error of any frame against the reconstruction from ``waypoints`` (0 implicit)."""
    P = _validate(positions, 0.0, metric)
    cols = tuple(np.ascontiguousarray(P[:, d]) for d in range(P.shape[1]))
    w = np.unique(np.concatenate([[0], np.asarray(waypoints, dtype=np.int64)]))
    worst = 0.0
    for a, b in zip(w[:-1], w[1:]):
        if b - a > 1:
            k = np.arange(a + 1, b)
            worst = max(worst, float(_segment_errors(cols, np.full_like(k, a), np.full_like(k, b), k, metric).max()))
    return worst


# --------------------------------------------------------------------------- fast exact search

_GRANULARITY = 32  # scanned offsets per doubling of the offset (horizon scans are strided)
_FIRST_BLOCK = 16
_FIRST_CELLS = 4096  # the first block of a scan covers about this many (scan x offset) cells
_MAX_BLOCK = 512
_CELLS = 1 << 21  # bound on (rows x columns) cells per vectorised step
_N_VIOLATORS = 4
_STRIDE_SAMPLES = 16
_SMALL_T = 48  # shorter pieces use the plain O(T^3) programme, which is faster there
_REF_RATIO = 1.5  # the reference direction e is the first frame farther than this many budgets
_GROUP_RADIUS = 0.25


def _scan_offsets(n: int) -> np.ndarray:
    """Offsets 1..n scanned for horizons: every offset up to _GRANULARITY, then a step of d // _GRANULARITY."""
    out, d = [], 1
    while d <= n:
        out.append(d)
        d += max(1, d // _GRANULARITY)
    return np.asarray(out, dtype=np.int64)


def _orthonormal_complement(E: np.ndarray) -> np.ndarray:
    """For unit rows E [n, D] (D >= 2), an orthonormal basis of their complements, [n, D-1, D]."""
    n, D = E.shape
    if D == 2:
        return np.stack([-E[:, 1], E[:, 0]], axis=1)[:, None, :]
    # Gram-Schmidt from the standard vector least aligned with e
    h = np.zeros_like(E)
    h[np.arange(n), np.argmin(np.abs(E), axis=1)] = 1.0
    f1 = h - (h * E).sum(axis=1, keepdims=True) * E
    f1 /= np.linalg.norm(f1, axis=1, keepdims=True)
    if D == 3:
        return np.stack([f1, np.cross(E, f1)], axis=1)
    Q, _ = np.linalg.qr(np.concatenate([E[:, :, None], f1[:, :, None], _standard_fill(E, f1)], axis=2))
    return Q[:, :, 1:].transpose(0, 2, 1)


def _standard_fill(E: np.ndarray, f1: np.ndarray) -> np.ndarray:
    """D-2 standard basis vectors completing (e, f1) to a basis (D >= 4), [n, D, D-2]."""
    n, D = E.shape
    # drop the two standard vectors most aligned with span(e, f1)
    score = E * E + f1 * f1
    order = np.argsort(score, axis=1)[:, : D - 2]
    out = np.zeros((n, D, D - 2))
    out[np.arange(n)[:, None], order, np.arange(D - 2)[None, :]] = 1.0
    return out


def _horizons(
    P: np.ndarray, apex: np.ndarray, start: np.ndarray, eta_c: np.ndarray, metric: str, offsets: np.ndarray,
    limit: np.ndarray | None = None,
) -> np.ndarray:
    """Sound horizons: for each scan (apex point a [D], first frame s, budget eta_c), a frame
    index beyond which no j can close a feasible segment.

    A scan stands for segments (i, j) whose start p_i lies within rho of the apex, with
    eta_c >= eta + rho, checked on frames k >= s (all of them in (i, j)): the segment
    [a, p_j] is within rho of [p_i, p_j], so the frames are within eta_c of it.

    Geometric: a feasible (i, j) has p_j - p_i inside every cone (apex p_i, axis p_k - p_i,
    half-angle asin(eta / |p_k - p_i|)), k in (i, j). Cones narrower than 30 degrees are
    mapped by the gnomonic projection about a reference direction e (the first such
    cone's axis) onto a plane, where the exact range of each cone's image along each
    coordinate is [tan(psi - delta), tan(psi + delta)]; the scan stops at the first frame
    whose cone is disjoint from e's cone or makes the running intersection of these boxes
    empty. Time: (p_j - p_i) / (j - i) lies in every ball around (p_k - p_i) / (k - i) of
    radius eta / (k - i); the scan stops when the running intersection of the balls'
    bounding boxes is empty. Only frames at ``offsets`` are used (fewer constraints: still
    sound). Scans end at ``limit`` (frame index, default T-1). Arrays are kept per coordinate ([rows, offsets] each) for fast elementwise work.
    """
    T, D = P.shape
    cols = [np.ascontiguousarray(P[:, c]) for c in range(D)]
    n = start.size
    eta_c = np.broadcast_to(np.asarray(eta_c, dtype=np.float64), (n,))
    limit = np.full(n, T - 1, dtype=np.int64) if limit is None else np.minimum(limit, T - 1)
    reach = limit.copy()
    geometric = metric == "geometric"
    m = D - 1 if geometric else D
    lo = np.full((m, n), -np.inf)
    hi = np.full((m, n), np.inf)
    cones = _Cones(n, T, D, m) if geometric else None
    active = np.arange(n)
    pos, B = 0, int(np.clip(_FIRST_CELLS // max(n, 1), _FIRST_BLOCK, _MAX_BLOCK))
    while active.size and pos < offsets.size:
        d = offsets[pos : pos + B]
        J = start[active, None] + (d[None, :] - 1)
        inb = J <= limit[active, None]
        Jc = np.minimum(J, T - 1)
        A = apex[active]
        V = [cols[c][Jc] - A[:, c, None] for c in range(D)]
        ec = eta_c[active][:, None]
        if cones is not None:
            stop, empty = _geometric_stops(cones, V, J, inb, ec, eta_c, active, lo, hi)
        else:
            stop, empty = _time_stops(V, d, inb, ec, active, lo, hi)
        stop = inb & (stop | empty)
        has = stop.any(axis=1)
        first = np.argmax(stop, axis=1)
        reach[active[has]] = J[has, first[has]] - 1
        active = active[~has & (J[:, -1] < limit[active])]
        pos += d.size
        B = min(2 * B, _MAX_BLOCK, max(1, _CELLS // max(active.size, 1)))
    return reach


class _Cones:
    """Per geometric scan: the reference direction e, a basis of its complement and e's cone (see _horizons)."""

    def __init__(self, n: int, T: int, D: int, m: int) -> None:
        self.e_set = np.zeros(n, dtype=bool)
        self.e_frame = np.full(n, T, dtype=np.int64)  # frame whose direction is e
        self.E = np.zeros((n, D))
        self.Fb = np.zeros((n, m, D))
        self.sin_e = np.zeros(n)
        self.cos_e = np.ones(n)

    def set_reference(self, active: np.ndarray, V: list[np.ndarray], J: np.ndarray, r: np.ndarray, big: np.ndarray,
                      eta_c: np.ndarray) -> None:
        """Scans without e yet take as e the direction of their first frame farther than _REF_RATIO budgets."""
        need = ~self.e_set[active] & big.any(axis=1)
        if need.any():
            rows_n = active[need]
            c0 = np.argmax(big[need], axis=1)
            r0 = r[need, c0]
            e = np.stack([v[need, c0] for v in V], axis=1) / r0[:, None]
            self.E[rows_n] = e
            self.Fb[rows_n] = _orthonormal_complement(e)
            self.sin_e[rows_n] = eta_c[rows_n] / r0
            self.cos_e[rows_n] = np.sqrt(1.0 - self.sin_e[rows_n] ** 2)
            self.e_set[rows_n] = True
            self.e_frame[rows_n] = J[need, c0]


def _intersect_boxes(lo: np.ndarray, hi: np.ndarray, k: int, active: np.ndarray, lo_k: np.ndarray,
                     hi_k: np.ndarray) -> np.ndarray:
    """Coordinate k of the running box intersections of the active scans, updated in lo, hi with one block
    [rows, offsets] of ranges; True where the intersection so far is empty."""
    lo_acc = np.maximum.accumulate(np.concatenate([lo[k, active, None], lo_k], axis=1), axis=1)
    hi_acc = np.minimum.accumulate(np.concatenate([hi[k, active, None], hi_k], axis=1), axis=1)
    empty = lo_acc[:, 1:] > hi_acc[:, 1:]
    lo[k, active] = lo_acc[:, -1]
    hi[k, active] = hi_acc[:, -1]
    return empty


def _geometric_stops(cones: _Cones, V: list[np.ndarray], J: np.ndarray, inb: np.ndarray, ec: np.ndarray,
                     eta_c: np.ndarray, active: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One block of the geometric scans: (stop, empty) [rows, offsets], a frame's cone disjoint from e's cone, and
    the gnomonic boxes' running intersection empty."""
    D, m = len(V), lo.shape[0]
    r2 = V[0] * V[0]
    for v in V[1:]:
        r2 = r2 + v * v
    r = np.sqrt(r2)
    big = inb & (r > _REF_RATIO * ec)
    cones.set_reference(active, V, J, r, big, eta_c)
    # only frames from e's own frame on: e's cone must be among the constraints
    valid = inb & (r > ec) & (J >= cones.e_frame[active][:, None])
    Ea, Fa = cones.E[active], cones.Fb[active]
    x = V[0] * Ea[:, 0, None]
    for c in range(1, D):
        x = x + V[c] * Ea[:, c, None]
    rs = np.where(valid, r, 1.0)
    s_k = ec / rs
    c_k = np.sqrt(np.maximum(1.0 - s_k * s_k, 0.0))
    stop = valid & (x / rs < c_k * cones.cos_e[active][:, None] - s_k * cones.sin_e[active][:, None] - 1e-12)
    # the whole cone must lie in the open hemisphere around e for the projection
    valid &= x * c_k - np.sqrt(np.maximum(rs * rs - x * x, 0.0)) * s_k > 1e-12 * rs
    xs = np.where(valid, x, 1.0)
    x2 = xs * xs - ec * ec
    empty = np.zeros_like(stop)
    for k in range(m):
        y = V[0] * Fa[:, k, 0, None]
        for c in range(1, D):
            y = y + V[c] * Fa[:, k, c, None]
        q = x2 + y * y
        t = y / xs
        tau = ec / np.sqrt(np.where(q > 0, q, 1.0))
        den_lo = 1.0 + t * tau
        den_hi = 1.0 - t * tau
        rep = valid & (q > 0) & (den_lo > 1e-9) & (den_hi > 1e-9)
        lo_k = np.where(rep, (t - tau) / np.where(rep, den_lo, 1.0) - 1e-12, -np.inf)
        hi_k = np.where(rep, (t + tau) / np.where(rep, den_hi, 1.0) + 1e-12, np.inf)
        empty |= _intersect_boxes(lo, hi, k, active, lo_k, hi_k)
    return stop, empty


def _time_stops(V: list[np.ndarray], d: np.ndarray, inb: np.ndarray, ec: np.ndarray, active: np.ndarray,
                lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One block of the time scans: (stop, empty) [rows, offsets]; stop is all False (only the balls' bounding
    boxes stop a time scan), empty where their running intersection is empty."""
    stop = np.zeros(inb.shape, dtype=bool)
    empty = np.zeros_like(stop)
    rho = ec / d[None, :]
    for k in range(lo.shape[0]):
        v = V[k] / d[None, :]
        lo_k = np.where(inb, v - rho, -np.inf)
        hi_k = np.where(inb, v + rho, np.inf)
        empty |= _intersect_boxes(lo, hi, k, active, lo_k, hi_k)
    return stop, empty


def _check(cols, ci, cj, eta, metric) -> tuple[np.ndarray, np.ndarray]:
    """Full check of segments (ci, cj): (feasible [n] bool, worst frame [n], -1 where feasible).

    A strided pass over at most _STRIDE_SAMPLES frames per segment rejects most
    infeasible segments before the frame-by-frame pass.
    """
    ok = np.ones(ci.shape, dtype=bool)
    worst = np.full(ci.shape, -1, dtype=np.int64)
    lengths = cj - ci - 1
    long_ = np.flatnonzero(lengths > _STRIDE_SAMPLES)
    if long_.size:
        stride = lengths[long_] // _STRIDE_SAMPLES
        K = ci[long_, None] + 1 + stride[:, None] * np.arange(_STRIDE_SAMPLES)[None, :]
        I = np.broadcast_to(ci[long_, None], K.shape)
        Jb = np.broadcast_to(cj[long_, None], K.shape)
        err = _segment_errors(cols, I, Jb, K, metric)
        bad = err.max(axis=1) > eta
        ok[long_[bad]] = False
        worst[long_[bad]] = K[bad, np.argmax(err[bad], axis=1)]
    todo = np.flatnonzero((lengths > 0) & ok)
    if todo.size == 0:
        return ok, worst
    # segments sharing a start: one [segments x frames] block each, no per-frame gathers
    todo = todo[np.argsort(ci[todo], kind="stable")]
    _, first, counts = np.unique(ci[todo], return_index=True, return_counts=True)
    ragged = []
    for f, c in zip(first.tolist(), counts.tolist()):
        grp = todo[f : f + c]
        if c < 8:
            ragged.append(grp)
            continue
        i0 = int(ci[grp[0]])
        grp = grp[np.argsort(cj[grp])]
        nk_all = int(cj[grp[-1]]) - i0 - 1
        # chunks of segments of similar length keep the padded block close to the triangle
        step = max(1, min(64, _CELLS // max(nk_all, 1)))
        for r0 in range(0, grp.size, step):
            sub = grp[r0 : r0 + step]
            jj = cj[sub]
            k = np.arange(i0 + 1, int(jj[-1]))[None, :]
            err = _segment_errors(cols, np.full((sub.size, 1), i0), jj[:, None], k, metric)
            err = np.where(k < jj[:, None], err, -np.inf)
            mx = err.max(axis=1)
            good = mx <= eta
            ok[sub] = good
            if not good.all():
                worst[sub[~good]] = k[0, np.argmax(err[~good], axis=1)]
    if not ragged:
        return ok, worst
    todo = np.concatenate(ragged)
    start = 0
    while start < todo.size:
        csum = np.cumsum(lengths[todo[start:]])
        stop = start + max(1, int(np.searchsorted(csum, _CELLS, side="right")))
        sel = todo[start:stop]
        L = lengths[sel]
        offs = np.concatenate([[0], np.cumsum(L)[:-1]])
        total = int(L.sum())
        seg = np.repeat(np.arange(sel.size), L)
        k = np.arange(total) - offs[seg] + ci[sel][seg] + 1
        err = _segment_errors(cols, ci[sel][seg], cj[sel][seg], k, metric)
        mx = np.maximum.reduceat(err, offs)
        good = mx <= eta
        ok[sel] = good
        bad = ~good
        if bad.any():
            at = np.minimum.reduceat(np.where(err == mx[seg], np.arange(total), total), offs)
            worst[sel[bad]] = k[at[bad]]
        start = stop
    return ok, worst


def _pass_samples(cols, I, J, samples, eta, metric) -> np.ndarray:
    """Exact kernel at a few frames per segment (I, J) (same shapes); False where one exceeds eta."""
    ok = np.ones(I.shape, dtype=bool)
    for s in samples:
        m = ok & (s > I) & (s < J)
        if m.any():
            idx = np.nonzero(m)
            ok[idx] = _segment_errors(cols, I[idx], J[idx], s[idx], metric) <= eta
    return ok


def _layer_members(cols, F, reach_F, groups, cand, eta, metric) -> np.ndarray:
    """Which candidates j have a feasible segment from some row of the layer F (any one will do).

    Each j first tries its nearest row (the shortest check); the worst frame of a failed
    check is kept. For the rest, whole groups of nearby rows are ruled out at once: a
    frame k after the group that is farther than eta + rho from the segment (apex, p_j) is
    farther than eta from the segment of every row within rho of the apex. The rows of
    the surviving groups are then tried nearest first, testing a few frames (the worst
    frames of the failed checks of that j first) before each full check.
    """
    member = np.zeros(cand.size, dtype=bool)
    p0 = np.searchsorted(F, cand) - 1
    viol = np.full((cand.size, _N_VIOLATORS), -1, dtype=np.int64)
    idx = np.flatnonzero(p0 >= 0)
    idx = idx[reach_F[p0[idx]] >= cand[idx]]
    if idx.size:
        I0, J0 = F[p0[idx]], cand[idx]
        sm = _pass_samples(cols, I0, J0, [(I0 + J0) // 2], eta, metric)
        ok, worst = _check(cols, I0[sm], J0[sm], eta, metric)
        member[idx[sm][ok]] = True
        viol[idx[sm][~ok], 0] = worst[~ok]
    open_ = np.flatnonzero(~member & (p0 >= 1))
    if not open_.size:
        return member
    ga, gb, grho = groups
    g_reach = reach_F[ga]
    pj, pr = [], []
    step = max(1, _CELLS // ga.size)
    for c0 in range(0, open_.size, step):
        o = open_[c0 : c0 + step]
        # groups with a row before j's nearest row, and a horizon reaching j
        jo, go = np.nonzero((ga[None, :] < p0[o][:, None]) & (g_reach[None, :] >= cand[o][:, None]))
        J = cand[o][jo]
        A = F[ga[go]]
        last = F[np.minimum(gb[go], p0[o][jo]) - 1]  # last row of the group that can be used
        alive = np.ones(jo.size, dtype=bool)
        span = J - last - 1
        strided = [last + 1 + (span * q) // _STRIDE_SAMPLES for q in range(1, _STRIDE_SAMPLES)]
        for k in [viol[o][jo, 0], (A + J) // 2, *strided]:
            m = alive & (k > last) & (k < J)
            if m.any():
                w = np.flatnonzero(m)
                err = _segment_errors(cols, A[w], J[w], k[w], metric)
                alive[w[err > eta + grho[go[w]]]] = False
        jo, go = jo[alive], go[alive]
        # expand the surviving groups into rows (positions < p0[j])
        n_rows = np.minimum(gb[go], p0[o][jo]) - ga[go]
        rows = np.repeat(ga[go], n_rows) + (np.arange(n_rows.sum()) - np.repeat(np.cumsum(n_rows) - n_rows, n_rows))
        pj.append(np.repeat(o[jo], n_rows))
        pr.append(rows)
    pj = np.concatenate(pj)
    pr = np.concatenate(pr)
    if not pj.size:
        return member
    order = np.lexsort((-pr, pj))  # by j, nearest row first
    pj, pr = pj[order], pr[order]
    groups_j, g_start = np.unique(pj, return_index=True)
    g_len = np.diff(np.append(g_start, pj.size))
    g_of = np.repeat(np.arange(groups_j.size), g_len)
    rank = np.arange(pj.size) - g_start[g_of]
    ptr = np.zeros(groups_j.size, dtype=np.int64)
    g_open = np.ones(groups_j.size, dtype=bool)
    width = 4
    while g_open.any():
        sel = np.flatnonzero(g_open[g_of] & (rank >= ptr[g_of]) & (rank < ptr[g_of] + width))
        I, J = F[pr[sel]], cand[pj[sel]]
        V = viol[pj[sel]]
        okw = _pass_samples(cols, I, J, [V[:, v] for v in range(_N_VIOLATORS)] + [(I + J) // 2], eta, metric)
        surv = sel[okw]
        first_of = np.full(groups_j.size, -1, dtype=np.int64)
        uniq, at = np.unique(g_of[surv], return_index=True)
        first_of[uniq] = surv[at]
        touched = np.unique(g_of[sel])
        ptr[touched[first_of[touched] < 0]] += width
        has = touched[first_of[touched] >= 0]
        if has.size:
            q = first_of[has]
            ok, worst = _check(cols, F[pr[q]], cand[pj[q]], eta, metric)
            member[pj[q[ok]]] = True
            g_open[has[ok]] = False
            jv = pj[q[~ok]]
            viol[jv, 1:] = viol[jv, :-1]
            viol[jv, 0] = worst[~ok]
            ptr[has[~ok]] = rank[q[~ok]] + 1
        g_open &= ptr < g_len
        width *= 4
    return member


def _earliest_pred(cols, F, reach_F, j, eta, metric) -> int:
    """The earliest row i of the layer F with a feasible segment (i, j)."""
    cand = F[(F < j) & (reach_F >= j)]
    viol: list[int] = []
    for s in range(0, cand.size, 64):
        I = cand[s : s + 64]
        J = np.full_like(I, j)
        samples = [(I + J) // 2] + [np.full_like(I, v) for v in viol[-_N_VIOLATORS:]]
        idx = np.flatnonzero(_pass_samples(cols, I, J, samples, eta, metric))
        for c in range(0, idx.size, 8):
            sub = I[idx[c : c + 8]]
            ok, worst = _check(cols, sub, np.full_like(sub, j), eta, metric)
            if ok.any():
                return int(sub[np.argmax(ok)])
            viol.extend(worst.tolist())
    raise AssertionError(f"no predecessor found for frame {j}; this is a bug")  # pragma: no cover


def _group_rows(P: np.ndarray, F: np.ndarray, radius: float) -> list[tuple[int, int, float]]:
    """Split the sorted rows F into runs whose points lie within ``radius`` of the run's
    first point: [(first position in F, end position in F (exclusive), max distance)]."""
    pts = P[F]
    out = []
    a = 0
    while a < F.size:
        w = 64
        while True:  # look ahead in growing windows until a row leaves the radius
            dd = np.sqrt(((pts[a : a + w] - pts[a]) ** 2).sum(axis=1))
            far = np.flatnonzero(dd > radius)
            if far.size or a + w >= F.size:
                break
            w *= 4
        b = a + (int(far[0]) if far.size else dd.size)
        out.append((a, b, float(dd[: b - a].max())))
        a = b
    return out


def _layer_horizons(Ps, F, eta, eta_c, metric, offsets):
    """Sound horizons of the rows of the layer F (sorted), and the row groups they came from.

    Geometric: one scan per group of nearby rows (apex = the group's first point, budget
    eta + the group's radius rho, frames after the group's last row). Time: one scan per
    row with the ball rule (much tighter for time-linear segments); groups are single rows.
    Returns (reach [|F|], groups [(start, end) positions in F, apex row, rho] as arrays).
    """
    if metric == "time" or _GROUP_RADIUS <= 0:
        reach = _horizons(Ps, Ps[F], F + 1, np.full(F.size, eta_c), metric, offsets)
        pos = np.arange(F.size)
        return reach, (pos, pos + 1, np.zeros(F.size))
    groups = _group_rows(Ps, F, _GROUP_RADIUS * eta)
    a = np.array([g[0] for g in groups])
    b = np.array([g[1] for g in groups])
    rho = np.array([g[2] for g in groups]) * (1 + 1e-9) + 1e-12 * float(np.abs(Ps).max())
    hz = _horizons(Ps, Ps[F[a]], F[b - 1] + 1, eta_c + rho, metric, offsets)
    return np.repeat(hz, b - a), (a, b, rho)


def _shortest_path(P: np.ndarray, eta: float, metric: str) -> np.ndarray:
    T = len(P)
    cols = tuple(np.ascontiguousarray(P[:, d]) for d in range(P.shape[1]))
    Ps = P if P.shape[1] >= 2 else np.concatenate([P, np.zeros_like(P)], axis=1)
    # slack for the pruning rules only (never for the decision): covers rounding
    eta_c = eta * (1 + 1e-9) + 1e-12 * float(np.abs(P).max()) + 1e-300
    offsets = _scan_offsets(T - 1)
    dist = np.full(T, -1, dtype=np.int64)
    reach = np.full(T, -1, dtype=np.int64)
    dist[0] = 0
    layers = [np.zeros(1, dtype=np.int64)]
    while dist[T - 1] < 0:
        F = layers[-1]
        reach[F], groups = _layer_horizons(Ps, F, eta, eta_c, metric, offsets)
        hi = int(reach[F].max())
        cand = np.arange(int(F[0]) + 1, hi + 1)
        cand = cand[dist[cand] < 0]
        member = _layer_members(cols, F, reach[F], groups, cand, eta, metric)
        new = cand[member]
        if new.size == 0:  # pragma: no cover - (i, i+1) is always feasible
            raise AssertionError("AWE search stalled; this is a bug")
        dist[new] = len(layers)
        layers.append(new)
    # backtrack with the earliest predecessor of the previous layer
    path = [T - 1]
    for L in range(dist[T - 1] - 1, 0, -1):
        F = layers[L]
        path.append(_earliest_pred(cols, F, reach[F], path[-1], eta, metric))
    return np.asarray(path[::-1], dtype=np.int64)


def awe_waypoints(
    positions: np.ndarray,
    eta: float,
    metric: Metric = "geometric",
    *,
    force: Sequence[int] | np.ndarray | None = None,
) -> np.ndarray:
    """Exact minimal AWE waypoints of a trajectory.

    positions: float [T, D] (or [T]); eta: error budget (same unit as positions).
    Returns the sorted waypoint indices, int64 [W]: index 0 (the implicit start) is not
    returned, T-1 always is (for T >= 2). ``force``: indices that must be waypoints
    (e.g. gripper open/close changes); the result is then the smallest set containing
    them, found by solving each piece between forced indices exactly.
    Raises ValueError for NaN/inf positions, a bad shape, eta < 0 or an unknown metric.
    """
    P = _validate(positions, eta, metric)
    T = len(P)
    if T <= 1:
        return np.empty(0, dtype=np.int64)
    cuts = [0, T - 1]
    if force is not None:
        f = np.asarray(list(force), dtype=np.int64)
        if f.size and (f.min() < 0 or f.max() > T - 1):
            raise ValueError(f"forced waypoints must lie in [0, {T - 1}], got {f.min()}..{f.max()}")
        cuts = sorted(set(cuts) | set(f.tolist()))
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        if b - a == 1:
            out.append(np.array([b], dtype=np.int64))
        elif b - a < _SMALL_T:
            out.append(awe_waypoints_bruteforce(P[a : b + 1], eta, metric) + a)
        else:
            out.append(_shortest_path(P[a : b + 1], eta, metric) + a)
    return np.concatenate(out)


# --------------------------------------------------------------------------- stage


class KeyframesConfig(BaseModel):
    """Config of the ``keyframes`` stage."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    eta: float = Field(default=0.05, ge=0, description="AWE error budget (m), paper tab:hparams-clustering")
    metric: Metric = "geometric"
    gripper_waypoints: bool = Field(default=True, description=(
        "force waypoints where the commanded gripper action flips (grasps and releases become keyframes)"))
    gripper_close_above: float = Field(default=0.5, description="the command closes the gripper once it reaches this")
    gripper_open_below: float = Field(default=0.25, description=(
        "... and opens it again once it falls to this (hysteresis; at most gripper_close_above)"))
    strict: bool = Field(default=False, description="fail the stage on any bad episode instead of recording it and going on")


    @model_validator(mode="after")
    def _hysteresis(self) -> "KeyframesConfig":
        if self.gripper_open_below > self.gripper_close_above:
            raise ValueError(f"gripper_open_below ({self.gripper_open_below}) must not exceed gripper_close_above "
                             f"({self.gripper_close_above})")
        return self


GRIPPER_CLOSE_ABOVE = 0.5
GRIPPER_OPEN_BELOW = 0.25


def gripper_closed(gripper_action: np.ndarray, close_above: float = GRIPPER_CLOSE_ABOVE,
                   open_below: float = GRIPPER_OPEN_BELOW) -> np.ndarray:
    """bool [T]: whether the commanded gripper (larger = closer) is closed at each step.

    Hysteresis: closed from a step whose command is >= ``close_above`` until one whose command is <= ``open_below``,
    open otherwise (step 0 is closed when its command is >= ``close_above``).
    """
    a = np.asarray(gripper_action, dtype=np.float64)
    if open_below > close_above:
        raise ValueError(f"open_below ({open_below}) must not exceed close_above ({close_above})")
    out = np.zeros(a.size, dtype=bool)
    closed = False
    for t in range(a.size):
        if (not closed and a[t] >= close_above) or (closed and a[t] <= open_below):
            closed = not closed
        out[t] = closed
    return out


def gripper_changes(gripper_action: np.ndarray, close_above: float = GRIPPER_CLOSE_ABOVE,
                    open_below: float = GRIPPER_OPEN_BELOW) -> np.ndarray:
    """Steps t >= 1 at which the commanded gripper flips open <-> closed (:func:`gripper_closed`'s state changes)."""
    closed = gripper_closed(gripper_action, close_above, open_below)
    return np.flatnonzero(closed[1:] != closed[:-1]) + 1


KEYFRAME_COLUMNS = (
    "episode", "task", "instruction", "variation", "seed", "success", "t", "rank", "T", "progress",
    "ee_x", "ee_y", "ee_z", "gripper", "gripper_action", "forced", "endpoint",
)


def episode_keyframes(ep, config: KeyframesConfig) -> tuple[list[dict], list[str]]:
    """Keyframe rows of one episode's step table (sorted by t); returns (rows, warnings)."""
    warnings: list[str] = []
    e = int(ep["episode"].iloc[0])
    T = len(ep)
    t_col = ep["t"].to_numpy()
    if not np.array_equal(t_col, np.arange(T)):
        raise ValueError(f"episode {e}: steps are not t = 0..{T - 1} without gaps")
    P = ep[["ee_x", "ee_y", "ee_z"]].to_numpy(dtype=np.float64)
    bad = ~np.isfinite(P).all(axis=1)
    if bad.any():
        raise ValueError(
            f"episode {e}: end-effector position is NaN/inf at {int(bad.sum())} steps (first t = {np.flatnonzero(bad)[:5].tolist()})"
        )
    if T < 2:
        warnings.append(f"episode {e}: only {T} step(s); it has no keyframes")
        return [], warnings
    force = (gripper_changes(ep["gripper_action"].to_numpy(), config.gripper_close_above, config.gripper_open_below)
             if config.gripper_waypoints else None)
    wps = awe_waypoints(P, config.eta, config.metric, force=force)
    forced = set(force.tolist()) if force is not None else set()
    first = ep.iloc[0]
    success = bool(ep["success"].astype(bool).max())
    rows = []
    for rank, t in enumerate(wps.tolist()):
        s = ep.iloc[t]
        rows.append({
            "episode": e, "task": str(first["task"]), "instruction": str(first["instruction"]),
            "variation": int(first["variation"]), "seed": int(first["seed"]), "success": success,
            "t": int(t), "rank": rank, "T": T, "progress": t / T,
            "ee_x": float(s["ee_x"]), "ee_y": float(s["ee_y"]), "ee_z": float(s["ee_z"]),
            "gripper": float(s["gripper"]), "gripper_action": float(s["gripper_action"]),
            "forced": t in forced, "endpoint": t == T - 1,
        })
    return rows, warnings


def run_keyframes(run_dir: Path, config: KeyframesConfig | None = None) -> Path:
    """The ``keyframes`` stage: AWE waypoints of every recorded episode -> keyframes.parquet."""
    import pandas as pd
    from rich.progress import track

    from eventsae.io import atomic_write_json
    from eventsae.rollouts import Rollouts
    from eventsae.rundir import RunDirError, is_complete, mark_complete, prepare_stage, reopen_stage, require_recording

    config = config or KeyframesConfig()
    run_dir = Path(run_dir)
    lay = RunLayout(run_dir)
    sdir = lay.events_stage("keyframes")
    out = lay.keyframes
    rollouts = Rollouts.open(run_dir)  # refuses a run without recorded rollouts before anything is written
    require_recording(run_dir)
    prepare_stage(sdir, config.model_dump())
    if is_complete(sdir) and out.exists():
        log.info("keyframes: %s is complete, skipping", out)
        return out
    reopened = reopen_stage(sdir, [out])
    if reopened:
        log.warning("keyframes: computed again: %s", reopened)
    steps = rollouts.steps()
    rows: list[dict] = []
    failures: list[dict] = []
    warnings: list[str] = []
    groups: list[tuple[Any, pd.DataFrame]] = list(steps.groupby("episode", sort=True))
    for e, ep in track(groups, description="AWE keyframes", transient=True):
        try:
            r, w = episode_keyframes(ep, config)
        except ValueError as exc:
            if config.strict:
                raise
            failures.append({"episode": int(e), "error": str(exc)})
            log.warning("keyframes: %s", exc)
            continue
        rows.extend(r)
        warnings.extend(w)
        for msg in w:
            log.warning("keyframes: %s", msg)
    if not rows:
        atomic_write_json(sdir / FAILURES_FILE, {"failures": failures, "warnings": warnings})
        raise RunDirError(f"{run_dir}: no episode yielded keyframes ({len(failures)} failed); see {sdir / FAILURES_FILE}")
    df = pd.DataFrame(rows, columns=list(KEYFRAME_COLUMNS))
    atomic_write_parquet(out, df)
    atomic_write_json(sdir / FAILURES_FILE, {"failures": failures, "warnings": warnings})
    n_eps = len(groups) - len(failures)
    n_end = int(np.count_nonzero(np.asarray(df["endpoint"], dtype=bool)))
    n_grip = int(np.count_nonzero(np.asarray(df["forced"], dtype=bool)))
    n_kin = len(df) - n_end  # the keyframes that can become events
    # served episodes: steps whose position the server integrated from the commanded actions (eventsae serve)
    n_integrated = int(np.asarray(steps["ee_from_actions"], dtype=bool).sum()) if "ee_from_actions" in steps else 0
    if n_integrated:
        log.warning("keyframes: %d of %d steps have end-effector positions integrated from the commanded actions, "
                    "not measured (column ee_from_actions)", n_integrated, len(steps))
    mark_complete(sdir, {
        "ee_path": "integrated from actions at some steps" if n_integrated else "as recorded",
        "ee_from_actions_steps": n_integrated,
        "episodes": n_eps, "keyframes": len(df), "keyframes_per_rollout": len(df) / max(n_eps, 1),
        "endpoints": n_end, "keyframes_without_endpoint": n_kin,
        "keyframes_per_rollout_without_endpoint": n_kin / max(n_eps, 1),
        "gripper_keyframes": n_grip, "failed_episodes": [f["episode"] for f in failures],
    }, outputs=[out], inputs=[lay.episodes])
    log.info("keyframes: %d keyframes over %d episodes (%.2f per rollout; %.2f without the episode's last step, "
             "%d at gripper changes) -> %s", len(df), n_eps, len(df) / max(n_eps, 1), n_kin / max(n_eps, 1), n_grip, out)
    return out
