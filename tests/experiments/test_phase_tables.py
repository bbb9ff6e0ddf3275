"""The α sweep, target/off-target, hook-site, fidelity and primary contrast tables carry each phase's rate and mean
step per condition (per arm), read from planted trials whose phase steps are known."""

from typing import Any

import numpy as np
import pandas as pd
import pytest

from eventsae.envs.base import PHASES
from eventsae.experiments.defs.alpha_sweep import tables_alpha_sweep
from eventsae.experiments.defs.fidelity import tables_fidelity
from eventsae.experiments.defs.hook_sites import tables_hook_sites
from eventsae.experiments.defs.primary_contrast import tables_primary
from eventsae.experiments.defs.target_offtarget import tables_target_offtarget
from eventsae.experiments.registry import ExperimentPlan

PP, DC = "pick-place-v3", "drawer-close-v3"  # pick-place lists every phase, drawer-close only reached and placed
SEEDS = range(4)
# condition -> (first step to reached on pick-place (drawer-close: +100), {seed: grasp step}, {seed: lift step});
# on pick-place a trial succeeds iff it grasped; drawer-close trials flag grasped at step 0, which must not count
PLANT = {
    "baseline": (1, {0: 10, 1: 11, 2: 12, 3: 13}, {0: 20, 1: 21}),
    "a": (2, {0: 30, 1: 31, 2: 32}, {}),
    "b": (4, {0: 40}, {0: 50}),
    "c": (6, {}, {}),
    "d": (8, {1: 61, 2: 62}, {2: 70}),
}


def _trial(cond: str, task: str, seed: int) -> dict:
    reach, grasp, lift = PLANT[cond]
    if task == DC:
        steps, success = {"reached": reach + 100, "grasped": 0}, seed % 2 == 0
    else:
        steps = {"reached": reach, "grasped": grasp.get(seed, np.nan), "lifted": lift.get(seed, np.nan)}
        success = seed in grasp
    if success:
        steps["placed"] = 80
    return {
        "condition": cond,
        "task": task,
        "seed": seed,
        "variation": 0,
        "success": success,
        "steps_to_success": 80.0 if success else np.nan,
        "diagnostics": {},
        "phases_known": True,
        **{f"{ph}_step": float(steps.get(ph, np.nan)) for ph in PHASES},
    }


class PlantedDB:
    """What the tables read of a TrialDB: every planted condition on both tasks and every seed."""

    def trials(self) -> pd.DataFrame:
        return pd.DataFrame([_trial(c, t, s) for c in PLANT for t in (PP, DC) for s in SEEDS])


DB: Any = PlantedDB()  # stands in for a TrialDB


def _close(got, want) -> bool:
    return bool(np.isnan(got)) if np.isnan(want) else got == pytest.approx(want)


def _check(row, want: dict, arm: str = "") -> None:
    """``row``'s phase columns (of ``arm``) against ``want``: phase -> (rate, mean step)."""
    sfx = f"_{arm}" if arm else ""
    for ph, (rate, step) in want.items():
        got = (row[f"{ph}_rate{sfx}"], row[f"{ph}_step{sfx}"])
        assert _close(got[0], rate) and _close(got[1], step), (arm, ph, got, (rate, step))


NAN = np.nan


def test_alpha_sweep_rows_carry_the_phases_of_their_k_features_trials():
    lay = [
        {"ranking": "event_aligned", "alpha": 0.0, "rank": r, "feature": r, "condition": c}
        for r, c in ((1, "a"), (2, "b"))
    ]
    lay += [
        {"ranking": "event_aligned", "alpha": 1.0, "rank": r, "feature": r, "condition": "baseline"} for r in (1, 2)
    ]
    lay += [{"ranking": "random_alive", "alpha": 0.0, "rank": r, "feature": 9 + r, "condition": "c"} for r in (1, 2)]
    t = tables_alpha_sweep(DB, ExperimentPlan("alpha_sweep", [], lay))["alpha_sweep"]
    cols = list(t.columns)
    assert cols[: cols.index("delta_sr_hi") + 1] == [
        "ranking",
        "alpha",
        "sr",
        "sr_lo",
        "sr_hi",
        "delta_sr",
        "delta_sr_lo",
        "delta_sr_hi",
    ]
    assert cols[cols.index("delta_sr_hi") + 1 :] == [c for ph in PHASES for c in (f"{ph}_rate", f"{ph}_step")]
    rows = t.set_index(["ranking", "alpha"])
    # a: 3 of 4 pick-place trials grasp (30, 31, 32), b: 1 (40); only b lifts (50); reached on both tasks
    _check(
        rows.loc[("event_aligned", 0.0)],
        {
            "reached": (1.0, (2 + 4) / 2 + 50),
            "grasped": (0.5, 133 / 4),
            "lifted": (1 / 8, 50.0),
            "placed": (8 / 16, 80.0),
        },
    )
    _check(
        rows.loc[("event_aligned", 1.0)],
        {"reached": (1.0, 51.0), "grasped": (1.0, 11.5), "lifted": (0.5, 20.5), "placed": (0.75, 80.0)},
    )
    _check(rows.loc[("random_alive", 0.0)], {"grasped": (0.0, NAN), "lifted": (0.0, NAN), "reached": (1.0, 56.0)})


