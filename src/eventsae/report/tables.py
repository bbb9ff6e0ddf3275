"""The report's tables, built from the stage outputs of every sub-run.

Each builder returns a :class:`ReportTable`: ``data`` holds numbers (success rates
as fractions, with ``*_lo``/``*_hi`` 95% interval columns) and is what the CSV file
holds; ``display()`` collapses each (value, lo, hi) triple into one
"value [lo, hi]" cell (SR in %, deltas in percentage points) for Markdown and HTML.
A builder returns ``None`` when no sub-run has the data, and lists the sub-runs
that lack it in ``missing`` otherwise.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import pandas as pd

from eventsae import rundir, stats
from eventsae.envs.base import PHASES
from eventsae.io import format_interval, markdown_table
from eventsae.ranking import RANKING_TITLES, RANKINGS
from eventsae.report.collect import RunData, SubRun

RANKING_ORDER = RANKING_TITLES.keys()  # the rankings, then their controls (a live view of the ranking table)
# the arms whose phase columns (<phase>_rate_<arm>, <phase>_step_<arm>) the two- and three-arm tables carry, titled
PHASE_ARMS = {"raw": "raw", "hooked": "hooked", "baseline": "baseline", "topk": "top-K", "target": "target",
              "offtarget": "off-target", "ranking": "ranking", "against": "against", "plant": "plant zeroed",
              "decoy": "decoy zeroed", "event_aligned": "event-aligned top-K zeroed", "task_mean": "task-mean top-K zeroed",
              "always": "always-on", "gated": "phase-gated"}
ARM_PHASE_HEADERS = {**{f"{ph}_rate_{a}": f"{ph}, {t} (%)" for a, t in PHASE_ARMS.items() for ph in PHASES},
                     **{f"{ph}_step_{a}": f"Steps to {ph}, {t}" for a, t in PHASE_ARMS.items() for ph in PHASES}}

# Column -> displayed header.
HEADERS = {
    "policy": "Policy", "site": "Site", "sae_size": "SAE size", "fve": "FVE", "alive_pct": "Alive %",
    "alive_topk_pct": "Alive % (batch top-k)", "l0": "Avg L0",
    "raw_sr": "Raw SR (%)", "hooked_sr": "Hooked SR (%)", "delta_sr": "ΔSR (pp)", "n_trials": "Trials/condition",
    "suite": "Suite", "episodes": "Rollouts", "keyframes": "Keyframes", "keyframes_per_rollout": "Keyframes/rollout",
    "waypoints_per_rollout": "AWE waypoints/rollout",
    "clusters": "Clusters", "recurring": "Recurring", "ranking": "Ranking", "K": "K", "baseline_sr": "Baseline SR (%)",
    "sr": "SR (%)", "p_vs_random_features": "p vs random (features)", "p_vs_random_seeds": "p vs random (seeds)",
    "path_divergence": "Path divergence (m)", "steps_to_success": "Steps to success", "rank": "Rank", "feature": "Feature",
    "alpha": "α", "event_clusters": "Event clusters", "target_sr": "Target SR (%)", "offtarget_sr": "Off-target SR (%)",
    "delta_target": "ΔSR target (pp)", "delta_offtarget": "ΔSR off-target (pp)", "n_features": "Features dropped",
    "n_seeds": "Seeds", "dropout_sr_mean": "Dropout SR (%)", "dropout_sr_sd": "SD over seeds (pp)",
    "per_seed_sr": "SR per seed", "intervention": "Intervention", "rho": "E[ρ]", "cos_before": "E[c_before]",
    "cos_after": "E[c_after]", "norm_x": "‖x‖", "norm_x_after": "‖x′‖", "input": "Probe input",
    "balanced_accuracy": "Balanced accuracy", "std": "SD over folds", "n_success": "Successes", "n_episodes": "Rollouts",
    "stage": "Stage", "seconds": "Wall time (s)", "status": "Status", "hooked_topk_sr": "Top-K zero-out SR (%)",
    "topk_sr_mean": "Top-K zero-out SR (%)", "topk_sr_sd_features": "SD over features (pp)", "hooked_sr_site": "Hooked SR (%)",
    "cluster": "Cluster", "task": "Task", "off_task": "Off-target task", "score": "Score",
    "p_vs_baseline": "p vs baseline", "detectable_drop": "Detectable drop (pp)", "forward_reach": "Edit reach (forwards %)",
    "row_reach": "Edit reach (rows %)", "rel_update": "‖Δx‖/‖x‖", "action_change": "‖Δa‖ per step",
    "matched_to": "Control of", "target_feature": "Matched feature", "p_vs_matched_random_seeds": "p vs matched-random (seeds)",
    "p_vs_random_direction_seeds": "p vs random-direction (seeds)", "p_vs_control_seeds": "p vs random direction (seeds)",
    "power": "Power at 15 pp", "reverse_rate": "Reverse-flip rate", "against": "Against", "sr_ranking": "SR ranking (%)",
    "sr_against": "SR against (%)", "delta_contrast": "ΔSR ranking − against (pp)", "p_primary": "p (two-sided)",
    "detectable_difference": "Detectable difference (pp)", "verdict": "Verdict", "n": "Seeds",
    "overlap": "Top-K overlap", "phase": "Phase", "n_clusters": "Clusters", "top_k": "Top-K",
    "top_score": "Top score", "overlap_event_aligned": "∩ event-aligned top-K (%)",
    "overlap_task_mean": "∩ task-mean top-K (%)",
    "agreement": "Split-half top-K agreement", "agreement_sd": "SD over splits", "n_splits": "Splits", "k": "K",
    "policy_spec": "Policy spec", "site_gate": "Hooked SR gate at the site", "plant_feature": "Plant feature", "plant_cos": "Plant |cos|",
    "plant_features": "Plant's features", "plant_span_cos": "Plant |cos| with their span", "decoy_features": "Decoy's features",
    "plant_rank_event_aligned": "Plant rank, event-aligned", "plant_rank_task_mean": "Plant rank, task-mean",
    "decoy_feature": "Decoy feature", "decoy_cos": "Decoy |cos|", "decoy_rank_task_mean": "Decoy rank, task-mean",
    "delta_sr_plant": "ΔSR plant zeroed (pp)", "p_plant": "p plant", "delta_sr_decoy": "ΔSR decoy zeroed (pp)",
    "p_decoy": "p decoy", "delta_sr_event_aligned": "ΔSR event-aligned top-K (pp)",
    "delta_sr_task_mean": "ΔSR task-mean top-K (pp)", "criterion": "Criterion", "requirement": "Requirement",
    "measured": "Measured", "result": "Result", "note": "Note", "attribution": "Attribution score",
    "max_abs_diff": "Max |Δ action|", "tolerance": "Tolerance", "output": "Compared", "parity_steps": "Steps",
    "measure": "Measure", "n_rows": "Recorded rows", "n_features_scored": "Features scored",
    "n_features_zeroed": "Features zeroed (n)", "spearman_rho": "Spearman ρ with ΔSR", "spearman_p": "p (Spearman)",
    "attribution_s": "Attribution wall time (s)", "rollout_s": "One rollout (s)",
    "one_rollout_per_feature_s": "One rollout per feature (s)",
    "gate": "Gate", "sr_always": "SR always-on (%)", "sr_gated": "SR phase-gated (%)",
    "delta_always": "ΔSR always-on (pp)", "delta_gated": "ΔSR phase-gated (pp)",
    "delta_gated_vs_always": "ΔSR gated − always (pp)", "p_gated_vs_always": "p gated vs always",
    "edit_steps": "Edit steps", "edit_share": "Edit share (%)", "edit_steps_always": "Edit steps, always-on",
    "edit_steps_gated": "Edit steps, phase-gated", "edit_share_always": "Edit share, always-on (%)",
    "edit_share_gated": "Edit share, phase-gated (%)",
    "source": "Source task (A)", "target": "Target task (B)", "mode": "Injected", "align": "Phase by",
    "features": "Features", "follows_a": "B follows A (%)", "baseline_follows_a": "B follows A, unedited (%)",
    "delta_follows_a": "Δ follows A (pp)", "follows_a_events": "B follows A by events (%)",
    "baseline_follows_a_events": "B follows A by events, unedited (%)", "baseline_target_sr": "Baseline SR of B (%)",
    "delta_target_sr": "ΔSR of B (pp)", "final_dist_to_a_mean": "Final distance to A's mean endpoint (m)",
    "shift_to_a": "Shift B → A (0 = B, 1 = A)",
    **{f"{ph}_rate": f"{ph} (%)" for ph in PHASES}, **{f"{ph}_step": f"Steps to {ph}" for ph in PHASES},
    **ARM_PHASE_HEADERS,
    "probe": "Probe", "calibrated_on": "Calibrated on", "auroc_step": "AUROC (steps)",
    "auroc_episode": "AUROC (episodes)", "lead_steps_median": "Lead, median (steps)",
    "lead_steps_mean": "Lead, mean (steps)", "detection_rate": "Failures detected (%)",
    "false_alarm": "False alarms, measured (%)", "false_alarm_target": "False alarms, target (%)",
    "threshold": "Threshold (log-odds)", "n_test_episodes": "Test episodes", "n_test_failed": "Failed",
}
# the pre-registered test stands alone, at its declared alpha; the calibration's p-values check the pipeline against
# a planted circuit (its verdict reads the intervals), they are no finding about the policy
HOLM_EXCLUDED = {"p_primary", "p_plant", "p_decoy"}
# Reach diagnostics shown with every intervention table (when the experiment recorded them).
REACH_COLUMNS = ["forward_reach", "row_reach", "rel_update", "action_change", "p_vs_baseline", "detectable_drop", "power",
                 "reverse_rate"]
PERCENT_POINT_COLUMNS = {"dropout_sr_sd", "topk_sr_sd_features", "detectable_drop", "detectable_difference"}
PERCENT_COLUMNS = {"detection_rate", "false_alarm", "false_alarm_target", "overlap", "dropout_sr_mean", "topk_sr_mean", "forward_reach", "row_reach", "power", "reverse_rate",
                   "sr_ranking", "sr_against", "baseline_sr", "sr_always", "sr_gated", "edit_share", "edit_share_always",
                   "edit_share_gated", *(f"{ph}_rate" for ph in PHASES),
                   *(c for c in ARM_PHASE_HEADERS if "_rate_" in c)}
# the phase columns of the experiment tables (eventsae.experiments.tables.phase_columns), per phase its rate and mean step
PHASE_COLUMNS = [c for ph in PHASES for c in (f"{ph}_rate", f"{ph}_step")]
PHASE_CAPTION = (" Phases (reached, grasped, lifted, placed: the env's per-step flags): the % of a row's trials that "
                 "reached the phase, among those whose task's success hinges on it (TaskSpec.phases), and the mean first "
                 "step to it among those that reached it; phase columns no row has (no trial's task lists the phase, or "
                 "the env reports none) are left out.")
POWER_CAPTION = ("Power and detectable drop: for the two-sided test in the p vs baseline column (5%), under the model "
                 "that each baseline success is lost with probability q and each baseline failure gained at the table's "
                 "reverse-flip rate (observed over its conditions; 10% assumed where the baseline never failed), the K "
                 "features of a row flipping the same seeds (the least favourable case); detectable drop: the smallest "
                 "net drop found with 80% power; power: at a 15 pp drop.")


@dataclass
class ReportTable:
    id: str
    title: str
    data: pd.DataFrame
    caption: str = ""
    missing: list[str] = field(default_factory=list)  # sub-runs without this data

    def display(self) -> pd.DataFrame:
        return display_frame(self.data)


def _is_delta(col: str) -> bool:
    return col.startswith("delta")


def _fmt_scalar(col: str, v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if col in PERCENT_COLUMNS:
            return f"{100 * v:.1f}"
        if col in PERCENT_POINT_COLUMNS:
            return f"{100 * v:.1f}"
        if col.startswith("p_"):
            return f"{v:.3f}" if v >= 0.001 else f"{v:.1e}"
        if col in ("fve", "cos_before", "cos_after", "balanced_accuracy", "std", "agreement", "agreement_sd"):
            return f"{v:.3f}"
        if col in ("alive_pct", "alive_topk_pct", "l0", "keyframes_per_rollout", "waypoints_per_rollout", "seconds"):
            return f"{v:.2f}" if col in ("keyframes_per_rollout", "waypoints_per_rollout") else f"{v:.1f}"
        if col == "alpha":
            return f"{v:g}"
        if v.is_integer() and abs(v) < 1e6 and col not in ("rho", "seconds"):
            return str(int(v))
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def display_frame(df: pd.DataFrame) -> pd.DataFrame:
    """Strings for people: interval triples merged, percentages, readable headers.

    A row whose edit never changed a token (``forward_reach`` == 0) shows "no reach" in place of
    its ΔSR: the edit did not fire, so its "+0.0" would be no result at all.
    """
    out: dict[str, list[str]] = {}
    no_reach = (np.asarray(df["forward_reach"], dtype=float) == 0) if "forward_reach" in df.columns else np.zeros(len(df), bool)
    skip: set[str] = set()
    col: str  # the tables' columns are named by strings
    for col in df.columns:
        if col in skip:
            continue
        lo, hi = f"{col}_lo", f"{col}_hi"
        head = f"{HEADERS.get(col[:-5], col[:-5])} (Holm)" if col.endswith("_holm") else HEADERS.get(col, col)
        if lo in df.columns and hi in df.columns:
            out[head] = [("no reach" if nr and _is_delta(col) else format_interval(v, a, b, delta=_is_delta(col), missing="not run"))
                         for v, a, b, nr in zip(df[col], df[lo], df[hi], no_reach)]
            skip |= {lo, hi}
        elif col in ("ranking", "against"):
            out[head] = [RANKING_TITLES.get(str(v), str(v)) for v in df[col]]
        elif col == "matched_to":  # a control row's informed ranking; empty (NaN once read back) on the others
            out[head] = [RANKING_TITLES.get(v, v) if isinstance(v, str) and v else "—" for v in df[col]]
        else:
            out[head] = [_fmt_scalar(col, v) for v in df[col]]
    return pd.DataFrame(out)


def markdown(df: pd.DataFrame) -> str:
    """GitHub-style Markdown of an already formatted frame."""
    return markdown_table(df, floatfmt=None)


def concat_frames(frames: list[pd.DataFrame]) -> pd.DataFrame | None:
    frames = [f for f in frames if f is not None and len(f)]
    return pd.concat(frames, ignore_index=True) if frames else None


def with_keys(df: pd.DataFrame, **keys) -> pd.DataFrame:
    df = df.copy()
    for i, (k, v) in enumerate(keys.items()):
        if k in df.columns:
            df = df.drop(columns=[k])
        df.insert(i, k, v)
    return df


def _ordered_rankings(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    if "ranking" not in df.columns:
        return df
    df = df.assign(_r=df["ranking"].map({r: i for i, r in enumerate(RANKING_ORDER)}).fillna(99))  # pyright: ignore[reportArgumentType]
    return df.sort_values(by=[c for c in by if c in df.columns] + ["_r"], kind="stable").drop(columns="_r").reset_index(drop=True)


def known_phases(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` without the phase columns (rate and mean step) of a phase, or of a phase of one arm
    (``<phase>_rate_<arm>``), whose rate no row has."""
    drop = []
    for rate, step in [(f"{ph}_rate", f"{ph}_step") for ph in PHASES] + [
            (c, c.replace("_rate_", "_step_")) for c in ARM_PHASE_HEADERS if "_rate_" in c]:
        if rate not in df.columns or not np.isfinite(
                np.asarray(pd.to_numeric(df[rate], errors="coerce"), dtype=float)).any():
            drop += [c for c in (rate, step) if c in df.columns]
    return df.drop(columns=drop)


