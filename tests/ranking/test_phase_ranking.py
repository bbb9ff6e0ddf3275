"""Phase-aware event-aligned ranking (eventsae.ranking.phases) and its outputs in the rank stage."""

import json

import numpy as np
import pandas as pd
import pytest

from eventsae import rundir
from eventsae.layout import RunLayout
from eventsae.ranking.codes import AggregationConfig, write_codes
from eventsae.ranking.phases import NO_LABELS, PhaseLabelError, phase_event_scores, phase_rankings, phase_summary
from eventsae.ranking.scoring import RankConfig, missing_outputs, rank
from eventsae.ranking.stability import top_k

SITE = "backbone.blocks.0.hook_resid_post"
TASK_PHASES = ("pre_grasp", "immobilization", "contact", "detach", "post_grasp")


def _planted_matrix(seed=0):
    """6 tasks x 5 phase clusters; feature 0 (the plant) scores 4.5 on the pre_grasp clusters of 4 tasks and 0
    elsewhere, features 1..8 score 1.4..2.5 at every cluster, 9..39 noise below 1, 40 dead."""
    rng = np.random.default_rng(seed)
    rows = [(f"task{t}", f"task{t}:{p}", p) for t in range(6) for p in TASK_PHASES]
    clusters = pd.DataFrame(rows, columns=["task", "cluster", "phase"])
    m = 41
    A = rng.uniform(0.0, 0.9, (len(rows), m))
    A[:, 1:9] = rng.uniform(1.4, 2.5, (len(rows), 8))
    A[:, 0] = 0.0
    pre = np.flatnonzero(clusters["phase"] == "pre_grasp")
    A[pre[:4], 0] = 4.5
    A[:, 40] = 0.0
    alive = np.ones(m, bool)
    alive[40] = False
    return A.astype(np.float32), alive, clusters


def test_a_feature_top_only_on_pre_grasp_clusters_leads_the_pre_grasp_ranking_not_the_suite():
    A, alive, clusters = _planted_matrix()
    k = 5
    suite = {"event_aligned": top_k(A.mean(axis=0), alive, k), "task_mean": [9, 10, 11, 12, 13]}
    assert 0 not in suite["event_aligned"]  # diluted: 4 x 4.5 / 30 = 0.6 against the natural features' ~2
    doc, table = phase_rankings(A, alive, clusters, suite, k)
    assert list(doc["phases"]) == list(TASK_PHASES) and doc["skipped"] is None and doc["unlabelled"] == []
    pre = doc["phases"]["pre_grasp"]
    assert pre["top_k"][0] == 0 and pre["n_clusters"] == 6
    assert {c["cluster"] for c in pre["clusters"]} == {f"task{t}:pre_grasp" for t in range(6)}
    assert pre["scores"][0] == pytest.approx(4.5 * 4 / 6, rel=1e-6)
    assert pre["overlap"]["event_aligned"] == 80.0 and pre["overlap"]["task_mean"] == 0.0
    for p in TASK_PHASES[1:]:
        assert 0 not in doc["phases"][p]["top_k"]
    np.testing.assert_allclose(table["R_event_pre_grasp"][alive], A[clusters["phase"] == "pre_grasp"].mean(axis=0)[alive],
                               rtol=1e-6)
    assert np.isnan(table.loc[40, "R_event_pre_grasp"])  # dead features are not ranked
    np.testing.assert_allclose(table["R_event"], A.mean(axis=0), rtol=1e-6)
    summary = phase_summary(doc)
    assert summary.loc[0, "phase"] == "pre_grasp" and summary.loc[0, "top_k"].startswith("f0, ")


def test_a_cluster_without_a_phase_is_an_error_unless_skipped():
    A, alive, clusters = _planted_matrix()
    phases = clusters["phase"].tolist()
    phases[3] = ""
    with pytest.raises(PhaseLabelError, match="1 of 30 retained clusters have no phase label"):
        phase_event_scores(A, phases, alive)
    scores, rows, unlabelled = phase_event_scores(A, phases, alive, skip_unlabelled=True)
    assert unlabelled.tolist() == [3] and 3 not in np.concatenate(list(rows.values()))
    # a hand-written label outside the labeller's set is a phase of its own, after the labeller's
    scores, rows, _ = phase_event_scores(A, ["grasping"] * 2 + phases[2:], alive, skip_unlabelled=True)
    assert list(scores)[-1] == "grasping" and rows["grasping"].tolist() == [0, 1]
    # no label at all: a skip with its reason, never an empty table that looks like a result
    doc, _ = phase_rankings(A, alive, clusters.assign(phase=""), {}, 5)
    assert doc["phases"] == {} and doc["skipped"] == NO_LABELS and len(doc["unlabelled"]) == 30
    assert phase_summary(doc).loc[0, "note"] == NO_LABELS


