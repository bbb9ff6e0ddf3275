import math

import numpy as np
import pytest

from eventsae import stats


def test_wilson_known_values():
    # Reference values of the Wilson score interval (z = 1.959964).
    iv = stats.wilson_interval(8, 10)
    assert iv.estimate == pytest.approx(0.8)
    assert iv.low == pytest.approx(0.4902, abs=1e-4)
    assert iv.high == pytest.approx(0.9433, abs=1e-4)
    iv0 = stats.wilson_interval(0, 10)
    assert iv0.low == pytest.approx(0.0, abs=1e-12)
    assert iv0.high == pytest.approx(0.2775, abs=1e-4)
    assert math.isnan(stats.wilson_interval(0, 0).estimate)
    with pytest.raises(ValueError):
        stats.wilson_interval(11, 10)


def test_success_rate_rejects_non_binary():
    with pytest.raises(ValueError, match="0/1"):
        stats.success_rate([0, 1, 2])


def test_paired_interval_is_informative_when_all_pairs_agree():
    y = np.ones(20, int)
    iv = stats.paired_delta_interval(y, y)
    assert iv.estimate == 0.0
    assert iv.low < -0.05 and iv.high >= 0.0  # a t-interval on zero differences would be [0, 0]


def test_paired_interval_coverage_by_simulation():
    """Newcombe's paired interval covers the true delta about 95% of the time (correlated pairs)."""
    rng = np.random.default_rng(0)
    n, reps = 40, 800
    p_base, p_cond, rho_u = 0.8, 0.6, 0.5
    true_delta = p_cond - p_base
    cover = 0
    for _ in range(reps):
        u_shared = rng.random(n)
        u1 = np.where(rng.random(n) < rho_u, u_shared, rng.random(n))
        u0 = np.where(rng.random(n) < rho_u, u_shared, rng.random(n))
        cond, base = (u1 < p_cond).astype(int), (u0 < p_base).astype(int)
        iv = stats.paired_delta_interval(cond, base)
        cover += iv.low <= true_delta <= iv.high
    assert 0.92 <= cover / reps <= 0.99


def test_paired_interval_is_narrower_than_unpaired_for_correlated_pairs():
    rng = np.random.default_rng(1)
    base = (rng.random(100) < 0.7).astype(int)
    cond = base.copy()
    flip = rng.choice(100, 8, replace=False)
    cond[flip] = 0
    paired = stats.paired_delta_interval(cond, base)
    w1, w0 = stats.success_rate(cond), stats.success_rate(base)
    unpaired_width = (w1.high - w1.low) + (w0.high - w0.low)
    assert paired.high - paired.low < 0.6 * unpaired_width
    assert paired.estimate == pytest.approx(cond.mean() - base.mean())
    assert paired.high < 0.0  # the drop is detected


def test_paired_mean_delta_interval_methods():
    base = np.array([1, 1, 1, 1, 0, 1, 1, 1, 1, 1] * 3)
    cond = np.stack([np.zeros(30), base, np.zeros(30)])  # two features kill success, one does nothing
    for method in ("newcombe", "bootstrap"):
        iv = stats.paired_mean_delta_interval(cond, base, method=method, seed=3)
        assert iv.estimate == pytest.approx(-(2 / 3) * base.mean())
        assert iv.low <= iv.estimate <= iv.high and iv.high < 0
    again = stats.paired_mean_delta_interval(cond, base, method="bootstrap", seed=3)
    assert again.low == stats.paired_mean_delta_interval(cond, base, method="bootstrap", seed=3).low
    # K = 1 reduces to Newcombe's paired interval
    rng = np.random.default_rng(2)
    y, b = (rng.random(25) < 0.6).astype(int), (rng.random(25) < 0.8).astype(int)
    one, ref = stats.paired_mean_delta_interval(y[None], b), stats.paired_delta_interval(y, b)
    assert (one.low, one.high) == pytest.approx((ref.low, ref.high))
    # every seed giving the same difference: the bootstrap collapses, the score interval does not
    flat = stats.paired_mean_delta_interval(np.stack([np.zeros(20), np.ones(20)]), np.ones(20))
    assert flat.estimate == -0.5 and flat.low < -0.55 and -0.5 < flat.high < -0.2


def test_paired_mean_delta_coverage_by_simulation():
    rng = np.random.default_rng(5)
    n, reps = 30, 600
    p_feat = np.array([0.3, 0.7, 0.9])
    cover = 0
    for _ in range(reps):
        u = rng.random(n)  # a shared per-seed difficulty correlates all conditions with the baseline
        base = (np.where(rng.random(n) < 0.5, u, rng.random(n)) < 0.85).astype(int)
        cond = np.stack([(np.where(rng.random(n) < 0.5, u, rng.random(n)) < p).astype(int) for p in p_feat])
        iv = stats.paired_mean_delta_interval(cond, base)
        cover += iv.low <= p_feat.mean() - 0.85 <= iv.high
    assert 0.93 <= cover / reps <= 0.995


