"""Cross-task activation injection on the toy world, where the planted circuit carries the goal offset in dims 0..2
of the action token at blocks.0: reach-right's goal lies along +x, reach-up's along +y.

Injecting reach-right's recorded action-token state into reach-up (all mode) sends reach-up to the right: it follows
A and fails its own task. Swapping only the busy features (dims 5..8, which the action ignores) changes nothing:
the control that can fail. Swapping the +x feature alone writes A's drive but keeps B's own codes: B fails as
under the all mode, yet its own -x code pulls it back short of A; with the four goal-offset features (+-x, +-y)
swapped it follows A as under the all mode.
"""

import json

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from eventsae.experiments.defs.inject import InjectConfig, inject_table, plan_inject, task_pairs
from eventsae.experiments.engine.db import TrialDB, db_path
from eventsae.experiments.engine.executors import LocalExecutor
from eventsae.experiments.engine.runner import run_trials
from eventsae.experiments.engine.trials import Condition
from eventsae.experiments.registry import ExperimentError, ExperimentSkipped, get_experiment
from eventsae.experiments.run import run_experiment
from eventsae.experiments.toy import (
    FEATURE_PLUS_X,
    FEATURE_PLUS_Y,
    TOY_SITE,
    record_toy_run,
    toy_engine,
    toy_factories,
    toy_sae,
)
from eventsae.interventions import InjectEdit, InjectionSource, InterventionSpec, load_injection_source
from eventsae.layout import RunLayout
from eventsae.report.collect import RunData
from eventsae.sites import ForwardInfo

TASKS = ("reach-right", "reach-up")
BUSY = tuple(f for k in range(5, 9) for f in (2 * k, 2 * k + 1))  # +-e_5 .. +-e_8: written by block 0, never read
GOAL = (FEATURE_PLUS_X, FEATURE_PLUS_X + 1, FEATURE_PLUS_Y, FEATURE_PLUS_Y + 1)  # +-e_0, +-e_1: the goal offset


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    run = tmp_path_factory.mktemp("inject") / "run"
    record_toy_run(run, TASKS, n_eps=8, max_steps=12)
    return run


def _cfg(**kw) -> InjectConfig:
    return InjectConfig(site=TOY_SITE, pairs=["reach-right:reach-up"], token_kind="action", **kw)


def test_pairs_default_to_each_task_into_the_next_and_are_checked():
    assert task_pairs(None, ["a", "b"]) == [("a", "b"), ("b", "a")]
    assert task_pairs(None, ["a", "b", "c"]) == [("a", "b"), ("b", "c"), ("c", "a")]
    assert task_pairs(["b:a"], ["a", "b"]) == [("b", "a")]
    with pytest.raises(ExperimentSkipped, match="two tasks"):
        task_pairs(None, ["a"])
    with pytest.raises(ExperimentError, match="not among the engine's tasks"):
        task_pairs(["a:z"], ["a", "b"])
    with pytest.raises(ExperimentError, match="'A:B'"):
        task_pairs(["a"], ["a", "b"])


def test_an_inject_condition_needs_its_source_and_names_it_in_its_id(tmp_path):
    c = Condition(kind="inject", site=TOY_SITE, features=(2, 0), token_kind="action", source=str(tmp_path / "a__b__0123.npz"))
    assert c.id == f"inject|{TOY_SITE}|f=0,2|src=a__b__0123|tk=action"
    assert Condition(**json.loads(c.spec())) == c
    assert "source" not in json.loads(Condition(kind="latent_edit", site=TOY_SITE, features=(0,), alpha=0.0).spec())
    with pytest.raises(ValidationError, match="needs its source file"):
        Condition(kind="inject", site=TOY_SITE)
    with pytest.raises(ValidationError, match="needs its source file"):
        Condition(kind="latent_edit", site=TOY_SITE, features=(0,), source="x.npz")
    with pytest.raises(ValidationError, match="source"):
        InterventionSpec(site=TOY_SITE, mode="inject")


def test_the_injection_replaces_the_token_set_or_swaps_only_the_chosen_codes():
    vec = np.zeros((3, 1, 16), np.float32)  # 2 progress bins + all
    vec[0, 0, 0], vec[1, 0, 0], vec[2, 0, 0] = 1.0, 2.0, 1.5
    src = InjectionSource(vec, np.array([1, 1, 2]), "progress", 4, "a", "b", TOY_SITE, "action")
    h = torch.zeros(2, 3, 16)
    h[:, :, 1] = 0.7  # B's own +y on every token
    h[:, 2, 9] = 0.3
    info = ForwardInfo("backbone", 0, 0, np.array(["state", "text", "action"]), np.full(3, -1), np.arange(2),
                       row_steps=np.array([0, 3]))
    out = InjectEdit(toy_sae(), src, (), "action")(h, info)
    assert out[0, 2, 0] == 1.0 and out[1, 2, 0] == 2.0  # step 0: bin 0; step 3 of a horizon of 4: bin 1
    assert out[:, 2, 1].abs().sum() == 0 and torch.equal(out[:, :2], h[:, :2])  # all mode: the token's state is A's
    swap = InjectEdit(toy_sae(), src, (FEATURE_PLUS_X, FEATURE_PLUS_Y), "action")(h, info)
    assert swap[0, 2, 0] == 1.0 and swap[0, 2, 1] == 0.0 and swap[0, 2, 9] == pytest.approx(0.3)  # the rest: B's
    phased = InjectEdit(toy_sae(), InjectionSource(vec, np.array([1, 1, 2]), "phase", 4, "a", "b", TOY_SITE, None))
    phased.set_phases(np.array([1]), np.array([0]))
    out = phased(h, info)
    assert out[0, 0, 0] == 1.5 and out[1, 0, 0] == 1.0  # slot 0 never told its phase: the all-bins vector


