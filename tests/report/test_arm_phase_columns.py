"""The report's α sweep, target/off-target, hook-site, fidelity and primary contrast tables show each phase's rate
and mean step (per arm where the table has arms), titled, and leave out the phases no row has."""

from typing import Any

import numpy as np
import pandas as pd

from eventsae.envs.base import PHASES
from eventsae.report.tables import (
    alpha_sweep_table,
    calibration_table,
    fidelity_table,
    hook_sites_table,
    primary_contrast_table,
    target_offtarget_table,
)


class FakeSub:
    """A sub-run holding given experiment tables (``{(experiment, table): frame}``) and no SAE stage."""

    def __init__(self, label, tables):
        self.label, self._tables = label, tables

    def instances(self, experiment):
        return [experiment] if any(e == experiment for e, _ in self._tables) else []

    def table(self, experiment, name):
        return self._tables.get((experiment, name))

    def plan(self, name):
        return {"meta": {"site": "s"}}

    def sae_sites(self):
        return []

    def sae_diagnostics(self, site):
        return None


class _Run:
    def __init__(self, subruns):
        self.subruns = list(subruns)


def FakeRun(*subruns) -> Any:
    """A run of the given sub-runs (what the builders read of a RunData)."""
    return _Run(subruns)


def _phases(arm: str = "", grasped=(0.25, 12.0), n: int = 1) -> dict:
    """Phase columns (of ``arm``) for ``n`` rows: reached 100% at 3, grasped as given, lifted and placed unknown."""
    sfx = f"_{arm}" if arm else ""
    vals = {"reached": (1.0, 3.0), "grasped": grasped, "lifted": (np.nan, np.nan), "placed": (np.nan, np.nan)}
    return {f"{ph}_{k}{sfx}": [v] * n for ph, (r, s) in vals.items() for k, v in (("rate", r), ("step", s))}


def _shown(arm: str = "") -> list[str]:
    """The phase columns (of ``arm``) the table keeps: reached and grasped."""
    sfx = f"_{arm}" if arm else ""
    return [f"{ph}_{k}{sfx}" for ph in ("reached", "grasped") for k in ("rate", "step")]


def test_alpha_sweep_table_shows_phases_after_delta_sr():
    df = pd.DataFrame(
        {
            "ranking": ["event_aligned"],
            "alpha": [0.0],
            "sr": [0.5],
            "sr_lo": [0.3],
            "sr_hi": [0.7],
            "delta_sr": [-0.5],
            "delta_sr_lo": [-0.7],
            "delta_sr_hi": [-0.3],
            **_phases(),
        }
    )
    t = alpha_sweep_table(FakeRun(FakeSub("p", {("alpha_sweep", "alpha_sweep"): df})))
    assert t is not None
    cols = list(t.data.columns)
    assert cols[cols.index("delta_sr_hi") + 1 :] == _shown()
    out = t.display()
    assert list(out.columns)[-4:] == ["reached (%)", "Steps to reached", "grasped (%)", "Steps to grasped"]
    assert out["grasped (%)"].tolist() == ["25.0"] and "Phases" in t.caption


def test_target_offtarget_table_shows_each_arms_phases():
    df = pd.DataFrame(
        {
            "event_clusters": [4],
            "target_sr": [0.0],
            "offtarget_sr": [1.0],
            **_phases("target"),
            **_phases("offtarget", grasped=(np.nan, np.nan)),
        }
    )  # off-target's task lists no grasp
    t = target_offtarget_table(FakeRun(FakeSub("p", {("target_offtarget", "target_offtarget"): df})))
    assert t is not None
    cols = list(t.data.columns)
    assert cols[cols.index("offtarget_sr") + 1 :] == _shown("target") + [
        "reached_rate_offtarget",
        "reached_step_offtarget",
    ]
    out = t.display()
    assert out["grasped, target (%)"].tolist() == ["25.0"] and out["Steps to reached, off-target"].tolist() == ["3"]
    assert "grasped, off-target (%)" not in out.columns and "Phases" in t.caption


