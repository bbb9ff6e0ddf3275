"""The paper's event statistics (tab:event-stats) and the cluster-space figure (fig:cluster-space)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import cast

import numpy as np
import pandas as pd

from eventsae.layout import RunLayout

STATS_COLUMNS = ("source", "suite", "episodes", "keyframes", "keyframes_per_rollout", "waypoints_per_rollout",
                 "paper_keyframes_per_rollout",
                 "clusters", "recurring", "endpoints_excluded", "terminal_events", "terminal_clusters",
                 "recurring_near_end")
BY_TASK_COLUMNS = ("task", "episodes", "keyframes", "keyframes_per_rollout", "clusters", "recurring", "terminal_events",
                   "terminal_clusters", "recurring_near_end")
PAPER_KEYFRAMES_PER_ROLLOUT = "3.9-6.9"  # tab:event-stats of the paper, over its policies and suites
NEAR_END_STEPS = 5  # the paper's scoring window radius w: a window of an event this close to the end runs past it


def terminal_mask(events: pd.DataFrame) -> np.ndarray:
    """bool [events]: the events at their episode's last step (t = T - 1)."""
    if not len(events):
        return np.zeros(0, dtype=bool)
    return np.asarray(events["t"], dtype=np.int64) == np.asarray(events["T"], dtype=np.int64) - 1


def _recurring(events: pd.DataFrame) -> np.ndarray:
    return np.asarray(events["recurring"], dtype=bool) if len(events) else np.zeros(0, dtype=bool)


def terminal_clusters(events: pd.DataFrame) -> int:
    """Recurring clusters of which at least half the events are at their episode's last step."""
    rec = _recurring(events)
    if not rec.any():
        return 0
    term = terminal_mask(events)[rec]
    _, inv = np.unique(np.asarray(events["cluster"], dtype=str)[rec], return_inverse=True)
    share = np.bincount(inv, weights=term.astype(np.float64)) / np.bincount(inv)
    return int((share >= 0.5).sum())


def near_end_fraction(events: pd.DataFrame, steps: int = NEAR_END_STEPS) -> float:
    """The fraction of recurring events within ``steps`` of their episode's end (t + steps > T - 1; NaN if none)."""
    rec = _recurring(events)
    if not rec.any():
        return float("nan")
    t = np.asarray(events["t"], dtype=np.int64)[rec]
    T = np.asarray(events["T"], dtype=np.int64)[rec]
    return float(np.mean(t + steps > T - 1))


def run_source(run_dir: Path) -> tuple[str, str]:
    """(source policy, suite) of a run: ``<run>/rollouts/config.json`` -> config.policy_name /
    config.policy and config.suite, falling back to the run folder's name and "default"."""
    run_dir = Path(run_dir)
    source, suite = run_dir.resolve().name, "default"
    path = RunLayout(run_dir).rollouts_config
    if path.exists():
        try:
            cfg = json.loads(path.read_text()).get("config", {})
        except (json.JSONDecodeError, AttributeError):
            cfg = {}
        pol = cfg.get("policy_name") or cfg.get("policy")
        if isinstance(pol, dict):
            pol = pol.get("name") or pol.get("kind")
        if pol:
            source = Path(str(pol)).name if "/" in str(pol) else str(pol)
        if cfg.get("suite"):
            suite = str(cfg["suite"])
    return source, suite


def event_stats(events: pd.DataFrame, clusters: pd.DataFrame, n_episodes: int, source: str, suite: str, *,
                endpoints_excluded: int = 0) -> pd.DataFrame:
    """One row of tab:event-stats.

    ``keyframes``: the keyframe events that were clustered, per rollout beside the paper's range
    (``paper_keyframes_per_rollout``); ``waypoints_per_rollout``: every AWE waypoint per rollout, the forced last
    step included, which is what the paper counts (it treats AWE's waypoints as the keyframes); ``n_episodes`` counts
    every rollout, also those without an event.
    ``endpoints_excluded``: episode last steps left out before clustering. ``terminal_events``: events at their
    episode's last step (0 unless they were kept); ``terminal_clusters``: recurring clusters made mostly of those;
    ``recurring_near_end``: the fraction of recurring events within :data:`NEAR_END_STEPS` of the end.
    """
    return pd.DataFrame([{
        "source": source, "suite": suite, "episodes": int(n_episodes), "keyframes": int(len(events)),
        "keyframes_per_rollout": float(len(events) / max(n_episodes, 1)),
        "waypoints_per_rollout": float((len(events) + endpoints_excluded) / max(n_episodes, 1)),
        "paper_keyframes_per_rollout": PAPER_KEYFRAMES_PER_ROLLOUT,
        "clusters": int(len(clusters)), "recurring": int(clusters["recurring"].sum()) if len(clusters) else 0,  # pyright: ignore[reportArgumentType]
        "endpoints_excluded": int(endpoints_excluded), "terminal_events": int(terminal_mask(events).sum()),
        "terminal_clusters": terminal_clusters(events), "recurring_near_end": near_end_fraction(events),
    }], columns=list(STATS_COLUMNS))


