"""AWE keyframes: exact layered search vs the plain exact DP and the published AWE DP, side by side.

Baselines, measured in the same run on the same trajectories:

* ``bruteforce``: ``eventsae.events.keyframes.awe_waypoints_bruteforce``, the exact dynamic
  programme over all O(T^2) segments, each checked on all its frames with numpy (O(T^3)).
* ``published``: the dynamic programme of the AWE release (``dp_waypoint_selection`` with
  ``pos_only_geometric_waypoint_trajectory``), re-implemented here with the same recurrence
  and cost profile: for each end frame i and each k in 1..i-1, the segment k -> i is checked
  point by point (numpy per point), it must be strictly below eta, and the count comes
  from memo[k - 1]. Its result is checked against the budget and against the exact
  minimum, to show where it differs.

Trajectories: ``scripted`` (minimum-jerk moves through random targets in a Meta-World-sized
box, 2 mm noise, the shape of scripted-expert rollouts) and ``walk`` (a smoothed random
walk scaled to 0.3 m, curvier). eta = 0.05 m, metric geometric unless --metric.

    .venv/bin/python benchmarks/bench_awe.py                 # T = 300, 1000, 10000; published at T = 300
    .venv/bin/python benchmarks/bench_awe.py --published-T 0 # skip the slow published baseline
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from eventsae.events.keyframes import awe_waypoints, awe_waypoints_bruteforce, max_reconstruction_error


def scripted(T: int, rng: np.random.Generator, n_targets: int = 8, noise: float = 0.002) -> np.ndarray:
    tg = rng.uniform([-0.3, 0.4, 0.05], [0.3, 0.9, 0.3], size=(n_targets, 3))
    cuts = np.sort(rng.choice(np.arange(1, T - 1), n_targets - 2, replace=False))
    bounds = np.concatenate([[0], cuts, [T - 1]])
    P = np.zeros((T, 3))
    for a, b, p, q in zip(bounds[:-1], bounds[1:], tg[:-1], tg[1:]):
        s = np.linspace(0, 1, b - a + 1)
        s = 10 * s**3 - 15 * s**4 + 6 * s**5
        P[a : b + 1] = p + s[:, None] * (q - p)
    return P + rng.normal(scale=noise, size=P.shape)


def walk(T: int, rng: np.random.Generator, scale: float = 0.3) -> np.ndarray:
    x = np.cumsum(rng.normal(size=(T + 120, 3)), axis=0)
    k = np.exp(-0.5 * (np.arange(-60, 61) / 20.0) ** 2)
    x = np.stack([np.convolve(x[:, d], k / k.sum(), mode="valid") for d in range(3)], axis=1)[:T]
    return (x - x.min(0)) / (np.ptp(x, 0) + 1e-12) * scale


def _point_segment(p, a, b):
    ab, ap = b - a, p - a
    den = float(np.dot(ab, ab))
    t = 0.0 if den == 0 else float(np.clip(np.dot(ap, ab) / den, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def published_dp(P: np.ndarray, eta: float) -> list[int]:
    """The AWE release's DP recurrence and per-point error loop (see the module docstring)."""
    T = len(P)
    memo = {i: (0, []) for i in range(T)}
    memo[1] = (1, [1])
    for i in range(1, T):
        best, best_w = float("inf"), []
        for k in range(1, i):
            err = max((_point_segment(P[m], P[k], P[i]) for m in range(k, i)), default=0.0)
            if err < eta:
                cnt = 1 + memo[k - 1][0]
                if cnt < best:
                    best, best_w = cnt, memo[k - 1][1] + [i]
        memo[i] = (best, best_w)
    return sorted(set(memo[T - 1][1]) | {T - 1})


def timed(fn, *a, repeat: int = 1, **kw):
    """(best wall seconds, CPU seconds of that call, result) over ``repeat`` calls.

    CPU time is reported beside wall time because the machine is shared: it moves much
    less with other jobs' load (all methods here run on one thread)."""
    best, cpu, out = float("inf"), float("inf"), None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn(*a, **kw)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        if dt < best:
            best, cpu = dt, dc
    return best, cpu, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--T", type=int, nargs="+", default=[300, 1000, 10000])
    ap.add_argument("--bruteforce-T", type=int, default=300, help="largest T for the O(T^3) exact DP")
    ap.add_argument("--published-T", type=int, default=300, help="T for the published DP (0: skip)")
    ap.add_argument("--eta", type=float, default=0.05)
    ap.add_argument("--metric", default="geometric", choices=["geometric", "time"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"# AWE benchmark: {platform.node()} {platform.processor() or platform.machine()}, eta={args.eta}, metric={args.metric}")
    print(f"# {time.strftime('%Y-%m-%d %H:%M')}")
    print(f"{'traj':9s} {'T':>6s} {'method':11s} {'wall s':>9s} {'cpu s':>9s} {'waypoints':>9s} {'max err':>8s} {'cpu ratio':>9s}")
    awe_waypoints(walk(100, np.random.default_rng(0)), args.eta)  # warm-up (imports, first calls)
    for name, gen in (("scripted", scripted), ("walk", walk)):
        for T in args.T:
            P = gen(T, np.random.default_rng(args.seed + T))
            t_ours, c_ours, w = timed(awe_waypoints, P, args.eta, args.metric, repeat=args.repeat if T <= 1000 else 1)
            err = max_reconstruction_error(P, w, args.metric)
            print(f"{name:9s} {T:6d} {'exact-fast':11s} {t_ours:9.4f} {c_ours:9.4f} {len(w):9d} {err:8.4f} {'1':>9s}", flush=True)
            if T <= args.bruteforce_T:
                t_bf, c_bf, wb = timed(awe_waypoints_bruteforce, P, args.eta, args.metric)
                same = "same" if np.array_equal(w, wb) else "DIFFERENT"
                print(f"{name:9s} {T:6d} {'bruteforce':11s} {t_bf:9.4f} {c_bf:9.4f} {len(wb):9d} "
                      f"{max_reconstruction_error(P, wb, args.metric):8.4f} {c_bf / c_ours:8.0f}x  ({same} waypoints)", flush=True)
            if args.metric == "geometric" and T == args.published_T:
                t_pub, c_pub, wp = timed(published_dp, P, args.eta)
                perr = max_reconstruction_error(P, wp)
                print(f"{name:9s} {T:6d} {'published':11s} {t_pub:9.4f} {c_pub:9.4f} {len(wp):9d} {perr:8.4f} {c_pub / c_ours:8.0f}x  "
                      f"({'within' if perr <= args.eta else 'OVER'} budget; minimum is {len(w)})", flush=True)


if __name__ == "__main__":
    main()
