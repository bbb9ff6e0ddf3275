"""The report's figures (matplotlib, Agg backend), each rendered to PNG and SVG bytes.

Every builder takes the run (or one sub-run) and returns a :class:`ReportFigure` or
``None`` when its data is absent. Figures:

``heatmap``         event-feature score heatmap (rows event clusters, columns top features by
                    R_event) with task and phase strips (paper fig:event-feature-matrix)
``cluster_space``   keyframes in end-effector position space, one panel per task, colour =
                    task-local event cluster (paper fig:cluster-space)
``bundles``         keyframe-bundle strips (offsets -4, -2, 0, 2, 4) of recurring clusters with
                    their phrase, phase and coverage (paper fig:event-cluster-examples)
``alpha_sweep``     ΔSR against α per ranking with 95% intervals (fig:ae-libero10-alpha-sweep)
``topk_bars``       per-feature ΔSR of each ranking's top-K with 95% intervals (fig:topk-three-arch)
``paired_frames``   paired baseline / zero-out rollouts of the strongest features
                    (fig:zeroout-failure-cases)
``hook_sites``      per-rank zero-out SR at two hook sites (fig:hook-site-zeroout)
``delta_vs_size``   ΔSR against the edit's size ‖Δx‖/‖x‖ for every zero-out ranking and control, and the
                    joint-dropout rows at the zero-out site with their random-direction controls
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from typing import cast

import numpy as np
import pandas as pd

from eventsae.layout import GALLERY_FILE
from eventsae.ranking import RANKING_COLORS, split_control
from eventsae.report.collect import RunData, SubRun
from eventsae.report.tables import RANKING_ORDER, RANKING_TITLES

log = logging.getLogger(__name__)

PHASES = ("pre_grasp", "immobilization", "contact", "detach", "post_grasp", "transition")
PHASE_COLORS = {"pre_grasp": "#4e79a7", "immobilization": "#f28e2b", "contact": "#e15759", "detach": "#76b7b2",
                "post_grasp": "#59a14f", "transition": "#b07aa1", "": "#d9d9d9"}
TASK_COLORS = ["#8dd3c7", "#fdb462", "#bebada", "#fb8072", "#80b1d3", "#b3de69", "#fccde5", "#bc80bd", "#ccebc5", "#ffed6f"]
BUNDLE_OFFSETS = (-4, -2, 0, 2, 4)


@dataclass
class ReportFigure:
    id: str
    title: str
    section: str
    caption: str
    png: bytes
    svg: bytes
    alt: str = ""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 8, "axes.titlesize": 9, "axes.labelsize": 8, "legend.fontsize": 7,
                         "svg.fonttype": "none", "svg.hashsalt": "eventsae", "axes.spines.top": False,
                         "axes.spines.right": False})
    return plt


def _render(fig, fid: str, title: str, section: str, caption: str, alt: str = "") -> ReportFigure:
    plt = _plt()
    png, svg = io.BytesIO(), io.BytesIO()
    fig.savefig(png, format="png", dpi=130, bbox_inches="tight", metadata={"Software": None})
    fig.savefig(svg, format="svg", bbox_inches="tight", metadata={"Date": None})
    plt.close(fig)
    return ReportFigure(fid, title, section, caption, png.getvalue(), svg.getvalue(), alt or title)


def _short(text: str, n: int) -> str:
    text = str(text)
    return text if len(text) <= n else text[: n - 1] + "…"


def _task_short(task: str) -> str:
    return str(task).removesuffix("-v3")


# ---------------------------------------------------------------------------------------
# Events and rankings


def heatmap_figure(sub: SubRun, site: str) -> ReportFigure | None:
    df = sub.heatmap(site)
    if df is None or not len(df):
        return None
    fcols = [c for c in df.columns if c.startswith("f") and c[1:].isdigit()]
    if not fcols:
        return None
    df = df.copy()
    # object first: an all-missing column reads back as float64, which a str fill value would not fit
    df["phase"] = df["phase"].astype(object).fillna("").astype(str) if "phase" in df else ""
    df["phrase"] = df["phrase"].astype(object).fillna("").astype(str) if "phrase" in df else ""
    df["task"] = df["task"].astype(str)
    phase_rank = {p: i for i, p in enumerate(PHASES)}
    df["_p"] = df["phase"].map(phase_rank).fillna(len(PHASES))  # pyright: ignore[reportArgumentType]
    df = df.sort_values(["task", "_p", "cluster"], kind="stable").reset_index(drop=True)
    max_rows = 60
    if len(df) > max_rows:  # keep the rows with the strongest scores, in the same order
        keep = np.sort(np.argsort(-df[fcols].to_numpy().max(axis=1), kind="stable")[:max_rows])
        df = df.iloc[keep].reset_index(drop=True)
    A = df[fcols].to_numpy(dtype=float)
    plt = _plt()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    n_rows, n_cols = A.shape
    tasks = list(dict.fromkeys(df["task"]))
    tcolor = {t: TASK_COLORS[i % len(TASK_COLORS)] for i, t in enumerate(tasks)}
    h = max(2.6, 0.17 * n_rows + 1.6)
    w = max(6.0, 0.2 * n_cols + 4.2)
    fig = plt.figure(figsize=(w, h))
    gs = fig.add_gridspec(1, 5, width_ratios=[0.3, 0.3, max(n_cols, 1) * 0.6, 0.25, 0.35], wspace=0.05)
    ax_t, ax_p, ax = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[0, 2])
    ax_c = fig.add_subplot(gs[0, 4])
    task_idx = np.array([tasks.index(t) for t in df["task"]])[:, None]
    ax_t.imshow(task_idx, aspect="auto", cmap=ListedColormap([tcolor[t] for t in tasks]), vmin=-0.5, vmax=len(tasks) - 0.5,
                interpolation="nearest")
    phases_present = list(dict.fromkeys(df["phase"]))
    ph_idx = np.array([phases_present.index(p) for p in df["phase"]])[:, None]
    ax_p.imshow(ph_idx, aspect="auto", cmap=ListedColormap([PHASE_COLORS.get(p, "#d9d9d9") for p in phases_present]),
                vmin=-0.5, vmax=len(phases_present) - 0.5, interpolation="nearest")
    vmax = float(np.nanmax(A)) if np.isfinite(A).any() and np.nanmax(A) > 0 else 1.0
    im = ax.imshow(A, aspect="auto", cmap="magma_r", vmin=0, vmax=vmax, interpolation="nearest")
    labels = [_short(p if p else f"cluster {c}", 42) for p, c in zip(df["phrase"], df["cluster"])]
    for a in (ax_t, ax_p):
        a.set_xticks([])
        a.set_yticks([])
        for s in a.spines.values():
            s.set_visible(False)
    ax_t.set_yticks(range(n_rows))
    ax_t.set_yticklabels(labels, fontsize=6.5)
    ax_t.tick_params(length=0)
    ax_t.set_xlabel("task", rotation=90, labelpad=2)
    ax_p.set_xlabel("phase", rotation=90, labelpad=2)
    ax.set_yticks([])
    ax.set_xticks(range(n_cols))
    ax.set_xticklabels(fcols, rotation=90, fontsize=6.5)
    ax.set_xlabel("SAE feature (top by event-aligned score)")
    ax.tick_params(length=0)
    fig.colorbar(im, cax=ax_c, label="event-aligned score A[r, f]")
    handles = [Patch(color=tcolor[t], label=_task_short(t)) for t in tasks]
    handles += [Patch(color=PHASE_COLORS.get(p, "#d9d9d9"), label=p or "unlabelled") for p in phases_present]
    ax.set_title(f"{sub.label} · {site}", pad=6)
    fig.legend(handles=handles, loc="lower center", ncol=min(8, len(handles)), frameon=False, bbox_to_anchor=(0.5, 0.97))
    return _render(fig, f"heatmap-{sub.label}", f"Event-feature heatmap: {sub.label}", "heatmaps",
                   f"Rows: recurring event clusters of {sub.label} (label phrase), grouped by task and phase (side strips); "
                   f"columns: the top features at {site} by event-aligned score; cell: A[r, f].")


def _keyframe_positions(sub: SubRun) -> pd.DataFrame | None:
    cl = sub.clusters
    if cl is None or not len(cl):
        return None
    if not {"ee_x", "ee_y", "ee_z"} <= set(cl.columns):
        kf = sub.keyframes
        if kf is None:
            return None
        cl = cl.merge(kf[["episode", "t", "ee_x", "ee_y", "ee_z"]], on=["episode", "t"], how="left")
    return cl.dropna(subset=["ee_x", "ee_y", "ee_z"])


def cluster_space_figure(sub: SubRun) -> ReportFigure | None:
    ev = _keyframe_positions(sub)
    if ev is None or not len(ev):
        return None
    plt = _plt()
    tasks = list(dict.fromkeys(ev["task"].astype(str)))
    n = len(tasks)
    ncols = min(3, n)
    nrows = int(np.ceil(n / ncols))
    fig = plt.figure(figsize=(3.3 * ncols, 3.0 * nrows))
    cmap = plt.get_cmap("tab10")
    for i, task in enumerate(tasks):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        e = cast(pd.DataFrame, ev[ev["task"].astype(str) == task])
        rec = cast(pd.DataFrame, e[e["recurring"].astype(bool)])
        other = cast(pd.DataFrame, e[~e["recurring"].astype(bool)])
        if len(other):
            ax.scatter(other["ee_x"], other["ee_y"], other["ee_z"], s=5, c="#bbbbbb", marker="x", linewidths=0.6,  # pyright: ignore[reportArgumentType]
                       label="not recurring")
        for j, (cid, g) in enumerate(rec.groupby("cluster", sort=True)):
            lab = sub.label_of(cid)
            name = lab.get("phase") or f"cluster {cid}"
            ax.scatter(g["ee_x"], g["ee_y"], g["ee_z"], s=10, color=cmap(j % 10), depthshade=False,  # pyright: ignore[reportArgumentType]
                       label=_short(f"{cid}: {name}", 28))
        ax.set_title(_task_short(task), pad=0)
        ax.set_xlabel("x", labelpad=-8)
        ax.set_ylabel("y", labelpad=-8)
        ax.set_zlabel("z", labelpad=-8)
        ax.tick_params(labelsize=5, pad=-2)
        ax.view_init(elev=25, azim=-60)
        if len(rec["cluster"].unique()) <= 8:
            ax.legend(loc="upper left", fontsize=5, frameon=False, bbox_to_anchor=(-0.05, 1.02))
    fig.suptitle(f"{sub.label}: keyframes in end-effector space (colour = task-local event cluster)")
    fig.subplots_adjust(wspace=0.05, hspace=0.15)
    return _render(fig, f"cluster-space-{sub.label}", f"Event clusters in end-effector space: {sub.label}", "events",
                   "AWE keyframes of every rollout at their end-effector position (m); each colour is one recurring "
                   "task-local event cluster, grey crosses are keyframes of clusters that do not recur.")


def _representative_events(sub: SubRun, max_rows: int) -> pd.DataFrame | None:
    cl = sub.clusters
    if cl is None or not len(cl):
        return None
    rec = cast(pd.DataFrame, cl[cl["recurring"].astype(bool)])
    if not len(rec):
        return None
    cov = None
    ct = sub.cluster_table
    if ct is not None and "coverage" in ct.columns:
        cov = {(str(t), str(c)): float(v) for t, c, v in ct[["task", "cluster", "coverage"]].itertuples(index=False)}
    n_eps = cl.groupby("task")["episode"].nunique()
    rows = []
    for (task, cid), g in rec.groupby(["task", "cluster"], sort=True):  # pyright: ignore[reportGeneralTypeIssues]
        coverage = cov.get((str(task), str(cid))) if cov else g["episode"].nunique() / max(int(n_eps.get(task, 1)), 1)  # pyright: ignore[reportArgumentType]
        med = g["t"].median()
        pick = g.iloc[int(np.argmin(np.abs(g["t"].to_numpy() - med)))]
        rows.append({"task": str(task), "cluster": cid, "coverage": coverage, "episode": int(pick["episode"]), "t": int(pick["t"]),
                     "n_events": len(g)})
    df = pd.DataFrame(rows).sort_values(["coverage", "n_events"], ascending=False, kind="stable")
    # round-robin over tasks so that every task shows up before any shows twice
    df["_k"] = df.groupby("task").cumcount()
    return df.sort_values(["_k", "task"], kind="stable").head(max_rows).drop(columns="_k").reset_index(drop=True)


def bundles_figure(sub: SubRun, max_rows: int = 6) -> ReportFigure | None:
    reps = _representative_events(sub, max_rows)
    if reps is None or not len(reps) or sub.episodes is None:
        return None
    plt = _plt()
    n = len(reps)
    fig, axes = plt.subplots(n, len(BUNDLE_OFFSETS), figsize=(6.4, 1.55 * n + 0.3), squeeze=False)
    for i, r in reps.iterrows():
        frames = sub.frames(r["episode"])  # pyright: ignore[reportArgumentType]
        T = len(frames)
        lab = sub.label_of(r["cluster"])
        phrase, phase = lab.get("phrase", ""), lab.get("phase", "")
        for j, off in enumerate(BUNDLE_OFFSETS):
            ax = axes[i, j]  # pyright: ignore[reportArgumentType, reportCallIssue]
            t = int(np.clip(r["t"] + off, 0, T - 1))
            ax.imshow(frames[t], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_xlabel(f"t{off:+d}" if off else "keyframe", fontsize=6, labelpad=1)
            if off == 0:
                for s in ax.spines.values():
                    s.set_edgecolor(PHASE_COLORS.get(phase, "#444444"))
                    s.set_linewidth(2)
        cid = str(r["cluster"])
        name = cid if str(r["task"]) in cid else f"{_task_short(r['task'])} · {cid}"  # pyright: ignore[reportArgumentType]
        head = f"{name}: {phrase or 'no label'}" + (f"  [{phase}]" if phase else "")
        sub_head = f"coverage {100 * r['coverage']:.0f}% of the task's episodes · shown: episode {r['episode']}, t = {r['t']}"
        axes[i, 0].set_title(_short(head, 95) + "\n" + sub_head, loc="left", fontsize=7, x=0, linespacing=1.4)  # pyright: ignore[reportArgumentType, reportCallIssue]
    fig.subplots_adjust(hspace=0.75, wspace=0.05)
    return _render(fig, f"bundles-{sub.label}", f"Keyframe bundles of recurring clusters: {sub.label}", "events",
                   "One keyframe bundle per recurring cluster: frames at offsets −4, −2, 0, +2, +4 around the keyframe "
                   "(clamped at the episode ends), with the cluster's label phrase, phase and episode coverage.")


# ---------------------------------------------------------------------------------------
# Closed-loop experiments


def _panels(n: int, w: float = 3.6, h: float = 2.8):
    plt = _plt()
    fig, axes = plt.subplots(1, n, figsize=(w * n, h), squeeze=False)
    return fig, axes[0]


MONITOR_EPISODES = 8  # served episodes drawn per panel at most (the first ones logged)
LINE_COLORS = ["#4e79a7", "#f28e2b", "#59a14f", "#b07aa1", "#76b7b2", "#edc948", "#9c755f", "#bab0ac"]


def monitor_scores_figure(run: RunData) -> ReportFigure | None:
    """A served run's failure score over the steps of its logged episodes, with the monitor's threshold."""
    items = [(sub, got) for sub in run.subruns if (got := sub.served_monitor) is not None]
    if not items:
        return None
    fig, axes = _panels(len(items), w=4.4)
    for ax, (sub, got) in zip(axes, items):
        steps = got["steps"]
        episodes = sorted(int(e) for e in steps["episode"].unique())
        for k, e in enumerate(episodes[:MONITOR_EPISODES]):
            g = steps[steps["episode"] == e].sort_values("t")
            above = g["score"] > got["threshold"]
            ok = "success" in g.columns and bool(g["success"].any())
            color = LINE_COLORS[k % len(LINE_COLORS)]
            ax.plot(g["t"], g["score"], lw=1, color=color, label=f"episode {e}" + (" (success)" if ok else ""))
            ax.scatter(g["t"][above], g["score"][above], s=8, color=color, zorder=3)
        ax.axhline(got["threshold"], color="#c0392b", ls="--", lw=1, label="threshold")
        ax.set_xlabel("step t")
        ax.set_ylabel("failure score (log-odds)")
        shown = f"{min(len(episodes), MONITOR_EPISODES)} of {len(episodes)} episodes"
        ax.set_title(f"{sub.label} · {shown}")
        ax.grid(alpha=0.25)
        ax.legend(frameon=False)
    fig.tight_layout()
    return _render(fig, "monitor-scores", "Failure monitor score over the served steps", "monitor",
                   "The failure monitor's score (eventsae serve --monitor) at every executed step of the logged episodes "
                   "(rollouts/, each step carrying its request's score), dots where it is above the threshold (dashed: "
                   "the monitor fires; what it then does is --monitor-action: "
                   + ", ".join(sorted({str(got.get("action")) for _, got in items})) + ").")


def alpha_sweep_figure(run: RunData) -> ReportFigure | None:
    items = []
    for sub in run.subruns:
        df = sub.table("alpha_sweep", "alpha_sweep")
        if df is not None and len(df):
            items.append((sub, df, (sub.plan("alpha_sweep") or {}).get("meta", {}).get("site", "")))
    if not items:
        return None
    fig, axes = _panels(len(items))
    for ax, (sub, df, site) in zip(axes, items):
        span = float(df["alpha"].max() - df["alpha"].min()) or 1.0
        for j, name in enumerate(RANKING_ORDER):
            g = df[df["ranking"] == name].sort_values("alpha")
            if not len(g):
                continue
            c = RANKING_COLORS[name]
            x = g["alpha"] + (j - 1.5) * 0.006 * span  # a small dodge so that coinciding lines stay visible
            ax.plot(x, 100 * g["delta_sr"], marker="o", ms=3, color=c, label=RANKING_TITLES[name])
            ax.fill_between(x, 100 * g["delta_sr_lo"], 100 * g["delta_sr_hi"], color=c, alpha=0.12, lw=0)
        ax.axhline(0, color="#444444", lw=0.7)
        ax.set_xlabel("α (0 = zero-out, 1 = identity)")
        ax.set_ylabel("ΔSR (pp), 95% interval")
        ax.set_title(f"{sub.label} · {site}")
        ax.grid(alpha=0.25)
    axes[0].legend(frameon=False)
    fig.tight_layout()
    return _render(fig, "alpha-sweep", "Dose-response: ΔSR against α", "alpha",
                   "Soft suppression z'_i = α z_i of each ranking's top-K features, one at a time; lines are the mean ΔSR "
                   "over the K features, bands their paired 95% interval.")


def topk_bars_figure(run: RunData) -> ReportFigure | None:
    items = []
    for sub in run.subruns:
        df = sub.table("zero_out", "zero_out_per_feature")
        if df is not None and len(df):
            items.append((sub, df, (sub.plan("zero_out") or {}).get("meta", {}).get("site", "")))
    if not items:
        return None
    fig, axes = _panels(len(items), w=4.0)
    for ax, (sub, df, site) in zip(axes, items):
        names = [r for r in RANKING_ORDER if r in set(df["ranking"])]
        K = int(df["rank"].max())
        width = 0.8 / max(len(names), 1)
        for j, name in enumerate(names):
            g = df[df["ranking"] == name].sort_values("rank")
            x = g["rank"].to_numpy() + (j - (len(names) - 1) / 2) * width
            y = 100 * g["delta_sr"].to_numpy()
            err = np.vstack([y - 100 * g["delta_sr_lo"].to_numpy(), 100 * g["delta_sr_hi"].to_numpy() - y])
            ax.bar(x, y, width=width * 0.95, color=RANKING_COLORS[name], label=RANKING_TITLES[name])
            ax.scatter(x, y, marker="_", s=40, color=RANKING_COLORS[name], zorder=3)  # keeps ΔSR = 0 bars visible
            ax.errorbar(x, y, yerr=np.clip(err, 0, None), fmt="none", ecolor="#222222", elinewidth=0.7, capsize=1.5)
        ax.axhline(0, color="#444444", lw=0.7)
        ax.set_xticks(range(1, K + 1))
        ax.set_xticklabels([f"top-{k}" for k in range(1, K + 1)])
        ax.set_ylabel("ΔSR under zero-out (pp)")
        ax.set_title(f"{sub.label} · {site}")
        ax.grid(axis="y", alpha=0.25)
    axes[0].legend(frameon=False, fontsize=6.5)
    fig.tight_layout()
    return _render(fig, "topk-bars", "Per-feature ΔSR of the top-K features", "topk",
                   "ΔSR of zeroing each of a ranking's top-K features alone, with paired 95% intervals over the shared "
                   "episode seeds.")


def ranking_color(name: str) -> str:
    """A ranking's colour; a control row (``<control>:<ranking>``) takes the colour of its informed ranking."""
    ctl = split_control(name)
    return RANKING_COLORS.get(ctl[1] if ctl else name, "#444444")