def event_stats_by_task(events: pd.DataFrame, clusters: pd.DataFrame, episodes_per_task: dict[str, int]) -> pd.DataFrame:
    """One row per task: the columns of :func:`event_stats` that are defined per task."""
    rows = []
    for task in sorted(episodes_per_task):
        n = episodes_per_task[task]
        c = cast(pd.DataFrame, clusters[clusters["task"] == task]) if len(clusters) else clusters
        ev = cast(pd.DataFrame, events[events["task"].to_numpy() == task])
        rows.append({"task": task, "episodes": n, "keyframes": len(ev), "keyframes_per_rollout": len(ev) / max(n, 1),
                     "clusters": int(len(c)), "recurring": int(c["recurring"].sum()) if len(c) else 0,  # pyright: ignore[reportArgumentType]
                     "terminal_events": int(terminal_mask(ev).sum()), "terminal_clusters": terminal_clusters(ev),
                     "recurring_near_end": near_end_fraction(ev)})
    return pd.DataFrame(rows, columns=list(BY_TASK_COLUMNS))


def combine_event_stats(run_dirs: list[Path]) -> pd.DataFrame:
    """tab:event-stats over several runs (one policy each): their event_stats.csv rows stacked."""
    frames = []
    for r in run_dirs:
        path = RunLayout(r).event_stats
        if not path.exists():
            raise FileNotFoundError(f"{path} does not exist; run `eventsae events --run {r}` first")
        frames.append(pd.read_csv(path))
    return pd.concat(frames, ignore_index=True)


def cluster_space_figure(events: pd.DataFrame, steps: pd.DataFrame | None, path: Path, *, max_paths: int = 8, dpi: int = 120) -> Path:
    """fig:cluster-space: keyframes in end-effector position space, one 3-D panel per task,
    one colour per recurring cluster (non-recurring ones as grey crosses), with a few
    episodes' paths faintly behind. Written as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eventsae.io import atomic_write_bytes

    tasks = sorted(events["task"].unique())
    ncol = min(3, max(1, len(tasks)))
    nrow = int(np.ceil(len(tasks) / ncol))
    fig = plt.figure(figsize=(4.2 * ncol, 3.8 * nrow))
    cmap = plt.get_cmap("tab20")
    for n, task in enumerate(tasks):
        ax = fig.add_subplot(nrow, ncol, n + 1, projection="3d")
        ev = cast(pd.DataFrame, events[events["task"] == task])
        if steps is not None:
            for e in ev["episode"].unique()[:max_paths]:
                s = steps[steps["episode"] == e]
                ax.plot(s["ee_x"], s["ee_y"], s["ee_z"], color="0.8", lw=0.6, zorder=0)
        rec = cast(pd.DataFrame, ev[ev["recurring"]])
        for i, (cid, g) in enumerate(rec.groupby("cluster", sort=True)):
            ax.scatter(g["ee_x"], g["ee_y"], g["ee_z"], s=14, color=cmap(i % 20), label=cid.split("/")[-1], depthshade=False)  # pyright: ignore[reportArgumentType, reportAttributeAccessIssue]
        other = cast(pd.DataFrame, ev[~ev["recurring"]])
        if len(other):
            ax.scatter(other["ee_x"], other["ee_y"], other["ee_z"], s=10, marker="x", color="0.5", label="non-recurring", depthshade=False)  # pyright: ignore[reportArgumentType]
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("x", fontsize=7)
        ax.set_ylabel("y", fontsize=7)
        ax.set_zlabel("z", fontsize=7)
        ax.tick_params(labelsize=6)
        if ev["cluster"].nunique() <= 12:  # pyright: ignore[reportGeneralTypeIssues]
            ax.legend(fontsize=5, loc="upper left", ncol=2)
    fig.suptitle("Keyframe event clusters in end-effector position space", fontsize=10)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(Path(path).with_suffix(".png"), buf.getvalue())
    return Path(path).with_suffix(".png")
