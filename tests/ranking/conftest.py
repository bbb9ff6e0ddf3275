from pathlib import Path

import pandas as pd
import pytest

from eventsae.io import atomic_write_json


def write_events(run: Path, events: pd.DataFrame, labels: dict | None = None) -> None:
    """Write <run>/events/{clusters,cluster_table}.parquet and labels.json as the events stage does."""
    root = Path(run) / "events"
    root.mkdir(parents=True, exist_ok=True)
    ev = events.copy()
    if "rank" not in ev.columns:
        ev["rank"] = ev.groupby("episode").cumcount()
    ev.to_parquet(root / "clusters.parquet", index=False)
    n_eps_task = ev.groupby("task")["episode"].nunique()
    table = ev.groupby(["cluster", "task"]).agg(n_events=("t", "size"), n_episodes=("episode", "nunique"),
                                                recurring=("recurring", "first")).reset_index()
    table["coverage"] = table["n_episodes"] / table["task"].map(n_eps_task)
    table.to_parquet(root / "cluster_table.parquet", index=False)
    atomic_write_json(root / "labels.json", labels or {})


@pytest.fixture
def events_writer():
    return write_events
