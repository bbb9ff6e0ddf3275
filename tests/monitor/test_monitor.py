"""The failure monitor: a planted foreshadowing feature is recovered, and the conformal threshold keeps its rate."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from eventsae.monitor.probe import conformal_threshold, first_alarm, prefix_means, split_episodes
from eventsae.monitor.stage import MonitorConfig, fit_monitors, write_monitor

PLANTED = 7
WARNING = 15  # failed episodes: the planted feature fires from this many steps before their end


def _planted(n_episodes: int = 48, m: int = 32, seed: int = 0, warning: int = WARNING):
    """Sparse non-negative codes; in failed episodes feature PLANTED fires over their last ``warning`` steps."""
    rng = np.random.default_rng(seed)
    codes, rows = {}, []
    for e in range(n_episodes):
        task = f"task{e % 2}"
        success = e % 4 != 0 and e % 4 != 1  # half of each task fails
        T = int(rng.integers(40, 70))
        z = rng.exponential(1.0, (T, m)) * (rng.random((T, m)) < 0.2)
        z[:, PLANTED] = 0.2 * rng.random(T)
        if not success:
            z[T - warning:, PLANTED] += 2.0 + 0.3 * rng.random(warning)
        codes[e] = z.astype(np.float32)
        rows.append({"episode": e, "task": task, "success": success})
    raw = {e: c @ np.random.default_rng(1).normal(size=(m, 24)) for e, c in codes.items()}  # a dense mix of the codes
    return {"sae": codes, "raw": raw}, pd.DataFrame(rows)


def test_planted_feature_is_recovered_with_its_lead_time(tmp_path):
    codes, episodes = _planted(n_episodes=80)
    cfg = MonitorConfig(site="backbone.blocks.1.hook_resid_post", false_alarm=0.1)
    fitted, split = fit_monitors(codes, episodes, cfg)
    sae = fitted["sae"]
    assert int(np.argmax(np.abs(sae.probe.coef))) == PLANTED and sae.probe.coef[PLANTED] > 0
    m = sae.metrics
    # every step of a failed episode counts as failing, the foreshadowing covers about a quarter of them
    assert m["auroc_episode"] == 1.0 and m["auroc_step"] > 0.6
    assert m["detection_rate"] == 1.0
    assert WARNING - 3 <= m["lead_steps_median"] <= WARNING  # it fires where the foreshadowing starts, not before
    assert m["false_alarm_episode"] <= 0.5
    # the per-step raw mix carries the same signal linearly; App. L's episode-mean probe fires later
    assert fitted["raw"].metrics["auroc_episode"] > 0.9
    assert fitted["app_l"].metrics["lead_steps_median"] < m["lead_steps_median"] or (
        fitted["app_l"].metrics["detection_rate"] < 1.0)
    out = write_monitor(tmp_path / "monitor", cfg, fitted, split, episodes, "fp")
    meta = json.loads((out / "monitor.json").read_text())
    assert meta["threshold"] == pytest.approx(sae.threshold) and set(meta["probes"]) == {"sae", "raw", "app_l"}
    table = pd.read_csv(out / "metrics.csv")
    assert list(table["probe"]) == ["sae", "raw", "app_l"]
    scores = pd.read_parquet(out / "scores.parquet")
    assert set(scores["episode"]) == set(split["test"].tolist())


def test_a_shuffled_plant_is_not_recovered():
    """The same codes with outcomes unrelated to the planted feature: no better than chance (the test above can fail)."""
    codes, episodes = _planted(warning=0)
    cfg = MonitorConfig(site="s", false_alarm=0.05)
    fitted, _ = fit_monitors(codes, episodes, cfg)
    assert fitted["sae"].metrics["auroc_episode"] < 0.9


@pytest.mark.parametrize("alpha", [0.05, 0.2])
def test_conformal_threshold_keeps_the_false_alarm_rate_on_held_out_successful_steps(alpha):
    """Calibrated on steps: the rate on held-out successful steps is near alpha, over several splits."""
    codes, episodes = _planted(n_episodes=120, seed=3)
    rates = []
    for seed in range(6):
        cfg = MonitorConfig(site="s", false_alarm=alpha, seed=seed, calibrate="step")
        fitted, _ = fit_monitors({"sae": codes["sae"]}, episodes, cfg)
        rates.append(fitted["sae"].metrics["false_alarm_step"])
    assert abs(np.mean(rates) - alpha) < 0.35 * alpha, rates


def test_episode_calibration_keeps_the_rate_of_successful_episodes_with_an_alarm():
    codes, episodes = _planted(n_episodes=240, seed=4)
    rates = []
    for seed in range(6):
        cfg = MonitorConfig(site="s", false_alarm=0.2, seed=seed)
        fitted, _ = fit_monitors({"sae": codes["sae"]}, episodes, cfg)
        rates.append(fitted["sae"].metrics["false_alarm_episode"])
    assert abs(np.mean(rates) - 0.2) < 0.08, rates


def test_conformal_quantile_is_the_split_conformal_rank():
    s = np.arange(1, 20, dtype=float)  # n = 19
    assert conformal_threshold(s, 0.1) == 18.0  # ceil(20 * 0.9) = 18th smallest
    assert conformal_threshold(s[:5], 0.1) == np.inf  # too few scores for that rate
    rng = np.random.default_rng(0)
    hits = [float(np.mean(rng.random(400) > conformal_threshold(rng.random(200), 0.1))) for _ in range(300)]
    assert abs(np.mean(hits) - 0.1) < 0.01


def test_split_prefix_means_and_first_alarm():
    episodes = pd.DataFrame({"episode": range(12), "task": ["a"] * 12, "success": [True] * 6 + [False] * 6})
    split = split_episodes(episodes, seed=1)
    assert sorted(np.concatenate(list(split.values())).tolist()) == list(range(12))
    for part in split.values():
        ok = episodes.set_index("episode").loc[part, "success"]
        assert ok.any() and (~ok).any()
    np.testing.assert_allclose(prefix_means(np.array([[1.0], [3.0], [5.0]]))[:, 0], [1, 2, 3])
    assert first_alarm(np.array([0.1, 0.5, 0.9]), 0.4) == 1 and first_alarm(np.array([0.1]), 0.4) is None


def test_too_few_failures_are_refused_with_what_to_do():
    from eventsae.rundir import RunDirError

    codes, episodes = _planted(n_episodes=12)
    episodes["success"] = [True] * 10 + [False] * 2
    with pytest.raises(RunDirError, match="at least 3 successful and 3 failed episodes; got 10 and 2"):
        fit_monitors(codes, episodes, MonitorConfig(site="s"))
