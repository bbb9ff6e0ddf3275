"""Evaluation protocols (``eventsae.envs.libero_protocol``, ``eventsae.policies.openvla.protocol``), each step against
values computed the way upstream computes them: TensorFlow's own outputs for the JPEG round trip, the lanczos3
resize and the whole image chain (a fixture written with TensorFlow 2.22 by ``scripts/tf_image_parity.py fixture``,
``tests/data/tf_image_reference.npz``), TensorFlow's ``crop_and_resize`` sampling points (as published) for the
centre crop, PIL for PIL's filters, the gripper and state formulas of OpenVLA's ``robot_utils.py`` and LeRobot's
``LiberoProcessorStep``. No simulator and no TensorFlow needed."""

import io
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.ndimage import map_coordinates

from eventsae.envs.libero_protocol import (
    EvalProtocol,
    ImagePipeline,
    ProtocolError,
    center_crop_resize,
    check_protocol,
    env_actions,
    jpeg_round_trip,
    lanczos3_weights,
    libero_state,
    policy_view,
    resize_uint8,
    resolve_unnorm_key,
)
from eventsae.envs.worlds import policy_action_dim, policy_protocol, world_env_factory
from eventsae.policies.openvla.protocol import LIBERO_IMAGES, openvla_protocol


def _scene(size: int = 256, seed: int = 0) -> np.ndarray:
    """A textured uint8 image: smooth gradients plus blocks and noise (JPEG and the crop both change it)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    img = np.stack([200 * x + 30, 180 * y + 40, 120 * (x * y) + 60], axis=-1)
    img += 60 * ((np.floor(x * 8) + np.floor(y * 8)) % 2)[..., None]
    img += rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


TF_REFERENCE = Path(__file__).resolve().parents[1] / "data" / "tf_image_reference.npz"
TF_SETS = ("small", "frame")  # 4 images 64 px -> 56 (3 frames block-averaged, 1 of sharp edges); 1 frame 128 -> 112


def _tf_reference() -> dict[str, np.ndarray]:
    with np.load(TF_REFERENCE) as d:
        return {k: d[k] for k in d.files}


def _within_one(pairs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[int, float]:
    """(largest absolute difference, share of values within one uint8 level) over all the (ours, TensorFlow's)."""
    d = np.concatenate([np.abs(a.astype(int) - b.astype(int)).ravel() for a, b in pairs])
    return int(d.max()), float((d <= 1).mean())


def _pil_jpeg_lanczos(img: np.ndarray, size: int) -> np.ndarray:
    """upstream's ``resize_image`` with PIL: JPEG encode (quality 95) + decode, lanczos resize."""
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95)
    decoded = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
    return np.asarray(decoded.resize((size, size), Image.Resampling.LANCZOS))


def _tf_crop_reference(img: np.ndarray, area: float) -> np.ndarray:
    """TensorFlow's ``crop_and_resize`` (bilinear) of the centred box of ``area``, output = input size, then
    ``convert_image_dtype(saturate=True)``; the sampling points written from the published formula
    ``in_y = y1 (H - 1) + i (y2 - y1) (H - 1) / (crop_h - 1)`` and sampled with scipy's linear interpolation."""
    H, W = img.shape[:2]
    side = math.sqrt(area)
    y1 = x1 = (1 - side) / 2
    ys = y1 * (H - 1) + np.arange(H) * side * (H - 1) / (H - 1)
    xs = x1 * (W - 1) + np.arange(W) * side * (W - 1) / (W - 1)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    f = img.astype(np.float64) / 255.0
    out = np.stack([map_coordinates(f[..., c], [yy, xx], order=1, mode="nearest") for c in range(3)], axis=-1)
    return np.trunc(np.clip(np.clip(out, 0, 1) * 255.5, 0, 255)).astype(np.uint8)


