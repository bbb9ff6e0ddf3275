"""The cross-task injection table on the toy world (not the study's suite): reach-right's recorded activations in
reach-up's rollouts, at blocks.0's action token.

    python scripts/inject_toy.py [OUT] [--episodes N]

Records 8 toy episodes per task into OUT (default: a temporary folder), then runs ``eventsae.experiments.defs.inject``
four times on N seeds (default 20): all mode, and features mode with the busy features (dims 5..8, which the action
never reads: the control), with the +x feature alone, and with the four goal-offset features (+-x, +-y). Prints one
Markdown table (the report's columns).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import pandas as pd

from eventsae.experiments.defs.inject import InjectConfig, plan_inject
from eventsae.experiments.run import run_experiment
from eventsae.experiments.toy import FEATURE_PLUS_X, FEATURE_PLUS_Y, TOY_SITE, record_toy_run, toy_engine, toy_factories
from eventsae.io import markdown_table
from eventsae.report.tables import display_frame

TASKS = ("reach-right", "reach-up")
SETS = {"all tokens' state": None,
        "busy features 10-17 (control)": [f for k in range(5, 9) for f in (2 * k, 2 * k + 1)],
        "+x feature (0)": [FEATURE_PLUS_X],
        "goal-offset features (0-3)": [FEATURE_PLUS_X, FEATURE_PLUS_X + 1, FEATURE_PLUS_Y, FEATURE_PLUS_Y + 1]}
COLUMNS = ["source", "target", "mode", "features", "align", "n", "follows_a", "baseline_follows_a", "delta_follows_a",
           "target_sr", "baseline_target_sr", "delta_target_sr", "shift_to_a"]


def main() -> None:
    ap = argparse.ArgumentParser(description="the cross-task injection table on the toy world")
    ap.add_argument("out", nargs="?", type=Path)
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args()
    run = args.out or Path(tempfile.mkdtemp(prefix="inject_toy_")) / "run"
    record_toy_run(run, TASKS, n_eps=8, max_steps=12)
    engine = toy_engine(n_seeds=args.episodes, tasks=TASKS, batch_size=10)
    rows = []
    for feats in SETS.values():
        cfg = InjectConfig(site=TOY_SITE, pairs=["reach-right:reach-up"], modes=["all" if feats is None else "features"],
                           features=feats, token_kind="action")
        t = run_experiment(run, plan_inject(run, cfg, engine), engine, progress=False, table_kwargs={"seed": 0},
                           **toy_factories())["inject"]
        rows.append(t[[c for col in COLUMNS for c in (col, f"{col}_lo", f"{col}_hi") if c in t.columns]])
    print(markdown_table(display_frame(pd.concat(rows, ignore_index=True)), floatfmt=None))
    print(f"\n(run: {run})")


if __name__ == "__main__":
    main()
