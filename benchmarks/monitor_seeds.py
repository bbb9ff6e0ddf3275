"""The failure monitor's held-out figures over several split seeds, as mean ± standard deviation per probe.

A monitor fitted on a small recording moves with its train / calibration / test split; docs/serve.md reports the
mean and spread over split seeds. This prints that table from one command (the inputs read once, nothing written):

    python benchmarks/monitor_seeds.py --run runs/mon --site backbone.blocks.1.hook_resid_post --false-alarm 0.1 \\
        --seeds 0,1,2,3,4
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

COLUMNS = [("auroc_step", "AUROC step", 3), ("auroc_episode", "AUROC episode", 3),
           ("false_alarm_step", "false alarms, steps", 3), ("false_alarm_episode", "false alarms, episodes", 3),
           ("detection_rate", "detected", 3), ("lead_steps_median", "median lead (steps)", 0)]
TITLES = {"sae": "SAE codes", "raw": "raw activations", "app_l": "App. L success probe"}


def table(df) -> str:
    """Markdown: one row per probe, each column's mean ± standard deviation over the seeds (ddof 1)."""
    head = "| probe | " + " | ".join(t for _, t, _ in COLUMNS) + " |"
    lines = [head, "|---|" + "---|" * len(COLUMNS)]
    for probe, g in df.groupby("probe", sort=False):
        cells = []
        for col, _, digits in COLUMNS:
            v = g[col].to_numpy(np.float64) if col in g else np.array([np.nan])
            v = v[np.isfinite(v)]
            sd = float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")
            cells.append("—" if not len(v) else f"{np.mean(v):.{digits}f} ± {sd:.{digits}f}")
        lines.append(f"| {TITLES.get(str(probe), probe)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from eventsae.monitor.stage import MonitorConfig, split_seed_metrics

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--site", required=True)
    ap.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated split seeds")
    ap.add_argument("--false-alarm", type=float, default=0.05)
    ap.add_argument("--calibrate", choices=["episode", "step"], default="episode")
    ap.add_argument("--aggregation", default="kind_mean:action")
    ap.add_argument("--tasks", default=None, help="comma-separated tasks (default: all)")
    args = ap.parse_args(argv)
    cfg = MonitorConfig(site=args.site, false_alarm=args.false_alarm, calibrate=args.calibrate,
                        aggregation=args.aggregation, tasks=args.tasks.split(",") if args.tasks else None)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    df = split_seed_metrics(args.run, cfg, seeds)
    print(f"{args.site}, --false-alarm {args.false_alarm:g} ({args.calibrate}), split seeds {seeds}: mean ± SD")
    print(table(df))


if __name__ == "__main__":
    main()
