"""`eventsae serve --inputs`: openpi's example clients' observations, served as they send them.

A client written as openpi's LIBERO example writes it (its keys, 224x224 images, ``reset()`` between episodes, a
broker consuming the chunks) drives flow-vla through whole Meta-World episodes through the real server; the served
log then gives keyframes (with positions integrated from the actions between requests) and events. The DROID and
ALOHA maps, the server-side resize, the reset rules and the errors (a wrong state width, an unknown map) each have a
test."""

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from serve_helpers import OPENPI, Broker, Client, config, plain_chunk, served_seed

from eventsae.events.keyframes import KeyframesConfig, run_keyframes
from eventsae.events.stage import run_events
from eventsae.layout import RunLayout
from eventsae.rollouts import Rollouts
from eventsae.serve import BackgroundServer
from eventsae.serve.client import ServeClient
from eventsae.serve.inputs import PANDA_FINGER_SPAN, input_map, translate
from eventsae.serve.kinematics import panda_flange_position, vx300s_gripper_position
from eventsae.serve.protocol import ObservationSpec, RequestError, fit_image, parse_observation

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")
TASK = "reach-v3"
FLOW_SPEC = ObservationSpec(64, ("proprio", "obj_pos", "goal_pos"), 4)


def libero_element(obs) -> dict:
    """What openpi's LIBERO example sends for row 0 of an observation (its keys; state = eef xyz, axis-angle, the
    two finger positions), plus the object and goal positions the Meta-World policy takes, under the server's keys."""
    half = float(obs.gripper[0]) * PANDA_FINGER_SPAN / 2
    state = np.concatenate([obs.ee_pos[0], np.zeros(3), [half, -half]]).astype(np.float64)
    return {"observation/image": obs.image[0], "observation/wrist_image": np.ascontiguousarray(obs.image[0][::-1]),
            "observation/state": state, "prompt": str(obs.instruction[0]), "obj_pos": obs.obj_pos[0],
            "goal_pos": obs.goal_pos[0]}


def run_episode(env, broker, seed: int, variation: int, mark_reset: bool = False, prompt: str | None = None) -> dict:
    """One whole episode (to success or the env's last step), one action per env step from the broker; ``prompt``
    instead of the env's instruction (openpi's LIBERO example sends its task's one description every episode)."""
    obs = env.reset([variation], [seed])
    broker.reset()
    ts, true_ee, first = [], [], None
    for step in range(env.max_steps):
        element = libero_element(obs)
        if prompt is not None:
            element["prompt"] = prompt
        if mark_reset and step == 0:
            element["reset"] = True
        first = element if first is None else first
        true_ee.append(obs.ee_pos[0].astype(np.float64))
        out = broker.infer(element)
        ts.append(out["t"])
        obs = env.step(np.asarray(out["actions"], np.float32)[None])
        if obs.success[0]:
            break
    return {"t": ts, "true_ee": np.asarray(true_ee), "first": first, "success": bool(obs.success[0])}