def phase_caption(df: pd.DataFrame) -> str:
    """:data:`PHASE_CAPTION` when ``df`` shows a phase column (of any arm), else ""."""
    return PHASE_CAPTION if any(c in df.columns for c in [*PHASE_COLUMNS, *ARM_PHASE_HEADERS]) else ""


def phase_table(tid: str, title: str, data: pd.DataFrame | None, missing: list[str],
                caption: str | Callable[[pd.DataFrame], str],
                arrange: Callable[[pd.DataFrame], pd.DataFrame] | None = None) -> ReportTable | None:
    """The report table ``tid`` of ``data`` without the phase columns that no row has (:func:`known_phases`), its
    rows put in order by ``arrange`` when given, its caption followed by :func:`phase_caption`'s note when a phase
    column is left; None when ``data`` is None. ``caption`` may be a function of the frame that is left."""
    if data is None:
        return None
    data = known_phases(data)
    if arrange is not None:
        data = arrange(data)
    text = caption(data) if callable(caption) else caption
    return ReportTable(tid, title, data, missing=missing, caption=text + phase_caption(data))


def _experiment_site(sub: SubRun, name: str) -> str | None:
    plan = sub.plan(name)
    return (plan or {}).get("meta", {}).get("site")


def plan_site(sub: SubRun, experiment: str) -> str:
    """The site ``experiment``'s plan.json (its ``meta``) names in ``sub``; "" when it names none."""
    return _experiment_site(sub, experiment) or ""