def test_feature_permutation_exact_and_monte_carlo():
    ranking = [-0.5, -0.4, -0.6]
    random = [0.0, -0.02, 0.02]
    assert stats.feature_permutation_pvalue(ranking, random) == pytest.approx(1 / 20)
    assert stats.feature_permutation_pvalue(random, ranking) == pytest.approx(1.0)
    # Large K: Monte Carlo, seeded.
    rng = np.random.default_rng(0)
    r1, r2 = rng.normal(-1, 0.3, 40), rng.normal(0, 0.3, 40)
    p = stats.feature_permutation_pvalue(r1, r2, n_resamples=2000, seed=1)
    assert p < 0.01
    assert p == stats.feature_permutation_pvalue(r1, r2, n_resamples=2000, seed=1)
    p_null = stats.feature_permutation_pvalue(r2[:20], r2[20:], n_resamples=2000, seed=1)
    assert p_null > 0.05


def test_signflip_pvalue():
    x = np.array([0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], float)
    y = np.ones(16)
    assert stats.paired_signflip_pvalue(x, y, seed=0) < 0.01
    assert stats.paired_signflip_pvalue(y, y) == 1.0


def test_finer_metrics():
    assert stats.steps_to_success([False, False, True, True]) == 3
    assert stats.steps_to_success([False, False]) is None
    assert stats.final_distance([[0, 0, 0], [3, 4, 0]], [0, 0, 0]) == pytest.approx(5.0)
    a = np.array([[0, 0, 0], [1, 0, 0]], float)
    assert stats.path_divergence(a, a) == (0.0, 0.0)
    b = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0]], float)
    assert stats.path_divergence(a, b) == (0.0, 0.0)  # early stop held at the final position
    c = b + np.array([0, 1.0, 0])
    mean, mx = stats.path_divergence(a, c)
    assert mean == pytest.approx(1.0) and mx == pytest.approx(1.0)
    with pytest.raises(ValueError):
        stats.path_divergence(np.zeros((0, 3)), a)


def test_mean_success_rate_uses_seed_count():
    y = np.stack([np.ones(10), np.zeros(10)])
    iv = stats.mean_success_rate(y)
    ref = stats.wilson_interval(5, 10)
    assert iv.estimate == 0.5 and (iv.low, iv.high) == pytest.approx((ref.low, ref.high))
    one = stats.mean_success_rate(np.ones((1, 8)))
    assert (one.low, one.high) == pytest.approx((stats.wilson_interval(8, 8).low, 1.0))


def test_paired_change_pvalue_is_exact_mcnemar_for_one_condition():
    from scipy.stats import binomtest

    from eventsae.stats import paired_change_pvalue

    rng = np.random.default_rng(3)
    for _ in range(20):
        base = rng.integers(0, 2, 30)
        cond = np.where(rng.random(30) < 0.3, 1 - base, base)
        b = int(((cond == 1) & (base == 0)).sum())
        c = int(((cond == 0) & (base == 1)).sum())
        expect = 1.0 if b + c == 0 else binomtest(c, b + c, 0.5, alternative="greater").pvalue
        assert paired_change_pvalue(cond, base) == pytest.approx(expect, abs=1e-12)
    # concordant pairs carry no information: adding agreeing seeds leaves p unchanged
    base = np.array([1] * 6)
    cond = np.array([0] * 5 + [1])
    p = paired_change_pvalue(cond, base)
    assert p == pytest.approx(0.5 ** 5)
    assert paired_change_pvalue(np.r_[cond, np.ones(40, int)], np.r_[base, np.ones(40, int)]) == pytest.approx(p)
    assert paired_change_pvalue(np.ones(10), np.ones(10)) == 1.0


def _simulate_rejections(n, s, q, r, k, reps, rng, alternative="two-sided"):
    """Rejection rate (p <= 0.05, ΔSR < 0) of paired_change_pvalue on designs drawn from the flip model: k
    conditions, each baseline success lost with probability q, each failure gained with probability r."""
    from eventsae.stats import paired_change_pvalue

    base = np.r_[np.ones(s, int), np.zeros(n - s, int)]
    hits = 0
    for _ in range(reps):
        u = rng.random((k, n))
        y = np.where(base == 1, u >= q, u < r).astype(int)
        p = paired_change_pvalue(y, base, alternative=alternative, n_resamples=4000, seed=int(rng.integers(1 << 30)))
        hits += p <= 0.05 and y.mean() < base.mean()
    return hits / reps