# marker and whether it is filled, per kind of row of the ΔSR-against-size figure
SIZE_MARKERS = {"ranking": ("o", True), "matched_random": ("s", False), "random_direction": ("^", False),
                "random_alive": ("D", True), "dropout": ("P", True), "dropout_control": ("X", False)}


def _size_points(sub: SubRun) -> tuple[str, list[dict]]:
    """(zero-out site, points): one per zero-out summary row and per joint-dropout row at that site with an edit
    size; each with label, x (rel_update), y/lo/hi (ΔSR in pp), colour and kind."""
    site = str((sub.plan("zero_out") or {}).get("meta", {}).get("site", ""))
    pts = []
    zo = sub.table("zero_out", "zero_out_summary")
    for r in (zo.to_dict("records") if zo is not None else []):
        ctl = split_control(r["ranking"])
        kind = ctl[0] if ctl else ("random_alive" if r["ranking"] == "random_alive" else "ranking")
        pts.append({"label": RANKING_TITLES.get(r["ranking"], r["ranking"]), "color": ranking_color(r["ranking"]),
                    "kind": kind, **r})
    jd = sub.table("joint_dropout", "joint_dropout")
    for r in (jd.to_dict("records") if jd is not None else []):
        if str(r["site"]) != site:
            continue
        control = r.get("intervention") == "random_direction"
        pts.append({"label": f"{'Random direction' if control else 'Joint dropout'} (N = {int(r['n_features'])})",
                    "color": "#222222", "kind": "dropout_control" if control else "dropout", **r})
    keep = [p for p in pts if np.isfinite(float(p.get("rel_update", np.nan))) and np.isfinite(float(p["delta_sr"]))]
    return site, keep


