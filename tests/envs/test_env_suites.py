import pytest

from eventsae.envs import (
    EVAL_VARIATIONS,
    SUITES,
    TRAIN_VARIATIONS,
    get_suite,
    instruction_for,
    instruction_index,
    max_steps_for,
    task_names,
    task_spec,
)


def test_default_suite_spans_the_skills():
    tasks = get_suite("default")
    assert len(tasks) >= 6
    skills = {task_spec(t).skill for t in tasks}
    assert {"reach", "push", "pick-place", "drawer", "button"} <= skills
    assert skills & {"window", "door"}


def test_mt10_is_metaworlds_mt10():
    from metaworld.env_dict import MT10_V3

    assert sorted(get_suite("mt10")) == sorted(MT10_V3)


def test_specs_have_paraphrases_and_lengths():
    seen = set()
    for name in {t for suite in SUITES.values() for t in suite}:
        spec = task_spec(name)
        assert spec.name == name
        assert len(spec.instructions) >= 3
        assert len(set(spec.instructions)) == len(spec.instructions)
        assert 10 <= spec.max_steps <= 500
        assert not seen & set(spec.instructions), "two tasks share an instruction"
        seen |= set(spec.instructions)


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match="valid tasks:.*reach-v3"):
        task_spec("reach-v9")
    with pytest.raises(ValueError, match="valid suites:.*default.*mt10"):
        get_suite("nope")


def test_instruction_is_a_deterministic_function_of_the_seed():
    spec = task_spec("push-v3")
    k = len(spec.instructions)
    assert [instruction_for("push-v3", s) for s in range(k)] == list(spec.instructions)
    assert instruction_for("push-v3", 7) == instruction_for("push-v3", 7 + k)
    assert instruction_index("push-v3", 5) == 5 % k
    with pytest.raises(ValueError):
        instruction_for("push-v3", -1)


def test_train_and_eval_variations_are_disjoint():
    assert set(TRAIN_VARIATIONS[:1000]).isdisjoint(EVAL_VARIATIONS[:1000])
    assert TRAIN_VARIATIONS.stop <= EVAL_VARIATIONS.start
    assert len(EVAL_VARIATIONS) > 50  # beyond Meta-World's 50 stored variations
    assert task_names() == sorted(task_names())


def test_max_steps_rule():
    assert [max_steps_for(n) for n in (60, 76, 84, 20)] == [90, 120, 130, 30]
    calibrated = set(get_suite("phase"))  # horizons chosen by the phase suite's calibration (docs/suites.md)
    for name in get_suite("default"):
        assert name in calibrated or task_spec(name).max_steps % 10 == 0, name


def test_phase_suite_tasks_hinge_on_a_phase():
    from eventsae.envs.base import PHASES

    tasks = get_suite("phase")
    assert len(tasks) >= 5 and len(set(tasks)) == len(tasks)
    for t in tasks:
        spec = task_spec(t)
        assert spec.phases and spec.phases[-1] == "placed" and set(spec.phases) <= set(PHASES), t
        assert [p for p in PHASES if p in spec.phases] == list(spec.phases), f"{t}: phases out of order"
        assert spec.success_tolerance is None or 0 < spec.success_tolerance < 0.3, t
    # most of the suite needs a grasp: that is the phase the calibration's plant sits in
    assert sum("grasped" in task_spec(t).phases for t in tasks) >= len(tasks) // 2


def test_calibration_choice_puts_the_worse_policy_nearest_the_band_centre():
    """scripts/calibrate_phase_suite.py's choice on planted traces: each episode reaches obj_to_target 0.03 m at a
    known step (and never closer), so SR(horizon, tolerance) is known in closed form."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / "calibrate_phase_suite.py"
    spec = importlib.util.spec_from_file_location("calibrate_phase_suite", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def episodes(hit_steps, horizon=100):
        return [{"success": True, "steps": h, "dist": [0.2] * (h - 1) + [0.03] * (horizon - h + 1)} for h in hit_steps]

    # policy a reaches 3 cm at steps 40..59, policy b at 50..69 (20 episodes each)
    traces = {"a": {"pick-place-v3": {"horizon": 100, "episodes": episodes(range(40, 60))}},
              "b": {"pick-place-v3": {"horizon": 100, "episodes": episodes(range(50, 70))}}}
    horizon, tol, srs = mod.choose(traces, "pick-place-v3")
    assert tol is not None and tol >= 0.03  # a tolerance below 3 cm gives 0% to both
    worst = max(abs(x - mod.BAND_CENTRE) for x in srs)
    for h in range(30, 101, 2):  # no other horizon (at any tolerance the traces allow) does better
        other = [mod.episode_sr(t["pick-place-v3"]["episodes"], h, 0.03) for t in traces.values()]
        assert max(abs(x - mod.BAND_CENTRE) for x in other) >= worst - 1e-9, h
    assert srs == [mod.episode_sr(t["pick-place-v3"]["episodes"], horizon, tol) for t in traces.values()]
    assert horizon == 58 and srs == [0.95, 0.45]  # SR a = (h - 39)/20, b = (h - 49)/20: worse side balanced at 58
    # a task that keeps its own test is chosen by horizon alone
    own = {"a": {"assembly-v3": {"horizon": 100, "episodes": episodes(range(40, 60))}}}
    h_own, tol_own, sr_own = mod.choose(own, "assembly-v3")
    assert tol_own is None and abs(sr_own[0] - mod.BAND_CENTRE) <= 0.05
