"""The calibration experiment on the toy world's real trial engine, and the report's calibration panel.

The toy SAE's feature 0 (+x) is the toy world's planted causal feature: zeroing it stops every reach-right rollout
(half the trials); zeroing feature 3 (-e_1) changes no outcome of either task. They
stand in for a planted policy's plant and decoy (whose directions the experiment would match in the SAE).
"""

import json

import numpy as np
import pandas as pd

from eventsae.experiments.defs.calibration import CRITERIA, CalibrationConfig, plan_calibration
from eventsae.experiments.defs.zero_out import ZeroOutConfig, plan_zero_out
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.run import run_experiment
from eventsae.experiments.toy import FEATURE_PLUS_X, TOY_SITE, make_toy_env, make_toy_policy, toy_engine, toy_sae
from eventsae.layout import RunLayout
from eventsae.ranking.scoring import RankingResult
from eventsae.report import build_report

TASKS = ["reach-right", "reach-up"]
DECOY = 3


def _calibrate(sub, k=None, decoy=DECOY):
    rk = RankingResult.open(RunLayout(sub).rankings(TOY_SITE))
    engine = toy_engine(n_seeds=6, tasks=TASKS, batch_size=6, max_steps=9)
    found = {"plant_feature": FEATURE_PLUS_X, "plant_cos": 1.0, "decoy_feature": decoy, "decoy_cos": 1.0}
    plan = plan_calibration(CalibrationConfig(site=TOY_SITE, token_kind="action", k=k), engine, rk, found)
    with TrialDB.open(RunLayout(sub).trials_db, engine) as db:
        before = set(db.trials()["condition"])
    tables = run_experiment(sub, plan, engine, progress=False, table_kwargs={"seed": 0}, env_factory=make_toy_env,
                            policy_factory=make_toy_policy, sae_factory=toy_sae)
    return rk, plan, before, tables


def test_calibration_runs_on_the_engine_reusing_the_zero_out_trials(toy_run_copy):
    sub = toy_run_copy / "toy-a"
    rk, plan, before, tables = _calibrate(sub)
    row = tables["calibration"].iloc[0]
    # the plant's zero-out stops every reach-right rollout; the decoy's changes nothing
    assert row["delta_sr_plant"] == -0.5 and row["delta_sr_plant_hi"] < 0 and row["p_plant"] < 0.05
    assert row["delta_sr_decoy"] == 0 and row["delta_sr_decoy_lo"] < 0 < row["delta_sr_decoy_hi"]
    assert row["n"] == 12 and row["K"] == rk.k and row["site_gate"] == "not run"  # the toy run chose no site
    # the ranks are those of the rankings folder; the verdict follows its criteria
    zo = plan_zero_out(ZeroOutConfig(site=TOY_SITE, token_kind="action"), toy_engine(tasks=TASKS), rk)
    in_ea = FEATURE_PLUS_X in rk.rankings["event_aligned"]
    assert (row["plant_rank_event_aligned"] <= rk.k) == in_ea
    assert (row["plant_rank_task_mean"] <= rk.k) == (FEATURE_PLUS_X in rk.rankings["task_mean"])
    crit = pd.read_csv(sub / "experiments" / "calibration" / "calibration_criteria.csv")
    assert list(crit["criterion"]) == [*CRITERIA, "overall"]
    failed = [c for c, ok in zip(crit["criterion"].iloc[:-1], crit["passed"].iloc[:-1]) if not ok]
    assert row["verdict"] == ("pass" if not failed else "fail: " + ", ".join(failed))
    assert bool(crit["passed"].iloc[-1]) == (not failed)
    assert row["criterion_plant_lowers_sr"] == "pass" and row["criterion_decoy_inert"] == "pass"
    # the top-K arms are the zero-out's own conditions: their trials were there already and ran again nowhere
    topk = {it["condition"] for it in plan.layout if it["arm"] in ("event_aligned", "task_mean")}
    assert topk <= {it["condition"] for it in zo.layout} and topk <= before
    per_task = tables["calibration_per_task"].set_index(["arm", "task"])
    assert per_task.loc[("plant", "reach-right"), "delta_sr"] == -1.0 and per_task.loc[("plant", "reach-up"), "delta_sr"] == 0