def subrun_rows(run: RunData, experiment: str, table: str | None = None, *,
                site_of: Callable[[SubRun, str], Any] | None = plan_site,
                keys: Callable[[SubRun], dict[str, Any]] | None = None,
                columns: Callable[[pd.DataFrame], list[str]] | None = None) -> tuple[pd.DataFrame | None, list[str]]:
    """Every sub-run's ``table`` (default: named like ``experiment``) of ``experiment``, in sub-run order, as one
    frame, and the labels of the sub-runs whose table is absent or empty (``missing``, in sub-run order).

    Each sub-run's rows get key columns in front, in this order (a column of the table with a key's name is
    replaced): ``policy``, the sub-run's label; ``site``, ``site_of(sub, experiment)`` (by default the site of
    the experiment's plan.json, "" when none), left out when ``site_of`` is None; then ``keys(sub)``'s, in its
    order. ``columns(df)``, when given, picks (and orders) the table's columns kept behind the keys. The frame is
    None when no sub-run has rows."""
    frames, missing = [], []
    for sub in run.subruns:
        df = sub.table(experiment, table or experiment)
        if df is None or not len(df):
            missing.append(sub.label)
            continue
        if columns is not None:
            df = cast(pd.DataFrame, df[columns(df)])
        site = {} if site_of is None else {"site": site_of(sub, experiment)}
        frames.append(with_keys(df, policy=sub.label, **site, **(keys(sub) if keys is not None else {})))
    return concat_frames(frames), missing


# ---------------------------------------------------------------------------------------
# Builders


# the fidelity table's phase columns: without hooks (raw), then under the reconstruction hook (hooked)
FIDELITY_PHASE_COLUMNS = [f"{c}_{a}" for a in ("raw", "hooked") for c in PHASE_COLUMNS]


