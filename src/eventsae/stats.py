"""Statistics for closed-loop trials: intervals, paired deltas, permutation p-values, finer metrics.

The paper reports bare success-rate means; here every success rate (SR) carries a
95% Wilson score interval, every paired change in SR a 95% interval computed from
the shared episode seeds, and every ranking-versus-random-alive comparison a
permutation p-value.

Conventions: success arrays are 0/1 (bool or int) aligned by episode seed, so
``cond[s]`` and ``base[s]`` are the outcomes of the same (task, seed, variation)
under a condition and under the baseline. Deltas are ``cond - base`` (negative =
the condition lowers success).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy import stats as _st


@dataclass(frozen=True)
class Interval:
    """A point estimate with a two-sided confidence interval."""

    estimate: float
    low: float
    high: float
    n: int
    method: str

    def as_dict(self, name: str) -> dict:
        """``{name: estimate, name_lo: low, name_hi: high}`` for table rows."""
        return {name: self.estimate, f"{name}_lo": self.low, f"{name}_hi": self.high}


def _binary(x, name: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.dtype == bool:
        return arr.astype(np.int64)
    if arr.size and not np.all((arr == 0) | (arr == 1)):
        raise ValueError(f"{name} must hold 0/1 outcomes, got values {np.unique(arr)[:5]}")
    return arr.astype(np.int64)


def _z(confidence: float) -> float:
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    return float(_st.norm.ppf(0.5 + confidence / 2))


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> Interval:
    """Wilson score interval for a binomial proportion ``successes / n``.

    Uses :meth:`scipy.stats.binomtest(...).proportion_ci(method="wilson")`.
    ``n == 0`` gives NaNs (no trials, no estimate).
    """
    successes, n = int(successes), int(n)
    if n < 0 or not 0 <= successes <= max(n, 0):
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, "wilson")
    ci = _st.binomtest(successes, n).proportion_ci(confidence_level=confidence, method="wilson")
    return Interval(successes / n, float(ci.low), float(ci.high), n, "wilson")


def success_rate(outcomes, confidence: float = 0.95) -> Interval:
    """SR of 0/1 outcomes with its Wilson interval."""
    y = _binary(outcomes, "outcomes")
    return wilson_interval(int(y.sum()), int(y.size), confidence)


def mean_success_rate(outcomes, confidence: float = 0.95) -> Interval:
    """SR averaged over K conditions run on the same n seeds, outcomes [K, n].

    The interval is Wilson's at n (the independent seeds) for the per-seed mean success,
    not at K n: the K conditions share their seeds, so they are not independent trials.
    With K = 1 it equals :func:`success_rate`.
    """
    y = np.atleast_2d(np.asarray(outcomes, dtype=np.float64))
    if np.any((y < 0) | (y > 1)):
        raise ValueError("outcomes must lie in [0, 1]")
    n = y.shape[1]
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, "wilson-seeds")
    p = float(y.mean())
    lo, hi = _wilson_bounds(p * n, n, _z(confidence))
    return Interval(p, lo, hi, n, "wilson-seeds")


def _wilson_bounds(k: float, n: int, z: float) -> tuple[float, float]:
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_delta_interval(cond, base, confidence: float = 0.95) -> Interval:
    """Interval for ``SR(cond) - SR(base)`` from paired 0/1 outcomes over shared seeds.

    Newcombe's hybrid score interval for paired proportions (Newcombe 1998, method 10):
    Wilson limits for each margin combined with the phi correlation of the 2x2 table.
    It stays informative at 0% and 100% and when every pair agrees, where a normal
    interval on the per-seed differences collapses to zero width.
    """
    y1, y0 = _binary(cond, "cond"), _binary(base, "base")
    if y1.shape != y0.shape or y1.ndim != 1:
        raise ValueError(f"paired outcomes must be 1-D of equal length, got {y1.shape} and {y0.shape}")
    n = int(y1.size)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, "newcombe-paired")
    z = _z(confidence)
    a = int(np.sum((y1 == 1) & (y0 == 1)))
    b = int(np.sum((y1 == 1) & (y0 == 0)))
    c = int(np.sum((y1 == 0) & (y0 == 1)))
    d = n - a - b - c
    denom = (a + b) * (c + d) * (a + c) * (b + d)
    phi = (a * d - b * c) / math.sqrt(denom) if denom > 0 else 0.0
    lo, hi = _hybrid_score((a + b) / n, (a + c) / n, n, phi, z)
    return Interval((b - c) / n, lo, hi, n, "newcombe-paired")


def _hybrid_score(p1: float, p0: float, n: int, phi: float, z: float) -> tuple[float, float]:
    """Newcombe's method-10 limits for p1 - p0 from Wilson margins at n and correlation phi."""
    l1, u1 = _wilson_bounds(p1 * n, n, z)
    l0, u0 = _wilson_bounds(p0 * n, n, z)
    theta = p1 - p0
    lo = theta - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u0 - p0) + (u0 - p0) ** 2))
    hi = theta + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p0 - l0) + (p0 - l0) ** 2))
    return max(-1.0, lo), min(1.0, hi)


