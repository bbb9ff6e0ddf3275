"""The planted flow VLA (eventsae.policies.planted): an event-locked plant and an inert decoy.

Observations are real: one scripted-expert pick-place-v3 episode (a held-out variation that the
calibration batch does not use), whose approach-to-grasp window covers part of its steps.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eventsae.envs.base import Observation
from eventsae.interventions import LatentEdit
from eventsae.policies.base import PolicyError, load_policy
from eventsae.policies.planted import (
    DECOY_FEATURE,
    PLANT_FEATURE,
    PlantConfig,
    PlantedFlowVLA,
    oracle_sae,
    parse_target,
    phase_indicator,
    plant_level,
    plant_spec,
)
from eventsae.policies.resolve import open_policy
from eventsae.sites import capture, patch, resolve_site

TASK = "pick-place-v3"


@pytest.fixture(scope="module")
def episode() -> Observation:
    """All steps of one clean scripted-expert pick-place episode as one Observation of N rows."""
    from eventsae.envs.suites import EVAL_VARIATIONS, instruction_for
    from eventsae.policies.expert_demos import collect_demos

    demo = collect_demos(TASK, [EVAL_VARIATIONS[7]], [7], noise_std=0.0, steps_after_success=0)
    n = demo.n_steps
    return Observation(image=demo.image, proprio=demo.proprio, ee_pos=demo.proprio[:, :3], gripper=demo.proprio[:, 3],
                       obj_pos=demo.obj_pos, goal_pos=demo.goal_pos, success=demo.success, step=0,
                       instruction=[instruction_for(TASK, 7)] * n, task=TASK)


@pytest.fixture(scope="module")
def planted() -> PlantedFlowVLA:
    pol = open_policy("planted:flow-vla")
    assert isinstance(pol, PlantedFlowVLA)
    return pol


@pytest.fixture(scope="module")
def base():
    return load_policy("flow-vla")


def chunks(policy, obs: Observation) -> np.ndarray:
    """The policy's denoised chunks float32 [N, H, A] for every row of ``obs`` (fresh noise streams)."""
    slots = np.arange(len(obs.instruction))
    policy.reset(len(slots))
    return policy.sample_chunks(obs, slots)


def site_coefficient(policy, obs: Observation, site: str, direction: torch.Tensor) -> np.ndarray:
    """Mean over action tokens and denoising steps of hidden . direction at ``site``: float [N]."""
    seen: list[torch.Tensor] = []
    with capture(policy, [site], lambda _s, h, _i: seen.append((h.float() @ direction).mean(dim=1))):
        chunks(policy, obs)
    return torch.stack(seen).mean(0).numpy()


def window(planted: PlantedFlowVLA, episode: Observation) -> np.ndarray:
    g = planted.phase(episode) > 0
    assert 3 <= g.sum() <= len(g) - 10, f"the episode's window covers {g.sum()} of {len(g)} steps"
    return g


def test_spec_names_a_calibrated_planted_policy(planted):
    assert planted.plant_site == "expert.blocks.3.hook_resid_post" and planted.plant_site in planted.sites()
    for site in planted.sites():  # the wrapped modules keep every site's module path
        resolve_site(planted, site)
    assert planted.config.name == "flow-vla+plant" and planted.kind == "planted-flow"
    u, v, w = planted.plant_direction, planted.decoy_direction, planted.push_direction
    assert abs(float(u.norm()) - 1) < 1e-5 and abs(float(v.norm()) - 1) < 1e-5 and abs(float(u @ v)) < 1e-5
    assert abs(float(w.norm()) - 1) < 1e-5
    ref = planted.plant.reference_norm
    assert ref is not None and 1.0 < ref < 100.0
    assert planted.plant_amplitude == pytest.approx(1.0 * ref) and planted.decoy_amplitude == pytest.approx(2.0 * ref)
    assert plant_spec(phase="always", amplitude=0.4) == "planted:flow-vla?phase=always&amplitude=0.4"
    base_name, cfg = parse_target("flow-vla?phase=always&amplitude=0.4&tasks=pick-place-v3,push-v3")
    assert base_name == "flow-vla" and cfg.phase == "always" and cfg.amplitude == 0.4
    assert cfg.tasks == ["pick-place-v3", "push-v3"]
    for bad in ("flow-vla?colour=red", "flow-vla?phase=sometimes", "flow-vla?amplitude"):
        with pytest.raises(PolicyError):
            open_policy(f"planted:{bad}")
    with pytest.raises(PolicyError, match="flow-VLA checkpoint"):
        open_policy("planted:token-vla")