def fidelity_table(run: RunData) -> ReportTable | None:
    """tab:setup: SAE size, FVE (held-out episodes), alive %, L0 at the inference threshold, raw and hooked SR."""
    rows, missing = [], []
    for sub in run.subruns:
        closed = sub.table("fidelity", "fidelity")
        closed = closed.set_index("site") if closed is not None and len(closed) else None
        # the closed-loop table lists the sites in the run's order (main site first)
        sites = list(dict.fromkeys((list(closed.index) if closed is not None else []) + sub.sae_sites()))
        if not sites:
            missing.append(sub.label)
            continue
        for site in sites:
            diag = sub.sae_diagnostics(site) or {}
            row = {"policy": sub.label, "site": site,
                   "sae_size": f"{diag['d_in']}→{diag['d_sae']}" if "d_in" in diag else "",
                   "fve": diag.get("fve", np.nan), "alive_pct": 100 * diag["alive_fraction"] if "alive_fraction" in diag else np.nan,
                   "alive_topk_pct": 100 * diag.get("alive_fraction_batch_topk", np.nan),
                   "l0": diag.get("l0_inference", np.nan)}
            c = closed.loc[site] if closed is not None and site in closed.index else None
            if c is not None and not np.isfinite(row["fve"]):
                row.update(fve=c.get("fve", np.nan), alive_pct=c.get("alive_pct", np.nan), l0=c.get("l0", np.nan))
            for key in ("raw_sr", "hooked_sr", "delta_sr"):
                for suf in ("", "_lo", "_hi"):
                    row[key + suf] = float(c[key + suf]) if c is not None and key + suf in c else np.nan
            row["n_trials"] = int(c["n"]) if c is not None and "n" in c else np.nan
            row.update({k: float(c[k]) if c is not None and k in c else np.nan for k in FIDELITY_PHASE_COLUMNS})
            rows.append(row)
    return phase_table("sae_fidelity", "SAE fidelity", pd.DataFrame(rows) if rows else None, missing, caption=(
        "Offline diagnostics of each BatchTopK SAE (FVE on held-out episodes, alive = fires on at least one recorded "
        "row at the inference threshold; alive (batch top-k) = selected by batch top-k on batches of the training "
        "batch size, the features training uses, which one global threshold can cut; average L0 at the inference threshold) and closed-loop fidelity: raw SR is the policy without hooks, "
        "hooked SR replaces the hidden state at the site by its SAE reconstruction, on the same episode seeds. "
        "Intervals: 95% Wilson (SR), paired 95% (ΔSR)."))


def parity_table(run: RunData) -> ReportTable | None:
    """The parity check of every edited site: the largest |action difference| between the unhooked policy and the
    policy hooked with the identity edit, the tolerance and whether the sweep went on."""
    rows, missing = [], []
    for sub in run.subruns:
        got = sub.parity()
        if not got:
            missing.append(sub.label)
        for r in got:
            rows.append({"policy": sub.label, "site": r["site"], "status": r["status"],
                         "max_abs_diff": np.nan if r.get("max_abs_diff") is None else float(r["max_abs_diff"]),
                         "tolerance": float(r["tolerance"]), "output": r.get("output") or "—",
                         "task": r.get("task", ""), "n_seeds": len(r.get("seeds") or []),
                         "parity_steps": int(r.get("steps") or 0)})
    if not rows:
        return None
    return ReportTable("parity", "Parity check of the hook", pd.DataFrame(rows), missing=missing, caption=(
        "Before any sweep edits a site, the policy hooked there with the identity edit (the SAE reconstruction plus "
        "its error term, Dec(Enc(x)) + (x − Dec(Enc(x))), in float32) replays the observations of a few freshly reset "
        "episodes against the unhooked policy, with the sampler's noise seeded identically; compared are the denoised "
        "action chunk (flow policies) or the decoded action tokens and their bin probabilities (token policies), else "
        "the actions. A site whose largest absolute "
        "difference exceeds the tolerance refuses the sweep (status 'refused'); 'skipped' means the config skipped "
        "the check explicitly, so the hook's transparency there is unverified."))


def _dropped_episodes(sub) -> str:
    """The episodes the events stage left out because their frames could not be read (``--skip-damaged``)."""
    marker = rundir.marker(sub.layout.events_stage("events"))
    try:
        failed = json.loads(marker.read_text()).get("failed_episodes") or [] if marker.exists() else []
    except (OSError, ValueError, AttributeError):
        return "unknown (unreadable COMPLETE.json)"
    return ", ".join(str(e) for e in failed)


def event_stats_table(run: RunData) -> ReportTable | None:
    """tab:event-stats: keyframes per rollout, task-local clusters, recurring clusters."""
    rows, missing = [], []
    for sub in run.subruns:
        kf, cl, ct = sub.keyframes, sub.clusters, sub.cluster_table
        if kf is None and cl is None:
            missing.append(sub.label)
            continue
        own = sub.event_stats
        if own is not None and len(own):  # the events stage's own tab:event-stats row
            r = own.iloc[0]
            row = {"policy": sub.label, "suite": r.get("suite", sub.suite), "episodes": int(r["episodes"]),
                   "keyframes": int(r["keyframes"]), "keyframes_per_rollout": float(r["keyframes_per_rollout"]),
                   "clusters": int(r["clusters"]), "recurring": int(r["recurring"])}
            # the edge-artefact counts of event_stats.csv (events made before they were counted lack them)
            for col in ("waypoints_per_rollout", "paper_keyframes_per_rollout", "endpoints_excluded", "terminal_events", "terminal_clusters",
                        "recurring_near_end"):
                if col in r.index:
                    row[col] = r[col]
            row["episodes_dropped"] = _dropped_episodes(sub)
            rows.append(row)
            continue
        eps = sub.episodes
        n_eps = len(eps) if eps is not None else (kf["episode"].nunique() if kf is not None else cast(pd.DataFrame, cl)["episode"].nunique())
        row = {"policy": sub.label, "suite": sub.suite, "episodes": int(n_eps),  # pyright: ignore[reportArgumentType]
               "keyframes": int(len(kf)) if kf is not None else np.nan,
               "keyframes_per_rollout": len(kf) / max(n_eps, 1) if kf is not None else np.nan}
        if ct is not None and {"task", "cluster"} <= set(ct.columns):
            row["clusters"] = int(ct[["task", "cluster"]].astype(str).drop_duplicates().shape[0])
            row["recurring"] = int(ct.loc[ct["recurring"].astype(bool), ["task", "cluster"]].astype(str).drop_duplicates().shape[0]) \
                if "recurring" in ct.columns else np.nan
        elif cl is not None:
            keys = cast(pd.DataFrame, cl[["task", "cluster"]]).astype(str)
            row["clusters"] = int(keys.drop_duplicates().shape[0])
            row["recurring"] = int(keys[cl["recurring"].astype(bool).to_numpy()].drop_duplicates().shape[0])
        else:
            row["clusters"] = row["recurring"] = np.nan
        row["episodes_dropped"] = _dropped_episodes(sub)
        rows.append(row)
    if not rows:
        return None
    return ReportTable("event_stats", "Keyframes and event clusters", pd.DataFrame(rows), missing=missing, caption=(
        "AWE keyframes per rollout that can become events (the episode's last step, AWE's forced endpoint, is left "
        "out: endpoints_excluded); AWE waypoints per rollout with that endpoint, which is what the paper counts, "
        "beside its 3.9-6.9; task-local event clusters of the suite, and the "
        "recurring ones (covering at least half of the task's episodes), which feed the rankings; terminal_events and "
        "terminal_clusters count events at an episode's last step (0 unless events.terminal = keep), "
        "recurring_near_end the fraction of recurring events within the ranking window of the end; episodes_dropped "
        "the episodes left out for unreadable frames (events --skip-damaged; empty: none)."))