def test_libero_client_drives_flow_vla_through_metaworld_episodes(tmp_path, flow_vla):
    from eventsae.envs import make_env

    env = make_env(TASK, 1, image_size=224)  # the size openpi's LIBERO example resizes to
    try:
        with BackgroundServer(config(tmp_path, inputs="libero"), policy=flow_vla, saes={}) as srv:
            client = ServeClient(srv.uri)  # reset() ends the episode on the server
            meta = client.get_server_metadata()
            assert meta["inputs"] == "libero" and "observation/state" in meta["observation_keys"]
            broker = Broker(client, meta["action_horizon"])
            episodes = [run_episode(env, broker, seed, seed) for seed in (2, 0)]
            client.reset()  # the last episode ends with a reset, as a next one would start
            client.close()
    finally:
        env.close()
    H = 4
    for ep in episodes:  # t restarts at 0 after each reset and runs over the episode's env steps
        assert ep["t"] == [H * (i // H) for i in range(len(ep["t"]))], ep["t"][:12]
    # the first chunk is the policy's on the server-resized image and the mapped state
    first = parse_observation(translate(episodes[0]["first"], input_map("libero")), FLOW_SPEC)
    np.testing.assert_array_equal(first.obs.image[0], fit_image(episodes[0]["first"]["observation/image"], 64))
    np.testing.assert_allclose(first.proprio, [*episodes[0]["first"]["observation/state"][:3], 1.0], atol=1e-6)
    ro = Rollouts.open(tmp_path / "run")
    assert ro.episodes() == [0, 1]
    steps = ro.steps()
    for e, ep in enumerate(episodes):
        s = steps[steps["episode"] == e]
        T = len(s)
        assert s["t"].tolist() == list(range(T)) and T >= len(ep["t"]) - H
        integrated = s["ee_from_actions"].to_numpy(bool)
        assert (integrated == (s["r"].to_numpy() > 0)).all()  # every step but a request's own is integrated
        P = s[["ee_x", "ee_y", "ee_z"]].to_numpy()
        err = np.linalg.norm(P - ep["true_ee"][:T], axis=1)
        assert err[~integrated].max() < 1e-6  # the observed positions as sent
        assert err[integrated].mean() < 0.005 and err[integrated].max() < 0.05, (err.mean(), err.max())
        print(f"episode {e}: {len(ep['t'])} env steps, success {ep['success']}, integrated positions off the "
              f"simulator's by {1000 * err[integrated].mean():.2f} mm on average, {1000 * err[integrated].max():.1f} "
              "mm at most")
    run_keyframes(tmp_path / "run", KeyframesConfig(eta=0.005))
    lay = RunLayout(tmp_path / "run")
    kf = pd.read_parquet(lay.keyframes)
    assert sorted(set(kf["episode"])) == [0, 1] and len(kf) >= 4
    done = json.loads((lay.events_stage("keyframes") / "COMPLETE.json").read_text())
    assert done["ee_path"] == "integrated from actions at some steps"
    assert done["ee_from_actions_steps"] == int(steps["ee_from_actions"].sum()) > 0
    run_events(tmp_path / "run")
    clusters = pd.read_parquet(lay.clusters)
    assert len(clusters) == int((~kf["endpoint"].astype(bool)).sum()) > 0


def test_a_client_whose_reset_sends_nothing_marks_the_first_observation(tmp_path, flow_vla):
    """openpi's ``WebsocketClientPolicy.reset()`` sends nothing: the ``reset`` key starts the next episode."""
    from eventsae.envs import make_env

    env = make_env(TASK, 1, image_size=224, max_steps=12)
    try:
        with BackgroundServer(config(tmp_path, inputs="libero"), policy=flow_vla, saes={}) as srv:
            client = Client(srv.uri) if OPENPI else _SilentReset(srv.uri)
            broker = Broker(client, 4)
            marked = [run_episode(env, broker, 0, 0, mark_reset=True) for _ in range(2)]
            unmarked = run_episode(env, broker, 0, 0)  # same prompt, no marker, no step: the episode goes on
            client._ws.close()  # openpi's client has no close()
            assert srv.server is not None
            deadline = time.time() + 10
            while len(srv.server.steplog.written) < 2 and time.time() < deadline:
                time.sleep(0.05)
    finally:
        env.close()
    assert marked[0]["t"] == marked[1]["t"] == [4 * (i // 4) for i in range(12)]
    assert unmarked["t"][0] == 12
    assert Rollouts.open(tmp_path / "run").episodes() == [0, 1]


@pytest.mark.parametrize("jump", [0.05, 0.0])
def test_an_unmodified_openpi_client_gets_an_episode_per_reset_from_the_arms_jump(tmp_path, flow_vla, jump):
    """openpi's own ``WebsocketClientPolicy`` and ``ActionChunkBroker`` as its LIBERO example uses them (its keys,
    224x224 images, ``reset()`` between episodes, which sends nothing), whole Meta-World episodes, no marker, no step:
    with ``--episode-jump`` the server starts an episode where the arm jumps back to its start, and only there; the
    served log then gives keyframes and events. Without it the episodes run together (the control)."""
    from eventsae.envs import make_env
    from eventsae.serve.steplog import arm_jump

    env = make_env(TASK, 1, image_size=224)
    jumps: list[float] = []
    try:
        with BackgroundServer(config(tmp_path, inputs="libero", episode_jump_m=jump), policy=flow_vla, saes={}) as srv:
            assert srv.server is not None
            log = srv.server.steplog
            seen = srv.server._client_reset  # record each request's jump as the server measures it

            def measured(cid, parsed, _orig=seen):
                ep = log.open.get(cid)
                if ep is not None and ep.entries and parsed.step is None:
                    jumps.append(arm_jump(ep, parsed, srv.server.cfg.action_path_scale))
                return _orig(cid, parsed)

            srv.server._client_reset = measured
            client = Client(srv.uri) if OPENPI else _SilentReset(srv.uri)
            broker = Broker(client, 4)
            # one prompt for the task, as openpi's LIBERO example sends (another would start an episode by itself)
            episodes = [run_episode(env, broker, seed, seed, prompt="reach the goal") for seed in (2, 0, 5)]
            assert len({ep["first"]["prompt"] for ep in episodes}) == 1
            client._ws.close()  # openpi's client has no close()
            deadline = time.time() + 10
            while len(log.written) < (3 if jump else 1) and time.time() < deadline:
                time.sleep(0.05)
    finally:
        env.close()
    n = [len(ep["t"]) for ep in episodes]
    requests = np.cumsum([-(-k // 4) for k in n])  # one per 4 env steps; the run's first has no episode to jump from
    at_resets = np.asarray([jumps[r - 1] for r in requests[:-1]])  # each later episode's first request
    within = np.delete(np.asarray(jumps), requests[:-1] - 1)
    print(f"arm jump within episodes: max {1000 * within.max():.1f} mm; at the resets: "
          f"{', '.join(f'{1000 * j:.0f} mm' for j in at_resets)}")
    assert within.max() < 0.05 < at_resets.min()
    ro = Rollouts.open(tmp_path / "run")
    if not jump:  # the control: same prompt, no marker, no gap: one episode
        assert episodes[1]["t"][0] == 4 * int(requests[0]) and ro.episodes() == [0]
        return
    for ep in episodes:
        assert ep["t"] == [4 * (i // 4) for i in range(len(ep["t"]))], ep["t"][:12]
    assert ro.episodes() == [0, 1, 2]
    run_keyframes(tmp_path / "run", KeyframesConfig(eta=0.005))
    lay = RunLayout(tmp_path / "run")
    assert sorted(set(pd.read_parquet(lay.keyframes)["episode"])) == [0, 1, 2]
    run_events(tmp_path / "run")
    assert len(pd.read_parquet(lay.clusters)) > 0


class _SilentReset(ServeClient):
    """A client whose reset() sends nothing (as openpi's does), for a plain install."""

    def reset(self) -> None:
        pass


def test_prompt_change_and_idle_gap_start_new_episodes(serve, token_vla):
    srv = serve(token_vla, episode_gap_s=0.5)
    client = Client(srv.uri)
    from serve_helpers import obs_msg

    assert [client.infer(obs_msg(k))["t"] for k in range(3)] == [0, 1, 2]
    assert client.infer(obs_msg(3, prompt="push the puck"))["t"] == 0  # another prompt: another episode
    assert client.infer(obs_msg(4, prompt="push the puck"))["t"] == 1
    time.sleep(0.7)
    assert client.infer(obs_msg(5, prompt="push the puck"))["t"] == 0  # after the idle gap
    assert client.infer(obs_msg(6, prompt="other", step=1))["t"] == 1  # an explicit step decides
    episodes = [ln["episode"] for ln in _lines(srv) if ln.get("kind") == "infer"]
    assert episodes == [0, 0, 0, 1, 1, 2, 2]


def _lines(srv) -> list[dict]:
    return [json.loads(x) for x in srv.server.layout.serve_requests.read_text().splitlines()]


@pytest.mark.parametrize("inputs, bad, expects", [
    ("libero", {"observation/state": np.zeros(4)}, "expects 8 values"),
    ("droid", {"observation/joint_position": np.zeros(6)}, "expects 7 values"),
    ("aloha", {"state": np.zeros(7)}, "expects 14 values"),
])
def test_a_state_of_the_wrong_width_names_expected_and_got(serve, token_vla, inputs, bad, expects):
    srv = serve(token_vla, inputs=inputs, default_prompt="reach the red goal")
    client = Client(srv.uri)
    good = _good_messages()[inputs]
    with pytest.raises(RuntimeError, match=rf"{expects} .*got shape \({len(next(iter(bad.values())))},\)"):
        client.infer({**good, **bad})
    assert client.infer(good)["actions"].shape == (1, 4)  # the connection goes on


def _good_messages() -> dict[str, dict]:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    goal = np.array([0.0, 0.85, 0.2], np.float32)
    own = {"goal_pos": goal, "obj_pos": np.array([0.0, 0.65, 0.02], np.float32)}  # the Meta-World policies' inputs
    return {
        "libero": {"observation/image": img, "observation/wrist_image": img, "prompt": "reach the red goal",
                   "observation/state": np.array([0.0, 0.6, 0.2, 0, 0, 0, 0.04, -0.04]), **own},
        "droid": {"observation/exterior_image_1_left": img, "observation/wrist_image_left": img, "prompt": "reach",
                  "observation/joint_position": np.zeros(7), "observation/gripper_position": np.array([0.25]),
                  **own},
        "aloha": {"images": {"cam_high": img.transpose(2, 0, 1).copy(), "cam_low": img.transpose(2, 0, 1).copy()},
                  "state": np.zeros(14), **own},
    }


def test_an_unknown_input_map_is_refused():
    from pydantic import ValidationError
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    with pytest.raises(ValueError, match="unknown input map 'openvla'; known: eventsae, libero, droid, aloha"):
        input_map("openvla")
    with pytest.raises(ValidationError, match="inputs"):
        config(Path("/nonexistent"), inputs="openvla")
    _register_all()
    res = CliRunner().invoke(app, ["serve", "--run", "/nonexistent/run", "--inputs", "openvla"], terminal_width=200)
    text = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 2 and "'openvla' is not one of eventsae, libero, droid, aloha" in text, res.output


def test_droid_and_aloha_observations_map_onto_the_policy(serve, token_vla):
    msgs = _good_messages()
    droid = parse_observation(translate(msgs["droid"], input_map("droid")), FLOW_SPEC)
    np.testing.assert_allclose(droid.proprio, [0.088, 0.0, 0.926, 0.75], atol=1e-9)  # Panda at q = 0, 1 - 0.25
    cart = {**msgs["droid"], "observation/cartesian_position": np.array([0.4, 0.1, 0.3, 0, 0, 0])}
    np.testing.assert_allclose(parse_observation(translate(cart, input_map("droid")), FLOW_SPEC).proprio[:3],
                               [0.4, 0.1, 0.3])
    aloha_map = input_map("aloha")
    with pytest.raises(RequestError, match="prompt"):  # ALOHA's client sends none: --default-prompt fills in
        parse_observation(translate(msgs["aloha"], aloha_map), FLOW_SPEC)
    aloha = parse_observation(translate(msgs["aloha"], aloha_map, "fold the towel"), FLOW_SPEC)
    assert aloha.obs.instruction == ["fold the towel"]
    np.testing.assert_allclose(aloha.proprio, [0.536494, 0.0, 0.42705, 0.0], atol=1e-9)  # ViperX at q = 0, closed
    np.testing.assert_array_equal(aloha.obs.image[0], fit_image(msgs["libero"]["observation/image"], 64))
    with pytest.raises(RequestError, match="unknown cameras \\['cam_side'\\]"):
        translate({**msgs["aloha"], "images": {"cam_high": msgs["libero"]["observation/image"], "cam_side": 0}},
                  aloha_map)
    with pytest.raises(RequestError, match="unknown observation keys \\['observation/image'\\] for --inputs droid"):
        translate({**msgs["droid"], "observation/image": 0}, input_map("droid"))
    # through the server: the chunk a plain call gives for the mapped observation
    srv = serve(token_vla, inputs="droid")
    out = Client(srv.uri).infer(msgs["droid"])
    want = plain_chunk(token_vla, {"image": fit_image(msgs["droid"]["observation/exterior_image_1_left"], 64),
                                   "prompt": "reach", "proprio": droid.proprio.astype(np.float32),
                                   "goal_pos": msgs["droid"]["goal_pos"], "obj_pos": msgs["droid"]["obj_pos"]},
                       served_seed(0, 0))
    np.testing.assert_array_equal(out["actions"], want)


def test_images_of_any_size_are_centre_cropped_and_resized():
    from PIL import Image

    rng = np.random.default_rng(1)
    wide = rng.integers(0, 255, (224, 300, 3), dtype=np.uint8)
    wide[:, :38] = 255  # the columns the centre crop cuts (38 on each side)
    wide[:, -38:] = 255
    got = fit_image(wide, 64)
    want = np.asarray(Image.fromarray(np.ascontiguousarray(wide[:, 38:262])).resize((64, 64), Image.Resampling.BILINEAR))
    np.testing.assert_array_equal(got, want)
    assert got.shape == (64, 64, 3) and got.mean() < 200  # none of the cut white border came in
    same = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    assert fit_image(same, 64) is same
    small = parse_observation({"image": rng.integers(0, 255, (20, 30, 3), dtype=np.uint8), "prompt": "p",
                               "proprio": np.zeros(4), "obj_pos": np.zeros(3), "goal_pos": np.zeros(3)}, FLOW_SPEC)
    assert small.obs.image.shape == (1, 64, 64, 3)


def test_kinematics_at_known_poses():
    ready = [0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4]  # the Panda's "ready" pose
    np.testing.assert_allclose(panda_flange_position(ready), [0.3069, 0.0, 0.5903], atol=5e-4)
    np.testing.assert_allclose(vx300s_gripper_position([np.pi / 2, 0, 0, 0, 0, 0]), [0.0, 0.536494, 0.42705],
                               atol=1e-9)
    # the wrist joints do not move the elbow: bending the elbow by 90 degrees points the forearm down
    down = vx300s_gripper_position([0, 0, np.pi / 2, 0, 0, 0])
    np.testing.assert_allclose(down, [0.05955, 0.0, 0.42705 - (0.536494 - 0.05955)], atol=1e-9)


def test_positions_stay_unknown_without_a_path_scale(serve, flow_vla):
    srv = serve(flow_vla, action_path_scale=0.0)
    from serve_helpers import obs_msg

    assert srv.server is not None
    client = Client(srv.uri)
    client.infer(obs_msg(0, step=0))
    client.infer({"eventsae": {"op": "end_episode", "executed": 4}})
    s = Rollouts.open(srv.server.layout.root).steps()
    assert s["t"].tolist() == [0, 1, 2, 3] and not s["ee_from_actions"].any()
    assert np.isnan(s["ee_x"].to_numpy()[1:]).all()