def test_detectable_drop_has_the_power_it_claims_for_the_two_sided_test_with_reverse_flips():
    from eventsae.stats import detectable_drop, pairs_for_drop, power_at

    # 48 pairs, 35 baseline successes: the one-sided claim the tables used to make, and the two-sided truth
    assert detectable_drop(48, 35, alternative="less") == pytest.approx(0.1346, abs=0.002)
    assert detectable_drop(48, 35) == pytest.approx(0.158, abs=0.003)
    assert power_at(0.135, 48, 35) == pytest.approx(0.65, abs=0.02)
    assert detectable_drop(48, 35, reverse_rate=0.1) > 0.19
    rng = np.random.default_rng(0)
    for n, s, r in ((30, 27, 0.0), (48, 35, 0.1)):
        mde = detectable_drop(n, s, reverse_rate=r)
        q = (mde * n + r * (n - s)) / s  # the flip probability whose expected net drop is mde
        assert 0.74 <= _simulate_rejections(n, s, q, r, 1, 500, rng) <= 0.88, (n, s, r)
        q_half = (mde / 2 * n + r * (n - s)) / s  # at half the drop the power is far lower
        assert _simulate_rejections(n, s, q_half, r, 1, 500, rng) < 0.5
    # K-feature rows: features flipping independently detect less than the same-seed (K = 1) case, and the
    # simulated K = 3 detectable drop has the power it states when the real test runs on simulated designs
    n, s, r = 48, 35, 0.1
    mde3 = detectable_drop(n, s, k=3, reverse_rate=r)
    assert mde3 < detectable_drop(n, s, reverse_rate=r)
    q3 = (mde3 * n + r * (n - s)) / s
    assert 0.72 <= _simulate_rejections(n, s, q3, r, 3, 300, rng) <= 0.9
    assert detectable_drop(30, 0) == float("inf")
    k = pairs_for_drop(0.25, 1.0)
    assert detectable_drop(k, k) <= 0.25 < detectable_drop(k - 1, k - 1)


def test_contrast_power_is_that_of_the_sign_flip_test_between_two_arms():
    """Two rankings' single-feature zero-outs on the same seeds: the detectable difference has ~80% power when
    the seed-level sign-flip test runs on simulated contrasts, and the test keeps its level at no difference."""
    from eventsae.stats import detectable_drop, paired_signflip_pvalue

    n, s, r, qa = 48, 36, 0.1, 0.2
    det = detectable_drop(n, s, reverse_rate=r, against_q=qa)
    assert 0.15 < det < 0.5
    base = np.r_[np.ones(s, int), np.zeros(n - s, int)]
    rng = np.random.default_rng(1)

    def rate(qr, reps=300):
        hits = 0
        for _ in range(reps):
            ya = np.where(base == 1, rng.random(n) >= qa, rng.random(n) < r).astype(float)
            yr = np.where(base == 1, rng.random(n) >= qr, rng.random(n) < r).astype(float)
            p = paired_signflip_pvalue(yr, ya, alternative="two-sided", n_resamples=2000, seed=int(rng.integers(1 << 30)))
            hits += p <= 0.05 and yr.mean() < ya.mean()
        return hits / reps

    assert rate(qa + det * n / s) >= 0.72
    assert rate(qa) <= 0.06  # no difference: rejections in the drop's direction stay under alpha


def test_holm_adjustment_matches_the_step_down_definition_and_controls_the_family():
    from eventsae.stats import holm

    p = np.array([0.01, 0.04, 0.03, np.nan, 0.005, 0.5])
    got = holm(p)
    # sorted: 0.005 (x5), 0.01 (x4), 0.03 (x3), 0.04 (x2), 0.5 (x1), made monotone
    assert np.isnan(got[3])
    assert got[[4, 0, 2, 1, 5]] == pytest.approx([0.025, 0.04, 0.09, 0.09, 0.5])
    # a planted family: 5 real effects among 45 nulls; Holm keeps the family-wise error at 5%, raw p does not
    rng = np.random.default_rng(2)
    any_false_raw = any_false_holm = 0
    for _ in range(400):
        nulls = rng.random(45)
        adj = holm(np.r_[rng.random(5) * 1e-4, nulls])
        any_false_raw += (nulls <= 0.05).any()
        any_false_holm += (adj[5:] <= 0.05).any()
        assert (adj[:5] <= 0.05).all()  # the planted effects survive
    assert any_false_raw / 400 > 0.8 and any_false_holm / 400 <= 0.08
    with pytest.raises(ValueError):
        holm([0.5, 1.5])
