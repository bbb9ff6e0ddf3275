"""report.tables.subrun_rows: one frame of every sub-run's experiment table, keyed by policy and site, and the
sub-runs that lack it."""

import json

import pandas as pd

from eventsae import rundir
from eventsae.layout import RunLayout
from eventsae.report.collect import RunData
from eventsae.report.tables import subrun_rows


def _plant(root, label, rows=None, site=None):
    """Sub-run ``label`` of ``root``, with experiment ``toy``'s table ``toy_rows`` (and its plan's site) if given."""
    exp = RunLayout(root).sub_run(label).experiment("toy")
    exp.mkdir(parents=True)
    if rows is not None:
        pd.DataFrame(rows).to_csv(exp / "toy_rows.csv", index=False)
    if site is not None:
        (exp / "plan.json").write_text(json.dumps({"meta": {"site": site}}))


def test_subrun_rows_keys_the_rows_and_lists_the_sub_runs_without_the_table(tmp_path):
    _plant(tmp_path, "lacks")
    _plant(tmp_path, "has", rows={"site": ["stale", "stale"], "x": [1, 2], "y": [3, 4]}, site="blocks.1")
    rundir.prepare_stage(RunLayout(tmp_path).study, {"profile": "test", "policies": [
        {"policy": "toy", "label": "lacks"}, {"policy": "toy", "label": "has"}]})
    run = RunData.open(tmp_path)
    assert [s.label for s in run.subruns] == ["lacks", "has"]

    data, missing = subrun_rows(run, "toy", "toy_rows")
    assert missing == ["lacks"]
    assert data is not None
    # the keys come first; the table's own "site" gives way to the plan's
    assert list(data.columns) == ["policy", "site", "x", "y"]
    assert data["policy"].tolist() == ["has", "has"] and data["site"].tolist() == ["blocks.1", "blocks.1"]
    assert data["x"].tolist() == [1, 2]

    data, missing = subrun_rows(run, "toy", "toy_rows", site_of=None, keys=lambda sub: {"alpha": 0.5},
                                columns=lambda df: ["y"])
    assert missing == ["lacks"]
    assert data is not None and list(data.columns) == ["policy", "alpha", "y"]
    assert data["alpha"].tolist() == [0.5, 0.5] and data["y"].tolist() == [3, 4]

    assert subrun_rows(run, "toy", "other_rows") == (None, ["lacks", "has"])