def test_the_source_is_the_recorded_mean_of_task_a_per_progress_bin(recorded):
    plan = plan_inject(recorded, _cfg(modes=["all"], bins=4), toy_engine(tasks=TASKS))
    src = load_injection_source(str(plan.requests[1][0].source))  # pyright: ignore[reportIndexIssue]
    assert src.align == "progress"  # the reach tasks' online phase never changes (contact: the "object" is the ee)
    assert src.task == "reach-right" and src.target == "reach-up" and src.vectors.shape == (5, 1, 16)
    x = src.vectors[:4, 0, 0]
    assert (x > 0).all() and (np.diff(x) < 0).all()  # A's +x offset, shrinking as it nears its goal
    assert abs(src.vectors[:4, 0, 1]).max() < 0.05 and src.counts[-1] == src.counts[:4].sum()


@pytest.mark.parametrize("mode", ["all", "features"])
def test_grouped_and_pipelined_injections_match_one_batch_at_a_time(recorded, tmp_path, mode):
    plan = plan_inject(recorded, _cfg(modes=[mode], features=[FEATURE_PLUS_X]), toy_engine(tasks=TASKS))

    def trials(path, **kw):
        run_trials(db_path(path), toy_engine(n_seeds=6, tasks=TASKS, batch_size=3, **kw), plan.requests, progress=False,
                   executor=LocalExecutor(pipeline=bool(kw)), **toy_factories())
        with TrialDB.open(db_path(path)) as db:
            return db.trials(with_paths=True)

    grouped, alone = trials(tmp_path / "g", group_rows=12), trials(tmp_path / "a")
    assert list(grouped["condition"]) == list(alone["condition"]) and list(grouped["steps"]) == list(alone["steps"])
    for a, b in zip(grouped["ee_path"], alone["ee_path"]):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_injection_recovers_the_planted_effect_and_its_control_does_not(recorded):
    engine = toy_engine(n_seeds=12, tasks=TASKS, batch_size=12)
    spec = get_experiment("inject")
    tables = {}
    for name, feats in (("all", None), ("busy", list(BUSY)), ("plus_x", [FEATURE_PLUS_X]), ("goal", list(GOAL))):
        cfg = _cfg(modes=["all"] if feats is None else ["features"], features=feats)
        plan = spec.plan(recorded, cfg, engine)  # pyright: ignore[reportOptionalCall]
        tables[name] = run_experiment(recorded, plan, engine, progress=False, table_kwargs={"seed": 0},
                                      **toy_factories())["inject"].iloc[0]
    al, busy, px, goal = (tables[k] for k in ("all", "busy", "plus_x", "goal"))
    assert al["baseline_follows_a"] == 0.0 and al["baseline_target_sr"] == 1.0
    assert al["follows_a"] > 0.8 and al["follows_a_lo"] > 0.5 and al["delta_follows_a_lo"] > 0
    assert al["target_sr"] < 0.2 and al["delta_target_sr_hi"] < 0 and al["shift_to_a"] > 0.8
    # the control that can fail: features the action never reads
    assert busy["follows_a"] == 0.0 and busy["target_sr"] == 1.0 and busy["delta_target_sr"] == 0.0
    assert abs(busy["shift_to_a"]) < 0.1
    # A's +x code alone: B fails as under the all mode, but does not follow A: its own -x code (kept, as every code
    # outside the swapped set) grows as it drifts right and holds it a few cm off its goal
    assert px["target_sr"] == al["target_sr"] and px["delta_target_sr"] == -1.0
    assert px["follows_a"] < 0.5 and 0 < px["shift_to_a"] < 0.5
    # the four goal-offset features (+-x, +-y) swapped: B's drive is A's, and it follows A as under the all mode
    assert goal["follows_a"] > 0.8 and goal["target_sr"] < 0.2 and goal["shift_to_a"] > 0.5 * al["shift_to_a"]
    assert np.isnan(al["follows_a_events"])  # the toy env reports no phases
    shown = inject_table(RunData.open(recorded))  # the report's table, read back from the files (the last plan's)
    assert shown is not None and list(shown.data.columns[:3]) == ["policy", "site", "source"]
    cells = shown.display()
    assert "B follows A (%)" in cells and "ΔSR of B (pp)" in cells and cells.loc[0, "Injected"] == "features"


def test_features_mode_takes_task_as_event_features_from_the_rankings(recorded, tmp_path):
    with pytest.raises(ExperimentSkipped, match="features mode needs the rankings"):
        plan_inject(recorded, _cfg(modes=["features"]), toy_engine(tasks=TASKS))
    with pytest.raises(ExperimentSkipped, match="no recorded activations"):
        plan_inject(tmp_path, _cfg(modes=["all"]), toy_engine(tasks=TASKS))
    assert RunLayout(recorded).experiment("inject").name == "inject"
