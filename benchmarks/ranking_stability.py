"""Split-half top-K agreement of every ranking of a run, computed from its codes and events as the rank stage does.

The rank stage writes ``rankings/<site>/stability.csv`` itself; this script recomputes it for a run whose
rankings were written before the stage did (or with other split counts), and prints one Markdown table:

    python benchmarks/ranking_stability.py RUN [--splits 20] [--write]

``--write`` also stores each table as the rank stage would (``rankings/<site>/stability.csv``), so that
``eventsae report --run RUN`` shows it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from eventsae.io import atomic_write_text
from eventsae.layout import STABILITY_FILE, RunLayout
from eventsae.ranking.codes import AggregationConfig, CodesStore
from eventsae.ranking.scoring import RankConfig, load_events, prepare_events, score_features, stability_table
from eventsae.rundir import STAGE_CONFIG, marker


def site_stability(sub: Path, site: str, splits: int):
    lay = RunLayout(sub)
    cfg_all = json.loads((lay.rankings(site) / STAGE_CONFIG).read_text())["config"]
    keep = {k: v for k, v in cfg_all.items() if k in RankConfig.model_fields and k != "codes"}
    cfg = RankConfig(**{**keep, "stability_splits": splits})
    codes = CodesStore(lay.codes(site, AggregationConfig(**cfg_all["aggregation"]).tag))
    events, _, _ = load_events(lay)
    prep = prepare_events(events, codes, w=cfg.w, edge=cfg.edge, recurring_only=cfg.recurring_only,
                          block_steps=cfg.block_steps)
    scores = score_features(codes, prep, w=cfg.w, block_features=cfg.block_features, event_batch=cfg.event_batch,
                            inner_features=cfg.inner_features, keep_groups=True)
    return stability_table(scores, prep, codes, events, cfg)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--splits", type=int, default=20)
    ap.add_argument("--write", action="store_true", help="write rankings/<site>/stability.csv")
    args = ap.parse_args()
    print("| policy | site | ranking | K | split-half top-K agreement (mean ± SD over splits) |")
    print("|---|---|---|---|---|")
    for sub in sorted(p for p in args.run.iterdir() if RunLayout(p).rankings_root.is_dir()):
        for site_dir in sorted(RunLayout(sub).rankings_root.iterdir()):
            if not marker(site_dir).exists():
                continue
            t = site_stability(sub, site_dir.name, args.splits)
            if args.write:
                atomic_write_text(site_dir / STABILITY_FILE, t.to_csv(index=False))
            for r in t.itertuples(index=False):
                print(f"| {sub.name} | `{site_dir.name}` | {r.ranking} | {r.k} | {r.agreement:.2f} ± {r.agreement_sd:.2f} |")


if __name__ == "__main__":
    main()
