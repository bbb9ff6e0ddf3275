"""The LIBERO world (``eventsae.envs.libero``): task table, reset, step, state restore, success, world wiring.

One batch env of two per suite (LIBERO task 0 of libero_spatial, libero_object, libero_goal and libero_10) is
built once per module and stepped a few times with scripted actions. Needs the ``libero`` extra.
"""

import numpy as np
import pytest

from eventsae.envs.base import CameraConfig
from eventsae.envs.libero_suites import LIBERO_INIT_STATES, LIBERO_MAX_STEPS, LIBERO_SUITES, LIBERO_TASKS

pytest.importorskip("libero.libero", reason="the libero extra is not installed")

from eventsae.envs.libero import (  # noqa: E402
    LiberoBatchEnv,
    libero_task_files,
    make_libero_env,
    to_libero_actions,
)

SUITES = list(LIBERO_SUITES)
TASK0 = {s: LIBERO_SUITES[s][0] for s in SUITES}


@pytest.fixture(scope="module")
def envs():
    built = {}
    try:
        for s in SUITES:
            built[s] = LiberoBatchEnv(TASK0[s], 2, image_size=64, action_dim=4)
        yield built
    finally:
        for e in built.values():
            e.close()


def _set_joint(env: LiberoBatchEnv, i: int, joint: str, value) -> None:
    """Move a joint of env i's scene by hand (qpos) and recompute the derived quantities."""
    import mujoco

    sim = env._envs[i].env.sim
    addr = sim.model.get_joint_qpos_addr(joint)
    if isinstance(addr, tuple):
        sim.data.qpos[addr[0]:addr[1]] = value
        sim.data.qvel[sim.model.get_joint_qvel_addr(joint)[0]:sim.model.get_joint_qvel_addr(joint)[1]] = 0.0
    else:
        sim.data.qpos[addr] = value
    mujoco.mj_forward(sim.model._model, sim.data._data)


def test_task_table_is_the_installed_benchmark():
    from eventsae.envs.suites import get_suite, task_spec

    lib = pytest.importorskip("libero.libero.benchmark")
    for suite, tasks in LIBERO_TASKS.items():
        bench = lib.get_benchmark(suite)(task_order_index=0)
        assert [(bench.get_task(i).name, bench.get_task(i).language) for i in range(bench.n_tasks)] == list(tasks)
        assert get_suite(suite) == [name for name, _ in tasks]
        spec = task_spec(tasks[0][0])
        assert spec.instructions == (tasks[0][1],) and spec.max_steps == LIBERO_MAX_STEPS[suite]
    bddl, init = libero_task_files(TASK0["libero_goal"])
    assert bddl.is_file() and init.shape[0] == LIBERO_INIT_STATES and init.dtype == np.float64


def test_actions_of_four_map_to_libero_seven_with_zero_rotation():
    a4 = np.array([[0.5, -2.0, 0.25, 1.0], [0.0, 0.0, 0.0, -0.3]], np.float32)
    a7 = to_libero_actions(a4)
    assert a7.shape == (2, 7)
    np.testing.assert_allclose(a7[:, :3], [[0.5, -1.0, 0.25], [0.0, 0.0, 0.0]])  # clipped to [-1, 1]
    assert (a7[:, 3:6] == 0).all()
    np.testing.assert_allclose(a7[:, 6], [1.0, -0.3], rtol=1e-6)
    native = np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, -1.0]])
    np.testing.assert_array_equal(to_libero_actions(native), native)


@pytest.mark.parametrize("suite", SUITES)
def test_reset_and_step_follow_scripted_actions(envs, suite):
    env = envs[suite]
    obs = env.reset([100_000, 100_001], [3, 4])
    assert env.action_dim == 4 and env.max_steps == LIBERO_MAX_STEPS[suite]
    assert obs.step == 0 and obs.image.shape == (2, 64, 64, 3) and obs.image.dtype == np.uint8
    assert obs.image.std() > 10  # a rendered scene, not a blank frame
    assert obs.instruction == [dict(LIBERO_TASKS[suite])[TASK0[suite]]] * 2
    assert not obs.success.any()
    assert np.isfinite(obs.ee_pos).all() and ((obs.gripper > 0.5) & (obs.gripper <= 1)).all()  # open after reset
    z0, g0 = obs.ee_pos[:, 2].copy(), obs.gripper.copy()
    up_close = np.array([[0.0, 0.0, 1.0, 1.0]] * 2, np.float32)  # +z at full speed, gripper closing
    for _ in range(4):
        obs = env.step(up_close)
    assert obs.step == 4
    assert (obs.ee_pos[:, 2] > z0 + 0.02).all(), (z0, obs.ee_pos[:, 2])  # OSC: up to 5 cm per step
    assert (obs.gripper < g0 - 0.1).all(), (g0, obs.gripper)
    held = env.get_states()[1]
    obs = env.step(np.array([[0.0, 0.0, -1.0, -1.0]] * 2, np.float32), active=np.array([True, False]))
    np.testing.assert_array_equal(env.get_states()[1][4:], held[4:])  # the inactive env did not move
    assert env.get_states()[1][2] == 5  # but its step counter advanced