def test_plant_coefficient_is_a_in_the_window_and_zero_outside(planted, base, episode):
    g = window(planted, episode)
    u, a = planted.plant_direction, planted.plant_amplitude
    on_planted = site_coefficient(planted, episode, planted.plant_site, u)
    on_base = site_coefficient(base, episode, planted.plant_site, u)
    added = on_planted - on_base  # the plant's own coefficient at the site: a m in the window
    m = added[g] / a
    jitter = planted.plant.jitter
    assert m.min() >= 1 - jitter - 1e-3 and m.max() <= 1 + jitter + 1e-3 and m.std() > jitter / 4
    np.testing.assert_allclose(added[g], a * plant_level(episode, planted.plant)[g], atol=1e-3 * a)
    np.testing.assert_allclose(added[~g], 0.0, atol=1e-3 * a)
    # what the site's hooks see along u: the plant plus a base component that is small beside a
    assert on_planted[g].min() > 0.4 * a and abs(on_planted[~g]).max() < 0.15 * a
    # the decoy is there at every step, larger than the plant
    decoy = site_coefficient(planted, episode, planted.plant_site, planted.decoy_direction)
    assert decoy.min() > 0.2 * planted.decoy_amplitude and decoy.mean() > 1.5 * a


def test_unedited_planted_policy_acts_as_its_base(planted, base, episode):
    np.testing.assert_allclose(chunks(planted, episode), chunks(base, episode), atol=1e-4)


def test_zeroing_the_plant_opens_the_gripper_in_the_window_only(planted, episode):
    g = window(planted, episode)
    sae = oracle_sae(planted)
    edit = LatentEdit(sae, [PLANT_FEATURE], 0.0)
    clean = chunks(planted, episode)
    with patch(planted, planted.plant_site, edit):
        edited = chunks(planted, episode)
    grip_clean, grip_edited = clean[:, 0, 3], edited[:, 0, 3]
    assert grip_edited[g].max() < -0.9, "the gripper is not pushed open in the window"
    assert grip_clean[g].mean() > grip_edited[g].mean() + 0.5
    np.testing.assert_allclose(edited[~g], clean[~g], atol=1e-5)
    reach = edit.diagnostics.summary()
    assert {s for s, r in reach.items() if r["forward_reach"] > 0} == set(np.flatnonzero(g).tolist())


def test_zeroing_the_decoy_changes_nothing(planted, episode):
    edit = LatentEdit(oracle_sae(planted), [DECOY_FEATURE], 0.0)
    clean = chunks(planted, episode)
    with patch(planted, planted.plant_site, edit):
        edited = chunks(planted, episode)
    reach = edit.diagnostics.summary()
    assert len(reach) == len(clean) and all(r["forward_reach"] == 1.0 for r in reach.values()), "the decoy edit did not fire"
    assert min(r["mean_rel_update"] for r in reach.values()) > 0.1
    np.testing.assert_allclose(edited, clean, atol=1e-4)


def test_phase_independent_variant(planted, base, episode):
    always = open_policy("planted:flow-vla?phase=always")
    assert isinstance(always, PlantedFlowVLA) and always.config.name == "flow-vla+plant-always"
    g = window(planted, episode)
    level = always.plant.always_level
    added = (site_coefficient(always, episode, always.plant_site, always.plant_direction)
             - site_coefficient(base, episode, always.plant_site, always.plant_direction))
    np.testing.assert_allclose(added, always.plant_amplitude * plant_level(episode, always.plant),
                               atol=1e-3 * always.plant_amplitude)
    assert added.min() >= always.plant_amplitude * level * (1 - always.plant.jitter) - 1e-3
    assert np.ptp(added) < 1e-3 * always.plant_amplitude  # one strength for the whole episode: no time course
    # at every step at always_level of the window plant's amplitude, one strength m in [1 - jitter, 1 + jitter]
    m = added.mean() / (always.plant_amplitude * level)
    assert 1 - always.plant.jitter - 1e-3 <= m <= 1 + always.plant.jitter + 1e-3
    np.testing.assert_allclose(chunks(always, episode), chunks(base, episode), atol=1e-4)
    # its removal pushes the gripper open at every step, outside the window too
    with patch(always, always.plant_site, LatentEdit(oracle_sae(always), [PLANT_FEATURE], 0.0)):
        edited = chunks(always, episode)
    assert edited[~g, 0, 3].max() < -0.9 and edited[g, 0, 3].max() < -0.9


