"""`eventsae rank` and `eventsae evaluate` on the toy world."""

import json

import numpy as np
import pandas as pd
from typer.testing import CliRunner

from eventsae.cli import _register_all, app
from eventsae.experiments.toy import TOY_SITE
from eventsae.layout import RunLayout
from eventsae.ranking.codes import AggregationConfig, write_codes


def test_rank_and_evaluate_commands(tmp_path):
    rng = np.random.default_rng(1)
    eps, rows = {}, []
    for e in range(6):
        z = (rng.random((30, 32)) < 0.2) * rng.gamma(1.0, 0.05, (30, 32))
        z[:, 0] += 2.0 * np.exp(-0.5 * (np.arange(30) - 12) ** 2)  # +x pulses at the event
        z[:, 9] += 5.0
        eps[e] = z.astype(np.float32)
        rows.append((e, "reach-right", 12, "c0", True))
    write_codes(RunLayout(tmp_path).codes(TOY_SITE, AggregationConfig().tag), eps)
    (tmp_path / "events").mkdir()
    pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"]).to_parquet(tmp_path / "events" / "clusters.parquet")
    _register_all()
    runner = CliRunner()
    res = runner.invoke(app, ["rank", "--run", str(tmp_path), "--site", TOY_SITE, "--k", "2", "--no-progress"])
    assert res.exit_code == 0, res.output
    ranks = json.loads((tmp_path / "rankings" / TOY_SITE / "rankings.json").read_text())
    assert ranks["event_aligned"][0] == 0 and ranks["task_mean"][0] == 9
    assert "phase-aware rankings skipped: no retained cluster has a phase label" in res.output  # no annotate stage
    res = runner.invoke(app, ["evaluate", "zero-out", "--run", str(tmp_path), "--site", TOY_SITE, "--world", "toy",
                              "--episodes", "6", "--batch-size", "6", "--token-kind", "action", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "Event-aligned" in res.output and "-100.0 [" in res.output  # +x zero-out: every reach fails
    summary = pd.read_csv(tmp_path / "experiments" / "zero_out" / "zero_out_summary.csv").set_index("ranking")
    assert summary.loc["event_aligned", "delta_sr"] == -0.5  # +x kills it, the second feature does not
    res = runner.invoke(app, ["evaluate", "zero-out", "--run", str(tmp_path), "--site", TOY_SITE, "--world", "toy",
                              "--episodes", "7", "--no-progress"])
    assert res.exit_code != 0 and "different engine config" in str(res.exception)
    res = runner.invoke(app, ["evaluate", "bogus", "--run", str(tmp_path), "--site", TOY_SITE])
    assert res.exit_code != 0


def test_evaluate_groups_two_batches_and_pipelines_unless_told_not_to(tmp_path, monkeypatch):
    """`eventsae evaluate` gives the engine two batches per group by default (or --group-rows), and its local
    executor pipelines unless --no-pipeline."""
    from eventsae.experiments.engine import executors
    from eventsae.experiments.engine.db import TrialDB, db_path

    made = []

    class RecordingExecutor(executors.LocalExecutor):
        def __init__(self, *args, **kwargs):
            made.append(kwargs.get("pipeline"))
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(executors, "LocalExecutor", RecordingExecutor)
    _register_all()
    runner = CliRunner()
    base = ["evaluate", "fidelity", "--site", TOY_SITE, "--world", "toy", "--episodes", "4", "--batch-size", "2",
            "--no-progress"]
    for name, extra, rows, pipeline in (("default", [], 4, None), ("given", ["--group-rows", "6"], 6, None),
                                        ("off", ["--no-pipeline"], 4, False)):
        run = tmp_path / name
        res = runner.invoke(app, base + ["--run", str(run)] + extra)
        assert res.exit_code == 0, res.output
        with TrialDB.open(db_path(run)) as db:
            assert db.engine.group_rows == rows and db.engine.batch_size == 2
        assert made[-1] is pipeline
