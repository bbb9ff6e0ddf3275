"""The online, causal phase detector (eventsae.events.online_phase) against planted phases and the offline labeller."""

from __future__ import annotations

import numpy as np
import pandas as pd
from events_synth import grasp_in_motion_episode, pick_place_episode

from eventsae.events.keyframes import run_keyframes
from eventsae.events.labels import PHASES, KinematicConfig
from eventsae.events.online_phase import OnlinePhaseDetector, online_phases, phase_agreement
from eventsae.layout import RunLayout
from eventsae.rollouts import Rollouts


def _table(ee, g_action, obj=None, episode=0):
    T = len(ee)
    d = {"episode": episode, "t": np.arange(T), "ee_x": ee[:, 0], "ee_y": ee[:, 1], "ee_z": ee[:, 2],
         "gripper_action": g_action, "gripper": np.where(g_action > 0, 0.0, 1.0)}
    if obj is not None:
        d.update(obj_x=obj[:, 0], obj_y=obj[:, 1], obj_z=obj[:, 2])
    return pd.DataFrame(d)


def _runs(seq):
    """Run-length encoding of a sequence -> [(value, start, length)]."""
    out = []
    for i, v in enumerate(seq):
        if out and out[-1][0] == v:
            out[-1][2] += 1
        else:
            out.append([v, i, 1])
    return [tuple(r) for r in out]


def test_the_planted_pick_and_place_polyline_gives_the_planted_phase_sequence():
    """Approach, close at the object, carry, open at the goal, retreat: the phases follow in that order, each change
    starting an immobilization / detach of w + 1 steps exactly at its step."""
    ee, _, g, obj, _, bounds, close_t, open_t = pick_place_episode(np.random.default_rng(0), jitter=0.0)
    cfg = KinematicConfig()
    w = cfg.window
    got = _runs(online_phases(_table(ee, g, obj), cfg))
    names = [r[0] for r in got]
    # step 0 has no past to approach from; the end effector is within the contact radius just before the close
    assert names == ["transition", "pre_grasp", "contact", "immobilization", "contact", "detach", "post_grasp"], got
    by = {r[0]: r for r in got if r[0] not in ("contact",)}
    assert by["pre_grasp"][1] == 1 and by["pre_grasp"][1] + by["pre_grasp"][2] <= close_t
    assert by["immobilization"][1:] == (close_t, w + 1)
    assert by["detach"][1:] == (open_t, w + 1)
    assert by["post_grasp"][1] == open_t + w + 1 and by["post_grasp"][1] + by["post_grasp"][2] == len(ee)
    assert int(bounds[1]) < close_t  # (the planted corners: the approach ends before the close)


def test_a_phase_depends_on_the_past_only():
    ee, _, g, obj, _, _, close_t, open_t = pick_place_episode(np.random.default_rng(1))
    ep = _table(ee, g, obj)
    full = online_phases(ep)
    for k in (5, close_t - 2, close_t + 1, open_t, open_t + 3, len(ee) - 1):
        assert online_phases(ep.iloc[:k]) == full[:k]


def test_rows_are_independent_and_restart_on_reset():
    """B rows step together; a row reset mid-way starts its episode afresh, as one detector per episode would."""
    rng = np.random.default_rng(2)
    a = pick_place_episode(rng)
    b = grasp_in_motion_episode(rng)
    eps = [_table(a[0], a[2], a[3]), _table(b[0], b[2], b[3])]
    alone = [online_phases(ep) for ep in eps]
    det = OnlinePhaseDetector(2)
    start = [0, 7]  # row 1 runs 7 steps of episode a first, then is reset onto episode b
    got: list[list[str]] = [[], []]
    for t in range(max(len(eps[0]), start[1] + len(eps[1]))):
        if t == start[1]:
            det.reset(np.array([False, True]))
        rows = [(eps[0], t), (eps[1] if t >= start[1] else eps[0], t - start[1] if t >= start[1] else t)]
        ee = np.stack([ep[["ee_x", "ee_y", "ee_z"]].to_numpy()[min(i, len(ep) - 1)] for ep, i in rows])
        g = np.array([ep["gripper_action"].to_numpy()[min(i, len(ep) - 1)] for ep, i in rows])
        obj = np.stack([ep[["obj_x", "obj_y", "obj_z"]].to_numpy()[min(i, len(ep) - 1)] for ep, i in rows])
        ph = det.update(ee, g, obj)
        for r, (ep, i) in enumerate(rows):
            if i < len(ep) and (r == 0 or t >= start[1]):
                got[r].append(PHASES[int(ph[r])])
    assert got == alone


def test_without_object_positions_the_gripper_and_motion_decide():
    ee, _, g, _, _, _, close_t, open_t = pick_place_episode(np.random.default_rng(3), jitter=0.0)
    got = online_phases(_table(ee, g))  # no obj_* columns: a closed gripper is the contact
    assert got[close_t] == "immobilization" and got[open_t] == "detach"
    assert got[close_t + 10] == "contact" and got[2] == "pre_grasp" and got[-1] == "post_grasp"


def test_a_closed_gripper_far_from_the_object_is_no_grasp_online_either():
    T = 50
    ee = np.stack([np.linspace(-0.2, 0.1, T), np.full(T, 0.6), np.full(T, 0.2)], axis=1)
    obj = np.tile([0.0, 0.9, 0.02], (T, 1))
    g = -np.ones(T)
    g[1:] = 1.0
    got = online_phases(_table(ee, g, obj), KinematicConfig(window=3))
    assert "immobilization" not in got and "contact" not in got


def test_agreement_with_the_offline_labeller_at_keyframes(pick_place_run):
    """Recorded-like planted episodes (jittered pick-and-place, two tasks) with the keyframes stage's keyframes:
    the online phase equals the offline one at 95% of the keyframes or more (measured: 112 of 112). On recorded
    Meta-World episodes it is lower (docs/events.md): the offline window sees w steps ahead."""
    run, _ = pick_place_run(n_episodes=8)
    run_keyframes(run)
    kf = pd.read_parquet(RunLayout(run).keyframes, columns=["episode", "t"])
    steps = Rollouts.open(run).steps(sorted(kf["episode"].unique().tolist()))
    df = phase_agreement(steps, kf)
    assert len(df) == len(kf) and set(df["offline"]) >= {"pre_grasp", "immobilization", "contact", "post_grasp"}
    assert df["agree"].mean() >= 0.95, df[~df["agree"]]
    # the batch (every episode a row of one detector) gives each episode's own online phases
    for e, g in df.groupby("episode"):
        ep = steps[steps["episode"] == e].sort_values("t")
        assert g["online"].tolist() == [online_phases(ep)[t] for t in g["t"]]