def _run(tmp_path, events_writer, labels):
    """Two clusters (c_pre at t=15, c_contact at t=40) in 6 episodes: feature 0 pulses (2) at both, feature 1 (3)
    only at c_pre, features 2.. noise."""
    rng = np.random.default_rng(0)
    T, eps, rows = 60, {}, []
    t = np.arange(T)
    for e in range(6):
        z = rng.gamma(1.0, 0.05, (T, 6)).astype(np.float32)
        for te in (15, 40):
            z[:, 0] += 2.0 * np.exp(-0.5 * (t - te) ** 2)
            rows += [(e, "task", te, "c_pre" if te == 15 else "c_contact", True)]
        z[:, 1] += 3.0 * np.exp(-0.5 * (t - 15) ** 2)
        eps[e] = z
    write_codes(RunLayout(tmp_path).codes(SITE, AggregationConfig().tag), eps)
    events_writer(tmp_path, pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"]), labels)
    cfg = RankConfig(site=SITE, k=1, stability_splits=0)
    return rank(tmp_path, cfg, progress=False), cfg


def test_the_rank_stage_writes_and_verifies_the_phase_rankings(tmp_path, events_writer):
    from eventsae.layout import RunLayout
    from eventsae.pipeline import get_stage

    labels = {"c_pre": {"phrase": "approaching", "phase": "pre_grasp"}, "c_contact": {"phrase": "x", "phase": "contact"}}
    out, cfg = _run(tmp_path, events_writer, labels)
    ranks = json.loads((out / "rankings.json").read_text())
    doc = json.loads((out / "phase_rankings.json").read_text())
    assert ranks["event_aligned"] == [0]
    assert doc["phases"]["pre_grasp"]["top_k"] == [1] and doc["phases"]["contact"]["top_k"] == [0]
    assert doc["phases"]["pre_grasp"]["overlap"] == {"event_aligned": 0.0, "task_mean": 100.0 * (ranks["task_mean"] == [1])}
    assert phase_summary(doc)["phase"].tolist() == ["pre_grasp", "contact"]  # the labeller's order, not the JSON's
    table = pd.read_parquet(out / "phase_scores.parquet")
    assert list(table.columns) == ["feature", "alive", "R_event", "R_event_pre_grasp", "R_event_contact"]
    assert rundir.read_json(out / "COMPLETE.json")["phases_ranked"] == ["pre_grasp", "contact"]
    # the new outputs are verified outputs of the stage: deleting one makes it incomplete and rank writes it again
    for name in ("phase_rankings.json", "phase_scores.parquet"):
        (out / name).unlink()
        assert missing_outputs(out) == [name]
        assert rundir.completion_problem(out) is not None
        st = get_stage("rank")
        stage_cfg = st.config_class()(sites=[SITE], k=1, w=5, edge="truncate", seed=0, heatmap_features=4)
        assert not st.is_done(RunLayout(tmp_path), stage_cfg)
        rank(tmp_path, cfg, progress=False)
        assert (out / name).stat().st_size > 0 and rundir.is_complete(out)
    assert json.loads((out / "phase_rankings.json").read_text()) == doc


def test_the_rank_stage_records_why_it_ranked_no_phase(tmp_path, events_writer):
    out, _ = _run(tmp_path, events_writer, {})  # the annotate stage never ran
    doc = json.loads((out / "phase_rankings.json").read_text())
    assert doc["phases"] == {} and doc["skipped"] == NO_LABELS
    assert {c["cluster"] for c in doc["unlabelled"]} == {"c_pre", "c_contact"}
    assert missing_outputs(out) == [] and rundir.is_complete(out)


def test_the_report_shows_each_phase_beside_the_rankings(tmp_path, events_writer):
    from eventsae.report.collect import RunData
    from eventsae.report.tables import phase_ranking_table

    labels = {"c_pre": {"phrase": "approaching", "phase": "pre_grasp"}, "c_contact": {"phrase": "x", "phase": "contact"}}
    _run(tmp_path / "labelled", events_writer, labels)
    _run(tmp_path / "unlabelled", events_writer, {})
    tab = phase_ranking_table(RunData.open(tmp_path))
    assert tab is not None and tab.id == "phase_rankings"
    shown = tab.display()
    assert shown["Policy"].tolist() == ["labelled", "labelled", "unlabelled"]
    assert shown["Phase"].tolist() == ["pre_grasp", "contact", "—"] and shown["Top-K"].tolist()[:2] == ["f1", "f0"]
    assert shown["∩ event-aligned top-K (%)"].tolist()[:2] == ["0", "100"] and shown["Note"].iloc[2] == NO_LABELS