def test_fast_jpeg_round_trip_is_tensorflows_and_pils_decode_is_not():
    """``tf.io.decode_image(tf.image.encode_jpeg(x, quality=95))`` is PIL's encode decoded with libjpeg's integer-fast
    IDCT and fancy upsampling: equal on every value of the fixture. PIL's decoder (the slow integer IDCT) is up to 14
    levels away on about 68% of the values (measured)."""
    ref = _tf_reference()
    for name in TF_SETS:
        for img, want in zip(ref[f"{name}_input"], ref[f"{name}_jpeg"]):
            np.testing.assert_array_equal(jpeg_round_trip(img, 95, "fast"), want)
    pil = [(jpeg_round_trip(img, 95, "accurate"), want) for name in TF_SETS
           for img, want in zip(ref[f"{name}_input"], ref[f"{name}_jpeg"])]
    worst, share = _within_one(pil)
    assert worst > 5 and share < 0.999  # the accurate decode fails the bound the fast one passes exactly
    with pytest.raises(ValueError, match="JPEG decode 'slow'"):
        jpeg_round_trip(ref["small_input"][0], 95, "slow")  # type: ignore[arg-type]


def test_lanczos3_is_tensorflows_and_pils_lanczos_is_not():
    """``tf.image.resize(method="lanczos3", antialias=True)``, rounded and clipped, against ``resize_filter="lanczos3"``
    on the fixture (64 -> 56 and 128 -> 112): measured 2 of 75,264 values one level off (0.003%), none more, so
    >= 99.9% within one level holds with room. PIL's LANCZOS on the same inputs: up to 23 levels, 98.7% within one."""
    ref = _tf_reference()
    ours, pil = [], []
    for name in TF_SETS:
        size = int(ref[f"{name}_size"])
        for img, want in zip(ref[f"{name}_input"], ref[f"{name}_lanczos3"]):
            got = resize_uint8(img, size, "lanczos3")
            assert got.shape == want.shape and got.dtype == np.uint8
            ours.append((got, want))
            pil.append((resize_uint8(img, size, "lanczos"), want))
    worst, share = _within_one(ours)
    assert worst <= 1 and share >= 0.999
    worst, share = _within_one(pil)
    assert worst > 5 and share < 0.999
    # the weights: each output's sum to 1 (float32), cached and read-only; an upscale widens nothing
    w = lanczos3_weights(256, 224)
    assert w.dtype == np.float32 and w.shape == (224, 256) and not w.flags.writeable
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-5)
    assert lanczos3_weights(256, 224) is w
    assert (lanczos3_weights(56, 64) != 0).sum(axis=1).max() <= 6 < (w != 0).sum(axis=1).max()


def test_center_crop_samples_where_tensorflow_does():
    img = _scene(224, seed=1)
    got = center_crop_resize(img, 0.9)
    ref = _tf_crop_reference(img, 0.9)
    assert got.shape == img.shape
    assert np.abs(got.astype(int) - ref).max() <= 1  # float rounding at the truncation only
    assert (got == ref).mean() > 0.99
    # a linear ramp is reproduced exactly by bilinear sampling: the crop's box and sampling points are right
    y = np.arange(224, dtype=np.float64)[:, None, None] * np.ones((1, 224, 3))
    ramp = np.clip(y, 0, 255).astype(np.uint8)
    side = math.sqrt(0.9)
    want_rows = (1 - side) / 2 * 223 + np.arange(224) * side
    np.testing.assert_allclose(center_crop_resize(ramp, 0.9)[:, 0, 0], np.trunc(want_rows / 255 * 255.5), atol=1)
    # close to PIL's crop + bilinear resize of the same box on a smooth image (a different sampling convention)
    box = ((1 - side) / 2 * 224, (1 - side) / 2 * 224, (1 + side) / 2 * 224, (1 + side) / 2 * 224)
    smooth = np.asarray(Image.fromarray(img).resize((56, 56), Image.Resampling.BILINEAR).resize((224, 224)))
    pil = np.asarray(Image.fromarray(smooth).resize((224, 224), Image.Resampling.BILINEAR, box=box))
    assert np.abs(center_crop_resize(smooth, 0.9).astype(int) - pil).mean() < 2.0


