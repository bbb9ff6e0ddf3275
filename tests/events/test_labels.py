"""Kinematic labeller on constructed phases, and the annotate stage's kinematic backend."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from events_synth import pick_place_episode

from eventsae.events.keyframes import run_keyframes
from eventsae.events.labels import PHASES, AnnotateConfig, KinematicConfig, event_phases, kinematic_labels, run_annotate
from eventsae.events.stage import EventsConfig, run_events
from eventsae.layout import RunLayout


def _table(ee, g_action, obj=None):
    T = len(ee)
    d = {"t": np.arange(T), "ee_x": ee[:, 0], "ee_y": ee[:, 1], "ee_z": ee[:, 2], "gripper_action": g_action,
         "gripper": np.where(g_action > 0, 0.0, 1.0)}
    if obj is not None:
        d.update(obj_x=obj[:, 0], obj_y=obj[:, 1], obj_z=obj[:, 2])
    return pd.DataFrame(d)


def test_constructed_pick_and_place_phases():
    ee, opening, g, obj, goal, bounds, close_t, open_t = pick_place_episode(np.random.default_rng(0), jitter=0.0)
    ep = _table(ee, g, obj)
    T = len(ee)
    approach = int(bounds[1]) // 2  # half way to the object, gripper open, closing in
    carry = (int(bounds[4]) + int(bounds[5])) // 2  # holding, far from both changes
    retreat = T - 1
    got = event_phases(ep, np.array([approach, close_t, carry, open_t, retreat]), KinematicConfig())
    assert got == ["pre_grasp", "immobilization", "contact", "detach", "post_grasp"]


def test_non_grasp_task_uses_object_contact():
    # push: the gripper never closes; the end effector reaches the object at t=20, pushes it to t=40, backs off
    T = 60
    x = np.concatenate([np.linspace(-0.3, 0.0, 21), np.linspace(0.0, 0.2, 20)[1:], np.linspace(0.2, 0.1, 20)])
    ee = np.stack([x, np.full(T, 0.6), np.full(T, 0.05)], axis=1)
    obj = ee.copy()
    obj[:20] = ee[20]
    obj[40:] = ee[39] + np.array([0.01, 0, 0])  # left where the push ended
    ep = _table(ee, -np.ones(T), obj)
    got = event_phases(ep, np.array([5, 30, 55]), KinematicConfig(window=3))
    assert got == ["pre_grasp", "contact", "post_grasp"]
    # no object positions: moving before any engagement still reads as an approach; a pause is a transition
    still = ee.copy()
    still[45:] = still[45]
    ep2 = _table(still, -np.ones(T))
    assert event_phases(ep2, np.array([5, 58]), KinematicConfig(window=3)) == ["pre_grasp", "transition"]
    pause = _table(np.repeat(ee[:1], T, axis=0), -np.ones(T))
    assert event_phases(pause, np.array([30]), KinematicConfig()) == ["transition"]


def test_cluster_label_is_the_majority_phase_with_the_instruction():
    ee, opening, g, obj, goal, bounds, close_t, open_t = pick_place_episode(np.random.default_rng(1), jitter=0.0)
    steps = _table(ee, g, obj).assign(episode=0)
    events = pd.DataFrame({"episode": 0, "t": [close_t, close_t + 1, 2, open_t], "instruction": "stack the cube",
                           "cluster": ["a/c00", "a/c00", "a/c00", "a/c01"]})
    labels, with_phase = kinematic_labels(events, steps, KinematicConfig())
    assert labels["a/c00"]["phase"] == "immobilization" and labels["a/c00"]["votes"] == {"pre_grasp": 1, "immobilization": 2}
    assert labels["a/c01"] == {"phrase": "releasing the object (stack the cube)", "phase": "detach", "source": "kinematic",
                               "votes": {"detach": 1}}
    assert "stack the cube" in labels["a/c00"]["phrase"]
    assert with_phase["phase"].tolist() == ["immobilization", "immobilization", "pre_grasp", "detach"]
    with pytest.raises(ValueError, match="episode 7"):
        kinematic_labels(events.assign(episode=7), steps, KinematicConfig())


def test_annotate_stage_kinematic(pick_place_run):
    run, truth = pick_place_run(n_episodes=3)
    with pytest.raises(Exception, match="eventsae events"):
        run_annotate(run)
    run_keyframes(run)
    run_events(run, EventsConfig(encoder={"name": "pixels"}, figure=False, write_bundles=False))
    s = run_annotate(run, AnnotateConfig())
    labels = json.loads((run / "events" / "labels.json").read_text())
    clusters = pd.read_parquet(run / "events" / "cluster_table.parquet")["cluster"].tolist()
    assert sorted(labels) == sorted(clusters) and s["failed"] == []
    assert all(v["phase"] in PHASES and v["source"] == "kinematic" and v["phrase"] for v in labels.values())
    # the phases planted in every episode show up among the clusters' labels
    assert {"pre_grasp", "post_grasp"} <= {v["phase"] for v in labels.values()}
    assert json.loads((run / "events" / "labels_failures.json").read_text()) == {}
    assert (RunLayout(run).events_stage("annotate_kinematic") / "COMPLETE.json").exists()
    # complete: a re-run skips and restores labels.json from labels_kinematic.json
    (run / "events" / "labels.json").write_text("{}")
    assert run_annotate(run, AnnotateConfig())["labelled"] == len(clusters)
    assert json.loads((run / "events" / "labels.json").read_text()) == labels


def test_closed_gripper_far_from_the_object_is_no_grasp():
    # reach / button press: the gripper is commanded closed from step 0; the object sits 0.3 m away
    T = 50
    ee = np.stack([np.linspace(-0.2, 0.1, T), np.full(T, 0.6), np.full(T, 0.2)], axis=1)
    obj = np.tile([0.0, 0.9, 0.02], (T, 1))
    g = -np.ones(T)
    g[1:] = 1.0  # closes at t = 1, far from the object
    ep = _table(ee, g, obj)
    got = event_phases(ep, np.array([3, 25, 45]), KinematicConfig(window=3))
    assert "immobilization" not in got and "contact" not in got
    steps = ep.assign(episode=0)
    events = pd.DataFrame({"episode": 0, "t": [25, 30], "instruction": "reach the goal", "cluster": "r/c00"})
    labels, _ = kinematic_labels(events, steps, KinematicConfig())
    assert "grasped" not in labels["r/c00"]["phrase"]
    # pressing a button: closed gripper in contact, object not lifted -> pushing, not carrying
    obj2 = ee.copy()
    obj2[:, 2] -= 0.01
    labels2, _ = kinematic_labels(events, _table(ee, g, obj2).assign(episode=0), KinematicConfig())
    assert labels2["r/c00"]["phase"] == "contact" and labels2["r/c00"]["phrase"].startswith("pushing against the object")