def paired_mean_delta_interval(cond, base, confidence: float = 0.95, method: str = "newcombe", n_resamples: int = 4000,
                               seed: int = 0) -> Interval:
    """Interval for the mean over K conditions of ``SR(cond_k) - SR(base)``, paired by seed.

    ``cond`` is [K, n] (K conditions, e.g. the top-K features of a ranking, each run on
    the same n seeds as the baseline ``base`` [n]); the estimate is
    ``mean_s (mean_k cond[k, s] - base[s])``.

    ``method="newcombe"`` (default) extends Newcombe's paired hybrid score interval to
    the per-seed mean ybar_s = mean_k cond[k, s]: Wilson limits for mean(ybar) and for
    SR(base), each at n (the seeds, conservatively not K n), combined with the Pearson
    correlation of ybar and base. With K = 1 it is exactly :func:`paired_delta_interval`,
    and like it it keeps a nonzero width when every seed gives the same difference.
    ``method="bootstrap"`` resamples seeds (percentile, ``scipy.stats.bootstrap``); it
    collapses to a point in that degenerate case.
    """
    y1 = np.atleast_2d(np.asarray(cond, dtype=np.float64))
    y0 = np.asarray(base, dtype=np.float64)
    if y0.ndim != 1 or y1.shape[1] != y0.shape[0]:
        raise ValueError(f"cond must be [K, n] and base [n] with the same n, got {y1.shape} and {y0.shape}")
    if np.any((y1 < 0) | (y1 > 1)) or np.any((y0 < 0) | (y0 > 1)):
        raise ValueError("outcomes must lie in [0, 1]")
    ybar = y1.mean(axis=0)
    d = ybar - y0
    n = int(d.size)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, method)
    est = float(d.mean())
    if method == "newcombe":
        phi = 0.0
        if ybar.std() > 0 and y0.std() > 0:
            phi = float(np.corrcoef(ybar, y0)[0, 1])
        lo, hi = _hybrid_score(float(ybar.mean()), float(y0.mean()), n, phi, _z(confidence))
        return Interval(est, lo, hi, n, "newcombe-paired-mean")
    if method != "bootstrap":
        raise ValueError(f"method must be 'newcombe' or 'bootstrap', got {method!r}")
    if n == 1 or np.all(d == d[0]):
        return Interval(est, est, est, n, "seed-bootstrap")
    res = _st.bootstrap((d,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                        method="percentile", rng=np.random.default_rng(seed))
    return Interval(est, float(res.confidence_interval.low), float(res.confidence_interval.high), n, "seed-bootstrap")


def paired_contrast_interval(cond, other, confidence: float = 0.95) -> Interval:
    """Interval for ``mean SR(cond) - mean SR(other)`` of two sets of conditions run on the same n seeds.

    ``cond`` [K1, n] and ``other`` [K2, n] (e.g. two rankings' top-K features, each zeroed alone); the estimate is
    the mean over seeds of ybar1_s - ybar2_s. Newcombe's hybrid score interval as in
    :func:`paired_mean_delta_interval`, with the second margin the other arm's per-seed mean instead of a baseline.
    """
    y1 = np.atleast_2d(np.asarray(cond, dtype=np.float64))
    y2 = np.atleast_2d(np.asarray(other, dtype=np.float64))
    if y1.shape[1] != y2.shape[1]:
        raise ValueError(f"both arms need the same seeds, got {y1.shape} and {y2.shape}")
    if np.any((y1 < 0) | (y1 > 1)) or np.any((y2 < 0) | (y2 > 1)):
        raise ValueError("outcomes must lie in [0, 1]")
    a, b = y1.mean(axis=0), y2.mean(axis=0)
    n = int(a.size)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, "newcombe-paired-contrast")
    phi = float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else 0.0
    lo, hi = _hybrid_score(float(a.mean()), float(b.mean()), n, phi, _z(confidence))
    return Interval(float((a - b).mean()), lo, hi, n, "newcombe-paired-contrast")