def test_openvla_libero_view_is_tensorflows_and_a_missing_crop_fails():
    """OpenVLA's LIBERO pipeline (``LIBERO_IMAGES``: fast decode, lanczos3, 0.9 crop), at the fixture's sizes, against
    TensorFlow's whole chain (``resize_image`` then ``crop_and_resize``): measured 7 of 75,264 values one level off
    (0.009%, the crop's truncation), none more. PIL's decode and lanczos in its place: 65% within one level."""
    proto = openvla_protocol("libero", model_action_dim=7)
    assert proto.images == LIBERO_IMAGES
    assert LIBERO_IMAGES.jpeg_quality == 95 and LIBERO_IMAGES.jpeg_decode == "fast"
    assert LIBERO_IMAGES.resize == 224 and LIBERO_IMAGES.resize_filter == "lanczos3"
    assert proto.images.center_crop_area == 0.9 and proto.images.flip_180 and proto.images.render_size == 256
    assert proto.cameras == {"image": "agentview"}
    ref = _tf_reference()
    ours, pil, no_crop = [], [], []
    for name in TF_SETS:
        pipe = LIBERO_IMAGES.model_copy(update={"resize": int(ref[f"{name}_size"])})
        for img, want in zip(ref[f"{name}_input"], ref[f"{name}_chain"]):
            ours.append((policy_view(img, pipe), want))
            pil.append((policy_view(img, pipe.model_copy(update={"jpeg_decode": "accurate", "resize_filter": "lanczos"})),
                        want))
            no_crop.append((policy_view(img, pipe.model_copy(update={"center_crop_area": None})), want))
    worst, share = _within_one(ours)
    assert worst <= 1 and share >= 0.999
    assert _within_one(pil)[1] < 0.999
    # the crop changes the image: its absence is caught
    assert np.mean([np.abs(a.astype(int) - b).mean() for a, b in no_crop]) > 5
    # a 256 px render comes out at 224, as upstream's does
    img = _scene(256, seed=2)
    got = policy_view(img, LIBERO_IMAGES)
    assert got.shape == (224, 224, 3) and got.dtype == np.uint8
    want = center_crop_resize(resize_uint8(jpeg_round_trip(img, 95, "fast"), 224, "lanczos3"), 0.9)
    np.testing.assert_array_equal(got, want)
    assert "libjpeg's fast integer IDCT" in proto.describe() and "TensorFlow's antialiased lanczos3 resize to 224" in (
        proto.describe())


def test_pils_steps_stay_available():
    """``jpeg_decode="accurate"`` and ``resize_filter="lanczos"`` (the defaults) are PIL's decode and LANCZOS."""
    img = _scene(256)
    pipe = ImagePipeline(render_size=256, jpeg_quality=95, resize=224)
    assert pipe.jpeg_decode == "accurate" and pipe.resize_filter == "lanczos"
    got = policy_view(img, pipe)
    np.testing.assert_array_equal(got, _pil_jpeg_lanczos(img, 224))
    # the JPEG round trip is there: without it the image differs
    no_jpeg = np.asarray(Image.fromarray(img).resize((224, 224), Image.Resampling.LANCZOS))
    assert np.abs(got.astype(int) - no_jpeg).mean() > 0.5
    assert "PIL's decode" in pipe.describe() and "PIL lanczos resize to 224" in pipe.describe()


def test_openvla_gripper_is_mapped_binarised_and_inverted():
    proto = openvla_protocol("libero", model_action_dim=7)
    raw = np.zeros((5, 7))
    raw[:, :6] = np.linspace(-1.5, 1.5, 30).reshape(5, 6)
    raw[:, 6] = [0.0, 0.3, 0.5, 0.6, 1.0]  # the model's gripper: [0, 1], 1 = open (RLDS convention)
    got = env_actions(raw, proto)
    # robot_utils.py: normalize_gripper_action(binarize=True): sign(2 (x - 0) / (1 - 0) - 1); invert: * -1
    want_g = -np.sign(2 * raw[:, 6] - 1)
    np.testing.assert_array_equal(got[:, 6], want_g)
    assert got[-1, 6] == -1.0 and got[0, 6] == 1.0  # open -> -1 (LIBERO opens at -1), closed -> +1
    np.testing.assert_allclose(got[:, :6], np.clip(raw[:, :6], -1, 1), rtol=1e-6)
    assert got.shape == (5, 7) and got.dtype == np.float32


