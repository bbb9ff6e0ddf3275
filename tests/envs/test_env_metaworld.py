"""The Meta-World batch env: reproducibility, latched success, state restore, expert, errors."""

import numpy as np
import pytest

from eventsae.envs import EVAL_VARIATIONS, BatchEnv, CameraConfig
from eventsae.envs.metaworld import MetaWorldBatchEnv


@pytest.fixture(scope="module")
def push_env():
    env = MetaWorldBatchEnv("push-v3", 2, image_size=32, max_steps=40)
    yield env
    env.close()


def _rollout(env, variations, seeds, steps):
    """Expert rollout -> (images [T+1,B,H,W,3], states [T+1,B,S], actions [T,B,4], obs list)."""
    obs = [env.reset(variations, seeds)]
    states, actions = [env.get_states()], []
    for _ in range(steps):
        a = env.expert_actions()
        actions.append(a)
        obs.append(env.step(a))
        states.append(env.get_states())
    return np.stack([o.image for o in obs]), np.stack(states), np.stack(actions), obs


def test_is_a_batch_env_with_documented_shapes(push_env):
    env = push_env
    assert isinstance(env, BatchEnv)
    assert (env.n, env.action_dim, env.max_steps, env.image_size) == (2, 4, 40, 32)
    o = env.reset([0, 1], [0, 1])
    assert o.image.shape == (2, 32, 32, 3) and o.image.dtype == np.uint8
    assert o.proprio.shape == (2, 4) and o.proprio.dtype == np.float32
    np.testing.assert_array_equal(o.proprio[:, :3], o.ee_pos)
    np.testing.assert_array_equal(o.proprio[:, 3], o.gripper)
    assert o.obj_pos.shape == o.goal_pos.shape == (2, 3)
    assert o.success.dtype == bool and not o.success.any()
    assert o.step == 0 and o.task == "push-v3" and len(o.instruction) == 2
    assert ((o.gripper >= 0) & (o.gripper <= 1)).all()
    assert env.get_states().shape == (2, env.state_dim)
    assert env.expert_actions().shape == (2, 4)


def test_same_inputs_reproduce_frames_states_and_expert(push_env):
    img_a, st_a, act_a, _ = _rollout(push_env, [3, 100_003], [5, 6], 8)
    # another episode in between must leave no trace
    _rollout(push_env, [11, 12], [0, 0], 5)
    img_b, st_b, act_b, _ = _rollout(push_env, [3, 100_003], [5, 6], 8)
    np.testing.assert_array_equal(img_a, img_b)
    np.testing.assert_array_equal(st_a, st_b)
    np.testing.assert_array_equal(act_a, act_b)
    assert (img_a[1:] != img_a[:-1]).any(axis=(1, 2, 3, 4)).all(), "frames do not change while the arm moves"


def test_fresh_env_reproduces_and_variations_differ(push_env):
    _, st_a, _, obs_a = _rollout(push_env, [7, 8], [0, 0], 3)
    with MetaWorldBatchEnv("push-v3", 1, image_size=32, max_steps=40) as other:
        _, st_b, _, obs_b = _rollout(other, [8], [0], 3)
    np.testing.assert_array_equal(st_a[:, 1], st_b[:, 0])
    np.testing.assert_array_equal(obs_a[-1].image[1], obs_b[-1].image[0])
    o = obs_a[0]
    assert np.linalg.norm(o.obj_pos[0] - o.obj_pos[1]) > 1e-3
    assert np.linalg.norm(o.goal_pos[0] - o.goal_pos[1]) > 1e-3