def _n_assignments(n1: int, n2: int) -> int:
    return math.comb(n1 + n2, n1)


def _tail_pvalue(null: np.ndarray, obs: float, alternative: str, rel_tol: float) -> float:
    """Fraction of a null distribution at least as extreme as ``obs`` (ties within a relative tolerance count)."""
    tol = rel_tol * max(1.0, abs(obs))
    if alternative == "less":
        return float(np.mean(null <= obs + tol))
    if alternative == "greater":
        return float(np.mean(null >= obs - tol))
    if alternative == "two-sided":
        return float(np.mean(np.abs(null) >= abs(obs) - tol))
    raise ValueError(f"alternative must be less, greater or two-sided, got {alternative!r}")


def feature_permutation_pvalue(ranking_deltas, random_deltas, *, alternative: str = "less",
                               n_resamples: int = 20000, seed: int = 0) -> float:
    """p-value that a ranking's features move SR more than random-alive features.

    Inputs are per-feature ΔSR values (one per top-K feature). Under the null the
    ranking's labels are exchangeable with random-alive's; the statistic is
    ``mean(ranking) - mean(random)``. ``alternative="less"`` (default) tests that the
    ranking lowers SR more. Exact over all label assignments when there are at most
    ``n_resamples`` of them (e.g. K = 3 + 3 gives 20, so p >= 0.05), else Monte Carlo.
    """
    x = np.asarray(ranking_deltas, dtype=np.float64)
    y = np.asarray(random_deltas, dtype=np.float64)
    if x.size == 0 or y.size == 0:
        raise ValueError("feature_permutation_pvalue needs at least one feature on each side")
    if _n_assignments(x.size, y.size) <= n_resamples:
        # Exact enumeration (scipy would also do this; done here to avoid its float tie issues).
        pooled = np.concatenate([x, y])
        obs = x.mean() - y.mean()
        stats_ = []
        for idx in combinations(range(pooled.size), x.size):
            mask = np.zeros(pooled.size, bool)
            mask[list(idx)] = True
            stats_.append(pooled[mask].mean() - pooled[~mask].mean())
        return _tail_pvalue(np.asarray(stats_), float(obs), alternative, 1e-12)
    res = _st.permutation_test((x, y), lambda a, b, axis: a.mean(axis=axis) - b.mean(axis=axis),
                               permutation_type="independent", vectorized=True, n_resamples=n_resamples,
                               alternative=alternative, rng=np.random.default_rng(seed))
    return float(res.pvalue)