def test_libero_state_is_eef_axis_angle_and_finger_qpos():
    theta, axis = 0.7, np.array([1.0, 2.0, -2.0]) / 3.0
    quat = np.concatenate([axis * math.sin(theta / 2), [math.cos(theta / 2)]])  # (x, y, z, w)
    state = libero_state(np.array([[0.1, -0.2, 1.0], [0.0, 0.0, 0.5]]), np.stack([quat, [0, 0, 0, 1.0]]),
                         np.array([[0.03, -0.03], [0.01, -0.02]]))
    assert state.shape == (2, 8) and state.dtype == np.float32
    np.testing.assert_allclose(state[0], [0.1, -0.2, 1.0, *(theta * axis), 0.03, -0.03], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(state[1], [0, 0, 0.5, 0, 0, 0, 0.01, -0.02], atol=1e-7)  # no rotation: zeros


def test_unnorm_key_suite_then_no_noops_then_refused():
    proto = openvla_protocol("libero", model_action_dim=7)
    keys = ["libero_spatial", "libero_10_no_noops", "bridge_orig"]
    assert resolve_unnorm_key(keys, proto, "libero_spatial", None, "ckpt") == "libero_spatial"
    assert resolve_unnorm_key(keys, proto, "libero_10", None, "ckpt") == "libero_10_no_noops"
    assert resolve_unnorm_key(keys, proto, "libero_10", "bridge_orig", "ckpt") == "bridge_orig"
    with pytest.raises(ValueError, match="ckpt: no action statistics for suite libero_goal .*libero_goal_no_noops"):
        resolve_unnorm_key(keys, proto, "libero_goal", None, "ckpt")
    with pytest.raises(ValueError, match="unnorm_key 'nope' is not in its statistics"):
        resolve_unnorm_key(keys, proto, "libero_10", "nope", "ckpt")
    assert resolve_unnorm_key(["only"], openvla_protocol("metaworld", model_action_dim=7), None, None, "c") == "only"


def test_the_check_refuses_what_upstream_never_ran():
    ok = openvla_protocol("libero", model_action_dim=7, name="openvla-7b-finetuned-libero-10")
    assert check_protocol(ok, world="libero", env_action_dim=7) == []
    with pytest.raises(ProtocolError, match="env takes 4-d actions but the protocol sends 7-d"):
        check_protocol(ok, world="libero", env_action_dim=4)
    with pytest.raises(ProtocolError, match="action_map \\[0, 1, 2, 6\\] on LIBERO"):
        check_protocol(openvla_protocol("libero", model_action_dim=7, action_map=[0, 1, 2, 6]), world="libero")
    with pytest.raises(ProtocolError, match="4-d actions; LIBERO's OpenVLA evaluation sends all 7"):
        check_protocol(openvla_protocol("libero", model_action_dim=4), world="libero")
    with pytest.raises(ProtocolError, match="image_aug.*center_crop is off"):
        check_protocol(openvla_protocol("libero", model_action_dim=7, center_crop=False, trained_with_image_aug=True),
                       world="libero")
    warned = check_protocol(openvla_protocol("libero", model_action_dim=7, center_crop=False), world="libero")
    assert len(warned) == 1 and "center_crop is off" in warned[0]
    with pytest.raises(ProtocolError, match="does not render the policy's cameras"):
        check_protocol(ok, world="libero", has_views=False)
    with pytest.raises(ProtocolError, match="protocol is for the libero world"):
        check_protocol(ok, world="metaworld")
    mw = openvla_protocol("metaworld", model_action_dim=7)
    assert mw.action_map == (0, 1, 2, 6) and "never evaluated OpenVLA on Meta-World" in check_protocol(mw, world="metaworld")[0]


def test_world_factory_states_and_checks_the_protocol(caplog):
    class Adapter:  # a policy that carries protocols, as the real-VLA adapters do
        def eval_protocol(self, world):
            return openvla_protocol(world, model_action_dim=7)

    pol = Adapter()
    assert policy_action_dim(pol, "libero") == 7 and policy_action_dim(pol, "metaworld") == 4
    assert policy_protocol(object(), "libero") is None and policy_action_dim(object(), "libero") is None
    with caplog.at_level("INFO", logger="eventsae.envs.worlds"):
        f = world_env_factory("libero", image_size=32, action_dim=policy_action_dim(pol, "libero"),
                              protocol=policy_protocol(pol, "libero"))
    assert f.keywords["action_dim"] == 7 and f.keywords["protocol"].name == "openvla-libero"
    text = caplog.text
    assert "protocol openvla-libero" in text and "centre crop 0.9" in text and "gripper [0,1]->[-1,+1]" in text
    assert "the suite's statistics (else <suite>_no_noops)" in text and "7-d env actions via map [0, 1, 2, 3, 4, 5, 6]" in text
    with pytest.raises(ProtocolError, match="4-d"):
        world_env_factory("libero", action_dim=4, protocol=policy_protocol(pol, "libero"))


def test_protocol_data_is_checked():
    with pytest.raises(ValueError, match="action_map \\[0, 1\\] has 2 entries for a 7-d env action"):
        EvalProtocol(name="x", world="libero", model_action_dim=7, action_dim=7, action_map=(0, 1))
    with pytest.raises(ValueError, match="must index the model's 4 action dimensions"):
        EvalProtocol(name="x", world="libero", model_action_dim=4, action_dim=2, action_map=(0, 6))


# --- LeRobot's LIBERO protocol (huggingface/lerobot 0.7.1 sim/integrations/libero.py, processor/env_processor.py) ---

PI0_LIBERO_CONFIG = {  # the features of a LeRobot LIBERO fine-tune's config.json
    "type": "pi0", "n_action_steps": 50,
    "input_features": {"observation.images.image": {"type": "VISUAL", "shape": [3, 256, 256]},
                       "observation.images.image2": {"type": "VISUAL", "shape": [3, 256, 256]},
                       "observation.state": {"type": "STATE", "shape": [8]}},
    "output_features": {"action": {"type": "ACTION", "shape": [7]}},
}


def test_lerobot_libero_protocol_maps_cameras_state_and_actions():
    from eventsae.policies.lerobot.protocol import config_protocol, libero_camera

    assert libero_camera("observation.images.image") == "agentview"
    assert libero_camera("observation.images.image2") == "robot0_eye_in_hand"
    assert libero_camera("observation.image") is None
    proto = config_protocol(PI0_LIBERO_CONFIG, "libero", "pi0_libero")
    assert proto.refusals == () and proto.action_map == tuple(range(7)) and proto.actions_per_inference == 50
    assert proto.cameras == {"observation.images.image": "agentview", "observation.images.image2": "robot0_eye_in_hand"}
    assert proto.state == "libero_eef_axisangle_gripper" and proto.settle_steps == 10
    assert proto.images.render_size == 256 and proto.images.flip_180 and proto.images.center_crop_area is None
    assert proto.images.jpeg_quality is None and proto.unnorm_key is None
    raw = np.array([[0.5, -2.0, 0.1, 0.0, 0.3, -0.3, -1.0], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0]])
    np.testing.assert_allclose(env_actions(raw, proto), np.clip(raw, -1, 1))  # LeRobot steps with the action as is