def test_variation_mapping_is_pinned_and_unbounded(push_env):
    o = push_env.reset([0, EVAL_VARIATIONS[0]], [0, 0])
    # Regression pins of the documented mapping (Meta-World's own sampler seeded by the index).
    np.testing.assert_allclose(o.obj_pos, [[0.02403813, 0.64922559, 0.01940468], [-0.0955228, 0.60118818, 0.01940468]], atol=1e-6)
    np.testing.assert_allclose(o.goal_pos, [[-0.08578067, 0.80406129, 0.01940468], [-0.06310552, 0.84980679, 0.01940468]], atol=1e-6)
    # indices far beyond Meta-World's 50 stored variations give distinct placements
    o = push_env.reset([10**6, 10**6 + 1], [0, 0])
    assert np.linalg.norm(o.obj_pos[0] - o.obj_pos[1]) > 1e-3
    with pytest.raises(ValueError, match="variation"):
        push_env.reset([-1, 0], [0, 0])
    with pytest.raises(ValueError, match="2 variations"):
        push_env.reset([0], [0])


def test_restore_state_of_step_t_reproduces_the_continuation(push_env):
    img, st, act, _ = _rollout(push_env, [21, 22], [1, 2], 12)
    t = 5
    # restore env 0 into slot 0 and env 1 into slot 1 (same variations) ...
    push_env.set_state(0, st[t, 0])
    push_env.set_state(1, st[t, 1])
    o = push_env.observe()
    assert o.step == t
    np.testing.assert_array_equal(o.image, img[t])
    for k in range(t, 12):
        o = push_env.step(act[k])
        np.testing.assert_array_equal(o.image, img[k + 1])
        np.testing.assert_array_equal(push_env.get_states(), st[k + 1])
    # ... and into an env that holds another variation (it is re-created from the state)
    with MetaWorldBatchEnv("push-v3", 1, image_size=32, max_steps=40) as other:
        other.reset([99], [0])
        other.set_state(0, st[t, 1])
        assert other.observe().instruction == [push_env.observe().instruction[1]]
        for k in range(t, 12):
            o = other.step(act[k][1:2])
            np.testing.assert_array_equal(o.image[0], img[k + 1, 1])
        np.testing.assert_array_equal(other.get_states()[0], st[12, 1])


def test_bad_states_and_actions_are_refused(push_env):
    push_env.reset([0, 1], [0, 0])
    s = push_env.get_states()
    with pytest.raises(ValueError, match="shape"):
        push_env.set_state(0, s[0, :-1])
    with pytest.raises(IndexError):
        push_env.set_state(2, s[0])
    bad = s[0].copy()
    bad[0] = 0.5
    with pytest.raises(ValueError, match="header"):
        push_env.set_state(0, bad)
    with pytest.raises(ValueError, match="shape"):
        push_env.step(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        push_env.step(np.full((2, 4), np.nan))
    # envs restored to different steps cannot be stepped together
    push_env.step(np.zeros((2, 4)))
    push_env.set_state(0, s[0])
    with pytest.raises(RuntimeError, match="different steps"):
        push_env.step(np.zeros((2, 4)))


def test_episode_ends_at_max_steps():
    with MetaWorldBatchEnv("reach-v3", 1, render=False, max_steps=3) as env:
        obs = env.reset([0], [0])
        assert obs.image.shape == (1, 0, 0, 3)
        for _ in range(3):
            obs = env.step(np.zeros((1, 4)))
        assert obs.step == 3
        with pytest.raises(RuntimeError, match="episode is over"):
            env.step(np.zeros((1, 4)))


def test_expert_succeeds_and_success_is_latched():
    with MetaWorldBatchEnv("reach-v3", 2, render=False, max_steps=200) as env:
        obs = env.reset([EVAL_VARIATIONS[0], EVAL_VARIATIONS[1]], [0, 1])
        while not obs.success.all() and obs.step < 120:
            obs = env.step(env.expert_actions())
        assert obs.success.all(), "reach expert failed within 120 steps"
        # drive the hand away: Meta-World's per-step flag turns false, the latched one stays true
        away = np.tile([0.0, -1.0, 1.0, 0.0], (2, 1))
        for _ in range(30):
            obs = env.step(away)
        dist = np.linalg.norm(env.raw_observations[:, 0:3] - obs.goal_pos, axis=1)
        assert (dist > 0.1).all()
        assert obs.success.all()


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError, match="valid tasks:.*push-v3"):
        MetaWorldBatchEnv("push-v9", 1)
    with pytest.raises(ValueError):
        MetaWorldBatchEnv("push-v3", 0)
    with pytest.raises(ValueError, match="camera"):
        MetaWorldBatchEnv("push-v3", 1, camera=CameraConfig(name="no-such-camera"))


