"""Phase-gated edits on the toy world's fetch task, where the planted +y feature carries the carry only.

On ``fetch-up`` the arm approaches the object along +x (the online detector's pre_grasp), closes on it
(immobilization, the close and the w steps after it) and carries it along +y (contact). Zeroing +y at every step
breaks the carry; gated to contact it breaks it as much; gated to pre_grasp it leaves the task intact; gated to a
phase the task never reaches (detach: nothing is released) it is never on and the rollouts are the baseline's.
"""

import json

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from eventsae.events.vlm import PHASES
from eventsae.experiments.defs.phase_gated import PhaseGatedConfig, gated_phases, phase_gated_table, plan_phase_gated
from eventsae.experiments.engine.db import TrialDB, db_path
from eventsae.experiments.engine.executors import LocalExecutor
from eventsae.experiments.engine.runner import run_trials
from eventsae.experiments.engine.trials import BASELINE, Condition
from eventsae.experiments.registry import ExperimentSkipped, get_experiment
from eventsae.experiments.run import run_experiment
from eventsae.experiments.toy import FEATURE_PLUS_X, FEATURE_PLUS_Y, TOY_SITE, toy_engine, toy_factories
from eventsae.interventions import GatedIntervention
from eventsae.layout import RunLayout
from eventsae.report.collect import RunData
from eventsae.sites import ForwardInfo

FETCH = ("fetch-up",)


def _zero(f, phase=None):
    return Condition(kind="latent_edit", site=TOY_SITE, features=(f,), alpha=0.0, token_kind="action", phase=phase)


def _trials(path, engine, conds, **kw):
    run_trials(db_path(path), engine, conds, progress=False, **toy_factories(), **kw)
    with TrialDB.open(db_path(path)) as db:
        return db.trials(with_paths=True)


def test_existing_condition_ids_and_specs_are_unchanged():
    pinned = {
        BASELINE: "baseline",
        _zero(FEATURE_PLUS_X): f"latent_edit|{TOY_SITE}|f=0|a=0|tk=action",
        Condition(kind="dropout", site=TOY_SITE, features=(5, 3), alpha=0.0, seed=2):
            f"dropout|{TOY_SITE}|f=3,5|s=2|tk=all",
        Condition(kind="redirect", site=TOY_SITE, features=(0, 2), alpha=0.0, token_kind="action", seed=3):
            f"redirect|{TOY_SITE}|f=0,2|a=0|s=3|tk=action",
        Condition(kind="steer", site=TOY_SITE, features=(4,), alpha=-3.0): f"steer|{TOY_SITE}|f=4|a=-3|tk=all",
    }
    for cond, cid in pinned.items():
        assert cond.id == cid
        assert "phase" not in json.loads(cond.spec())  # the database's record of an ungated condition is as before
    assert _zero(FEATURE_PLUS_X).spec() == json.dumps({"alpha": 0.0, "features": [0], "kind": "latent_edit", "seed": 0,
                                                       "site": TOY_SITE, "token_kind": "action"}, sort_keys=True)
    gated = _zero(FEATURE_PLUS_Y, "contact")
    assert gated.id == f"latent_edit|{TOY_SITE}|f=2|a=0|tk=action|ph=contact"
    assert Condition(**json.loads(gated.spec())) == gated and json.loads(gated.spec())["phase"] == "contact"


def test_an_unknown_phase_is_refused_naming_the_phases():
    with pytest.raises(ValidationError, match="phase gate 'grasping' is not a phase of the labeller; phases: pre_grasp, "
                                              "immobilization, contact, detach, post_grasp, transition"):
        _zero(FEATURE_PLUS_Y, "grasping")
    with pytest.raises(ValidationError, match="baseline condition takes no"):
        Condition(kind="baseline", phase="contact")


def test_a_gated_intervention_edits_only_the_rows_it_is_on_for():
    def plus(h, info):
        plus.seen = list(info.batch_slots)
        return h + 1.0

    gate = GatedIntervention(plus, 4)
    h = torch.zeros(4, 3, 2)
    info = ForwardInfo("backbone", 0, 0, np.array(["text"] * 3), np.full(3, -1), np.array([3, 2, 1, 0]))
    assert gate(h, info) is h  # no row on: the hidden state itself
    gate.set_gate(np.array([0, 1, 2, 3]), np.array([True, False, True, False]), running=np.array([True, True, False, True]))
    out = gate(h, info)
    assert out[:, 0, 0].tolist() == [0.0, 1.0, 0.0, 1.0] and plus.seen == [2, 0]  # rows of slots 2 and 0
    assert h.abs().sum() == 0 and gate.steps_on.tolist() == [1, 0, 0, 0]  # slot 2's trial had ended: not counted
    gate.set_gate(np.array([1, 3]), np.array([True, True]))
    assert gate.steps_on.tolist() == [1, 1, 0, 1] and gate(h, info)[:, 0, 0].tolist() == [1.0, 1.0, 1.0, 1.0]
    gate.set_gate(np.array([5]), np.array([True]))  # a slot past the mask grows it
    assert gate.on.size == 6 and gate.steps_on[5] == 1