def test_lerobot_refuses_what_its_libero_env_does_not_give():
    from eventsae.policies.lerobot.protocol import config_protocol

    four = {**PI0_LIBERO_CONFIG, "output_features": {"action": {"type": "ACTION", "shape": [4]}}}
    with pytest.raises(ProtocolError, match="4-d actions; LeRobot's LIBERO env steps with 7"):
        check_protocol(config_protocol(four, "libero"), world="libero")
    feats = dict(PI0_LIBERO_CONFIG["input_features"])
    feats["observation.image"] = feats.pop("observation.images.image")
    feats["observation.state"] = {"type": "STATE", "shape": [4]}
    with pytest.raises(ProtocolError, match="reads camera 'observation.image'.*reads a 4-d state"):
        check_protocol(config_protocol({**PI0_LIBERO_CONFIG, "input_features": feats}, "libero"), world="libero")
    mw = config_protocol(PI0_LIBERO_CONFIG, "metaworld")
    assert mw.action_map == (0, 1, 2, 3) and "no Meta-World evaluation" in check_protocol(mw, world="metaworld")[0]


def test_lerobot_inputs_take_each_camera_and_the_env_state():
    from eventsae.envs.libero import LiberoObservation
    from eventsae.policies.lerobot.protocol import config_protocol, lerobot_inputs

    proto = config_protocol(PI0_LIBERO_CONFIG, "libero")
    keys = list(PI0_LIBERO_CONFIG["input_features"])[:2]
    rng = np.random.default_rng(0)
    B = 2
    views = rng.integers(0, 255, (B, 2, 16, 16, 3), dtype=np.uint8)
    state = rng.normal(size=(B, 8)).astype(np.float32)
    obs = LiberoObservation(image=np.zeros((B, 8, 8, 3), np.uint8), proprio=np.zeros((B, 4), np.float32),
                            ee_pos=np.zeros((B, 3), np.float32), gripper=np.zeros(B, np.float32),
                            obj_pos=np.zeros((B, 3), np.float32), goal_pos=np.zeros((B, 3), np.float32),
                            success=np.zeros(B, bool), step=0, instruction=["x"] * B, task="turn_on_the_stove",
                            views=views, state=state, view_keys=tuple(keys))
    images, st = lerobot_inputs(obs, proto, keys[::-1], 8)  # the policy's order need not be the env's
    np.testing.assert_allclose(images["observation.images.image"], views[:, 0].transpose(0, 3, 1, 2) / 255.0)
    np.testing.assert_allclose(images["observation.images.image2"], views[:, 1].transpose(0, 3, 1, 2) / 255.0)
    assert images["observation.images.image"].dtype == np.float32
    np.testing.assert_array_equal(st, state)
    with pytest.raises(ValueError, match="the env's state is 8-d, the policy reads 4"):
        lerobot_inputs(obs, proto, keys, 4)
    obs.view_keys = (keys[0],)
    with pytest.raises(ValueError, match="no view for 'observation.images.image2' \\(camera robot0_eye_in_hand"):
        lerobot_inputs(obs, proto, keys, 8)
    mw_images, mw_state = lerobot_inputs(obs, config_protocol(PI0_LIBERO_CONFIG, "metaworld"), keys, 8)
    assert set(mw_images) == set(keys) and mw_state is not None and mw_state.shape == (B, 8)  # proprio, zero-padded


