"""Extending eventsae from outside the package: a ranking, an experiment and a world (with the policy family its
recordings use), each one registry row in tests/report/toy_plugin.py, run through the CLI and the report."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from eventsae.cli import _register_all, app
from eventsae.experiments.toy import TOY_SITE, toy_sae
from eventsae.layout import RunLayout

HERE = Path(__file__).parent


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"eventsae_test_{name}", HERE / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def plugin():
    mod = _load("toy_plugin")
    mod.register()
    try:
        yield mod
    finally:
        mod.unregister()


def _invoke(args: list[str]) -> str:
    res = CliRunner().invoke(app, [str(a) for a in args], terminal_width=200)
    assert res.exit_code == 0, (res.output, res.exception)
    return res.output


def test_a_ranking_an_experiment_and_a_world_from_outside_run_through_the_cli_and_the_report(plugin, tmp_path):
    from eventsae.events.keyframes import KeyframesConfig, run_keyframes
    from eventsae.ranking import INFORMED_RANKINGS, RANKING_TITLES, RANKINGS
    from eventsae.ranking.codes import CodesConfig, compute_codes
    from eventsae.report.build import build_report

    helpers = _load("conftest")
    assert plugin.TOY_RANKING in RANKINGS and plugin.TOY_RANKING in INFORMED_RANKINGS  # the live views see it
    assert RANKING_TITLES[plugin.TOY_RANKING] == "Event − task"
    _register_all()
    run = tmp_path / "run"
    # the world and the family: record the toy policy in the dots world
    out = _invoke(["record", "--run", run, "--world", "dots", "--suite", "dots", "--policy", "toyfam:any",
                   "--episodes", "8", "--batch-size", "8", "--max-steps", "7", "--site", TOY_SITE,
                   "--dtype", "float32"])
    assert "recorded 16 episodes" in out
    assert json.loads((run / "rollouts" / "config.json").read_text())["config"]["world"] == "dots"
    run_keyframes(run, KeyframesConfig(eta=0.01))
    helpers.cluster_by_rank(run)
    compute_codes(run, toy_sae(TOY_SITE), CodesConfig(site=TOY_SITE), progress=False)
    # the ranking: `eventsae rank` ranks it beside the paper's four
    out = _invoke(["rank", "--run", run, "--site", TOY_SITE, "--k", "3", "--no-progress"])
    ranks = json.loads((run / "rankings" / TOY_SITE / "rankings.json").read_text())
    top = ranks[plugin.TOY_RANKING]
    assert len(top) == 3 and plugin.TOY_RANKING in out
    assert {"event_aligned", "window_mean", "task_mean", "random_alive"} < set(ranks)
    assert not set(top) & set(ranks["random_alive"])  # the draw excludes every informed top-K, the toy one's too
    overlap = pd.read_csv(run / "rankings" / TOY_SITE / "overlap.csv")
    assert "Event-aligned ∩ Event − task" in overlap.columns
    stability = pd.read_csv(run / "rankings" / TOY_SITE / "stability.csv")  # an informed ranking: a stability row
    # the attribution ranking (optional: this run has none) keeps its row, saying it does not apply
    assert list(stability["ranking"]) == ["event_aligned", "window_mean", "task_mean", "attribution", plugin.TOY_RANKING]
    # the world in evaluate (its kit: the toy policy and SAE), and the toy ranking's top-K zeroed by zero-out
    common = ["--run", run, "--site", TOY_SITE, "--world", "dots", "--episodes", "4", "--batch-size", "4",
              "--max-steps", "9", "--no-progress"]
    out = _invoke(["evaluate", "zero-out", *common, "--token-kind", "action"])
    assert "Event − task" in out
    summary = pd.read_csv(run / "experiments" / "zero_out" / "zero_out_summary.csv")
    assert plugin.TOY_RANKING in set(summary["ranking"])
    # the experiment: a command of `eventsae evaluate`, its table in the run
    out = _invoke(["evaluate", "toy-probe", *common])
    probe = pd.read_csv(run / "experiments" / "toy_probe" / "toy_probe.csv")
    assert list(probe["feature"]) == [-1, top[0]] and "Toy probe" in out
    # the report: the toy ranking in the overlap and zero-out tables, the toy experiment's section and table
    index = build_report(run)
    report = index.parent
    manifest = json.loads((report / "manifest.json").read_text())
    sections = {s["id"]: s for s in manifest["sections"]}
    assert sections["toy-probe"]["status"] == "ok" and sections["toy-probe"]["tables"] == ["toy_probe"]
    ids = [s["id"] for s in manifest["sections"]]
    assert ids.index("probes") < ids.index("toy-probe") < ids.index("hook-sites")
    zero_out = pd.read_csv(report / "tables" / "zero_out.csv")
    assert plugin.TOY_RANKING in set(zero_out["ranking"])
    tables_md = (report / "tables.md").read_text()
    assert "Event − task" in (report / "tables" / "zero_out.md").read_text()
    assert "Event-aligned ∩ Event − task" in (report / "tables" / "ranking_overlap.md").read_text()
    assert "Toy probe: the toy ranking's top feature zeroed" in tables_md
    assert "Toy probe" in index.read_text()


def test_rankings_made_before_a_ranking_was_registered_are_made_again(plugin, tmp_path):
    from eventsae.ranking import RankingDef, register_ranking, unregister_ranking
    from eventsae.ranking.codes import AggregationConfig, write_codes
    from eventsae.ranking.scoring import RankConfig, missing_outputs, rank

    rng = np.random.default_rng(0)
    eps = {e: ((rng.random((20, 8)) < 0.3) * rng.gamma(1.0, 0.1, (20, 8))).astype(np.float32) for e in range(4)}
    write_codes(RunLayout(tmp_path).codes(TOY_SITE, AggregationConfig().tag), eps)
    (tmp_path / "events").mkdir()
    events = pd.DataFrame([(e, "reach-right", 10, "c0", True) for e in range(4)],
                          columns=["episode", "task", "t", "cluster", "recurring"])
    events.to_parquet(tmp_path / "events" / "clusters.parquet")
    out = rank(tmp_path, RankConfig(site=TOY_SITE, k=2, stability_splits=0), progress=False)
    assert missing_outputs(out) == []
    register_ranking(RankingDef("task_minus_event", "Task − event", "#000000", score=lambda s: s.R_task - s.R_event))
    try:
        assert missing_outputs(out) == ["rankings.json"]  # a ranking of the table that the folder lacks
        rank(tmp_path, RankConfig(site=TOY_SITE, k=2, stability_splits=0), progress=False)
        assert len(json.loads((out / "rankings.json").read_text())["task_minus_event"]) == 2
    finally:
        unregister_ranking("task_minus_event")


def test_the_registries_are_back_to_the_built_in_rows_after_the_plugin_goes():
    from eventsae.config import BUILTIN_EXPERIMENTS
    from eventsae.envs.worlds import WORLDS
    from eventsae.experiments.registry import EXPERIMENTS
    from eventsae.policies.base import FAMILIES
    from eventsae.ranking import RANKINGS

    mod = _load("toy_plugin")
    mod.register()
    mod.unregister()
    assert list(RANKINGS) == ["event_aligned", "window_mean", "task_mean", "random_alive", "attribution"]
    assert list(WORLDS) == ["metaworld", "libero", "toy"]
    assert list(EXPERIMENTS) == list(BUILTIN_EXPERIMENTS)
    assert sorted(FAMILIES) == ["lerobot", "openvla", "planted"]
