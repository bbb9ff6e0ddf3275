"""Exact AWE waypoints: planted polylines, degenerate input, and minimality against brute force."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from eventsae.events.keyframes import (
    KeyframesConfig,
    _shortest_path,
    awe_waypoints,
    awe_waypoints_bruteforce,
    episode_keyframes,
    feasibility_matrix,
    gripper_changes,
    gripper_closed,
    max_reconstruction_error,
    run_keyframes,
)
from eventsae.layout import RunLayout


def polyline(corners, step):
    """Constant-speed path with frames ``step`` apart through the corners; returns (P, corner frames)."""
    pts, idx = [np.asarray(corners[0], float)], [0]
    for a, b in zip(corners[:-1], corners[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(round(np.linalg.norm(b - a) / step)))
        pts.extend(a + (b - a) * (s / n) for s in range(1, n + 1))
        idx.append(idx[-1] + n)
    return np.array(pts), idx


# --------------------------------------------------------------------------- planted structure


@pytest.mark.parametrize("metric", ["geometric", "time"])
def test_planted_corners_are_exactly_the_waypoints(metric):
    # steps of 0.1 > 2 * eta: a corner cannot be cut, so the corners are the unique answer
    P, idx = polyline([(0, 0, 0), (1, 0, 0), (1, 1, 0), (1, 1, 1), (0, 1, 1)], step=0.1)
    w = awe_waypoints(P, 0.05, metric)
    assert w.tolist() == idx[1:]


def test_dense_polyline_has_one_waypoint_per_corner_near_it():
    P, idx = polyline([(0, 0, 0), (0.5, 0, 0), (0.5, 0.4, 0), (0.1, 0.4, 0.3)], step=0.005)
    w = awe_waypoints(P, 0.02)
    assert len(w) == 3 and w[-1] == len(P) - 1
    # a waypoint may sit a few frames from its corner (cutting it by < eta), never farther
    for c, got in zip(idx[1:-1], w[:-1]):
        assert abs(int(got) - c) <= 0.02 / 0.005 + 1
    assert max_reconstruction_error(P, w) <= 0.02


def test_straight_line_speed_matters_only_for_time_metric():
    s = np.concatenate([np.linspace(0, 0.1, 50), np.linspace(0.1, 1.0, 10)[1:]])  # slow, then fast
    P = np.stack([s, 2 * s, 0 * s], axis=1)
    assert awe_waypoints(P, 0.01, "geometric").tolist() == [len(P) - 1]
    w_time = awe_waypoints(P, 0.01, "time")
    assert len(w_time) >= 2 and max_reconstruction_error(P, w_time, "time") <= 0.01
    # uniform speed on the same line: one segment suffices for both metrics
    U = np.linspace(0, 1, 40)[:, None] * np.array([[1.0, 2.0, 0.0]])
    assert awe_waypoints(U, 0.01, "time").tolist() == [39]


def test_segment_metric_differs_from_time_metric_on_a_turnaround():
    # out and back along a line: the geometric distance to the start->end segment is large
    # at the far end, and the time interpolation is wrong as well
    P = np.array([[0.0], [1.0], [2.0], [1.0], [0.0]])
    assert awe_waypoints(P, 0.5, "geometric").tolist() == [2, 4]
    assert awe_waypoints(P, 0.5, "time").tolist() == [2, 4]


def test_identical_positions_and_tiny_inputs():
    assert awe_waypoints(np.zeros((1, 3)), 0.05).tolist() == []
    assert awe_waypoints(np.zeros((2, 3)), 0.05).tolist() == [1]
    assert awe_waypoints(np.zeros((50, 3)), 0.05).tolist() == [49]
    assert awe_waypoints(np.zeros((50, 3)), 0.0, "time").tolist() == [49]
    # a pause in the middle of a corner: repeated frames give no NaN and no extra waypoint
    P, idx = polyline([(0, 0, 0), (1, 0, 0), (1, 1, 0)], step=0.1)
    Q = np.concatenate([P[: idx[1] + 1], np.repeat(P[idx[1] : idx[1] + 1], 5, axis=0), P[idx[1] + 1 :]])
    w = awe_waypoints(Q, 0.05)
    assert len(w) == 2 and idx[1] <= w[0] <= idx[1] + 5
    for metric in ("geometric", "time"):
        assert np.array_equal(awe_waypoints(Q, 0.05, metric), awe_waypoints_bruteforce(Q, 0.05, metric))


def test_eta_zero_keeps_every_bend_and_only_bends():
    P = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [3, 3]], float)
    assert awe_waypoints(P, 0.0).tolist() == [2, 4, 5]


def test_bad_input_is_refused_with_the_step():
    P = np.zeros((10, 3))
    P[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN or infinite.*\[4\]"):
        awe_waypoints(P, 0.05)
    with pytest.raises(ValueError, match="eta"):
        awe_waypoints(np.zeros((3, 3)), -1.0)
    with pytest.raises(ValueError, match="metric"):
        awe_waypoints(np.zeros((3, 3)), 0.1, "cosine")
    with pytest.raises(ValueError, match="shape"):
        awe_waypoints(np.zeros((3, 3, 3)), 0.1)


def test_forced_waypoints_split_the_problem_exactly():
    rng = np.random.default_rng(3)
    P = np.cumsum(rng.normal(scale=0.02, size=(120, 3)), axis=0)
    force = [17, 60, 61]
    w = awe_waypoints(P, 0.05, force=force)
    assert set(force) <= set(w.tolist()) and w[-1] == 119
    expected = []
    for a, b in zip([0, 17, 60, 61], [17, 60, 61, 119]):
        expected.extend((awe_waypoints_bruteforce(P[a : b + 1], 0.05) + a).tolist())
    assert w.tolist() == expected
    with pytest.raises(ValueError, match="forced"):
        awe_waypoints(P, 0.05, force=[500])


def test_gripper_changes():
    g = np.array([-1, -1, 1, 1, 1, -1, -1, 1])
    assert gripper_changes(g).tolist() == [2, 5, 7]
    assert gripper_changes(np.ones(5)).tolist() == []


def test_gripper_changes_read_recorded_commands_with_hysteresis():
    """Commands as policies record them: a token VLA's open level is the bin nearest 0 (0.0039), not below 0, so a
    sign test never sees its grasp; a continuous policy's command hovers about 0 while open and about its grasp
    level after closing, which a single threshold would turn into a flip per crossing."""
    token = np.r_[np.full(10, 0.0039), np.full(8, 0.9961), np.full(6, 0.0039)]
    assert gripper_changes(token).tolist() == [10, 18]
    hover = np.r_[0.08, -0.05, 0.1, -0.12, 0.07, 0.3, 0.54, 0.46, 0.62, 0.41, 0.55, 0.38, 0.5, 0.2, -0.9, -0.95]
    assert gripper_changes(hover).tolist() == [6, 13]  # closes at 0.54, holds through 0.38-0.62, opens at 0.2
    assert gripper_closed(hover).tolist() == [False] * 6 + [True] * 7 + [False] * 3
    assert gripper_changes(hover, close_above=0.6, open_below=0.6).tolist() == [8, 9]  # no hysteresis: flips twice
    assert gripper_changes(np.full(5, 0.7)).tolist() == [] and gripper_closed(np.full(3, 0.7)).all()
    with pytest.raises(ValueError, match="open_below"):
        gripper_changes(hover, close_above=0.2, open_below=0.3)
    with pytest.raises(ValueError, match="gripper_open_below"):
        KeyframesConfig(gripper_close_above=0.2, gripper_open_below=0.3)


# --------------------------------------------------------------------------- exactness against brute force


def _smooth(rng, T, scale):
    x = np.cumsum(rng.normal(size=(T + 40, 3)), axis=0)
    k = np.exp(-0.5 * (np.arange(-20, 21) / 7.0) ** 2)
    x = np.stack([np.convolve(x[:, d], k / k.sum(), mode="valid") for d in range(3)], axis=1)[:T]
    return (x - x.min(0)) / (np.ptp(x, 0) + 1e-12) * scale


coords = st.one_of(
    st.integers(-3, 3).map(float),  # exact ties, collinear and coincident points
    # on a 1e-6 grid (a micrometre for positions in metres): magnitudes like 1e-258 make the
    # squared errors of one programme underflow to 0 while the other's stay positive
    st.floats(-2.0, 2.0, allow_nan=False, allow_subnormal=False).map(lambda v: round(v, 6)),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(
    P=st.integers(1, 3).flatmap(lambda D: hnp.arrays(np.float64, st.tuples(st.integers(2, 20), st.just(D)), elements=coords)),
    eta=st.sampled_from([0.0, 0.25, 0.5, 1.0, 1.5, 2.0]) | st.floats(0.0, 3.0, allow_subnormal=False),
    metric=st.sampled_from(["geometric", "time"]),
)
def test_minimal_and_tie_rule_match_brute_force(P, eta, metric):
    # the layered search itself (awe_waypoints hands pieces this short to the plain programme)
    got = _shortest_path(P, eta, metric)
    want = awe_waypoints_bruteforce(P, eta, metric)
    assert got.tolist() == want.tolist()
    assert awe_waypoints(P, eta, metric).tolist() == want.tolist()
    T = len(P)
    if T >= 2:
        assert got[-1] == T - 1 and 0 not in got.tolist() and np.all(np.diff(got) > 0)
        # every consecutive pair (0 implicit) is a feasible segment
        feas = feasibility_matrix(P, eta, metric)
        path = [0, *got.tolist()]
        assert all(feas[a, b] for a, b in zip(path[:-1], path[1:]))


@settings(max_examples=8, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), T=st.integers(60, 200), kind=st.sampled_from(["smooth", "walk", "grid"]),
       eta=st.sampled_from([0.01, 0.03, 0.05, 0.1]), metric=st.sampled_from(["geometric", "time"]))
def test_longer_trajectories_match_brute_force(seed, T, kind, eta, metric):
    rng = np.random.default_rng(seed)
    if kind == "smooth":
        P = _smooth(rng, T, 0.3)
    elif kind == "walk":
        P = np.cumsum(rng.normal(scale=0.01, size=(T, 3)), axis=0)
    else:
        P = np.round(_smooth(rng, T, 0.3) * 40) / 40
    assert awe_waypoints(P, eta, metric).tolist() == awe_waypoints_bruteforce(P, eta, metric).tolist()


def test_long_trajectory_result_is_valid():
    rng = np.random.default_rng(11)
    P = _smooth(rng, 2000, 0.3)
    for metric in ("geometric", "time"):
        w = awe_waypoints(P, 0.05, metric)
        assert w[-1] == 1999 and max_reconstruction_error(P, w, metric) <= 0.05
        # dropping any single waypoint breaks the budget (a necessary condition of minimality)
        for drop in range(len(w) - 1):
            assert max_reconstruction_error(P, np.delete(w, drop), metric) > 0.05


# --------------------------------------------------------------------------- the stage


def test_keyframes_stage_on_planted_episodes(pick_place_run):
    run, truth = pick_place_run(n_episodes=3)
    out = run_keyframes(run, KeyframesConfig())
    assert out == RunLayout(run).keyframes
    df = pd.read_parquet(out)
    for col in ("episode", "task", "instruction", "success", "t", "rank", "T", "progress", "ee_x", "gripper"):
        assert col in df.columns
    for e, info in truth.items():
        ep = df[df.episode == e].sort_values("t")
        assert ep["rank"].tolist() == list(range(len(ep)))
        assert (ep["T"] == info["T"]).all() and ep["t"].iloc[-1] == info["T"] - 1
        np.testing.assert_allclose(ep["progress"], ep["t"] / info["T"])
        # every planted corner with a real turn has a keyframe within a few frames
        for c in info["bounds"][[1, 2, 4, 5, 6]]:
            assert np.min(np.abs(ep["t"].to_numpy() - c)) <= 3, (e, c, ep["t"].tolist())
    assert json.loads((RunLayout(run).events_stage("keyframes") / "COMPLETE.json").read_text())["episodes"] == len(truth)
    # a second run skips, a different config is refused
    mtime = out.stat().st_mtime_ns
    run_keyframes(run, KeyframesConfig())
    assert out.stat().st_mtime_ns == mtime
    from eventsae.rundir import RunDirError

    with pytest.raises(RunDirError, match="eta"):
        run_keyframes(run, KeyframesConfig(eta=0.1))


def test_keyframes_stage_forces_gripper_changes(pick_place_run):
    """By default the stage forces the grasp and the release in and flags them; the last step is flagged as the
    endpoint, and COMPLETE.json counts keyframes per rollout with and without it."""
    run, truth = pick_place_run(n_episodes=2)
    df = pd.read_parquet(run_keyframes(run))
    for e, info in truth.items():
        ts = set(df[df.episode == e]["t"].tolist())
        assert {info["close"], info["open"]} <= ts
        assert set(df[(df.episode == e) & df.forced]["t"]) == {info["close"], info["open"]}
        assert df[(df.episode == e) & df.endpoint]["t"].tolist() == [info["T"] - 1]
    done = json.loads((RunLayout(run).events_stage("keyframes") / "COMPLETE.json").read_text())
    n = len(truth)
    assert done["endpoints"] == n and done["gripper_keyframes"] == 2 * n
    assert done["keyframes_per_rollout"] == pytest.approx(len(df) / n)
    assert done["keyframes_per_rollout_without_endpoint"] == pytest.approx((len(df) - n) / n)


def _step_table(ee, opening, g_action, episode=0):
    T = len(ee)
    return pd.DataFrame({"episode": episode, "task": "reach", "instruction": "reach", "variation": 0, "seed": 0,
                         "success": np.arange(T) == T - 1, "t": np.arange(T), "ee_x": ee[:, 0], "ee_y": ee[:, 1],
                         "ee_z": ee[:, 2], "gripper": opening, "gripper_action": g_action})


def test_default_keyframes_recover_a_planted_polyline_and_its_grasp():
    """Corners at 12 and 32 and a grasp at 22, half way along a straight segment: by default the grasp is a
    keyframe (flagged forced) beside AWE's corners, and the last step is flagged as the endpoint; without gripper
    waypoints AWE alone has nothing at the grasp."""
    from events_synth import grasp_in_motion_episode

    ee, opening, g_action, _, _, corners, grasp = grasp_in_motion_episode(np.random.default_rng(0))
    T = len(ee)
    ep = _step_table(ee, opening, g_action)
    df = pd.DataFrame(episode_keyframes(ep, KeyframesConfig())[0])
    t = df["t"].to_numpy()
    assert len(t) == 4 and grasp in t and t[-1] == T - 1
    for c in corners:  # one keyframe per corner, within the 2 steps that the budget eta leaves AWE to choose from
        assert np.sum(np.abs(t - c) <= 2) == 1, (c, t.tolist())
    assert df.loc[df["forced"], "t"].tolist() == [grasp]
    assert df.loc[df["endpoint"], "t"].tolist() == [T - 1]
    assert df["rank"].tolist() == [0, 1, 2, 3]
    off = pd.DataFrame(episode_keyframes(ep, KeyframesConfig(gripper_waypoints=False))[0])
    assert len(off) == 3 and np.min(np.abs(off["t"].to_numpy() - grasp)) > 5
    assert not off["forced"].to_numpy(dtype=bool).any()
    assert off.loc[off["endpoint"], "t"].tolist() == [T - 1]


def test_keyframes_stage_records_bad_episodes_and_goes_on(tmp_path):
    from events_synth import pick_place_episode, write_episode

    from eventsae.rollouts import RolloutWriter

    rng = np.random.default_rng(0)
    w = RolloutWriter(tmp_path / "rollouts", frame_shape=(32, 32, 3), state_dim=2)
    for e in range(3):
        ee, opening, g, obj, goal, *_ = pick_place_episode(rng)
        if e == 1:
            ee = ee.copy()
            ee[7, 2] = np.nan
        write_episode(w, e, "pick-place", "pick it", ee, opening, g, obj, goal)
    ee, opening, g, obj, goal, *_ = pick_place_episode(rng)
    write_episode(w, 3, "pick-place", "pick it", ee[:1], opening[:1], g[:1], obj[:1], goal)  # a single step
    df = pd.read_parquet(run_keyframes(tmp_path, KeyframesConfig()))
    assert sorted(df.episode.unique().tolist()) == [0, 2]
    fails = json.loads((RunLayout(tmp_path).events_stage("keyframes") / "failures.json").read_text())
    assert fails["failures"][0]["episode"] == 1 and "episode 1" in fails["failures"][0]["error"] and "t = [7]" in fails["failures"][0]["error"]
    assert any("episode 3" in m for m in fails["warnings"])
    import shutil

    shutil.copytree(tmp_path / "rollouts", tmp_path / "strict" / "rollouts")
    with pytest.raises(ValueError, match="episode 1"):
        run_keyframes(tmp_path / "strict", KeyframesConfig(strict=True))


def test_timings_sanity():
    """Loose guard against algorithmic regressions (the benchmark records real timings)."""
    import time

    rng = np.random.default_rng(5)
    P = _smooth(rng, 1000, 0.3)
    awe_waypoints(P[:100], 0.05)
    t = time.process_time()
    awe_waypoints(P, 0.05)
    assert time.process_time() - t < 1.0 * math.e  # the target is 50 ms; this only catches blow-ups