def test_hook_sites_table_shows_baseline_hooked_and_top_k_phases():
    df = pd.DataFrame(
        {
            "site": ["a", "b"],
            "hooked_sr": [1.0, 0.9],
            "topk_sr_mean": [0.5, 0.8],
            **_phases("baseline", n=2),
            **_phases("hooked", n=2),
            **_phases("topk", grasped=(0.0, np.nan), n=2),
        }
    )
    t = hook_sites_table(FakeRun(FakeSub("p", {("hook_sites", "hook_sites"): df})))
    assert t is not None
    cols = list(t.data.columns)
    assert cols[cols.index("topk_sr_mean") + 1 :] == [c for a in ("baseline", "hooked", "topk") for c in _shown(a)]
    out = t.display()
    assert out["grasped, top-K (%)"].tolist() == ["0.0", "0.0"] and out["Steps to grasped, top-K"].tolist() == [
        "—",
        "—",
    ]
    assert out["grasped, hooked (%)"].tolist() == ["25.0", "25.0"]


def test_fidelity_table_shows_raw_and_hooked_phases_after_the_trial_count():
    df = pd.DataFrame(
        {
            "site": ["s1"],
            "raw_sr": [1.0],
            "hooked_sr": [0.75],
            "n": [20],
            **_phases("raw", grasped=(1.0, 11.5)),
            **_phases("hooked"),
        }
    )
    t = fidelity_table(FakeRun(FakeSub("p", {("fidelity", "fidelity"): df})))
    assert t is not None
    cols = list(t.data.columns)
    assert cols[cols.index("n_trials") + 1 :] == _shown("raw") + _shown("hooked")
    out = t.display()
    assert out["grasped, raw (%)"].tolist() == ["100.0"] and out["Steps to grasped, raw"].tolist() == ["11.5"]
    assert out["grasped, hooked (%)"].tolist() == ["25.0"] and "Phases" in t.caption


def test_primary_contrast_table_shows_each_arms_phases_and_runs_without_them_keep_their_columns():
    row = {
        "site": "s",
        "ranking": "event_aligned",
        "against": "task_mean",
        "K": 2,
        "sr_ranking": 0.5,
        "sr_against": 0.4,
        "verdict": "not detected",
    }
    df = pd.DataFrame(
        {**{k: [v] for k, v in row.items()}, **_phases("ranking"), **_phases("against", grasped=(0.5, 20.0))}
    )
    t = primary_contrast_table(FakeRun(FakeSub("p", {("primary_contrast", "primary_contrast"): df})))
    assert t is not None
    cols = list(t.data.columns)
    assert cols[cols.index("verdict") + 1 :] == _shown("ranking") + _shown("against")
    out = t.display()
    assert out["grasped, ranking (%)"].tolist() == ["25.0"] and out["Steps to grasped, against"].tolist() == ["20"]
    assert "Phases" in t.caption
    old = pd.DataFrame([row])  # a table written before the phase columns
    t = primary_contrast_table(FakeRun(FakeSub("p", {("primary_contrast", "primary_contrast"): old})))
    assert t is not None and list(t.data.columns) == ["policy", *row] and "Phases" not in t.caption
    nan = pd.DataFrame(
        {
            "site": ["s1"],
            "raw_sr": [1.0],
            "n": [20],
            **{f"{ph}_{k}_{a}": [np.nan] for ph in PHASES for k in ("rate", "step") for a in ("raw", "hooked")},
        }
    )
    t = fidelity_table(FakeRun(FakeSub("p", {("fidelity", "fidelity"): nan})))
    assert (
        t is not None and not any(c.endswith(("_raw", "_hooked")) for c in t.data.columns) and "Phases" not in t.caption
    )


def test_calibration_panel_shows_each_arms_phase_rates_after_the_verdict():
    """The plant's arm never grasps, the decoy's always does: the panel shows both rates, titled, after the verdict,
    and leaves out the phases no arm has."""
    row = {"site": "s", "K": 3, "n": 4, "plant_feature": 7, "verdict": "pass"}
    cols = {**{k: [v] for k, v in row.items()}, **_phases("baseline", grasped=(1.0, 5.0)),
            **_phases("plant", grasped=(0.0, np.nan)), **_phases("decoy", grasped=(1.0, 6.0))}
    t = calibration_table(FakeRun(FakeSub("p", {("calibration", "calibration"): pd.DataFrame(cols)})))
    assert t is not None
    shown = list(t.data.columns)
    rates = [f"{ph}_rate_{a}" for a in ("baseline", "plant", "decoy") for ph in ("reached", "grasped")]
    assert shown[shown.index("verdict") + 1:] == rates
    out = t.display()
    assert out["grasped, plant zeroed (%)"].tolist() == ["0.0"] and out["grasped, decoy zeroed (%)"].tolist() == ["100.0"]
    assert "Phases" in t.caption and t.data["verdict"].tolist() == ["PASS"]