def test_inactive_envs_hold_still(push_env):
    obs = push_env.reset([0, 1], [0, 1])
    before = push_env.get_states()
    a = np.tile([[1.0, 0.0, 0.0, 0.0]], (2, 1))
    active = np.array([True, False])
    out = push_env.step(a, active=active)
    after = push_env.get_states()
    # columns 0-3: variation, seed, step, success; the step counter advances for every env
    assert np.array_equal(after[1, 4:], before[1, 4:]) and np.array_equal(out.image[1], obs.image[1])
    assert not np.array_equal(after[0, 4:], before[0, 4:])
    assert out.step == 1 and (after[:, 2] == 1).all()
    a[1] = np.nan  # an inactive env's action is not used
    push_env.step(a, active=active)
    with pytest.raises(ValueError, match="active must be a bool mask"):
        push_env.step(a, active=np.array([True]))


def _expert_phase_steps(task: str, n: int = 3, **env_kwargs):
    """First step each phase is seen (-1 never) [n, len(PHASES)] and the success step [n] of clean-expert episodes."""
    env = MetaWorldBatchEnv(task, n, render=False, **env_kwargs)
    try:
        obs = env.reset(list(EVAL_VARIATIONS[:n]), list(range(n)))
        assert obs.phases is not None and not obs.phases.any()  # nothing has happened at reset
        first = np.full((n, 4), -1)
        success = np.full(n, -1)
        while obs.step < env.max_steps and (success < 0).any():
            obs = env.step(env.expert_actions())
            first[obs.phases & (first < 0)] = obs.step
            success[obs.success & (success < 0)] = obs.step
    finally:
        env.close()
    return first, success


def test_phases_follow_a_pick_and_place_in_order():
    from eventsae.envs.base import PHASES

    first, success = _expert_phase_steps("pick-place-v3")
    reached, grasped, lifted, placed = (first[:, PHASES.index(p)] for p in ("reached", "grasped", "lifted", "placed"))
    assert (success > 0).all() and (placed == success).all()  # placed is the (unlatched) success test
    assert ((0 < reached) & (reached <= grasped) & (grasped <= placed)).all(), first
    assert ((0 < lifted) & (lifted < placed)).all(), first


def test_phases_of_a_contact_task_have_no_lift():
    from eventsae.envs.base import PHASES

    first, success = _expert_phase_steps("drawer-close-v3")
    assert (success > 0).all() and (first[:, PHASES.index("lifted")] == -1).all()
    assert (first[:, PHASES.index("reached")] > 0).all()


def test_success_tolerance_replaces_metaworlds_flag(monkeypatch):
    import dataclasses

    from eventsae.envs import suites

    spec = dataclasses.replace(suites.task_spec("pick-place-v3"), max_steps=90)  # room for the expert at every tolerance
    monkeypatch.setitem(suites._SPECS, "pick-place-v3", dataclasses.replace(spec, success_tolerance=None))
    _, own = _expert_phase_steps("pick-place-v3")
    # Meta-World's own test is obj_to_target <= 0.07: a tighter tolerance succeeds later, a looser one earlier
    monkeypatch.setitem(suites._SPECS, "pick-place-v3", dataclasses.replace(spec, success_tolerance=0.045))
    _, tight = _expert_phase_steps("pick-place-v3")
    monkeypatch.setitem(suites._SPECS, "pick-place-v3", dataclasses.replace(spec, success_tolerance=0.15))
    _, loose = _expert_phase_steps("pick-place-v3")
    assert (tight > own).all() and (loose < own).all(), (loose, own, tight)