def test_the_report_shows_the_panel_after_the_primary_contrast_and_says_pass_or_fail(toy_run_copy):
    sub = toy_run_copy / "toy-a"
    _, _, _, tables = _calibrate(sub, k=1)
    row = tables["calibration"].iloc[0]
    index = build_report(toy_run_copy)
    manifest = json.loads((index.parent / "manifest.json").read_text())
    ids = [s["id"] for s in manifest["sections"]]
    assert ids.index("calibration") == ids.index("summary") + 1  # right after the primary contrast's section
    status = {s["id"]: s for s in manifest["sections"]}
    assert status["calibration"]["status"] == "ok"
    panel = pd.read_csv(index.parent / "tables" / "calibration.csv")
    assert list(panel["policy"]) == ["toy-a"]  # toy-b ran no calibration
    shown = "PASS" if row["verdict"] == "pass" else "FAIL" + row["verdict"][4:]
    assert panel["verdict"].iloc[0] == shown
    md = (index.parent / "tables" / "calibration.md").read_text()
    assert shown in md and "-50.0 [" in md and "phase-independent twin" in md and "expected to FAIL" in md
    crit = pd.read_csv(index.parent / "tables" / "calibration_criteria.csv")
    assert set(crit["result"]) <= {"PASS", "FAIL"} and crit["result"].iloc[-1] == ("PASS" if shown == "PASS" else "FAIL")
    from eventsae.report.collect import RunData
    from eventsae.report.tables import headline

    heads = {h["policy"]: h for h in headline(RunData.open(toy_run_copy))}
    assert heads["toy-a"]["calibration"]["verdict"] == row["verdict"] and "calibration" not in heads["toy-b"]
    assert heads["toy-a"]["calibration"]["text"].endswith(": " + row["verdict"])
    html = index.read_text()
    assert "Calibration panel" in html and html.index('<section id="calibration"') < html.index('<section id="fidelity"')
    # its p-values are not in the policy's Holm family
    zo = pd.read_csv(index.parent / "tables" / "zero_out.csv")
    assert "p_plant_holm" not in panel.columns and "p_vs_baseline_holm" in zo.columns


def test_a_failing_calibration_names_its_criteria_in_the_panel(toy_run_copy):
    """A decoy whose zero-out is not inert (here: the toy's other causal feature) fails the check, and the panel
    says which criterion failed."""
    from eventsae.experiments.toy import FEATURE_PLUS_Y

    _, _, _, tables = _calibrate(toy_run_copy / "toy-a", decoy=FEATURE_PLUS_Y)
    row = tables["calibration"].iloc[0]
    assert row["delta_sr_decoy"] == -0.5 and row["criterion_decoy_inert"] == "fail"
    assert "decoy_inert" in row["verdict"] and row["verdict"].startswith("fail: ")
    index = build_report(toy_run_copy)
    panel = pd.read_csv(index.parent / "tables" / "calibration.csv")
    assert panel["verdict"].iloc[0].startswith("FAIL: ") and "decoy_inert" in panel["verdict"].iloc[0]
    crit = pd.read_csv(index.parent / "tables" / "calibration_criteria.csv").set_index("criterion")
    assert crit.loc["decoy_inert", "result"] == "FAIL" and crit.loc["overall", "result"] == "FAIL"
    assert "decoy_inert" in crit.loc["overall", "measured"]
    assert np.isfinite(panel["p_decoy"].iloc[0])


def test_without_a_planted_policy_the_section_says_how_to_get_one(toy_run_copy):
    index = build_report(toy_run_copy)
    manifest = json.loads((index.parent / "manifest.json").read_text())
    sec = {s["id"]: s for s in manifest["sections"]}["calibration"]
    assert sec["status"] == "not run" and "--profile control" in sec["note"]
    assert "calibration" not in {t["id"] for t in manifest["tables"]}