def _zero_out_frames(run: RunData, table: str, keep: list[str]) -> tuple[list[pd.DataFrame], list[str]]:
    """One frame per zero-out instance (the main site, then other streams' sites) of every sub-run, and the
    labels of sub-runs without any."""
    frames, missing = [], []
    for sub in run.subruns:
        found = False
        for name in sub.instances("zero_out"):
            df = sub.table(name, table)
            if df is None or not len(df):
                continue
            found = True
            frames.append(with_keys(cast(pd.DataFrame, df[[c for c in keep if c in df.columns]]), policy=sub.label,
                                     site=_experiment_site(sub, name) or ""))
        if not found:
            missing.append(sub.label)
    return frames, missing


def zero_out_table(run: RunData) -> ReportTable | None:
    """tab:causal-results-summary with intervals and p-values against random-alive."""
    keep = ["ranking", "K", "baseline_sr", "baseline_sr_lo", "baseline_sr_hi", "sr", "sr_lo", "sr_hi", "delta_sr", "delta_sr_lo",
            "delta_sr_hi", "matched_to", "p_vs_random_seeds", "p_vs_matched_random_seeds", "p_vs_random_direction_seeds",
            "path_divergence", "steps_to_success", *PHASE_COLUMNS, *REACH_COLUMNS,
            *[f"{ph}_rate_baseline" for ph in PHASES]]
    frames, missing = _zero_out_frames(run, "zero_out_summary", keep)
    return phase_table("zero_out", "Zero-out per ranking", concat_frames(frames), missing,
                       arrange=lambda data: _ordered_rankings(data, ["policy", "site"]), caption=(
        "Single-feature zero-out (α = 0, residual-preserving latent edit) of each ranking's top-K features, one at a "
        "time. SR is the mean over the K features (Wilson interval at the shared seeds); ΔSR = SR − baseline with a "
        "paired 95% interval; p vs random (seeds): two-sided sign-flip test over seeds of the ranking's per-seed "
        "K-mean against random-alive's (the feature-permutation p of the experiment's CSV, whose floor is 1/C(2K, K), "
        "is not shown). Path divergence: mean distance of the end-effector path "
        "from the paired baseline rollout. Edit reach: the fraction of intervened forward passes (and of edited token "
        "rows) in which an edited feature was active; ‖Δx‖/‖x‖ the edit's mean relative size; ‖Δa‖ the mean per-step "
        "action change against the paired baseline; p vs baseline: two-sided sign-flip test over seeds of the per-seed "
        "K-mean (exact McNemar for one feature). A ranking whose features never fire shows \"no reach\"."))


def attribution_screen_table(run: RunData) -> ReportTable | None:
    """The action-space attribution beside the closed-loop zero-out: its Spearman correlation with the per-feature
    ΔSR and its cost against one rollout per feature (zero_out_attribution; eventsae.ranking.attribution)."""
    keep = ["measure", "n_rows", "n_features_scored", "n_features_zeroed", "spearman_rho", "spearman_p", "attribution_s",
            "rollout_s", "one_rollout_per_feature_s"]
    frames, missing = _zero_out_frames(run, "zero_out_attribution", keep)
    data = concat_frames(frames)
    if data is None:
        return None
    return ReportTable("zero_out_attribution", "Action-space attribution as a screen", data, missing=missing, caption=(
        "The attribution ranking scores every alive feature offline by the mean change of the action output when it "
        "is zeroed (the zero-out's edit) on recorded steps (measure: KL over action bins for token policies, L2 change "
        "of the denoised chunk for flow policies, L2 change of the action otherwise), without simulating. Spearman ρ: "
        "its rank correlation with the closed-loop ΔSR over the distinct features the zero-out zeroed (n; a useful "
        "screen has ρ < 0), with the two-sided p. Its wall time is shown beside the measured time of one closed-loop "
        "rollout (the zero-out's trials' mean) and of one rollout per scored feature."))


def _per_ranked_site(run: RunData, read) -> tuple[pd.DataFrame | None, list[str]]:
    """``read(sub, site)``'s frame for every ranked site of every sub-run, keyed by policy and site, and the labels
    of sub-runs without any."""
    frames, missing = [], []
    for sub in run.subruns:
        got = False
        for site in sub.ranked_sites():
            df = read(sub, site)
            if df is not None and len(df):
                frames.append(with_keys(df, policy=sub.label, site=site))
                got = True
        if not got:
            missing.append(sub.label)
    return concat_frames(frames), missing


def overlap_table(run: RunData) -> ReportTable | None:
    data, missing = _per_ranked_site(run, lambda sub, site: sub.overlap(site))
    if data is None:
        return None
    data = data.rename(columns=lambda c: c if c in ("policy", "site") else f"{c} (%)")
    return ReportTable("ranking_overlap", "Ranking overlap", data, missing=missing, caption=(
        "Top-K features shared by two rankings, as a percentage of K. Random-alive shares none by construction."))


def phase_ranking_table(run: RunData) -> ReportTable | None:
    """The phase-aware event-aligned top-K per ranked site and phase (eventsae.ranking.phases)."""
    data, missing = _per_ranked_site(run, lambda sub, site: sub.phase_rankings(site))
    if data is None:
        return None
    return ReportTable("phase_rankings", "Phase-aware event-aligned ranking", data, missing=missing, caption=(
        "R_event restricted to the retained clusters of one phase (the mean of their event-aligned cluster scores), "
        "its top-K and the share of it (% of K) that the suite-level event-aligned and task-mean top-K hold. A "
        "feature that responds at the events of one phase only is diluted in the suite-level mean over every "
        "cluster; here it is ranked among that phase's clusters alone. Top score: R_event over the phase's clusters of "
        "its first feature. Clusters without a phase label are left out (the note says how many)."))


def stability_table(run: RunData) -> ReportTable | None:
    """Each ranking's split-half top-K agreement per ranked site (eventsae.ranking.stability)."""
    data, missing = _per_ranked_site(run, lambda sub, site: sub.stability(site))
    if data is None:
        return None
    return ReportTable("ranking_stability", "Ranking stability across half-splits", _ordered_rankings(data, ["policy", "site"]),
                       missing=missing, caption=(
        "For each of 20 splits every task's episodes are halved at random and each ranking's top-K recomputed on each "
        "half alone; agreement is the fraction of the top-K the two halves share (mean and SD over splits). A ranking "
        "with low agreement picks features that the recordings decide: read its zero-out ΔSR with that in mind."))


def topk_table(run: RunData) -> ReportTable | None:
    """tab:pi05-topk: per-feature ΔSR of each ranking's top-K."""
    keep = ["ranking", "rank", "feature", "attribution", "sr", "sr_lo", "sr_hi", "delta_sr", "delta_sr_lo", "delta_sr_hi",
            "path_divergence", *PHASE_COLUMNS, *REACH_COLUMNS]
    frames, missing = _zero_out_frames(run, "zero_out_per_feature", keep)
    return phase_table("topk", "Per-feature top-K zero-out", concat_frames(frames), missing, arrange=lambda data: (
        _ordered_rankings(data, ["policy", "site"]).sort_values(["policy", "site"], kind="stable").reset_index(drop=True)),
        caption="Zero-out of each top-K feature alone: SR with its Wilson interval and ΔSR against the paired baseline.")