def paired_signflip_pvalue(cond_mean, other_mean, *, alternative: str = "less",
                           n_resamples: int = 20000, seed: int = 0) -> float:
    """Seed-level paired permutation (sign-flip) p-value for ``mean(cond - other)``.

    ``cond_mean`` and ``other_mean`` are per-seed outcomes (e.g. a ranking's mean
    success over its K features at each seed, and random-alive's). Tests whether the
    difference exceeds rollout-to-rollout noise for these particular features.
    """
    x = np.asarray(cond_mean, dtype=np.float64)
    y = np.asarray(other_mean, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or x.size == 0:
        raise ValueError(f"paired per-seed arrays must be 1-D of equal nonzero length, got {x.shape}, {y.shape}")
    if np.all(x == y):
        return 1.0
    res = _st.permutation_test((x, y), lambda a, b, axis: (a - b).mean(axis=axis), permutation_type="samples",
                               vectorized=True, n_resamples=n_resamples, alternative=alternative,
                               rng=np.random.default_rng(seed))
    return float(res.pvalue)


def paired_change_pvalue(cond, base, *, alternative: str = "less", n_resamples: int = 20000, seed: int = 0) -> float:
    """p-value that a condition changes SR against its paired baseline, from the discordant pairs.

    ``cond`` is [n] or [K, n] outcomes (K conditions on the baseline's n seeds), ``base`` [n].
    The statistic is the mean over seeds of d_s = mean_k cond[k, s] - base[s]; under the null
    each d_s is symmetric about 0, so its sign flips freely (the sign-flip test). Seeds with
    d_s = 0 carry no information and drop out, so the power follows the discordant pairs:
    with K = 1 this is the exact McNemar test (a binomial test on the discordant pairs). Exact
    over all sign patterns for up to 16 nonzero d_s, else Monte Carlo with ``n_resamples``.
    ``alternative="less"``: the condition lowers SR. No discordant pair gives p = 1.
    """
    y1 = np.atleast_2d(np.asarray(cond, dtype=np.float64))
    y0 = np.asarray(base, dtype=np.float64)
    if y0.ndim != 1 or y1.shape[1] != y0.shape[0]:
        raise ValueError(f"cond must be [n] or [K, n] and base [n] with the same n, got {y1.shape} and {y0.shape}")
    d = y1.mean(axis=0) - y0
    d = d[np.abs(d) > 1e-12]
    if d.size == 0:
        return 1.0
    obs = float(d.sum())
    if d.size <= 16:
        signs = 1 - 2 * ((np.arange(2 ** d.size)[:, None] >> np.arange(d.size)[None, :]) & 1)
        sums = signs @ d
    else:
        rng = np.random.default_rng(seed)
        sums = np.concatenate([[obs], (rng.choice([-1.0, 1.0], size=(n_resamples, d.size)) @ d)])
    return _tail_pvalue(sums, obs, alternative, 1e-9)


ASSUMED_REVERSE_RATE = 0.10
"""Reverse-flip rate (a baseline failure that succeeds under the condition) assumed where a run shows none yet:
the rate seen in the quick and standard profiles' zero-out trials (push +20 pp under an edit)."""


def _two_sided_threshold(n_max: int, alpha: float, alternative: str) -> np.ndarray:
    """t[m]: the smallest harmful-minus-helpful count (c - b) among m discordant pairs that the exact
    McNemar test (:func:`paired_change_pvalue` with K = 1) rejects at ``alpha`` (inf where none does)."""
    out = np.full(n_max + 1, np.inf)
    for m in range(1, n_max + 1):
        x = np.arange(m + 1)
        pmf = _st.binom.pmf(x, m, 0.5)
        stat = np.abs(2 * x - m)  # |sum of signs| for every sign count
        for t in range(m % 2, m + 1, 2):
            if alternative == "two-sided":
                p = float(pmf[stat >= t].sum())
            elif alternative == "less":
                p = float(pmf[(2 * x - m) >= t].sum())  # the sign pattern of the observed drop or a larger one
            else:
                raise ValueError(f"alternative must be 'two-sided' or 'less' for a drop, got {alternative!r}")
            if p <= alpha + 1e-12:
                out[m] = t
                break
    return out


def _exact_power_k1(n: int, s: int, q: float, r: float, alpha: float, alternative: str) -> float:
    """P(the exact McNemar test rejects with c > b): c ~ Bin(s, q) harmful flips, b ~ Bin(n - s, r) helpful ones."""
    t = _threshold_table(n, alpha, alternative)
    c = np.arange(s + 1)[:, None]
    b = np.arange(n - s + 1)[None, :]
    pc = _st.binom.pmf(c, s, q)
    pb = _st.binom.pmf(b, n - s, r) if n - s else np.ones((1, 1))
    hit = (c - b) >= t[np.minimum(c + b, n)]
    return float((pc * pb * hit).sum())


@functools.lru_cache(maxsize=256)
def _threshold_table(n: int, alpha: float, alternative: str) -> np.ndarray:
    return _two_sided_threshold(n, alpha, alternative)


def _simulated_arms(base: np.ndarray, k: int, q: float, r: float, u: np.ndarray) -> np.ndarray:
    """Per-seed mean success [S, n] of k conditions under the flip model, from uniforms ``u`` [S, k, n]:
    each baseline success fails with probability q, each baseline failure succeeds with probability r."""
    y = np.where(base[None, None, :] == 1, u >= q, u < r)
    return y.mean(axis=1)


def _signflip_rejects(d: np.ndarray, signs: np.ndarray, alpha: float, alternative: str) -> np.ndarray:
    """Whether the sign-flip test of :func:`paired_change_pvalue` rejects each row of d [S, n] at ``alpha`` in the
    direction of a drop (sum < 0), with Monte Carlo signs [M, n] (the observed pattern counted once)."""
    obs = d.sum(axis=1)
    null = d @ signs.T  # [S, M]
    tol = 1e-9 * np.maximum(1.0, np.abs(obs))
    if alternative == "two-sided":
        extreme = (np.abs(null) >= (np.abs(obs) - tol)[:, None]).sum(axis=1)
    elif alternative == "less":
        extreme = (null <= (obs + tol)[:, None]).sum(axis=1)
    else:
        raise ValueError(f"alternative must be 'two-sided' or 'less' for a drop, got {alternative!r}")
    p = (1 + extreme) / (1 + signs.shape[0])
    return (p <= alpha + 1e-12) & (obs < 0)


class _PowerModel:
    """Power of the paired test that the tables run, by exact sum (K = 1) or by simulating that test (K > 1).

    Model (stated in every table caption): the baseline's ``s`` successes and ``n - s`` failures over ``n`` seeds
    are fixed; each of the K conditions independently turns each baseline success into a failure with probability
    q and each baseline failure into a success with probability r (the reverse-flip rate). The test is
    :func:`paired_change_pvalue` on the per-seed K-mean (exact McNemar for K = 1), two-sided by default; power
    counts rejections in the direction of a drop. ``against_q``: instead of the baseline, the comparison is a
    second arm of K conditions with flip probability ``against_q`` (a contrast of two rankings, tested with
    :func:`paired_signflip_pvalue` on the per-seed difference of the two K-means).
    """

    def __init__(self, n: int, s: int, k: int, r: float, alpha: float, alternative: str, *, against_q: float | None = None,
                 n_sim: int = 1000, n_signs: int = 2000, seed: int = 0):
        if n <= 0 or not 0 <= s <= n or k < 1:
            raise ValueError(f"need n_pairs > 0, 0 <= base_successes <= n_pairs and k >= 1, got n={n}, s={s}, k={k}")
        if not 0 <= r <= 1:
            raise ValueError(f"reverse_rate must lie in [0, 1], got {r}")
        if not 0 < alpha < 1:
            raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
        self.n, self.s, self.k, self.r, self.alpha, self.alternative = n, s, k, r, alpha, alternative
        self.against_q = against_q
        self.exact = k == 1 and against_q is None
        if not self.exact:
            rng = np.random.default_rng(seed)
            self.base = np.r_[np.ones(s, np.int64), np.zeros(n - s, np.int64)]
            self.u = rng.random((n_sim, k, n))
            self.u_against = rng.random((n_sim, k, n)) if against_q is not None else None
            self.signs = rng.choice([-1.0, 1.0], size=(n_signs, n))

    def power(self, q: float) -> float:
        if self.exact:
            return _exact_power_k1(self.n, self.s, q, self.r, self.alpha, self.alternative)
        y = _simulated_arms(self.base, self.k, q, self.r, self.u)
        if self.against_q is None:
            ref = self.base[None, :].astype(np.float64)
        else:
            assert self.u_against is not None
            ref = _simulated_arms(self.base, self.k, self.against_q, self.r, self.u_against)
        return float(_signflip_rejects(y - ref, self.signs, self.alpha, self.alternative).mean())

    def drop_of(self, q: float) -> float:
        """The expected net SR drop (a fraction) at flip probability q (against the baseline or the other arm)."""
        if self.against_q is None:
            return (q * self.s - self.r * (self.n - self.s)) / self.n
        return (q - self.against_q) * self.s / self.n

    def q_of(self, drop: float) -> float:
        if self.against_q is None:
            return (drop * self.n + self.r * (self.n - self.s)) / self.s if self.s else math.inf
        return self.against_q + drop * self.n / self.s if self.s else math.inf

    def detectable(self, power: float) -> float:
        lo_q = 0.0 if self.against_q is None else self.against_q
        if self.s == 0 or self.power(1.0) < power:
            return math.inf
        lo, hi = lo_q, 1.0
        for _ in range(30 if self.exact else 16):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if self.power(mid) >= power else (mid, hi)
        return max(0.0, self.drop_of(hi))


@functools.lru_cache(maxsize=512)
def _detectable_cached(n: int, s: int, k: int, r: float, alpha: float, power: float, alternative: str,
                       against_q: float | None, seed: int) -> float:
    return _PowerModel(n, s, k, r, alpha, alternative, against_q=against_q, seed=seed).detectable(power)


def detectable_drop(n_pairs: int, base_successes: int, *, k: int = 1, alpha: float = 0.05, power: float = 0.8,
                    reverse_rate: float = 0.0, alternative: str = "two-sided", against_q: float | None = None,
                    seed: int = 0) -> float:
    """The smallest expected net SR drop (a fraction, >= 0) that the tables' paired test detects with ``power``.

    The test is the one the tables report: :func:`paired_change_pvalue` on the per-seed mean of ``k`` conditions
    against the paired baseline, two-sided at ``alpha`` unless ``alternative="less"``; exact for k = 1 (McNemar),
    by simulation of that test for k > 1 (1000 simulated designs, 2000 sign patterns each, common random numbers
    across the search). Flip model and ``against_q`` (a contrast of two K-feature arms): :class:`_PowerModel`.
    The drop is net of the reverse flips: ``(q s - reverse_rate (n - s)) / n``. Returns inf when even q = 1 lacks
    the power (too few baseline successes).
    """
    n, s = int(n_pairs), int(base_successes)
    if n <= 0 or not 0 <= s <= n:
        raise ValueError(f"need 0 <= base_successes <= n_pairs and n_pairs > 0, got {s} of {n}")
    if not 0 < alpha < 1 or not 0 < power < 1:
        raise ValueError(f"alpha and power must lie in (0, 1), got {alpha}, {power}")
    aq = None if against_q is None else round(float(against_q), 4)
    return _detectable_cached(n, s, int(k), round(float(reverse_rate), 4), float(alpha), float(power), alternative,
                              aq, int(seed))


def power_at(drop: float, n_pairs: int, base_successes: int, *, k: int = 1, alpha: float = 0.05,
             reverse_rate: float = 0.0, alternative: str = "two-sided", against_q: float | None = None,
             seed: int = 0) -> float:
    """Power of the tables' paired test (see :func:`detectable_drop`) at an expected net SR drop ``drop`` (a
    fraction > 0). NaN when the flip model cannot produce that drop (it would need q > 1)."""
    if not drop > 0:
        raise ValueError(f"drop must be > 0, got {drop}")
    m = _PowerModel(int(n_pairs), int(base_successes), int(k), float(reverse_rate), float(alpha), alternative,
                    against_q=against_q, seed=seed)
    q = m.q_of(float(drop))
    if not 0 <= q <= 1:
        return math.nan
    return m.power(q)


def pairs_for_drop(drop: float, base_sr: float, *, k: int = 1, alpha: float = 0.05, power: float = 0.8,
                   reverse_rate: float = 0.0, alternative: str = "two-sided", max_pairs: int = 2000) -> int:
    """The fewest paired trials whose :func:`detectable_drop` is at most ``drop`` at baseline SR ``base_sr``."""
    if not 0 < drop <= base_sr <= 1:
        raise ValueError(f"need 0 < drop <= base_sr <= 1, got drop={drop}, base_sr={base_sr}")
    for n in range(1, max_pairs + 1):
        if detectable_drop(n, int(round(base_sr * n)), k=k, alpha=alpha, power=power, reverse_rate=reverse_rate,
                           alternative=alternative) <= drop + 1e-12:
            return n
    raise ValueError(f"more than {max_pairs} pairs needed to detect a {drop:.3f} drop at baseline SR {base_sr:.3f}")


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values [m] (NaNs stay NaN and do not count in the family).

    Adjusted p_(i) = max_{j <= i} min(1, (m - j + 1) p_(j)) over the p-values sorted ascending; rejecting the
    adjusted p <= alpha controls the family-wise error rate at alpha.
    """
    p = np.asarray(pvalues, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    if ok.size == 0:
        return out
    if np.any((p[ok] < 0) | (p[ok] > 1)):
        raise ValueError("p-values must lie in [0, 1]")
    order = ok[np.argsort(p[ok], kind="stable")]
    m = order.size
    adj = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(adj)
    return out


# ---------------------------------------------------------------------------------------
# Finer behaviour metrics than binary success.


def steps_to_success(success) -> int | None:
    """Number of env steps until success first latched (1-based), None if never.

    ``success`` is the latched flag after each step, shape [T].
    """
    s = np.asarray(success, dtype=bool)
    hit = np.flatnonzero(s)
    return int(hit[0]) + 1 if hit.size else None


def final_distance(pos, goal) -> float:
    """Euclidean distance between the final position [3] (or last row of [T,3]) and the goal [3]."""
    p = np.asarray(pos, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    p = p[-1] if p.ndim == 2 else p
    g = g[-1] if g.ndim == 2 else g
    return float(np.linalg.norm(p - g))


def _pad_to(path: np.ndarray, n: int) -> np.ndarray:
    if path.shape[0] >= n:
        return path[:n]
    return np.concatenate([path, np.repeat(path[-1:], n - path.shape[0], axis=0)])


def path_divergence(path, baseline_path) -> tuple[float, float]:
    """(mean, max) pointwise distance between two end-effector paths [T,3] and [T',3].

    The shorter path (a rollout that ended early at success) is held at its final
    position up to the longer one's length, so a rollout that stops where the baseline
    stopped has divergence 0.
    """
    a = np.asarray(path, dtype=np.float64)
    b = np.asarray(baseline_path, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or not len(a) or not len(b):
        raise ValueError(f"paths must be non-empty [T, D] arrays of the same D, got {a.shape} and {b.shape}")
    n = max(len(a), len(b))
    dist = np.linalg.norm(_pad_to(a, n) - _pad_to(b, n), axis=1)
    return float(dist.mean()), float(dist.max())


def action_change(actions, baseline_actions) -> float:
    """Mean per-step ||a_t - a'_t|| between two executed action sequences [T, A] and [T', A],
    over the steps both ran (NaN when they share none)."""
    a = np.asarray(actions, dtype=np.float64)
    b = np.asarray(baseline_actions, dtype=np.float64)
    n = min(len(a), len(b))
    if n == 0:
        return math.nan
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"action sequences must be [T, A] arrays of the same A, got {a.shape} and {b.shape}")
    return float(np.linalg.norm(a[:n] - b[:n], axis=1).mean())


__all__ = [
    "Interval",
    "wilson_interval",
    "success_rate",
    "mean_success_rate",
    "paired_delta_interval",
    "paired_mean_delta_interval",
    "paired_contrast_interval",
    "feature_permutation_pvalue",
    "paired_signflip_pvalue",
    "paired_change_pvalue",
    "detectable_drop",
    "power_at",
    "pairs_for_drop",
    "holm",
    "ASSUMED_REVERSE_RATE",
    "steps_to_success",
    "final_distance",
    "path_divergence",
    "action_change",
]