@pytest.mark.parametrize("suite", SUITES)
def test_set_state_then_step_reproduces_the_rollout(envs, suite):
    env = envs[suite]
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (6, 2, 4)).astype(np.float32)
    env.reset([7, 8], [0, 1])
    for a in actions[:2]:
        env.step(a)
    saved = env.get_states()
    assert saved.shape == (2, env.state_dim)
    first = [env.step(a) for a in actions[2:]]
    after = env.get_states()
    env.reset([9, 10], [5, 6])  # elsewhere: other initial states
    for i in range(2):
        env.set_state(i, saved[i])
    again = env.observe()
    assert again.step == 2 and env.seeds.tolist() == [0, 1] and env.variations.tolist() == [7, 8]
    for o1, a in zip(first, actions[2:]):
        o2 = env.step(a)
        np.testing.assert_array_equal(o1.image, o2.image)
        np.testing.assert_array_equal(o1.ee_pos, o2.ee_pos)
        np.testing.assert_array_equal(o1.gripper, o2.gripper)
        np.testing.assert_array_equal(o1.obj_pos, o2.obj_pos)
    np.testing.assert_array_equal(env.get_states(), after)


def test_initial_states_are_libero_s_and_fixed_per_variation(envs):
    env = envs["libero_goal"]
    _, init = libero_task_files(TASK0["libero_goal"])
    nq = env._envs[0].env.sim.model.nq
    env.settle_steps = 0
    try:
        env.reset([3, 3 + LIBERO_INIT_STATES], [0, 1])  # LIBERO's initial state v mod 50 for both
        qpos = env.get_states()[:, -env._mj_size:][:, 1:1 + nq]
        np.testing.assert_allclose(qpos, init[[3, 3], 1:1 + nq], rtol=0, atol=1e-12)
    finally:
        env.settle_steps = 10
    env.step(np.ones((2, 4), np.float32))
    a = env.reset([3, 3], [0, 1])
    s = env.get_states()
    np.testing.assert_array_equal(s[0, 2:], s[1, 2:])  # the same scene, fixtures and settling included
    np.testing.assert_array_equal(a.image[0], a.image[1])
    b = env.reset([3, 4], [0, 0])
    np.testing.assert_array_equal(a.image[0], b.image[0])  # whatever the env ran before
    assert not np.array_equal(env.get_states()[0, 4:], env.get_states()[1, 4:])  # another initial state


def test_success_is_libero_s_predicate_and_latched(envs):
    env = envs["libero_goal"]  # open the middle drawer of the cabinet
    env.reset([0, 1], [0, 0])
    drawer = "wooden_cabinet_1_middle_level"
    _set_joint(env, 0, drawer, -0.15)  # pulled out (the joint's range is [-0.16, 0.01])
    assert env.check_success(0) and not env.check_success(1)
    obs = env.step(np.zeros((2, 4), np.float32))
    assert obs.success.tolist() == [True, False]
    _set_joint(env, 0, drawer, 0.0)  # pushed back in: the predicate is false, the latch holds
    obs = env.step(np.zeros((2, 4), np.float32))
    assert not env.check_success(0) and obs.success.tolist() == [True, False]
    states = env.get_states()
    assert states[:, 3].tolist() == [1.0, 0.0]
    assert not env.reset([0, 1], [0, 0]).success.any()
    env.set_state(0, states[1])
    env.set_state(1, states[0])  # the latch travels with the state
    assert env.observe().success.tolist() == [False, True]


def test_an_object_dropped_into_the_basket_succeeds(envs):
    env = envs["libero_object"]  # pick up the alphabet soup and place it in the basket
    env.reset([0, 1], [0, 0])
    inner = env._envs[0].env
    basket = inner.object_states_dict["basket_1"].get_geom_state()["pos"].copy()
    _set_joint(env, 0, "alphabet_soup_1_joint0", np.r_[basket + [0.0, 0.0, 0.08], 1.0, 0.0, 0.0, 0.0])
    hits = []
    for _ in range(15):
        hits.append(env.step(np.zeros((2, 4), np.float32)).success.copy())
    assert hits[-1].tolist() == [True, False]
    assert np.linalg.norm(env.observe().obj_pos[0, :2] - env.observe().goal_pos[0, :2]) < 0.1