def test_target_offtarget_phases_are_read_on_each_arms_own_task():
    lay = [
        {"cluster": "k1", "task": PP, "off_task": DC, "feature": 1, "score": 1.0, "condition": "a"},
        {"cluster": "k2", "task": DC, "off_task": PP, "feature": 2, "score": 0.5, "condition": "b"},
    ]
    t = tables_target_offtarget(DB, ExperimentPlan("target_offtarget", [], lay))
    per = t["target_offtarget_per_cluster"].set_index("cluster")
    _check(per.loc["k1"], {"reached": (1.0, 2.0), "grasped": (0.75, 31.0), "lifted": (0.0, NAN)}, "target")
    _check(per.loc["k1"], {"reached": (1.0, 102.0), "grasped": (NAN, NAN), "placed": (0.5, 80.0)}, "offtarget")
    _check(per.loc["k2"], {"reached": (1.0, 104.0), "grasped": (NAN, NAN)}, "target")
    _check(per.loc["k2"], {"grasped": (0.25, 40.0), "lifted": (0.25, 50.0), "placed": (0.25, 80.0)}, "offtarget")
    s = t["target_offtarget"].iloc[0]
    # pooled over the clusters: a on pick-place with b on drawer-close (target), the other way round (off-target)
    _check(s, {"reached": (1.0, (2 + 104) / 2), "grasped": (0.75, 31.0), "placed": (5 / 8, 80.0)}, "target")
    _check(s, {"reached": (1.0, (102 + 4) / 2), "grasped": (0.25, 40.0), "placed": (3 / 8, 80.0)}, "offtarget")
    cols = list(s.index)
    assert cols.index("delta_offtarget_hi") < cols.index("reached_rate_target") < cols.index("reached_rate_offtarget")


def test_hook_sites_phases_of_baseline_hooked_and_the_pooled_top_k():
    lay = [
        {"site": "s1", "rank": 0, "feature": -1, "condition": "a"},
        {"site": "s1", "rank": 1, "feature": 4, "condition": "b"},
        {"site": "s1", "rank": 2, "feature": 5, "condition": "c"},
        {"site": "s2", "rank": 0, "feature": -1, "condition": "c"},
        {"site": "s2", "rank": 1, "feature": 6, "condition": "a"},
    ]
    t = tables_hook_sites(DB, ExperimentPlan("hook_sites", [], lay))
    s = t["hook_sites"].set_index("site")
    for site in ("s1", "s2"):
        _check(s.loc[site], {"grasped": (1.0, 11.5), "lifted": (0.5, 20.5)}, "baseline")
    _check(s.loc["s1"], {"grasped": (0.75, 31.0), "lifted": (0.0, NAN)}, "hooked")
    _check(s.loc["s1"], {"reached": (1.0, 55.0), "grasped": (1 / 8, 40.0), "lifted": (1 / 8, 50.0)}, "topk")
    _check(s.loc["s2"], {"grasped": (0.0, NAN)}, "hooked")
    _check(s.loc["s2"], {"grasped": (0.75, 31.0)}, "topk")
    assert list(s.columns)[-3 * 2 * len(PHASES) :][:2] == ["reached_rate_baseline", "reached_step_baseline"]
    per = t["hook_sites_per_rank"].set_index(["site", "rank"])
    _check(per.loc[("s1", 1)], {"grasped": (0.25, 40.0), "lifted": (0.25, 50.0)})
    _check(per.loc[("s1", 2)], {"grasped": (0.0, NAN), "reached": (1.0, 56.0)})


def test_fidelity_phases_without_hooks_and_under_the_reconstruction():
    lay = [{"site": "s1", "condition": "a"}, {"site": "s2", "condition": "d"}]
    t = tables_fidelity(DB, ExperimentPlan("fidelity", [], lay))["fidelity"]
    rows = t.set_index("site")
    for site in ("s1", "s2"):
        _check(rows.loc[site], {"reached": (1.0, 51.0), "grasped": (1.0, 11.5), "lifted": (0.5, 20.5)}, "raw")
    _check(rows.loc["s1"], {"reached": (1.0, 52.0), "grasped": (0.75, 31.0), "lifted": (0.0, NAN)}, "hooked")
    _check(rows.loc["s2"], {"grasped": (0.5, 61.5), "lifted": (0.25, 70.0), "placed": (0.5, 80.0)}, "hooked")
    cols = list(t.columns)
    assert cols.index("reverse_rate") + 1 == cols.index("reached_rate_raw")


def test_primary_contrast_phases_of_each_arm():
    lay = [
        {"arm": "ranking", "ranking": "event_aligned", "feature": 1, "condition": "a"},
        {"arm": "ranking", "ranking": "event_aligned", "feature": 2, "condition": "b"},
        {"arm": "against", "ranking": "task_mean", "feature": 3, "condition": "c"},
        {"arm": "against", "ranking": "task_mean", "feature": 4, "condition": "d"},
    ]
    plan = ExperimentPlan("primary_contrast", [], lay, {"site": "s", "alpha": 0.05})
    row = tables_primary(DB, plan)["primary_contrast"].iloc[0]
    _check(row, {"reached": (1.0, 53.0), "grasped": (0.5, 133 / 4), "lifted": (1 / 8, 50.0)}, "ranking")
    _check(row, {"reached": (1.0, 57.0), "grasped": (0.25, 61.5), "lifted": (1 / 8, 70.0)}, "against")
    cols = list(row.index)
    assert cols.index("verdict") < cols.index("reached_rate_ranking") < cols.index("reached_rate_against")
    assert row["sr_ranking"] == pytest.approx(8 / 16) and row["sr_against"] == pytest.approx(6 / 16)  # as before