def alpha_sweep_table(run: RunData) -> ReportTable | None:
    return phase_table("alpha_sweep", "Soft intervention: α sweep", *subrun_rows(run, "alpha_sweep"),
                       arrange=lambda data: _ordered_rankings(data.sort_values("alpha", kind="stable"), ["policy", "site"]),
                       caption=(
        "z'_i = α z_i on each top-K feature in turn; α = 0 is zero-out and α = 1 the identity. SR is the mean over the "
        "K features; a row's phases pool its K features' trials."))


def target_offtarget_table(run: RunData) -> ReportTable | None:
    return phase_table("target_offtarget", "Target / off-target zero-out", *subrun_rows(run, "target_offtarget"), caption=(
        "For up to a few event clusters per task, the cluster's highest-scoring feature is zeroed on the task that "
        "selected it (target) and on one other task of the suite (off-target). A task-specific feature lowers target SR "
        "more than off-target SR. The phases are shown for the target and the off-target trials apart."))


def _steering_keys(sub: SubRun) -> dict[str, Any]:
    """The steering plan's site (kept as the plan has it), steered feature (NaN: none) and α (NaN: none)."""
    plan = sub.plan("steering") or {}
    meta = plan.get("meta", {})
    feat = next((it.get("feature") for it in plan.get("layout", []) if "feature" in it), None)
    return {"site": meta.get("site", ""), "feature": feat if feat is not None else np.nan, "alpha": meta.get("alpha", np.nan)}


def steering_table(run: RunData) -> ReportTable | None:
    keep = ["intervention", "sr", "sr_lo", "sr_hi", "delta_sr", "delta_sr_lo", "delta_sr_hi", "rho", "cos_before", "cos_after",
            "norm_x", "norm_x_after", "path_divergence", *PHASE_COLUMNS]
    data, missing = subrun_rows(run, "steering", site_of=None, keys=_steering_keys,
                                columns=lambda df: [c for c in keep if c in df.columns])
    return phase_table("steering", "Decoder-vector steering against a random control", data, missing, caption=(
        "x' = x + α d_i for the top event-aligned feature, against a random unit vector with the same update norm. "
        "ρ = ‖α d‖ / ‖x‖; c = cos(x, v) before and cos(x', v) after the edit (v the injected direction)."))


def probes_table(run: RunData) -> ReportTable | None:
    frames, missing = [], []
    for sub in run.subruns:
        tabs = sub.probe_tables()
        if not tabs:
            missing.append(sub.label)
            continue
        for site, df in tabs.items():
            if df is not None and len(df):
                frames.append(with_keys(df, policy=sub.label, site=site))
    data = concat_frames(frames)
    if data is None:
        return None
    return ReportTable("probes", "Success-prediction probes", data, missing=missing, caption=(
        "Balanced accuracy of L2 logistic regression predicting rollout success from mean-pooled inputs (stratified "
        "cross-validation): SAE codes, raw hidden states with the same token aggregation, task identity only, and SAE "
        "codes with shuffled labels (chance reference)."))


# the probes ``eventsae monitor train`` fits (eventsae.monitor.probe.PROBES), as the monitor table names them
MONITOR_PROBES = {"sae": "SAE codes (the monitor)", "raw": "raw activations",
                  "app_l": "App. L success probe (episode means so far)"}
MONITOR_METRICS = ("auroc_step", "auroc_episode", "lead_steps_median", "lead_steps_mean", "detection_rate")


def monitor_table(run: RunData) -> ReportTable | None:
    """The trained failure monitors' held-out numbers, as ``eventsae monitor train`` stored them in monitor.json: per
    probe its AUROC, lead time, detection rate and measured false-alarm rate against the target."""
    rows, missing = [], []
    for sub in run.subruns:
        monitors = sub.monitors()
        if not monitors:
            missing.append(sub.label)
        for site, meta in monitors.items():
            unit = str(meta.get("calibrate", "episode"))
            probes = meta.get("probes") or {}
            for name in [*[p for p in MONITOR_PROBES if p in probes], *[p for p in probes if p not in MONITOR_PROBES]]:
                m = probes[name]
                rows.append({"policy": sub.label, "site": site, "probe": MONITOR_PROBES.get(name, name),
                             **{k: m.get(k) for k in MONITOR_METRICS}, "calibrated_on": unit,
                             "false_alarm": m.get(f"false_alarm_{unit}"), "false_alarm_target": meta.get("false_alarm"),
                             "threshold": m.get("threshold"), "n_test_episodes": m.get("n_test_episodes"),
                             "n_test_failed": m.get("n_test_failed")})
    if not rows:
        return None
    data = pd.DataFrame(rows)
    for col in (*MONITOR_METRICS, "false_alarm", "false_alarm_target", "threshold"):
        data[col] = np.asarray([np.nan if v is None else float(v) for v in data[col]], np.float64)
    return ReportTable("monitor", "Failure monitor on held-out rollouts", data, missing=missing, caption=(
        "Linear probes scoring impending failure at every step (every step of an episode that does not succeed counts "
        "as failing), from RUN/monitor/SITE/monitor.json (eventsae monitor train): on the SAE codes (what eventsae "
        "serve --monitor scores with), on the raw activations aggregated the same way, and App. L's success probe "
        "(fitted on episode means, scored on the mean so far). Thresholds are split-conformal on the calibration "
        "episodes' successful rollouts for the target false-alarm rate, counted per successful episode with an alarm "
        "or per successful step (calibrated on); the measured rate is the same count on the test episodes. AUROC: "
        "steps, or episodes by their highest score; lead: steps from the first alarm to the end of a failed episode; "
        "failures detected: failed test episodes with an alarm."))


def hook_sites_table(run: RunData) -> ReportTable | None:
    data, missing = subrun_rows(run, "hook_sites", site_of=None)  # the table holds its two sites itself
    return phase_table("hook_sites", "Hook-site comparison", data, missing, caption=(
        "Reconstruction fidelity and top-K event-aligned zero-out at two hook sites of the same layer. The phases are "
        "shown for the baseline, the reconstruction hook (hooked) and the top-K zero-outs (their trials pooled)."))


def timings_table(run: RunData) -> ReportTable | None:
    t = run.timings or {}
    stages = t.get("stages") or []
    if not stages:
        return None
    rows = [{"policy": s.get("policy", ""), "stage": s["stage"], "seconds": float(s.get("seconds", np.nan)),
             "status": s.get("status", "")} for s in stages]
    return ReportTable("timings", "Wall time per stage", pd.DataFrame(rows), caption=(
        "Seconds each stage took when it ran (from <run>/demo/timings.json); 'skipped' stages were complete already and "
        "show the time of the run that made them. The report's own build appears from the next build on."))