def test_saved_planted_checkpoint_loads_by_kind(planted, episode, tmp_path):
    planted.save(tmp_path / "planted")
    again = load_policy(tmp_path / "planted")
    assert isinstance(again, PlantedFlowVLA) and again.plant == planted.plant
    torch.testing.assert_close(again.push_direction, planted.push_direction)
    np.testing.assert_allclose(chunks(again, episode), chunks(planted, episode), atol=1e-6)


@pytest.mark.slow
def test_closed_loop_plant_removal_breaks_grasps_and_decoy_removal_does_not(planted):
    from eventsae.policies.planted import removal_check

    res = removal_check(planted, TASK, episodes=8, batch_size=8)
    base, plant, decoy = res["baseline"], res["plant_removed"], res["decoy_removed"]
    # the phase suite's pick-place places within 4.7 cm (its calibrated tolerance): the baseline grasps nearly always
    # and succeeds less often; what the plant's removal breaks is the grasp, and with it every success
    assert base["sr"] >= 0.25 and base["grasped"] >= 0.75, res
    assert plant["grasped"] <= base["grasped"] - 0.5 and plant["sr"] <= base["sr"] - 0.25, res
    assert abs(decoy["sr"] - base["sr"]) <= 0.125 and abs(decoy["grasped"] - base["grasped"]) <= 0.125, res


def test_episode_decoy_is_constant_within_an_episode_and_differs_between_them():
    from types import SimpleNamespace

    from eventsae.policies.planted import PlantConfig, decoy_level

    plant = PlantConfig()
    goal = np.array([[0.1, 0.8, 0.2]] * 5 + [[-0.1, 0.7, 0.2]] * 5, np.float32)
    ee = 0.05 * np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)  # the arm moves; h must not
    obs = SimpleNamespace(goal_pos=goal, ee_pos=ee, obj_pos=ee * 0, task="pick-place-v3")
    h = decoy_level(obs, plant)
    assert np.ptp(h[:5]) == 0 and np.ptp(h[5:]) == 0 and h[0] != h[5]
    assert ((h >= 1 - plant.decoy_jitter) & (h <= 1 + plant.decoy_jitter)).all()
    other = decoy_level(SimpleNamespace(goal_pos=goal, ee_pos=ee, obj_pos=ee * 0, task="assembly-v3"), plant)
    assert other[0] != h[0]  # the task is part of the key
    many = decoy_level(SimpleNamespace(goal_pos=np.random.default_rng(1).uniform(size=(400, 3)).astype(np.float32),
                                       ee_pos=np.zeros((400, 3), np.float32), obj_pos=np.zeros((400, 3), np.float32),
                                       task="pick-place-v3"), plant)
    assert many.std() > 0.3 * plant.decoy_jitter  # spread over the range, so no decoder bias absorbs it
    dist = decoy_level(obs, PlantConfig(decoy="distance"))
    assert np.ptp(dist) > 0  # the first construction follows the arm


def test_closing_window_marks_the_gripper_between_its_band_edges_in_any_task():
    from types import SimpleNamespace

    plant = PlantConfig(window="closing", closing_low=0.5, closing_high=0.98)
    opening = np.array([1.0, 0.99, 0.97, 0.7, 0.51, 0.5, 0.45, 0.2], np.float32)
    far = np.zeros((8, 3), np.float32)  # the object far from the hand: the closing window does not look at it
    obs = SimpleNamespace(instruction=["x"] * 8, task="door-open-v3", gripper=opening, ee_pos=far, obj_pos=far + 1.0)
    assert phase_indicator(obs, plant).tolist() == [0, 0, 1, 1, 1, 0, 0, 0]
    approach = PlantConfig()  # the approach window needs the hand within radius of the object
    assert phase_indicator(obs, approach).sum() == 0
    with pytest.raises(ValueError, match="closing_high"):
        PlantConfig(window="closing", closing_low=0.9, closing_high=0.8)
