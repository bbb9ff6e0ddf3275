"""Scripted-expert demonstrations: relabelling, noise, episode ends, save/load, cache."""

import dataclasses

import numpy as np
import pytest

import eventsae.policies.expert_demos as demos_mod
from eventsae.envs import task_spec
from eventsae.envs.metaworld import MetaWorldBatchEnv
from eventsae.policies.expert_demos import (
    DemoSet,
    ExpertDemoConfig,
    _noise_schedule,
    cached_demos,
    collect_demos,
    demo_cache_key,
    expert_stats,
    suite_demos,
)

KW = dict(image_size=32, max_steps=25, steps_after_success=3)


@pytest.fixture(scope="module")
def noisy():
    # episode 0 noisy (std 0.5), episode 1 clean (clean_fraction 0.5 -> every second episode)
    return collect_demos("push-v3", [4, 5], [10, 11], noise_std=0.5, clean_fraction=0.5, n_envs=2, **KW)


def test_shapes_and_bookkeeping(noisy):
    d = noisy
    n = d.n_steps
    assert d.image.shape == (n, 32, 32, 3) and d.image.dtype == np.uint8
    assert d.proprio.shape == (n, 4) and d.action.shape == d.executed_action.shape == (n, 4)
    assert d.n_episodes == 2 and list(d.episode_noise_std) == [0.5, 0.0]
    for e in range(2):
        rows = d.episode == e
        np.testing.assert_array_equal(d.t[rows], np.arange(d.episode_length[e]))
    assert set(d.task) == {"push-v3"}
    assert d.instructions()[0] == task_spec("push-v3").instructions[10 % len(task_spec("push-v3").instructions)]


def test_labels_are_the_clean_expert_at_the_visited_states(noisy):
    d = noisy
    with MetaWorldBatchEnv("push-v3", 1, image_size=32, max_steps=25) as env:
        for e, (v, s) in enumerate(zip(d.episode_variation, d.episode_seed)):
            rows = np.flatnonzero(d.episode == e)
            obs = env.reset([int(v)], [int(s)])
            rng = np.random.default_rng([int(s), int(v)])
            for r in rows:
                np.testing.assert_array_equal(obs.image[0], d.image[r])
                np.testing.assert_array_equal(obs.proprio[0], d.proprio[r])
                label = env.expert_actions()[0]
                np.testing.assert_array_equal(label, d.action[r])
                noise = rng.standard_normal(4).astype(np.float32)
                expected = np.clip(label + d.episode_noise_std[e] * noise, -1, 1).astype(np.float32)
                np.testing.assert_array_equal(d.executed_action[r], expected)
                obs = env.step(d.executed_action[r][None])
    noisy_rows = d.episode == 0
    clean_rows = d.episode == 1
    np.testing.assert_array_equal(d.executed_action[clean_rows], d.action[clean_rows])
    diff = (d.executed_action - d.action)[noisy_rows]
    inside = np.abs(d.executed_action[noisy_rows]) < 1  # not clipped
    assert inside.sum() > 40
    assert 0.35 < diff[inside].std() < 0.65
    # the noisy episode visits other states than the expert would: its labels correct the drift
    assert not np.allclose(d.proprio[noisy_rows][-1], d.proprio[clean_rows][-1], atol=1e-3)


def test_batching_does_not_change_the_data(noisy):
    one = collect_demos("push-v3", [4, 5], [10, 11], noise_std=0.5, clean_fraction=0.5, n_envs=1, **KW)
    for f in dataclasses.fields(DemoSet):
        np.testing.assert_array_equal(getattr(one, f.name), getattr(noisy, f.name), err_msg=f.name)


def test_episode_stops_after_success():
    d = collect_demos("reach-v3", [0], [0], noise_std=0.0, image_size=16, steps_after_success=4)
    s = int(d.episode_success_step[0])
    assert d.episode_success[0] and s > 0
    assert d.episode_length[0] == s + 4 + 1
    np.testing.assert_array_equal(d.success, d.t >= s)
    stats = expert_stats("reach-v3", [0])
    assert stats.successes == 1 and stats.success_steps[0] == s  # same episode without noise


def test_save_load_and_cache(tmp_path, noisy, monkeypatch):
    path = noisy.save(tmp_path / "d.npz")
    back = DemoSet.load(path)
    for f in dataclasses.fields(DemoSet):
        np.testing.assert_array_equal(getattr(back, f.name), getattr(noisy, f.name), err_msg=f.name)
    assert not list(tmp_path.glob(".*tmp"))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        DemoSet.load(tmp_path / "bad.npz")

    args = ("push-v3", [4, 5], [10, 11])
    kw = dict(noise_std=0.5, clean_fraction=0.5, **KW)
    monkeypatch.setattr(demos_mod, "collect_demos", lambda *a, **k: noisy)
    first = cached_demos(tmp_path / "cache", *args, **kw)
    monkeypatch.setattr(demos_mod, "collect_demos", lambda *a, **k: pytest.fail("cache miss"))
    again = cached_demos(tmp_path / "cache", *args, **kw)
    np.testing.assert_array_equal(again.image, first.image)
    key = demo_cache_key(*args, **kw)
    assert key == demo_cache_key(*args, **kw, n_envs=3)  # batching is not part of the key
    assert key != demo_cache_key(*args, **dict(kw, noise_std=0.4))
    assert key != demo_cache_key("push-v3", [4, 6], [10, 11], **kw)


def test_concat_and_select(noisy):
    both = DemoSet.concat([noisy, noisy])
    assert both.n_episodes == 4 and both.n_steps == 2 * noisy.n_steps
    back = both.select_episodes([3])
    np.testing.assert_array_equal(back.image, noisy.select_episodes([1]).image)
    assert set(back.episode) == {0}
    with pytest.raises(ValueError):
        both.select_episodes([4])


def test_noise_schedule():
    np.testing.assert_array_equal(_noise_schedule(4, 0.2, 0.5), np.float32([0.2, 0, 0.2, 0]))
    assert (_noise_schedule(8, 0.3, 0.25) == 0).sum() == 2
    np.testing.assert_array_equal(_noise_schedule(2, [0.1, 0.3], 0.0), np.float32([0.1, 0.3]))
    with pytest.raises(ValueError):
        _noise_schedule(3, [0.1, 0.2], 0.0)
    with pytest.raises(ValueError):
        _noise_schedule(3, -0.1, 0.0)
    with pytest.raises(ValueError, match="valid tasks"):
        collect_demos("nope-v3", [0], [0], noise_std=0.1)


def test_suite_demos_from_config(tmp_path):
    cfg = ExpertDemoConfig(tasks=["reach-v3"], episodes=2, noise_std=0.2, clean_fraction=0.5, image_size=16,
                     steps_after_success=0, n_envs=2)
    d = suite_demos(cfg, tmp_path)
    assert d.n_episodes == 2 and list(d.episode_variation) == [0, 1] and list(d.episode_seed) == [0, 1]
    assert list(d.episode_noise_std) == [0.2, 0.0]
    assert len(list(tmp_path.glob("demos_reach-v3_*.npz"))) == 1
    again = suite_demos(cfg, tmp_path)
    np.testing.assert_array_equal(again.action, d.action)
    with pytest.raises(ValueError):
        ExpertDemoConfig(episodes=0)