def holm_adjust(tables: dict[str, ReportTable | None]) -> dict[str, int]:
    """Add ``<p column>_holm`` beside every p-value column of every table: Holm's adjustment within each policy's
    family (every p-value the report shows for that policy, the primary contrast's excepted). Returns the family
    size per policy."""
    cells: dict[str, list[tuple[str, int, str]]] = {}
    for tid, t in tables.items():
        if t is None or "policy" not in t.data.columns:
            continue
        for col in [c for c in t.data.columns if c.startswith("p_") and c not in HOLM_EXCLUDED and not c.endswith("_holm")]:
            vals = np.asarray(pd.to_numeric(t.data[col], errors="coerce"), dtype=float)
            for i in np.flatnonzero(np.isfinite(vals)):
                cells.setdefault(str(t.data["policy"].iloc[i]), []).append((tid, int(i), col))
    sizes = {}
    for policy, where in cells.items():
        adj = stats.holm([float(cast(ReportTable, tables[tid]).data[col].iloc[i]) for tid, i, col in where])
        sizes[policy] = len(where)
        for (tid, i, col), a in zip(where, adj):
            t = cast(ReportTable, tables[tid])
            hc = f"{col}_holm"
            if hc not in t.data.columns:
                t.data.insert(int(t.data.columns.get_loc(col)) + 1, hc, np.nan)  # pyright: ignore[reportArgumentType]
            t.data.loc[t.data.index[i], hc] = a
    for t in tables.values():
        if t is not None and any(c.endswith("_holm") for c in t.data.columns):
            t.caption += (" Columns marked (Holm) hold each p-value adjusted by Holm's method within its policy's "
                          "family: every p-value this report shows for that policy except the primary contrast's.")
    return sizes


def primary_contrast_table(run: RunData) -> ReportTable | None:
    """The pre-registered primary contrast of each sub-run that ran it and, with two or more (replicates: other
    training seeds), their pooled row."""
    from eventsae.experiments.defs.primary_contrast import pooled_contrast

    frames, missing, pairs = [], [], []
    for sub in run.subruns:
        df = sub.table("primary_contrast", "primary_contrast")
        if df is None or not len(df):
            continue
        frames.append(with_keys(df, policy=sub.label))
        pr = sub.table("primary_contrast", "primary_contrast_pairs")
        if pr is not None and len(pr):
            pairs.append(pr)
    if len(pairs) >= 2 and len(pairs) == len(frames):
        rows = [f.iloc[0].to_dict() for f in frames]
        pooled = pooled_contrast(pairs, rows, float(rows[0]["alpha"]))
        frames.append(pd.DataFrame([{"policy": f"pooled ({pooled.pop('replicates')} replicates)",
                                     "site": rows[0]["site"], **pooled}]))
    return phase_table("primary_contrast", "Primary contrast (pre-registered)", concat_frames(frames), missing,
                       caption=lambda data: (
        "The one test declared in the study's config before any trial ran: the top-K zero-out of one ranking against "
        "another's at the declared site, ΔSR = mean SR(ranking) − mean SR(against) over the shared seeds with a paired "
        "95% interval, a two-sided sign-flip test over seeds at the declared α, outside the Holm families. Verdict: "
        "supported (rejects, ranking lower), contradicted (rejects, ranking higher), not detected (with the difference "
        "the test detects at 80% power, simulating this test with the against ranking's observed loss rate and the "
        "run's reverse-flip rate), no reach (the ranking's edits never fired), same features (the two top-K are the same "
        "features: both arms ran the same edits, so the contrast is zero by construction and tests nothing; overlap: "
        "the share of the top-K the two rankings share). With replicates (experiments.primary."
        "replicates: the same contrast on other training seeds), the pooled row is the pre-registered test: every "
        "episode pair of every replicate in one sign-flip test, the replicate as a block."
        + (" The phases are shown for each arm (its K features' trials pooled); the pooled row has none."
           if any(c in data.columns for c in ARM_PHASE_HEADERS) else "")))


CALIBRATION_COLUMNS = ["policy", "policy_spec", "site", "site_gate", "K", "n", "baseline_sr", "plant_feature", "plant_cos",
                       "plant_features", "plant_span_cos", "plant_rank_event_aligned", "plant_rank_task_mean", "decoy_feature", "decoy_cos",
                       "decoy_features", "decoy_rank_task_mean", "delta_sr_plant", "delta_sr_plant_lo", "delta_sr_plant_hi", "p_plant",
                       "delta_sr_decoy", "delta_sr_decoy_lo", "delta_sr_decoy_hi", "p_decoy", "delta_sr_event_aligned",
                       "delta_sr_event_aligned_lo", "delta_sr_event_aligned_hi", "delta_sr_task_mean",
                       "delta_sr_task_mean_lo", "delta_sr_task_mean_hi", "verdict"]
CALIBRATION_CAPTION = (
    "The study checked against a known circuit (eventsae.policies.planted): a planted policy carries a plant, a "
    "direction at its site active only in the grasp window and read downstream (removing it breaks the grasp), and an "
    "inert high-mass decoy that nothing reads. The plant and decoy features are the run's SAE decoder rows closest to "
    "the planted directions (|cos|); an SAE can tile one large direction with several features that fire together, so the "
    "plant's features are every alive decoder row with cos at least 0.4 to it (with the |cos| of the plant with their "
    "span): their rank is the best member's, 1-based among the alive features, and their zero-out zeroes them all at "
    "once; the decoy is its best match alone. Each ΔSR is a closed-loop "
    "zero-out on the baseline's own episode seeds (paired 95% interval; the top-K rows: the ranking's K-feature mean), "
    "pooled over the trial tasks; they run whatever the Hooked SR gate said at the site (shown), since the edits "
    "are residual-preserving: the SAE's reconstruction error, which the gate measures, is not part of them. PASS means all five criteria hold: both features found (alive, best |cos| at least the "
    "threshold), the plant in the event-aligned top-K, the plant not in the task-mean top-K, the plant's zero-out "
    "lowering SR (interval below 0) and the decoy's inert (interval containing 0): the pipeline then recovers an "
    "event-locked causal feature that a magnitude ranking misses and does not mistake mass for cause. FAIL names the "
    "criteria that failed. The phase-independent twin (phase=always: the same plant at every step, its removal as "
    "harmful) is expected to FAIL, on the event-aligned criterion: a pass there would mean the event-aligned ranking "
    "finds the plant without its event alignment. The task-mean top-K's own zero-out stands beside it because a "
    "high-mass feature's removal can break the policy too.")


