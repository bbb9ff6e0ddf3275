"""The report's experiment tables show each phase's rate and mean step beside steps to success."""

from typing import Any

import numpy as np
import pandas as pd

from eventsae.experiments.defs.joint_dropout import joint_dropout_table
from eventsae.report.tables import zero_out_table


class FakeSub:
    """A sub-run holding given experiment tables (``{(experiment, table): frame}``)."""

    def __init__(self, label, tables):
        self.label, self._tables = label, tables

    def instances(self, experiment):
        return [experiment] if any(e == experiment for e, _ in self._tables) else []

    def table(self, experiment, name):
        return self._tables.get((experiment, name))

    def plan(self, name):
        return {"meta": {"site": "s"}}


class _Run:
    def __init__(self, subruns):
        self.subruns = list(subruns)


def FakeRun(*subruns) -> Any:
    """A run of the given sub-runs (what the builders read of a RunData)."""
    return _Run(subruns)


def _summary(**phase) -> pd.DataFrame:
    return pd.DataFrame({"ranking": ["event_aligned", "task_mean"], "K": [2, 2], "sr": [0.5, 0.8], "sr_lo": [0.3, 0.6],
                         "sr_hi": [0.7, 0.9], "path_divergence": [0.01, 0.02], "steps_to_success": [40.0, 35.0],
                         **phase, "forward_reach": [0.5, 0.5]})


def test_zero_out_table_shows_phase_rates_and_steps_after_steps_to_success_and_leaves_out_phases_no_row_has():
    phases = {"reached_rate": [1.0, 0.9], "reached_step": [5.0, 6.5], "grasped_rate": [0.25, np.nan],
              "grasped_step": [12.0, np.nan], "lifted_rate": [np.nan, np.nan], "lifted_step": [np.nan, np.nan],
              "placed_rate": [0.5, 0.8], "placed_step": [40.0, 35.0]}
    t = zero_out_table(FakeRun(FakeSub("p", {("zero_out", "zero_out_summary"): _summary(**phases)})))
    assert t is not None
    cols = list(t.data.columns)
    i = cols.index("steps_to_success")
    assert cols[i + 1 : i + 7] == ["reached_rate", "reached_step", "grasped_rate", "grasped_step", "placed_rate", "placed_step"]
    assert "lifted_rate" not in cols and "lifted_step" not in cols  # no row has it
    out = t.display()
    heads = list(out.columns)
    j = heads.index("Steps to success")
    assert heads[j + 1 : j + 3] == ["reached (%)", "Steps to reached"]
    assert out["grasped (%)"].tolist() == ["25.0", "—"] and out["Steps to reached"].tolist() == ["5", "6.5"]
    assert "Phases" in t.caption


def test_tables_of_runs_without_phases_keep_their_columns():
    t = zero_out_table(FakeRun(FakeSub("p", {("zero_out", "zero_out_summary"): _summary()})))
    assert t is not None and not any(c.endswith(("_rate", "_step")) for c in t.data.columns) and "Phases" not in t.caption
    nan = {f"{ph}_{k}": [np.nan, np.nan] for ph in ("reached", "grasped", "lifted", "placed") for k in ("rate", "step")}
    jd = pd.DataFrame({"site": ["s", "s"], "n_features": [16, 16], "steps_to_success": [30.0, 31.0], **nan})
    t = joint_dropout_table(FakeRun(FakeSub("p", {("joint_dropout", "joint_dropout"): jd})))
    assert t is not None and list(t.data.columns) == ["policy", "site", "n_features", "steps_to_success"]