def test_bad_inputs_are_refused(envs):
    env = envs["libero_spatial"]
    env.reset([0, 1], [0, 0])
    with pytest.raises(ValueError, match=r"shape \(2, 7\) or \(2, 4\)"):
        env.step(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.full((2, 4), np.nan))
    with pytest.raises(ValueError, match="state has shape"):
        env.set_state(0, np.zeros(3))
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        env.reset([0, 1], [0, -1])
    with pytest.raises(RuntimeError, match="no scripted expert"):
        env.expert_actions()
    with pytest.raises(ValueError, match="unknown LIBERO task"):
        make_libero_env("reach-v3", 1)


# --- evaluation protocols applied by the env (eventsae.envs.libero_protocol) ---

LEROBOT_KEYS = ["observation.images.image", "observation.images.image2"]


def _lerobot_libero():
    from eventsae.policies.lerobot.protocol import lerobot_protocol

    return lerobot_protocol("libero", policy_type="pi0", action_dim=7, n_action_steps=2, visual_keys=LEROBOT_KEYS,
                            state_dim=8)


def test_a_protocol_env_renders_the_policy_views_as_upstream_prepares_them():
    from eventsae.envs.libero import LiberoObservation
    from eventsae.envs.libero_protocol import policy_view
    from eventsae.envs.render import BatchRenderer
    from eventsae.policies.openvla.protocol import openvla_protocol
    from eventsae.rollout_loop import take_rows

    proto = openvla_protocol("libero", model_action_dim=7)
    with LiberoBatchEnv(TASK0["libero_10"], 2, image_size=64, protocol=proto) as env:
        assert env.max_steps == 520
        obs = env.reset([0, 1], [0, 0])
        assert isinstance(obs, LiberoObservation) and obs.view_keys == ("image",)
        assert obs.views.shape == (2, 1, 224, 224, 3) and obs.views.dtype == np.uint8 and obs.image.shape == (2, 64, 64, 3)
        raw = env._raw_views[0]
        assert raw.shape == (2, 256, 256, 3)
        for i in range(2):  # the views are the protocol's pipeline (JPEG, lanczos 224, centre crop) of the 256 px render
            np.testing.assert_array_equal(obs.views[i, 0], policy_view(raw[i], proto.images))
        # the render is robosuite's frame rotated by 180 degrees (upstream: obs["agentview_image"][::-1, ::-1])
        model, data = env._mj(0)
        robosuite_frame = np.zeros((256, 256, 3), np.uint8)
        r = BatchRenderer(model, 256, CameraConfig(name="agentview", flip_vertical=True), key="test-raw",
                          mesh_max_faces=None, geom_groups=(1, 2))
        try:
            r.render(model, data, robosuite_frame)
        finally:
            r.close()
        np.testing.assert_array_equal(raw[0], robosuite_frame[::-1, ::-1])
        stepped = env.step(np.zeros((2, 7)))
        assert take_rows(stepped, [1]).views.shape == (1, 1, 224, 224, 3)  # the views are per-row fields
    with pytest.raises(ValueError, match="env takes 4-d actions but the protocol sends 7-d"):
        LiberoBatchEnv(TASK0["libero_10"], 1, action_dim=4, protocol=proto)
    with pytest.raises(ValueError, match="does not render the policy's cameras"):
        LiberoBatchEnv(TASK0["libero_10"], 1, render=False, protocol=proto)


def test_lerobot_protocol_env_gives_both_cameras_and_the_8d_state():
    from robosuite.utils import transform_utils  # pyright: ignore[reportMissingImports]

    proto = _lerobot_libero()
    assert proto.cameras == dict(zip(LEROBOT_KEYS, ["agentview", "robot0_eye_in_hand"]))
    with LiberoBatchEnv(TASK0["libero_spatial"], 1, image_size=64, protocol=proto) as env:
        assert env.max_steps == 280  # LeRobot's libero_spatial horizon (OpenVLA's is 220)
        obs = env.reset([3], [0])
        for _ in range(3):
            obs = env.step(np.array([[0.5, 0.2, -0.3, 0.1, 0.0, 0.2, 1.0]]))
        assert obs.views.shape == (1, 2, 256, 256, 3) and obs.view_keys == tuple(LEROBOT_KEYS)
        assert np.abs(obs.views[0, 0].astype(int) - obs.views[0, 1]).mean() > 10  # two different cameras
        # LeRobot's LiberoProcessorStep from robosuite's own observation
        raw = env._envs[0].env._get_observations(force_update=True)
        want = np.concatenate([raw["robot0_eef_pos"], transform_utils.quat2axisangle(raw["robot0_eef_quat"].copy()),
                               raw["robot0_gripper_qpos"]])
        assert obs.state.shape == (1, 8) and obs.state.dtype == np.float32
        np.testing.assert_allclose(obs.state[0], want, rtol=1e-5, atol=1e-6)
