"""Where one feature ranks per phase, recomputed from a finished rankings folder (nothing is written).

    python scripts/phase_rank_of.py RUN SITE FEATURE [--k K]

Reads ``<run>/rankings/<site>/`` (scores.npz, clusters.parquet with its phase column, rankings.json) and prints the
feature's suite-level event-aligned rank and, per phase (``eventsae.ranking.phases``), the phase's clusters, top-K,
the feature's R_event^p and rank, and the top-K's overlap with the suite-level event-aligned and task-mean top-K.
Works on folders written before the rank stage wrote the phase rankings.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from eventsae.layout import CLUSTERS_FILE, RANKINGS_FILE, SCORES_FILE, RunLayout
from eventsae.ranking.phases import phase_rankings
from eventsae.ranking.stability import top_k


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("site")
    ap.add_argument("feature", type=int)
    ap.add_argument("--k", type=int, default=None, help="top-K (default: the folder's)")
    args = ap.parse_args()
    d = RunLayout(args.run).rankings(args.site)
    ranks = json.loads((d / RANKINGS_FILE).read_text())
    k = args.k or int(ranks["k"])
    with np.load(d / SCORES_FILE) as s:
        A, alive = s["A"], s["alive"]
    clusters = pd.read_parquet(d / CLUSTERS_FILE)
    doc, table = phase_rankings(A, alive, clusters, ranks, k)
    f = args.feature

    def rank_of(score: np.ndarray) -> int:
        return top_k(score, alive, int(alive.sum())).index(f) + 1

    print(f"{args.run} {args.site}: {len(clusters)} clusters, f{f} R_event {table.loc[f, 'R_event']:.2f}, "
          f"event-aligned rank {rank_of(table['R_event'].to_numpy())}, suite top-{k} {ranks['event_aligned'][:k]}")
    if doc["skipped"]:
        print(f"  no phase ranked: {doc['skipped']}")
    for p in doc["order"]:
        ph = doc["phases"][p]
        overlap = ", ".join(f"{n} {v:.0f}%" for n, v in ph["overlap"].items())
        print(f"  {p}: {ph['n_clusters']} clusters, top-{k} {ph['top_k']}, f{f} R^p {table.loc[f, 'R_event_' + p]:.2f} "
              f"rank {rank_of(table['R_event_' + p].to_numpy())}; overlap {overlap}")


if __name__ == "__main__":
    main()
