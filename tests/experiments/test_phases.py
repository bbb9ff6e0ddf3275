"""Per-trial phase outcomes: the worker latches each phase's first step, the trial database stores them (and opens a
database written before them), the experiment tables report each phase's rate and mean step."""

import sqlite3
from dataclasses import dataclass
from typing import cast

import numpy as np
import pandas as pd
import pytest

from eventsae.envs.base import PHASES
from eventsae.experiments.engine.db import TrialDB, db_path
from eventsae.experiments.engine.runner import run_trials
from eventsae.experiments.engine.trials import BASELINE, TrialResult, plan_batches, plan_groups
from eventsae.experiments.engine.worker import TrialWorker
from eventsae.experiments.tables import finer_columns, phase_columns
from eventsae.experiments.toy import ToyObservation, make_toy_env, toy_engine, toy_factories

# episode seed -> phase -> the steps its flag is True at (not latched); the toy baseline succeeds at step 7-9
PLANT = {100: {"reached": (0, 2), "grasped": (3, 5)},  # reached at reset, grasped first at 3
         101: {},                                       # never any phase
         102: {"grasped": (9,)},                        # after its success (step 7): the row is no longer stepped
         103: {"lifted": (4,)}}


@dataclass
class PhasedObservation(ToyObservation):
    phases: np.ndarray | None = None  # bool [B, len(PHASES)]


class PhasedEnv:
    """The toy env whose observations carry the planted :data:`PLANT` flags; ``placed`` is the success flag."""

    def __init__(self, task, n):
        self._env = make_toy_env(task, n)
        self.n, self.max_steps, self.task = self._env.n, self._env.max_steps, task
        self._seeds: list[int] = []

    def _obs(self, o: ToyObservation) -> PhasedObservation:
        flags = np.array([[o.step in PLANT.get(s, {}).get(ph, ()) for ph in PHASES] for s in self._seeds], bool)
        flags[:, PHASES.index("placed")] = o.success
        return PhasedObservation(**vars(o), phases=flags)

    def reset(self, variations, seeds):
        self._seeds = [int(s) for s in seeds]
        return self._obs(self._env.reset(variations, seeds))

    def step(self, actions, active=None):
        return self._obs(self._env.step(actions, active=active))


def _run(env_factory, pipeline: bool) -> dict[int, TrialResult]:
    engine = toy_engine(n_seeds=4, batch_size=2, group_rows=4)
    f = toy_factories()
    w = TrialWorker(env_factory, f["policy_factory"], f["sae_factory"], engine, pipeline=pipeline)
    try:
        return {r.seed: r for g in plan_groups(engine, plan_batches(engine, [BASELINE]))
                for rs in w.run_group(g) for r in rs}
    finally:
        w.close()


@pytest.mark.parametrize("pipeline", [False, True])
def test_worker_latches_the_first_step_of_each_phase(pipeline):
    res = _run(PhasedEnv, pipeline)
    assert all(r.success for r in res.values())
    assert res[100].phase_steps == {"reached": 0, "grasped": 3, "lifted": None, "placed": res[100].steps_to_success}
    assert res[101].phase_steps == {"reached": None, "grasped": None, "lifted": None, "placed": res[101].steps_to_success}
    assert (res[102].steps_to_success or 99) < 9 <= res[103].steps  # its half of the group still steps at 9 (103 runs on)
    assert res[102].phase_steps is not None and res[102].phase_steps["grasped"] is None
    assert res[103].phase_steps is not None and res[103].phase_steps["lifted"] == 4
    plain = _run(make_toy_env, pipeline)  # an env that reports no phases: unknown, not never
    assert all(r.phase_steps is None for r in plain.values())


def test_phase_steps_reach_the_trial_database(tmp_path):
    engine = toy_engine(n_seeds=4, batch_size=2, group_rows=4)
    f = toy_factories()
    run_trials(db_path(tmp_path / "phased"), engine, [BASELINE], progress=False, **{**f, "env_factory": PhasedEnv})
    run_trials(db_path(tmp_path / "plain"), engine, [BASELINE], progress=False, **f)
    with TrialDB.open(db_path(tmp_path / "phased")) as db:
        got = db.trials().set_index("seed").to_dict("index")
    with TrialDB.open(db_path(tmp_path / "plain")) as db:
        plain = db.trials().to_dict("records")
    assert all(r["phases_known"] for r in got.values()) and not any(r["phases_known"] for r in plain)
    assert got[100]["reached_step"] == 0 and got[100]["grasped_step"] == 3 and np.isnan(got[100]["lifted_step"])
    assert np.isnan(got[101]["grasped_step"]) and got[103]["lifted_step"] == 4
    assert all(r["placed_step"] == r["steps_to_success"] for r in got.values())
    assert all(np.isnan(r[f"{ph}_step"]) for r in plain for ph in PHASES)


OLD_TRIALS = ("CREATE TABLE trials(condition TEXT NOT NULL, task TEXT NOT NULL, seed INTEGER NOT NULL, "
              "variation INTEGER NOT NULL, success INTEGER NOT NULL, steps INTEGER NOT NULL, steps_to_success INTEGER, "
              "final_ee_goal_dist REAL, final_obj_goal_dist REAL, ee_path BLOB, diagnostics TEXT, batch TEXT, elapsed_s REAL, "
              "actions BLOB, action_dim INTEGER, "
              "PRIMARY KEY(condition, task, seed, variation))")


def _result(seed: int, phase_steps) -> TrialResult:
    return TrialResult(condition="baseline", task="reach-right", seed=seed, variation=0, success=True, steps=2,
                       steps_to_success=2, final_ee_goal_dist=0.0, final_obj_goal_dist=0.0,
                       ee_path=np.zeros((3, 3), np.float32), actions=np.zeros((2, 4), np.float32), phase_steps=phase_steps)


