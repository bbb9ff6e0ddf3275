"""The calibration experiment inside ``eventsae demo``: the planted flow VLA from recording to report, at small sizes.

At these sizes (a few rollouts of one grasp task) the check is not expected to pass; what is tested is that the
study finds the plant and decoy in its own SAE, reads their ranks from its own rankings, zeroes them on the
baseline's seeds and that the report's calibration panel says pass or fail with the failing criteria named.
"""

import json
import os

import pandas as pd
import pytest

from eventsae.config import ExperimentSettings, PolicyPlan, RecordSettings, StudyConfig
from eventsae.experiments.defs.calibration import CRITERIA
from eventsae.study import run_demo

SITE = "expert.blocks.3.hook_resid_post"


@pytest.mark.slow
def test_planted_policy_through_the_whole_study(tmp_path):
    cfg = StudyConfig(
        profile="test", tasks=["pick-place-v3", "assembly-v3"],
        policies=[PolicyPlan(policy="planted:flow-vla", label="planted", sites=[SITE], k=3)],
        record=RecordSettings(episodes_per_task=3, batch_size=3, max_steps=60),
        sae={"steps": 300, "batch_size": 256, "max_eval_rows": 5000, "norm_sample_rows": 2048},
        events={"encoder": {"name": "pixels"}, "clip_radius": 2, "image_scale": 1,
                "clustering": {"distance_threshold": 0.6, "coverage_threshold": 0.25}},
        experiments=ExperimentSettings(episodes_per_task=2, batch_size=2, max_steps=60, matched_controls=[], alphas=[],
                                       target_offtarget_clusters_per_task=0, joint_dropout_seeds=[], steering=False,
                                       probes=False, gallery_features=0),
    )
    run = tmp_path / "run"
    run_demo(run, cfg)
    exp = run / "planted" / "experiments" / "calibration"
    row = pd.read_csv(exp / "calibration.csv").iloc[0]
    assert row["site"] == SITE and row["K"] == 3 and row["n"] == 4
    assert 0 < row["plant_cos"] <= 1 and 0 < row["decoy_cos"] <= 1 and row["plant_feature"] != row["decoy_feature"]
    crit = pd.read_csv(exp / "calibration_criteria.csv")
    assert list(crit["criterion"]) == [*CRITERIA, "overall"]
    failed = [c for c, ok in zip(crit["criterion"].iloc[:-1], crit["passed"].iloc[:-1]) if not ok]
    assert row["verdict"] == ("pass" if not failed else "fail: " + ", ".join(failed))
    plan = json.loads((exp / "plan.json").read_text())
    assert plan["meta"]["policy"] == "planted:flow-vla"
    # the plant's and the top-K's zero-outs are single-feature edits at the site, paired with the baseline
    zo = json.loads((run / "planted" / "experiments" / "zero_out" / "plan.json").read_text())
    topk = {it["condition"] for it in plan["layout"] if it["arm"] in ("event_aligned", "task_mean")}
    assert topk <= {it["condition"] for it in zo["layout"]}
    panel = pd.read_csv(run / "report" / "tables" / "calibration.csv")
    assert list(panel["policy"]) == ["planted"]
    assert panel["verdict"].iloc[0] == ("PASS" if not failed else "FAIL: " + ", ".join(failed))
    html = (run / "report" / "index.html").read_text()
    assert html.index('<section id="calibration"') < html.index('<section id="fidelity"')


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("EVENTSAE_QUICK_DEMO_TEST"), reason="set EVENTSAE_QUICK_DEMO_TEST=1: the control "
                    "profile with the built-in flow VLA takes ~12 minutes on 2 cores")
def test_control_profile_passes_on_the_plant_and_fails_on_its_phase_independent_twin(tmp_path):
    """The issue's check of the method against a known answer, as a user runs it (`eventsae demo --profile control`):
    the event-locked plant passes every criterion; the same plant at every step fails on the event-aligned one."""
    from eventsae.study import profile_config

    run = tmp_path / "control"
    run_demo(run, profile_config("control"))
    panel = pd.read_csv(run / "report" / "tables" / "calibration.csv").set_index("policy")
    assert panel.loc["flow-vla-planted", "verdict"] == "PASS", panel.to_string()
    twin = panel.loc["flow-vla-planted-always", "verdict"]
    assert twin.startswith("FAIL") and "plant_event_aligned_topk" in twin, twin
    crit = pd.read_csv(run / "flow-vla-planted" / "experiments" / "calibration" / "calibration_criteria.csv")
    assert crit["passed"].all(), crit.to_string()