# --- horizons: each family's episode length per suite, as its upstream evaluation sets it ---


def test_each_family_runs_libero_episodes_for_its_upstreams_horizons():
    """OpenVLA's run_libero_eval.py: max_steps 220 / 280 / 300 / 520 (libero_90: 400) after the 10 waits; LeRobot's
    TASK_SUITE_MAX_STEPS (lerobot 0.7.1 sim/integrations/libero.py): the same except libero_spatial, 280."""
    from eventsae.envs.libero_protocol import episode_steps
    from eventsae.envs.libero_suites import LIBERO_MAX_STEPS
    from eventsae.policies.lerobot.protocol import config_protocol

    openvla = openvla_protocol("libero", model_action_dim=7)
    lerobot = config_protocol(PI0_LIBERO_CONFIG, "libero", "pi0_libero")
    upstream = {"openvla": {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520},
                "lerobot": {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520}}
    for suite, table in LIBERO_MAX_STEPS.items():
        assert table == upstream["openvla"][suite]  # the world's own table is OpenVLA's
        assert episode_steps(openvla, suite, table) == upstream["openvla"][suite]
        assert episode_steps(lerobot, suite, table) == upstream["lerobot"][suite]
        assert episode_steps(None, suite, table) == table  # no protocol: the table
        assert episode_steps(lerobot, suite, table, max_steps=17) == 17  # the user's cap wins
    assert openvla.horizons["libero_90"] == lerobot.horizons["libero_90"] == 400
    assert "horizons libero_spatial 280" in lerobot.describe()
    assert "horizons libero_spatial 220" in openvla.describe()
