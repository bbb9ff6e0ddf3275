"""The report on a toy-world run built by the real stage functions (see conftest.py)."""

import json
import re
import shutil

import numpy as np
import pandas as pd
import pytest

from eventsae.experiments.toy import FEATURE_PLUS_X, FEATURE_PLUS_Y
from eventsae.report import build_report
from eventsae.report.tables import display_frame, markdown
from eventsae.rundir import RunDirError

EXPECTED_FIGURES = {"heatmap-toy-a", "heatmap-toy-b", "cluster-space-toy-a", "cluster-space-toy-b", "bundles-toy-a",
                    "bundles-toy-b", "alpha-sweep", "topk-bars", "paired-frames-toy-a", "delta-vs-size"}
EXPECTED_TABLES = {"sae_fidelity", "event_stats", "zero_out", "ranking_overlap", "ranking_stability", "topk", "alpha_sweep", "target_offtarget",
                   "joint_dropout", "steering", "probes", "timings", "parity", "zero_out_attribution",
                   "phase_rankings"}


@pytest.fixture(scope="module")
def report(toy_run):
    index = build_report(toy_run)
    return index, json.loads((index.parent / "manifest.json").read_text())


def test_report_has_every_table_and_figure_with_files(report):
    index, manifest = report
    root = index.parent
    assert {f["id"] for f in manifest["figures"]} == EXPECTED_FIGURES
    assert {t["id"] for t in manifest["tables"]} == EXPECTED_TABLES
    for f in manifest["figures"]:
        assert (root / f["png"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"<svg" in (root / f["svg"]).read_bytes()[:2000]
    for t in manifest["tables"]:
        df = pd.read_csv(root / t["csv"])
        assert len(df) == t["rows"] > 0
        md = (root / t["md"]).read_text()
        assert md.count("\n| ") >= t["rows"]  # header + one line per row
    status = {s["id"]: s["status"] for s in manifest["sections"]}
    assert status["hook-sites"] == "not run" and status["zero-out"] == "ok" and status["gallery"] == "ok"


def test_planted_causal_feature_shows_up_in_the_tables(report):
    """Zeroing +x stops every reach-right rollout (half of the trials): ΔSR = -50 pp; +y the same for reach-up."""
    index, _ = report
    top = pd.read_csv(index.parent / "tables" / "topk.csv")
    for f in (FEATURE_PLUS_X, FEATURE_PLUS_Y):
        rows = top[top["feature"] == f]
        if len(rows):
            assert np.allclose(rows["delta_sr"], -0.5) and (rows["delta_sr_hi"] < 0).all()
    assert (top["feature"] == FEATURE_PLUS_X).any()
    others = top[~top["feature"].isin([FEATURE_PLUS_X, FEATURE_PLUS_Y])]
    assert (others["delta_sr"] == 0).all()
    md = (index.parent / "tables" / "topk.md").read_text()
    assert "-50.0 [" in md
    fid = pd.read_csv(index.parent / "tables" / "sae_fidelity.csv").set_index("policy")
    assert fid.loc["toy-a", "hooked_sr"] == fid.loc["toy-a", "raw_sr"]  # the toy SAE reconstructs exactly
    assert np.isnan(fid.loc["toy-b", "hooked_sr"])  # no closed-loop run for toy-b
    html = index.read_text()
    assert "Not run for: toy-b" in html


def test_page_is_self_contained(report):
    index, manifest = report
    html = index.read_text()
    assert not re.search(r"https?://", html)
    srcs = re.findall(r'\bsrc="([^"]*)"', html)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert len(re.findall(r"<img data-figure=", html)) == len(manifest["figures"])
    assert "<script" not in html
    assert all(h.startswith(("#", "tables/", "figures/", "data:")) for h in re.findall(r'\bhref="([^"]*)"', html))


def test_sections_without_data_say_not_run(toy_run_copy):
    for sub in ("toy-a", "toy-b"):
        shutil.rmtree(toy_run_copy / sub / "experiments", ignore_errors=True)
        shutil.rmtree(toy_run_copy / sub / "rankings")
    (toy_run_copy / "toy-a" / "experiments" / "probes").mkdir(parents=True)
    (toy_run_copy / "toy-a" / "experiments" / "probes" / "SKIPPED.json").write_text(
        json.dumps({"reason": "only 2 failed rollouts; 5-fold probes need 5"}))
    index = build_report(toy_run_copy)
    manifest = json.loads((index.parent / "manifest.json").read_text())
    status = {s["id"]: (s["status"], s["note"]) for s in manifest["sections"]}
    for sec in ("summary", "heatmaps", "overlap", "zero-out", "topk", "alpha", "steering", "gallery"):
        assert status[sec][0] == "not run", sec
    assert status["events"][0] == "ok" and status["fidelity"][0] == "ok"
    assert "only 2 failed rollouts" in status["probes"][1]
    html = index.read_text()
    assert html.count('class="not-run"') >= 8
    assert "toy-a: only 2 failed rollouts; 5-fold probes need 5" in html


def test_rebuilding_replaces_the_report_atomically(toy_run_copy):
    index = build_report(toy_run_copy)
    (index.parent / "stale.txt").write_text("old")
    index2 = build_report(toy_run_copy)
    assert index2 == index and not (index.parent / "stale.txt").exists()
    assert not [p for p in toy_run_copy.iterdir() if p.name.startswith(".report")]


def test_a_killed_build_leaves_no_temporary_folder_behind(toy_run_copy):
    """The folder of a build whose process is gone (kill -9 mid-build) is removed by the next build; one whose
    process still runs is left alone."""
    import os
    import subprocess
    import sys

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale, live = toy_run_copy / ".report.killed1", toy_run_copy / ".report.running"
    for folder, pid in ((stale, gone.stdout.strip()), (live, str(os.getppid()))):
        (folder / "tables").mkdir(parents=True)
        (folder / ".builder_pid").write_text(pid)
    build_report(toy_run_copy)
    assert not stale.exists() and live.exists()


def test_the_events_table_lists_the_episodes_left_out_as_damaged(toy_run_copy):
    import json

    import pandas as pd

    stage = toy_run_copy / "toy-a" / "events" / "stages" / "events"
    stage.mkdir(parents=True, exist_ok=True)
    (stage / "COMPLETE.json").write_text(json.dumps({"failed_episodes": [3, 7]}))  # as events --skip-damaged leaves it
    build_report(toy_run_copy)
    ev = pd.read_csv(toy_run_copy / "report" / "tables" / "event_stats.csv", keep_default_na=False).set_index("policy")
    assert ev.loc["toy-a", "episodes_dropped"] == "3, 7" and ev.loc["toy-b", "episodes_dropped"] == ""


def test_bad_input_names_what_and_where(tmp_path, toy_run_copy):
    with pytest.raises(RunDirError, match="does not exist"):
        build_report(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDirError, match="holds no pipeline outputs"):
        build_report(tmp_path / "empty")
    before = build_report(toy_run_copy).parent.joinpath("manifest.json").read_text()
    bad = toy_run_copy / "toy-a" / "experiments" / "zero_out" / "zero_out_summary.csv"
    bad.write_bytes(b"\xff\xfe\x00garbage\n\x00\x01")
    with pytest.raises(RunDirError, match="zero_out_summary.csv"):
        build_report(toy_run_copy)
    assert (toy_run_copy / "report" / "manifest.json").read_text() == before  # the last good report is kept whole
    assert not [p for p in toy_run_copy.iterdir() if p.name.startswith(".report")]


def test_display_merges_intervals_and_formats_percentages():
    df = pd.DataFrame({"ranking": ["event_aligned"], "sr": [0.5], "sr_lo": [0.25], "sr_hi": [0.75], "delta_sr": [-0.25],
                       "delta_sr_lo": [-0.5], "delta_sr_hi": [np.nan], "p_vs_random_features": [0.0004]})
    out = display_frame(df)
    assert list(out.columns) == ["Ranking", "SR (%)", "ΔSR (pp)", "p vs random (features)"]
    assert out.iloc[0].tolist() == ["Event-aligned", "50.0 [25.0, 75.0]", "-25.0", "4.0e-04"]
    assert markdown(out).splitlines()[2] == "| Event-aligned | 50.0 [25.0, 75.0] | -25.0 | 4.0e-04 |"


def test_report_in_headless_chromium(report, report_browser, tmp_path):
    reason = report_browser.chromium_or_skip_reason()
    if reason:
        pytest.skip(reason)
    index, manifest = report
    got = report_browser.inspect_report(index, screenshot=tmp_path / "shot.png")
    errors = [m for m in got["console"] if m["type"] in ("error", "warning")]
    assert not errors and not got["page_errors"] and not got["failed_requests"], (errors, got["page_errors"])
    assert all(u.startswith(("file://", "data:")) for u in got["requests"]), got["requests"]
    figs = got["figures"]
    assert sorted(f["id"] for f in figs) == sorted(f["id"] for f in manifest["figures"])
    assert all(f["complete"] and f["w"] > 100 and f["h"] > 50 for f in figs), figs
    assert sorted(got["tables"]) == sorted(t["id"] for t in manifest["tables"])
    assert dict(got["sections"])["hook-sites"] == "not run"
    assert (tmp_path / "shot.png").stat().st_size > 10_000


def test_an_edit_that_never_fired_shows_no_reach_instead_of_a_delta():
    import pandas as pd

    from eventsae.report.tables import display_frame

    df = pd.DataFrame({"ranking": ["event_aligned", "random_alive"], "delta_sr": [0.0, -0.1], "delta_sr_lo": [-0.1, -0.2],
                       "delta_sr_hi": [0.1, 0.0], "forward_reach": [0.0, 0.4]})
    out = display_frame(df)
    assert out["ΔSR (pp)"].tolist() == ["no reach", "-10.0 [-20.0, +0.0]"]
    assert out["Edit reach (forwards %)"].tolist() == ["0.0", "40.0"]


def test_control_rows_read_as_their_titles_and_the_size_figure_sits_with_the_zero_out(report):
    df = pd.DataFrame({"ranking": ["event_aligned", "random_direction:event_aligned", "matched_random:task_mean"],
                       "matched_to": [np.nan, "event_aligned", "task_mean"]})
    out = display_frame(df)
    assert out["Ranking"].tolist() == ["Event-aligned", "Random-direction (event-aligned)", "Matched-random (task-mean)"]
    assert out["Control of"].tolist() == ["—", "Event-aligned", "Task-mean"]
    index, manifest = report
    section = {s["id"]: s for s in manifest["sections"]}["zero-out"]
    assert "delta-vs-size" in section["figures"]
    zo = pd.read_csv(index.parent / "tables" / "zero_out.csv")
    rows = set(zo["ranking"])
    assert {f"{c}:{r}" for c in ("matched_random", "random_direction") for r in ("event_aligned", "window_mean", "task_mean")} <= rows
    assert list(zo["ranking"])[:5] == ["event_aligned", "window_mean", "task_mean", "random_alive", "attribution"]


def test_the_attribution_ranking_is_in_the_zero_out_tables_and_the_report(report):
    """The fifth ranking: zeroed like the others, its screen table (Spearman with the per-feature ΔSR, its cost beside
    one rollout) in the zero-out section, and a real split-half stability row."""
    index, manifest = report
    section = {s["id"]: s for s in manifest["sections"]}["zero-out"]
    assert "zero_out_attribution" in section["tables"]
    zo = set(pd.read_csv(index.parent / "tables" / "zero_out.csv")["ranking"])
    assert {"attribution", "matched_random:attribution", "random_direction:attribution"} <= zo  # its matched controls
    overlap = pd.read_csv(index.parent / "tables" / "ranking_overlap.csv")
    assert "Event-aligned ∩ Action attribution (%)" in overlap.columns
    screen = pd.read_csv(index.parent / "tables" / "zero_out_attribution.csv")
    assert list(screen["policy"]) == ["toy-a"] and (screen["n_features_zeroed"] >= 3).all()
    assert screen["spearman_rho"].between(-1, 1).all() and (screen["attribution_s"] > 0).all()
    assert (screen["rollout_s"] > 0).all() and (screen["one_rollout_per_feature_s"] > screen["rollout_s"]).all()
    topk = pd.read_csv(index.parent / "tables" / "topk.csv")
    assert topk["attribution"].notna().all()
    stab = pd.read_csv(index.parent / "tables" / "ranking_stability.csv").set_index(["policy", "ranking"])
    assert (stab.loc[(slice(None), "attribution"), "n_splits"] > 0).all()
    assert "Action-space attribution as a screen" in index.read_text()


def test_holm_families_are_per_policy_and_leave_the_primary_contrast_alone():
    import numpy as np
    import pandas as pd

    from eventsae.report.tables import ReportTable, holm_adjust
    from eventsae.stats import holm

    zo = ReportTable("zero_out", "z", pd.DataFrame({"policy": ["a", "a", "b"], "p_vs_baseline": [0.01, 0.04, 0.01],
                                                    "p_vs_random_seeds": [0.02, np.nan, 0.5]}))
    jd = ReportTable("joint_dropout", "j", pd.DataFrame({"policy": ["a"], "p_vs_baseline": [0.03]}))
    prim = ReportTable("primary_contrast", "p", pd.DataFrame({"policy": ["a"], "p_primary": [0.01]}))
    sizes = holm_adjust({"zero_out": zo, "joint_dropout": jd, "primary_contrast": prim, "none": None})
    assert sizes == {"a": 4, "b": 2}
    fam_a = holm([0.01, 0.04, 0.02, 0.03])  # a's four p-values across both tables, in the order they were collected
    assert zo.data["p_vs_baseline_holm"].tolist()[:2] == pytest.approx([fam_a[0], fam_a[1]])
    assert zo.data["p_vs_random_seeds_holm"].iloc[0] == pytest.approx(fam_a[2])
    assert jd.data["p_vs_baseline_holm"].iloc[0] == pytest.approx(fam_a[3])
    assert zo.data["p_vs_baseline_holm"].iloc[2] == pytest.approx(holm([0.01, 0.5])[0])  # b's family is its own
    assert np.isnan(zo.data["p_vs_random_seeds_holm"].iloc[1])
    assert list(prim.data.columns) == ["policy", "p_primary"]  # the pre-registered test stands alone
    assert list(zo.data.columns)[:3] == ["policy", "p_vs_baseline", "p_vs_baseline_holm"]  # beside its raw column
    assert "Holm" in zo.caption and "Holm" not in prim.caption


def test_primary_contrast_table_pools_replicates():
    """Two sub-runs that ran the contrast (training seeds of one recipe) get a pooled row over all their pairs."""
    import numpy as np
    import pandas as pd

    from eventsae.experiments.defs.primary_contrast import contrast_numbers
    from eventsae.report.tables import primary_contrast_table

    rng = np.random.default_rng(0)

    class Sub:
        def __init__(self, label):
            self.label = label
            base = (rng.random(40) < 0.8).astype(int)
            y_r = np.where(base == 1, rng.random(40) >= 0.3, 0).astype(float)
            y_a = base.astype(float)
            row = {"site": "s", "ranking": "event_aligned", "against": "task_mean", "K": 1,
                   **contrast_numbers(y_r[None], y_a[None], base, 0.05, 0, 0.5)}
            self.tabs = {"primary_contrast": pd.DataFrame([row]),
                         "primary_contrast_pairs": pd.DataFrame({"task": "t", "seed": np.arange(40), "variation": 0,
                                                                 "y_ranking": y_r, "y_against": y_a, "base": base})}

        def table(self, experiment, name):
            return self.tabs.get(name) if experiment == "primary_contrast" else None

    class Run:
        subruns = [Sub("seed-0"), Sub("seed-1")]

    t = primary_contrast_table(Run())  # pyright: ignore[reportArgumentType]
    assert t is not None and list(t.data["policy"]) == ["seed-0", "seed-1", "pooled (2 replicates)"]
    pooled = t.data.iloc[2]
    assert pooled["n"] == 80 and pooled["site"] == "s"
    both = pd.concat([s.tabs["primary_contrast_pairs"] for s in Run.subruns])
    assert pooled["delta_contrast"] == pytest.approx((both["y_ranking"] - both["y_against"]).mean())