def test_a_database_written_before_the_phase_columns_opens_and_gains_them(tmp_path):
    p = db_path(tmp_path)
    engine = toy_engine(n_seeds=2)
    with TrialDB.open(p, engine):  # meta and conditions as the current version writes them
        pass
    with sqlite3.connect(p) as conn:  # the trials table as the version before phases made it, with one trial
        conn.execute("DROP TABLE trials")
        conn.execute(OLD_TRIALS)
        conn.execute("INSERT INTO trials VALUES ('baseline', 'reach-right', 100, 0, 1, 2, 2, 0.1, 0.2, ?, '{}', 'b', 0.0, "
                     "NULL, NULL)", (np.zeros((3, 3), np.float32).tobytes(),))
    with TrialDB.open(p) as db:  # a reader
        old = db.trials(with_paths=True).to_dict("records")
    assert len(old) == 1 and old[0]["success"] and not old[0]["phases_known"]
    assert all(np.isnan(old[0][f"{ph}_step"]) for ph in PHASES)
    with TrialDB.open(p, engine) as db:  # a writer adds trials beside the old one
        db.write([_result(101, {"reached": 1, "grasped": None, "lifted": None, "placed": 2})])
        df = db.trials().set_index("seed")
    assert list(df.index) == [100, 101]
    assert not df.loc[100, "phases_known"] and df.loc[101, "phases_known"]
    assert df.loc[101, "reached_step"] == 1 and np.isnan(df.loc[101, "grasped_step"]) and df.loc[101, "placed_step"] == 2
    assert np.isnan(df.loc[100, "reached_step"])
    assert np.isnan(phase_columns(df.reset_index().assign(task="pick-place-v3").iloc[:1])["reached_rate"])  # unknown


def _trial(cond, task, seed, known=True, **steps):
    return {"condition": cond, "task": task, "seed": seed, "variation": 0, "phases_known": known,
            **{f"{ph}_step": float(steps.get(ph, np.nan)) for ph in PHASES}}


def test_tables_report_each_phase_rate_among_the_tasks_that_list_it_and_its_mean_step():
    # pick-place-v3 lists all four phases; drawer-close-v3 only reached and placed (its grasp flag is meaningless)
    df = pd.DataFrame([
        _trial("c", "pick-place-v3", 0, reached=1, grasped=4, lifted=6, placed=9),
        _trial("c", "pick-place-v3", 1, reached=2, grasped=8),
        _trial("c", "pick-place-v3", 2, reached=3),
        _trial("c", "drawer-close-v3", 0, reached=5, grasped=0, placed=7),  # grasped not counted here
        _trial("c", "drawer-close-v3", 1),
        _trial("c", "pick-place-v3", 3, known=False, reached=1, grasped=1, lifted=1, placed=1),  # env without phases
        _trial("c", "reach-right", 0, reached=1, grasped=1),  # a task outside the suites: lists none
        _trial("other", "pick-place-v3", 9, reached=1, grasped=1, lifted=1, placed=1),
    ])
    def rows(mask) -> pd.DataFrame:
        return cast(pd.DataFrame, df[mask])

    got = phase_columns(rows(df["condition"] == "c"))
    assert got["reached_rate"] == pytest.approx(4 / 5) and got["reached_step"] == pytest.approx((1 + 2 + 3 + 5) / 4)
    assert got["grasped_rate"] == pytest.approx(2 / 3) and got["grasped_step"] == pytest.approx(6.0)
    assert got["lifted_rate"] == pytest.approx(1 / 3) and got["lifted_step"] == pytest.approx(6.0)
    assert got["placed_rate"] == pytest.approx(2 / 5) and got["placed_step"] == pytest.approx(8.0)
    only_drawer = phase_columns(rows(df["task"] == "drawer-close-v3"))
    assert np.isnan(only_drawer["grasped_rate"]) and np.isnan(only_drawer["grasped_step"])  # no task lists it
    assert only_drawer["reached_rate"] == pytest.approx(0.5)
    never = phase_columns(rows((df["task"] == "pick-place-v3") & (df["seed"] == 2)))
    assert never["grasped_rate"] == 0 and np.isnan(never["grasped_step"])  # listed, never reached
    assert all(np.isnan(v) for v in phase_columns(rows(~df["phases_known"])).values())


def test_finer_columns_carry_the_phase_columns_after_steps_to_success():
    rows = [{**_trial(c, "pick-place-v3", s, reached=2, grasped=3 if c == "baseline" else np.nan),
             "steps_to_success": 5.0, "final_obj_goal_dist": 0.0, "final_ee_goal_dist": 0.0,
             "ee_path": np.zeros((3, 3), np.float32), "diagnostics": {}} for c in ("baseline", "c") for s in (0, 1)]
    cols = finer_columns(pd.DataFrame(rows), "c")
    keys = list(cols)
    i = keys.index("steps_to_success")
    assert keys[i + 1 : i + 1 + 2 * len(PHASES)] == [c for ph in PHASES for c in (f"{ph}_rate", f"{ph}_step")]
    assert cols["reached_rate"] == 1 and cols["reached_step"] == 2 and cols["grasped_rate"] == 0
    assert finer_columns(pd.DataFrame(rows), "baseline")["grasped_rate"] == 1
    # the paired baseline's own phase rates come last, beside the arm's
    assert keys[-2 * len(PHASES):] == [c for ph in PHASES for c in (f"{ph}_rate_baseline", f"{ph}_step_baseline")]
    assert cols["grasped_rate_baseline"] == 1 and cols["grasped_step_baseline"] == 3
