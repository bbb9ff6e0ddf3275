"""Bundles, descriptors, clusters and the ``events`` stage on planted pick-and-place episodes."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pandas as pd
import pytest

from eventsae import rundir
from eventsae.events.bundles import clip_indices, strip_indices, write_bundle
from eventsae.events.clustering import (
    ClusterConfig,
    DescriptorConfig,
    cluster_events,
    cluster_labels,
    descriptors,
    progress_vectors,
    state_vectors,
    strip_vectors,
)
from eventsae.events.encoders import (
    PixelEncoder,
    available_encoders,
    encode_batched,
    make_encoder,
    register_encoder,
)
from eventsae.events.keyframes import KeyframesConfig, run_keyframes
from eventsae.events.stage import EventsConfig, run_events
from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError


class ColourEncoder:
    """Tiny deterministic encoder for tests: fractions of red, blue and white pixels, plus a bias."""

    name = "test-colours"
    dim = 4

    def encode(self, frames):
        f = frames.astype(np.int32)
        red = ((f[..., 0] > 150) & (f[..., 2] < 100)).mean(axis=(1, 2))
        blue = ((f[..., 2] > 150) & (f[..., 0] < 100)).mean(axis=(1, 2))
        white = (f.min(axis=-1) > 200).mean(axis=(1, 2))
        return np.stack([red, blue, white, np.full(len(f), 0.05)], axis=1) * 10


register_encoder("test-colours")(lambda: ColourEncoder())
FAST = {"encoder": {"name": "test-colours"}, "figure": False}


# --------------------------------------------------------------------------- bundles


def test_strip_and_clip_indices_clamp_at_the_ends():
    assert strip_indices(10, 50).tolist() == [6, 8, 10, 12, 14]
    assert strip_indices(1, 50).tolist() == [0, 0, 1, 3, 5]
    assert strip_indices(49, 50).tolist() == [45, 47, 49, 49, 49]
    assert strip_indices(0, 1).tolist() == [0, 0, 0, 0, 0]
    assert clip_indices(2, 10, 3).tolist() == [0, 0, 1, 2, 3, 4, 5]
    with pytest.raises(ValueError):
        strip_indices(0, 0)


def test_write_bundle_files_a_person_can_open(tmp_path):
    frames = np.zeros((20, 8, 6, 3), dtype=np.uint8)
    frames[:, :, :, 0] = np.arange(20)[:, None, None] * 10  # frame index in the red channel
    meta = write_bundle(tmp_path / "b", frames, 1, {"task": "t", "episode": 3}, clip_radius=2, fps=5, scale=2)
    strip = iio.imread(tmp_path / "b" / "strip.png")
    assert strip.shape == (16, 5 * 12 + 4 * 2, 3)
    # panels show frames 0, 0, 1, 3, 5 (clamped at the start)
    assert [int(strip[0, i * 14, 0]) for i in range(5)] == [0, 0, 10, 30, 50]
    write_bundle(tmp_path / "c", frames, 10, {}, clip_radius=2, fps=5, scale=1)
    clip = iio.imread(tmp_path / "c" / "clip.gif", index=None)
    assert clip.shape == (5, 8, 6, 3) and [int(f[0, 0, 0]) for f in clip] == [80, 90, 100, 110, 120]
    on_disk = json.loads((tmp_path / "b" / "meta.json").read_text())
    assert on_disk == meta and meta["strip_frames"] == [0, 0, 1, 3, 5] and meta["clamped"] and meta["episode"] == 3


# --------------------------------------------------------------------------- encoders


def test_encoder_registry_and_batching():
    assert {"efficientnet-lite0", "hf-vision", "pixels", "test-colours"} <= set(available_encoders())
    with pytest.raises(ValueError, match="unknown visual encoder"):
        make_encoder("nope")
    enc = make_encoder("pixels", size=2)
    frames = np.random.default_rng(0).integers(0, 255, size=(7, 8, 8, 3), dtype=np.uint8)
    out = encode_batched(enc, frames, batch_size=3)
    assert out.shape == (7, 12) and out.dtype == np.float32
    np.testing.assert_allclose(out, PixelEncoder(2).encode(frames), rtol=1e-6)
    np.testing.assert_allclose(out[0, :3], frames[0, :4, :4].reshape(-1, 3).mean(axis=0) / 255, rtol=1e-5)  # top-left bin
    odd = PixelEncoder(3).encode(frames[:, :7, :5])  # sizes that do not divide: overlapping bins, still the mean
    np.testing.assert_allclose(odd[0, :3], frames[0, :3, :2].reshape(-1, 3).mean(axis=0) / 255, rtol=1e-5)
    with pytest.raises(ValueError, match="uint8"):
        encode_batched(enc, frames.astype(np.float32), 3)

    class Broken:
        name, dim = "broken", 3

        def encode(self, f):
            return np.zeros((len(f), 2))

    with pytest.raises(ValueError, match="broken"):
        encode_batched(Broken(), frames, 4)
    with pytest.raises(TypeError, match="lacks"):
        register_encoder("not-an-encoder")(lambda: object())
        make_encoder("not-an-encoder")


def test_efficientnet_lite0_ships_real_weights_and_is_deterministic():
    enc = make_encoder("efficientnet-lite0", image_size=64)
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, size=(3, 32, 32, 3), dtype=np.uint8)
    b = np.zeros((1, 32, 32, 3), dtype=np.uint8)
    b[0, :, :16] = 255
    e1 = enc.encode(np.concatenate([a, b]))
    assert e1.shape == (4, 1280) and np.isfinite(e1).all()
    np.testing.assert_allclose(enc.encode(a[:1]), e1[:1], rtol=1e-4, atol=1e-5)  # batch-independent
    cos = (e1[0] @ e1[3]) / np.linalg.norm(e1[0]) / np.linalg.norm(e1[3])
    assert cos < 0.99  # noise and a half-white image look different
    # pretrained, not random: the classifier head is ImageNet's 1000 classes and the stem is not at init
    assert enc.model._fc.weight.shape == (1000, 1280)
    w = enc.model._conv_stem.weight.detach().numpy()
    assert 0.1 < np.abs(w).mean() < 10


@pytest.mark.slow
def test_hf_vision_encoder_from_a_local_folder(tmp_path):
    import torch
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel

    torch.manual_seed(0)
    cfg = CLIPConfig(
        text_config=dict(vocab_size=99, hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                         max_position_embeddings=16, eos_token_id=2),
        vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, image_size=32, patch_size=8),
        projection_dim=8,
    )
    CLIPModel(cfg).save_pretrained(tmp_path)
    CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}).save_pretrained(tmp_path)
    enc = make_encoder("hf-vision", path=str(tmp_path))
    x = np.random.default_rng(0).integers(0, 255, size=(3, 24, 24, 3), dtype=np.uint8)
    out = encode_batched(enc, x, 2)
    assert enc.dim == 8 and out.shape == (3, 8) and np.isfinite(out).all()


# --------------------------------------------------------------------------- descriptors and clusters


def test_descriptor_components_are_unit_and_weighted():
    rng = np.random.default_rng(0)
    v = strip_vectors(rng.normal(size=(6, 5, 4)))
    assert v.shape == (6, 20) and np.allclose(np.linalg.norm(v, axis=1), 1)
    assert strip_vectors(rng.normal(size=(6, 5, 4)), "mean").shape == (6, 4)
    s = state_vectors(rng.normal(size=(6, 4)), np.array(["a"] * 3 + ["b"] * 3))
    assert s.shape == (6, 5) and np.allclose(np.linalg.norm(s, axis=1), 1)
    # constant state columns within a task do not produce NaN
    assert np.isfinite(state_vectors(np.ones((4, 4)), np.array(["a"] * 4))).all()
    p = progress_vectors(np.array([0.0, 0.5, 1.0]))
    assert np.allclose(p, [[1, 0], [np.sqrt(0.5), np.sqrt(0.5)], [0, 1]])
    assert np.allclose(progress_vectors(np.array([0.2, 0.9]), "raw"), 1.0)  # the literal reading is constant
    cfg = DescriptorConfig()
    d = descriptors(v, s, p[[0, 0, 1, 1, 2, 2]], cfg)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    # the squared weights split the descriptor's norm: 1.0^2 : 0.5^2 : 0.4^2
    share = np.array([np.sum(d[0, :20] ** 2), np.sum(d[0, 20:25] ** 2), np.sum(d[0, 25:] ** 2)])
    np.testing.assert_allclose(share / share.sum(), np.array([1.0, 0.25, 0.16]) / 1.41)


def test_clustering_recovers_planted_groups_and_threshold():
    rng = np.random.default_rng(1)
    centres = np.eye(8)[:3]
    X = np.concatenate([c + rng.normal(scale=0.02, size=(10, 8)) for c in centres])
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    lab = cluster_labels(X, 0.18)
    assert len(set(lab)) == 3 and all(len(set(lab[i * 10 : (i + 1) * 10])) == 1 for i in range(3))
    assert len(set(cluster_labels(X, 1.5))) == 1  # orthogonal groups merge above distance 1
    assert cluster_labels(X[:1], 0.18).tolist() == [0]


def _events(task, episodes_times):
    rows = [{"task": task, "episode": e, "t": t, "progress": t / 100} for e, ts in episodes_times for t in ts]
    return pd.DataFrame(rows)


def test_coverage_recurrence_and_warnings():
    # 4 episodes: an event at t=10 in all, one at t=50 in only one episode
    ev = _events("a", [(0, [10]), (1, [10]), (2, [10]), (3, [10, 50])])
    desc = np.array([[1.0, 0, 0]] * 4 + [[0, 1.0, 0]])
    out, table, warnings = cluster_events(ev, desc, ClusterConfig())
    assert table["cluster"].tolist() == ["a/c00", "a/c01"]  # numbered by mean progress
    assert table["coverage"].tolist() == [1.0, 0.25] and table["recurring"].tolist() == [True, False]
    assert out["recurring"].tolist() == [True] * 4 + [False] and warnings == []
    # a task whose clusters never recur, and a task with one episode
    ev2 = pd.concat([_events("b", [(10, [1]), (11, [60]), (12, [90])]), _events("c", [(20, [5, 70])])], ignore_index=True)
    desc2 = np.eye(5)[:, :5]
    _, t2, w2 = cluster_events(ev2, desc2, ClusterConfig())
    assert not t2[t2.task == "b"]["recurring"].any()
    assert any("'b'" in w and "none of its" in w for w in w2)
    assert any("'c'" in w and "single episode" in w for w in w2)
    assert t2[t2.task == "c"]["recurring"].all()
    with pytest.raises(ValueError, match="descriptors"):
        cluster_events(ev, desc[:2], ClusterConfig())


# --------------------------------------------------------------------------- the stage


def test_events_stage_recovers_planted_phases(pick_place_run):
    run, truth = pick_place_run(n_episodes=5)
    run_keyframes(run, KeyframesConfig())
    summary = run_events(run, EventsConfig(**FAST))
    ev = pd.read_parquet(run / "events" / "clusters.parquet")
    for col in ("episode", "task", "t", "rank", "cluster", "recurring", "bundle"):
        assert col in ev.columns
    assert summary["events"] == len(ev)
    table = pd.read_parquet(run / "events" / "cluster_table.parquet")
    for task in ("pick-place", "bin-place"):
        sub = ev[ev.task == task]
        assert sub["cluster"].str.startswith(f"{task}/c").all()
        # the same planted keyframe (same rank: the phases are planted identically) lands in one cluster
        for r, g in sub.groupby("rank"):
            assert g["cluster"].nunique() == 1, (task, r, g["cluster"].tolist())
        # keyframes whose strips differ in gripper state are never merged
        for _cid, g in sub.groupby("cluster"):
            assert g["gripper"].round().nunique() == 1 or g["rank"].nunique() == 1
        t = table[table.task == task]
        assert 3 <= len(t) <= sub.groupby("episode").size().max()
        assert (t["coverage"] == 1.0).all() and t["recurring"].all()
    # bundles carry their cluster
    meta = json.loads((run / "events" / ev["bundle"].iloc[0] / "meta.json").read_text())
    assert meta["cluster"] == ev["cluster"].iloc[0] and meta["t"] == ev["t"].iloc[0]
    # tab:event-stats labelled by the recorded policy
    stats = pd.read_csv(run / "events" / "event_stats.csv")
    assert stats.to_dict("records")[0] == {
        "source": "token-vla", "suite": "synthetic", "episodes": 10, "keyframes": len(ev),
        "keyframes_per_rollout": len(ev) / 10, "waypoints_per_rollout": (len(ev) + 10) / 10,
        "paper_keyframes_per_rollout": "3.9-6.9", "clusters": len(table),
        "recurring": int(table.recurring.sum()), "endpoints_excluded": 10, "terminal_events": 0,
        "terminal_clusters": 0, "recurring_near_end": 0.0}
    assert not np.any(ev["t"].to_numpy() == ev["T"].to_numpy() - 1)  # the episodes' last steps are not events
    assert "| token-vla | synthetic |" in (run / "events" / "event_stats.md").read_text()
    desc = np.load(run / "events" / "descriptors.npy")
    assert desc.shape[0] == len(ev) and np.allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-5)
    # complete: a re-run skips; a changed clustering config is refused
    assert run_events(run, EventsConfig(**FAST)) == json.loads((RunLayout(run).events_stage("events") / "COMPLETE.json").read_text())
    with pytest.raises(RunDirError, match="distance_threshold"):
        run_events(run, EventsConfig(**FAST, clustering={"distance_threshold": 0.3}))


def test_events_stage_figure_and_fallback_source(pick_place_run):
    run, _ = pick_place_run(n_episodes=2, tasks={"pick-place": ("pick it", (40, 120, 40))}, policy=None)
    run_keyframes(run)
    run_events(run, EventsConfig(encoder={"name": "test-colours"}, write_bundles=False))
    assert (run / "events" / "cluster_space.png").stat().st_size > 1000
    assert iio.imread(run / "events" / "cluster_space.png").ndim == 3
    assert pd.read_csv(run / "events" / "event_stats.csv")["source"].iloc[0] == run.name
    assert not (run / "events" / "bundles").exists()


def test_events_stage_bad_input(pick_place_run, tmp_path):
    import zarr
    from events_synth import pick_place_episode, polyline, write_episode

    from eventsae.layout import episode_name
    from eventsae.rollouts import RolloutWriter

    with pytest.raises(RunDirError, match="eventsae keyframes"):
        run_events(tmp_path / "nothing", EventsConfig(**FAST))
    run, truth = pick_place_run(n_episodes=3)
    # a short episode (fewer steps than the strip) and an episode whose frames are gone
    w = RolloutWriter(run / "rollouts", frame_shape=(32, 32, 3), state_dim=2)
    ee, op, g, obj, goal, *_ = pick_place_episode(np.random.default_rng(9))
    short = polyline(np.array([[0.0, 0.6, 0.3], [-0.3, 0.6, 0.3], [-0.3, 0.8, 0.3]]), [3, 2])  # 6 steps, a corner at 3
    write_episode(w, 100, "pick-place", "pick up the block and place it at the goal", short, op[:6], g[:6], obj[:6],
                  goal)
    run_keyframes(run)
    zarr.open_group(run / "rollouts" / "frames.zarr", mode="a").__delitem__(episode_name(1))
    # a damaged input refuses the stage, naming the episode, the folder and the option that leaves it out
    with pytest.raises(RunDirError, match=r"episode 1.*frames.zarr.*--skip-damaged"):
        run_events(run, EventsConfig(**FAST))
    assert not (RunLayout(run).events_stage("events") / "COMPLETE.json").exists()
    summary = run_events(run, EventsConfig(**FAST, skip_damaged=True))  # asked for: left out and listed
    assert summary["failed_episodes"] == [1]
    assert rundir.is_complete(RunLayout(run).events_stage("events"))
    ev = pd.read_parquet(run / "events" / "clusters.parquet")
    assert 1 not in set(ev.episode) and 100 in set(ev.episode)
    warns = json.loads((RunLayout(run).events_stage("events") / "warnings.json").read_text())["warnings"]
    assert any("episode 100" in m and "clamped" in m for m in warns)
    fails = json.loads((RunLayout(run).events_stage("events") / "failures.json").read_text())["failures"]
    assert fails[0]["episode"] == 1 and "episode 1" in fails[0]["error"]


def _grasp_run(root, n_episodes: int, n_still: int = 0):
    """A run of one task: ``n_episodes`` paths with corners at ~12 and ~32 and a grasp at 22 mid-segment, and
    ``n_still`` more with the same path but no grasp."""
    from events_synth import grasp_in_motion_episode, write_episode

    from eventsae.rollouts import RolloutWriter

    rng = np.random.default_rng(5)
    w = RolloutWriter(root / "rollouts", frame_shape=(32, 32, 3), state_dim=2)
    for e in range(n_episodes + n_still):
        ee, op, g, obj, goal, *_ = grasp_in_motion_episode(rng, gripper=e < n_episodes)
        write_episode(w, e, "grasp", "grasp the block on the way", ee, op, g, obj, goal)
    return root


def test_terminal_step_is_never_an_event_and_the_grasp_is(tmp_path):
    """Planted: two corners, a grasp half way along a straight segment and the episode's end. With the defaults the
    events are the corners and the grasp, each a recurring cluster, and no event or cluster sits at the last
    step; keeping the endpoints (the earlier behaviour) adds a cluster of last steps, which the stats count."""
    run = _grasp_run(tmp_path / "run", 6)
    run_keyframes(run)
    summary = run_events(run, EventsConfig(**FAST))
    ev = pd.read_parquet(RunLayout(run).clusters)
    T = 43
    t_all, T_all = ev["t"].to_numpy(), ev["T"].to_numpy()
    assert not np.any(t_all == T - 1) and np.all(T_all == T)
    for e, g in ev.groupby("episode"):
        t = np.sort(g["t"].to_numpy())
        assert len(t) == 3 and t[1] == 22 and abs(t[0] - 12) <= 2 and abs(t[2] - 32) <= 2, (e, t.tolist())
        forced = g["forced"].to_numpy(dtype=bool)
        assert forced[g["t"].to_numpy() == 22].all() and forced.sum() == 1
    table = pd.read_parquet(RunLayout(run).cluster_table)
    # (the grasp and the next corner may share a cluster)
    assert 2 <= len(table) <= 3 and table["recurring"].to_numpy(dtype=bool).all()
    assert ev.loc[ev["t"] == 22, "cluster"].nunique() == 1  # the grasp of every episode: one event type
    stats = pd.read_csv(RunLayout(run).event_stats).iloc[0]
    assert stats["keyframes_per_rollout"] == 3.0 and stats["endpoints_excluded"] == 6
    assert stats["waypoints_per_rollout"] == 4.0  # the paper's count: AWE's waypoints, its forced last one included
    assert stats["terminal_events"] == 0 and stats["terminal_clusters"] == 0
    assert summary["terminal_events"] == 0 and summary["keyframes_per_rollout"] == 3.0
    assert summary["paper_keyframes_per_rollout"] == "3.9-6.9"
    by_task = pd.read_csv(RunLayout(run).events / "event_stats_by_task.csv")
    assert len(by_task) == 1 and by_task.iloc[0]["task"] == "grasp"
    assert by_task.iloc[0]["keyframes_per_rollout"] == 3.0 and by_task.iloc[0]["terminal_events"] == 0
    # the earlier behaviour, for comparison: the last step becomes an event of every episode, and a cluster
    kept = _grasp_run(tmp_path / "kept", 6)
    run_keyframes(kept)
    run_events(kept, EventsConfig(**FAST, terminal="keep"))
    ev_kept = pd.read_parquet(RunLayout(kept).clusters)
    assert np.sum(ev_kept["t"].to_numpy() == T - 1) == 6
    old = pd.read_csv(RunLayout(kept).event_stats).iloc[0]
    assert old["terminal_events"] == 6 and old["terminal_clusters"] == 1 and old["endpoints_excluded"] == 0
    assert old["keyframes_per_rollout"] == 4.0 and old["recurring_near_end"] == pytest.approx(6 / 24)
    assert old["waypoints_per_rollout"] == 4.0  # the same waypoints, whether or not the last becomes an event


def test_recurrence_counts_the_rollouts_left_without_events(tmp_path):
    """Rollouts whose only keyframe was their last step still count among the task's episodes: a cluster found in
    4 of 6 rollouts covers 4/6, not 4/4."""
    from events_synth import write_episode

    from eventsae.rollouts import RolloutWriter

    run = _grasp_run(tmp_path / "run", 4)
    w = RolloutWriter(run / "rollouts", frame_shape=(32, 32, 3), state_dim=2)
    line = np.linspace([0.0, 0.6, 0.3], [0.2, 0.7, 0.3], 30)  # straight, no grasp: AWE gives only the last step
    for e in (10, 11):
        write_episode(w, e, "grasp", "grasp the block on the way", line, np.ones(30), -np.ones(30),
                      np.repeat(line[:1], 30, axis=0), line[-1])
    run_keyframes(run)
    summary = run_events(run, EventsConfig(**FAST, clustering=ClusterConfig(coverage_threshold=0.7)))
    table = pd.read_parquet(RunLayout(run).cluster_table)
    assert np.allclose(table["coverage"], 4 / 6) and not table["recurring"].to_numpy(dtype=bool).any()
    assert summary["episodes"] == 6 and summary["endpoints_excluded"] == 6
    stats = pd.read_csv(RunLayout(run).event_stats).iloc[0]
    assert stats["episodes"] == 6 and stats["keyframes_per_rollout"] == pytest.approx(12 / 6)
    with pytest.raises(ValueError, match="episodes_per_task"):
        cluster_events(pd.read_parquet(RunLayout(run).clusters), np.load(RunLayout(run).descriptors), ClusterConfig(),
                       episodes_per_task={"grasp": 2})