def test_the_gated_edit_breaks_the_task_in_its_phase_only(tmp_path):
    conds = [_zero(FEATURE_PLUS_Y), _zero(FEATURE_PLUS_Y, "contact"), _zero(FEATURE_PLUS_Y, "pre_grasp")]
    df = _trials(tmp_path, toy_engine(n_seeds=12, tasks=FETCH, batch_size=6), conds)
    sr = df.groupby("condition")["success"].mean()
    assert sr["baseline"] == 1.0
    assert sr[conds[0].id] == 0.0  # always on: the carry needs +y
    assert sr[conds[1].id] == sr[conds[0].id]  # gated to the carry's phase: as broken
    assert sr[conds[2].id] == 1.0  # gated to the approach: intact
    steps = {c.id: df[df["condition"] == c.id] for c in conds}
    on = {c.id: np.array([d["gate_steps"] for d in steps[c.id]["diagnostics"]]) for c in conds[1:]}
    assert "gate_steps" not in steps[conds[0].id]["diagnostics"].iloc[0]  # an ungated edit has no gate
    # the approach: a few steps; the carry: every step after the close's window, to the end of the episode
    assert (on[conds[2].id] >= 3).all() and (on[conds[2].id] < steps[conds[2].id]["steps"].to_numpy()).all()
    assert (on[conds[1].id] >= 20).all() and (on[conds[1].id] < 40).all()


def test_a_gate_that_is_never_on_replays_the_baseline_bit_for_bit(tmp_path):
    never = _zero(FEATURE_PLUS_Y, "detach")  # the fetch task never releases the object
    df = _trials(tmp_path, toy_engine(n_seeds=6, tasks=FETCH, batch_size=6), [never])
    base, gated = df[df["condition"] == "baseline"], df[df["condition"] == never.id]
    assert list(base["seed"]) == list(gated["seed"]) and list(base["steps"]) == list(gated["steps"])
    for a, b in zip(base["ee_path"], gated["ee_path"]):
        assert np.array_equal(a, b)
    for a, b in zip(base["actions"], gated["actions"]):
        assert np.array_equal(a, b)
    assert [d["gate_steps"] for d in gated["diagnostics"]] == [0] * 6


def test_gated_trials_grouped_and_pipelined_match_one_batch_at_a_time(tmp_path):
    """Each part's detector and each gate's rows follow the rows wherever the group puts them."""
    conds = [_zero(FEATURE_PLUS_Y, "contact"), _zero(FEATURE_PLUS_Y, "pre_grasp"), _zero(FEATURE_PLUS_X, "pre_grasp")]
    grouped = _trials(tmp_path / "g", toy_engine(n_seeds=6, tasks=FETCH, batch_size=3, group_rows=12), conds,
                      executor=LocalExecutor(pipeline=True))
    alone = _trials(tmp_path / "a", toy_engine(n_seeds=6, tasks=FETCH, batch_size=3), conds,
                    executor=LocalExecutor(pipeline=False))
    assert list(grouped["condition"]) == list(alone["condition"]) and list(grouped["seed"]) == list(alone["seed"])
    assert list(grouped["success"]) == list(alone["success"]) and list(grouped["steps"]) == list(alone["steps"])
    assert [d.get("gate_steps") for d in grouped["diagnostics"]] == [d.get("gate_steps") for d in alone["diagnostics"]]
    for a, b in zip(grouped["ee_path"], alone["ee_path"]):
        np.testing.assert_allclose(a, b, atol=1e-5)


def _doc(phases: dict, k: int = 1) -> dict:
    return {"k": k, "order": [p for p in PHASES if p in phases] + [p for p in phases if p not in PHASES],
            "phases": {p: {"n_clusters": n, "clusters": [], "top_k": top, "scores": [1.0] * len(top), "overlap": {}}
                       for p, (n, top) in phases.items()}, "unlabelled": [], "skipped": None}


