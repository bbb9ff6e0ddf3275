"""The report's failure-monitor section: the numbers `eventsae monitor train` stored, shown as stored; no section for
a run without a monitor. (A served run's score-over-steps figure: tests/serve/test_monitor_serve.py.)"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from eventsae.layout import RunLayout
from eventsae.monitor.stage import MonitorConfig, fit_monitors, write_monitor
from eventsae.report import build_report
from eventsae.report.tables import MONITOR_PROBES

SITE = "backbone.blocks.1.hook_resid_post"


def _planted_codes(n_episodes: int = 80, m: int = 16, seed: int = 0):
    """Codes whose feature 3 rises over the last 10 steps of the failing half of the episodes."""
    rng = np.random.default_rng(seed)
    codes, rows = {}, []
    for e in range(n_episodes):
        success = e % 4 >= 2
        T = int(rng.integers(30, 45))
        z = rng.exponential(1.0, (T, m)) * (rng.random((T, m)) < 0.2)
        z[:, 3] = 0.2 * rng.random(T)
        if not success:
            z[T - 10:, 3] += 2.0
        codes[e] = z.astype(np.float32)
        rows.append({"episode": e, "task": f"task{e % 2}", "success": success})
    raw = {e: c @ np.random.default_rng(1).normal(size=(m, 8)) for e, c in codes.items()}
    return {"sae": codes, "raw": raw}, pd.DataFrame(rows)


def _same(shown, stored) -> bool:
    """A number of the table's CSV is the stored one (stored None, a metric without its cases: shown empty)."""
    return bool(np.isnan(shown)) if stored is None else shown == pytest.approx(stored)


def _manifest(index) -> dict:
    return json.loads(index.with_name("manifest.json").read_text())


def test_a_trained_monitor_shows_its_stored_numbers(toy_run_copy):
    codes, episodes = _planted_codes()
    cfg = MonitorConfig(site=SITE, false_alarm=0.2)
    fitted, split = fit_monitors(codes, episodes, cfg)
    folder = write_monitor(RunLayout(toy_run_copy / "toy-a").monitor(SITE), cfg, fitted, split, episodes, "fp")
    stored = json.loads((folder / "monitor.json").read_text())
    index = build_report(toy_run_copy)
    manifest = _manifest(index)
    section = next(s for s in manifest["sections"] if s["id"] == "monitor")
    assert section["status"] == "ok" and section["tables"] == ["monitor"]
    table = pd.read_csv(index.parent / "tables" / "monitor.csv")
    assert list(table["probe"]) == [MONITOR_PROBES[p] for p in ("sae", "raw", "app_l")]
    assert set(table["policy"]) == {"toy-a"} and set(table["site"]) == {SITE}
    for name, row in zip(("sae", "raw", "app_l"), table.to_dict("records")):
        numbers = stored["probes"][name]
        for col in ("auroc_step", "auroc_episode", "lead_steps_median", "detection_rate", "threshold"):
            assert _same(row[col], numbers[col]), (name, col)
        assert _same(row["false_alarm"], numbers["false_alarm_episode"])
        assert row["false_alarm_target"] == 0.2 and row["calibrated_on"] == "episode"
    assert stored["probes"]["sae"]["auroc_episode"] > 0.8 and stored["probes"]["sae"]["lead_steps_median"] > 0
    md = (index.parent / "tables" / "monitor.md").read_text()
    assert "AUROC (episodes)" in md and "False alarms, target (%)" in md and "| 20.0 |" in md
    html = index.read_text()
    assert 'id="monitor"' in html and "Failure monitor on held-out rollouts" in html


def test_a_run_without_a_monitor_has_no_monitor_section(toy_run_copy):
    index = build_report(toy_run_copy)
    manifest = _manifest(index)
    assert "monitor" not in [s["id"] for s in manifest["sections"]]
    assert not any(t["id"] == "monitor" for t in manifest["tables"])
    assert 'id="monitor"' not in index.read_text()