def calibration_tables(run: RunData) -> tuple[ReportTable | None, ReportTable | None]:
    """The calibration panel: one row per sub-run that ran the calibration experiment (the two features, their ranks,
    the four zero-outs, the verdict), and each criterion of each sub-run with what was measured."""
    rows, crits, missing = [], [], []
    for sub in run.subruns:
        df = sub.table("calibration", "calibration")
        if df is None or not len(df):
            if sub.skipped("calibration"):
                missing.append(f"{sub.label} ({sub.skipped('calibration')})")
            continue
        rows.append(with_keys(df, policy=sub.label))
        cr = sub.table("calibration", "calibration_criteria")
        if cr is not None and len(cr):
            cr = with_keys(cr, policy=sub.label)
            cr["result"] = ["PASS" if bool(v) else "FAIL" for v in cr["passed"]]
            crits.append(cr.drop(columns=["passed"]))
    data = concat_frames(rows)
    if data is None:
        return None, None
    # each arm's and the baseline's phase rates after the verdict (how the plant's removal breaks the grasp)
    phase_rates = [c for c in data.columns if any(c.startswith(f"{ph}_rate_") for ph in PHASES)]
    data = known_phases(cast(pd.DataFrame, data[[c for c in CALIBRATION_COLUMNS if c in data.columns] + phase_rates]))
    data = data.copy()
    data["verdict"] = [str(v).upper() if v == "pass" else "FAIL" + str(v)[4:] for v in data["verdict"]]
    panel = ReportTable("calibration", "Calibration panel: a planted circuit and an inert decoy", data,
                        missing=missing, caption=CALIBRATION_CAPTION + phase_caption(data))
    cdata = concat_frames(crits)
    detail = None if cdata is None else ReportTable(
        "calibration_criteria", "Calibration: each criterion", cdata, missing=missing, caption=(
            "Each criterion of the calibration panel with what the run measured; overall is PASS only when every "
            "criterion passed, else it names the ones that failed."))
    return panel, detail


def calibration_table(run: RunData) -> ReportTable | None:
    return calibration_tables(run)[0]


def calibration_criteria_table(run: RunData) -> ReportTable | None:
    return calibration_tables(run)[1]


def site_choice_notes(run: RunData) -> list[str]:
    """One line per policy: which site the experiments intervene at, why, and which sites were refused."""
    notes = []
    for sub in run.subruns:
        choice = sub.site_choice
        if not choice:
            continue
        cands = ", ".join(f"{c['site']} {100 * c['hooked_sr']:.1f}%" for c in choice.get("candidates", []))
        per = choice.get("per_stream") or {}
        more = [s for s in per.values() if s != choice["site"]]
        tail = f" Zero-out also runs at each other stream's site: {', '.join(more)}." if more else ""
        refused = "".join(f" Refused: {s}: {r}." for s, r in (choice.get("refused") or {}).items())
        secondary = [s for s in choice.get("secondary") or [] if s not in more]
        sec = f" Secondary sites (fidelity and joint dropout only): {', '.join(secondary)}." if secondary else ""
        where = choice["site"] or "no site (every site refused)"
        notes.append(f"{sub.label}: the experiments intervene at {where}, {choice['rule']} (Hooked SR: {cands})."
                     f"{refused}{tail}{sec}")
    return notes


def headline(run: RunData, tables: dict[str, ReportTable | None] | None = None) -> list[dict]:
    """Per sub-run: raw SR, hooked SR per site, the primary contrast, the calibration's verdict (planted policies),
    and ΔSR per ranking with intervals and the seed-level p vs baseline (Holm-adjusted where ``tables`` went through
    :func:`holm_adjust`)."""
    zo_rep = (tables or {}).get("zero_out")
    out = []
    for sub in run.subruns:
        item: dict = {"policy": sub.label, "hooked": [], "zero_out": []}
        r: Any  # a table row (pandas does not type its values)
        fid = sub.table("fidelity", "fidelity")
        if fid is not None and len(fid):
            r = fid.iloc[0]
            item["raw_sr"] = [float(r["raw_sr"]), float(r["raw_sr_lo"]), float(r["raw_sr_hi"])]
            item["n_trials"] = int(r["n"]) if "n" in r else None
            for _, r in fid.iterrows():
                item["hooked"].append({"site": r["site"], "sr": [float(r["hooked_sr"]), float(r["hooked_sr_lo"]), float(r["hooked_sr_hi"])]})
        prim = sub.table("primary_contrast", "primary_contrast")
        if prim is not None and len(prim):
            from eventsae.experiments.defs.primary_contrast import describe

            item["primary"] = {"site": str(prim.iloc[0]["site"]), "text": describe(prim.iloc[0]),
                               "verdict": str(prim.iloc[0]["verdict"])}
        elif sub.skipped("primary_contrast"):
            item["primary"] = {"site": "", "text": f"not tested: {sub.skipped('primary_contrast')}", "verdict": "not tested"}
        cal = sub.table("calibration", "calibration")
        if cal is not None and len(cal):
            from eventsae.experiments.defs.calibration import summary

            item["calibration"] = {"verdict": str(cal.iloc[0]["verdict"]), "text": summary(cal.iloc[0])}
        zo = sub.table("zero_out", "zero_out_summary")
        if zo is not None and len(zo):
            site = _experiment_site(sub, "zero_out")
            item["zero_out_site"] = site
            holm_p: dict = {}
            if zo_rep is not None and "p_vs_baseline_holm" in zo_rep.data.columns:
                mine = zo_rep.data[(zo_rep.data["policy"] == sub.label) & (zo_rep.data["site"] == (site or ""))]
                holm_p = dict(zip(mine["ranking"], mine["p_vs_baseline_holm"]))
            for _, r in _ordered_rankings(zo, []).iterrows():
                if r["ranking"] not in RANKINGS:  # the matched controls are in the zero-out table
                    continue
                item["zero_out"].append({"ranking": r["ranking"], "sr": float(r["sr"]),
                                         "delta_sr": [float(r["delta_sr"]), float(r["delta_sr_lo"]), float(r["delta_sr_hi"])],
                                         "p_vs_baseline": float(r["p_vs_baseline"]) if "p_vs_baseline" in r else None,
                                         "p_vs_baseline_holm": holm_p.get(r["ranking"])})
        out.append(item)
    return out


def dumps(obj) -> str:
    return json.dumps(obj, indent=2, default=lambda o: None if isinstance(o, float) and math.isnan(o) else str(o))


__all__ = ["ReportTable", "site_choice_notes", "with_keys", "concat_frames", "subrun_rows", "plan_site", "phase_table", "known_phases", "phase_caption", "display_frame", "markdown", "headline", "holm_adjust", "RANKING_TITLES",
           "monitor_table", "MONITOR_PROBES"]