def delta_vs_size_figure(run: RunData) -> ReportFigure | None:
    items = [(sub, *_size_points(sub)) for sub in run.subruns]
    items = [it for it in items if it[2]]
    if not items:
        return None
    fig, axes = _panels(len(items), w=5.2, h=3.2)
    for ax, (sub, site, pts) in zip(axes, items):
        for p in pts:
            marker, filled = SIZE_MARKERS[p["kind"]]
            y = 100 * float(p["delta_sr"])
            err = np.clip([[y - 100 * float(p["delta_sr_lo"])], [100 * float(p["delta_sr_hi"]) - y]], 0, None)
            ax.errorbar([float(p["rel_update"])], [y], yerr=err, fmt=marker, ms=5, color=p["color"],
                        mfc=p["color"] if filled else "white", elinewidth=0.8, capsize=2, label=p["label"])
            if p["kind"] in ("dropout", "dropout_control"):  # several draws share the marker: name their N
                ax.annotate(f"N={int(p['n_features'])}", (float(p["rel_update"]), y), xytext=(4, 3),
                            textcoords="offset points", fontsize=5.5, color=p["color"])
        ax.axhline(0, color="#444444", lw=0.7)
        ax.set_xlabel("edit size ‖Δx‖/‖x‖ (mean over the edited token rows)")
        ax.set_ylabel("ΔSR (pp), paired 95% interval")
        ax.set_title(f"{sub.label} · {site}")
        ax.grid(alpha=0.25)
        ax.legend(frameon=False, fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return _render(fig, "delta-vs-size", "ΔSR against edit size", "zero-out",
                   "Each zero-out ranking and control (filled circles: the rankings' top-K zeroed one at a time; hollow "
                   "squares: alive features matched to a ranking's top-K in code mass and firing rate; hollow triangles: "
                   "the ranking's own edits at their own size in a random direction; grey diamond: random-alive) and "
                   "the joint-dropout draws at the same site (black; hollow cross: the dose's random-direction control), "
                   "at their mean relative edit size over the token rows they act on, with paired 95% intervals of ΔSR. "
                   "An edit that matters beyond its size lies below its same-size control.")


def hook_sites_figure(run: RunData) -> ReportFigure | None:
    items = []
    for sub in run.subruns:
        per = sub.table("hook_sites", "hook_sites_per_rank")
        summ = sub.table("hook_sites", "hook_sites")
        if per is not None and len(per) and summ is not None and len(summ):
            items.append((sub, per, summ))
    if not items:
        return None
    fig, axes = _panels(len(items))
    for ax, (sub, per, summ) in zip(axes, items):
        for site, g in per.groupby("site", sort=False):
            y = 100 * g["sr"]
            ax.errorbar(g["rank"], y, yerr=[y - 100 * g["sr_lo"], 100 * g["sr_hi"] - y], marker="o", ms=3, capsize=2,
                        label=site.split(".")[-1])
        ax.axhline(100 * summ["baseline_sr"].iloc[0], color="#666666", ls="--", lw=0.9, label="no intervention")
        ax.set_xlabel("event-aligned rank")
        ax.set_ylabel("SR under zero-out (%)")
        ax.set_title(sub.label)
        ax.legend(frameon=False)
    fig.tight_layout()
    return _render(fig, "hook-sites", "Hook-site comparison", "hook_sites",
                   "Zero-out SR of each hook site's own top event-aligned features (95% Wilson intervals); dashed: "
                   "no intervention.")


def paired_frames_figure(sub: SubRun, n_frames: int = 6) -> ReportFigure | None:
    items = sub.gallery()
    if not items:
        return None
    plt = _plt()
    n_rows = 2 * len(items)
    fig, axes = plt.subplots(n_rows, n_frames, figsize=(1.15 * n_frames + 0.2, 1.35 * n_rows + 0.3), squeeze=False)
    for i, it in enumerate(items):
        for k, (kind, frames, steps) in enumerate((("baseline", it["baseline_frames"], it["baseline_steps"]),
                                                   ("intervention", it["intervention_frames"], it["intervention_steps"]))):
            row = 2 * i + k
            for j in range(n_frames):
                ax = axes[row, j]
                ax.set_xticks([])
                ax.set_yticks([])
                if j < len(frames):
                    ax.imshow(frames[j], interpolation="nearest")
                    ax.set_xlabel(f"t = {int(steps[j])}", fontsize=6, labelpad=1)
                else:
                    ax.axis("off")
            ok = it[f"{kind}_success"]
            outcome = f"success at step {it[f'{kind}_length']}" if ok else f"failed ({it[f'{kind}_length']} steps)"
            if kind == "baseline":
                head = f"{_task_short(it['task'])} (seed {it['seed']}) · baseline: {outcome}"
            else:
                head = (f"zero-out f{it['feature']} ({RANKING_TITLES.get(it.get('ranking', ''), it.get('ranking', ''))} "
                        f"#{it.get('rank', '?')}, ΔSR {100 * it.get('delta_sr', np.nan):+.0f} pp): {outcome}")
            axes[row, 0].set_title(_short(head, 100), loc="left", fontsize=7, x=0,
                                   color="#1b5e20" if ok else "#b71c1c")
    fig.subplots_adjust(hspace=0.6, wspace=0.05)
    return _render(fig, f"paired-frames-{sub.label}", f"Paired baseline / zero-out rollouts: {sub.label}", "gallery",
                   "For the features whose zero-out lowered SR most: the same episode (task, seed, variation) without and "
                   "with the feature zeroed, frames evenly spaced over each rollout.")


def paired_frames_figures(run: RunData) -> list[ReportFigure]:
    """The gallery section's figures: each sub-run's paired rollouts."""
    return [f for f in (paired_frames_figure(sub) for sub in run.subruns) if f]


def gallery_notes(run: RunData) -> str:
    """Why sub-runs without paired rollouts have none, where their gallery says (its ``note``)."""
    from eventsae import rundir

    notes = []
    for sub in run.subruns:
        path = sub.experiment_dir("gallery") / GALLERY_FILE
        if not sub.gallery() and path.exists() and (note := rundir.read_json(path).get("note")):
            notes.append(f"{sub.label}: {note}")
    return "; ".join(notes)


__all__ = ["ReportFigure", "paired_frames_figures", "gallery_notes", "heatmap_figure", "cluster_space_figure", "bundles_figure", "alpha_sweep_figure",
           "topk_bars_figure", "hook_sites_figure", "paired_frames_figure", "delta_vs_size_figure", "ranking_color",
           "monitor_scores_figure"]