def test_the_gated_phases_are_those_with_most_clusters_of_the_labellers_vocabulary():
    doc = _doc({"pre_grasp": (2, [0]), "contact": (5, [2]), "transition": (2, [9]), "wiggle": (9, [1])})
    assert gated_phases(doc, 2) == ["contact", "pre_grasp"]  # ties: the document's order; "wiggle" cannot be gated
    assert gated_phases(doc, 5) == ["contact", "pre_grasp", "transition"]
    with pytest.raises(ExperimentSkipped, match="no phase-aware ranking: no labels"):
        gated_phases({"skipped": "no labels", "phases": {}, "order": []}, 2)
    with pytest.raises(ExperimentSkipped, match="no ranked phase of the labeller's vocabulary"):
        gated_phases(_doc({"wiggle": (3, [1])}), 2)
    plan = plan_phase_gated(PhaseGatedConfig(site=TOY_SITE, phases=1), toy_engine(), doc)
    assert [(it["phase"], it["gate"], it["feature"]) for it in plan.layout] == [("contact", "always", 2),
                                                                                ("contact", "gated", 2)]
    assert plan.requests[1] == Condition(kind="latent_edit", site=TOY_SITE, features=(2,), alpha=0.0, phase="contact")


def test_phase_gated_experiment_tables_on_the_toy(tmp_path):
    run = tmp_path / "run"
    site_dir = RunLayout(run).rankings(TOY_SITE)
    site_dir.mkdir(parents=True)
    # both phases rank +y first; the carry (contact) needs it, the approach (pre_grasp) does not
    (site_dir / "phase_rankings.json").write_text(json.dumps(_doc({"contact": (4, [FEATURE_PLUS_Y]),
                                                                   "pre_grasp": (3, [FEATURE_PLUS_Y]),
                                                                   "transition": (1, [FEATURE_PLUS_X])})))
    spec = get_experiment("phase_gated")
    cfg = PhaseGatedConfig(site=TOY_SITE, token_kind="action")
    engine = toy_engine(n_seeds=10, tasks=FETCH, batch_size=10)
    plan = spec.plan(run, cfg, engine)  # pyright: ignore[reportOptionalCall]
    assert plan.meta["phases"] == ["contact", "pre_grasp"]
    tables = run_experiment(run, plan, engine, progress=False, table_kwargs={"seed": 0}, **toy_factories())
    t = tables["phase_gated"].set_index("phase")
    assert t.loc["contact", "delta_always"] == -1.0 and t.loc["contact", "delta_gated"] == -1.0
    assert t.loc["contact", "delta_gated_vs_always"] == 0.0 and t.loc["contact", "p_gated_vs_always"] == 1.0
    assert t.loc["pre_grasp", "delta_gated"] == 0.0 and t.loc["pre_grasp", "delta_gated_vs_always"] == 1.0
    assert t.loc["pre_grasp", "delta_gated_vs_always_lo"] > 0 and t.loc["pre_grasp", "p_gated_vs_always"] < 0.01
    assert t.loc["pre_grasp", "edit_share_always"] == 1.0 and 0 < t.loc["pre_grasp", "edit_share_gated"] < 0.5
    assert t.loc["contact", "edit_steps_always"] == 40.0 and 20 <= t.loc["contact", "edit_steps_gated"] < 40
    arms = tables["phase_gated_arms"].set_index(["phase", "gate"])
    assert arms.loc[("contact", "gated"), "delta_sr"] == -1.0 and arms.loc[("pre_grasp", "gated"), "delta_sr"] == 0.0
    assert arms.loc[("contact", "always"), "delta_sr_hi"] < 0 and "p_vs_baseline" in arms.columns
    assert "p_vs_random_seeds" not in arms.columns
    per = tables["phase_gated_per_feature"]
    assert len(per) == 4 and set(per["gate"]) == {"always", "gated"}
    out = RunLayout(run).experiment("phase_gated")
    assert {"phase_gated.csv", "phase_gated_arms.md", "phase_gated_per_feature.csv", "plan.json"} <= {
        p.name for p in out.iterdir()}
    shown = phase_gated_table(RunData.open(run))  # the report's table, read back from the files
    assert shown is not None and list(shown.data["phase"]) == ["contact", "pre_grasp"]
    assert list(shown.data.columns[:3]) == ["policy", "site", "phase"] and set(shown.data["site"]) == {TOY_SITE}
    cells = shown.display()
    assert cells.loc[1, "ΔSR gated − always (pp)"].startswith("+100.0 [") and "Edit steps, phase-gated" in cells


def test_phase_gated_skips_a_run_without_phase_rankings(tmp_path):
    with pytest.raises(ExperimentSkipped, match="phase_rankings.json is missing"):
        get_experiment("phase_gated").plan(tmp_path, PhaseGatedConfig(site=TOY_SITE), toy_engine())  # pyright: ignore[reportOptionalCall]
