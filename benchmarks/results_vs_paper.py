"""The zero-out results of a demo run side by side with the paper's tab:causal-results-summary.

Reads every ``<run>/<policy>/experiments/zero_out*/zero_out_summary.csv`` (the main site and each
other stream's site) and prints one Markdown table per (policy, site): SR and ΔSR per ranking with
their 95% intervals, the p-value against the paired baseline and against random-alive (sign-flip
over seeds), the smallest drop the pairs detect, edit reach and action change, next to the paper's
row for the matching stream (token VLA ~ OpenVLA layer 31, flow-VLA backbone ~ pi0.5 PG, flow-VLA
expert ~ pi0.5 AE).

    python benchmarks/results_vs_paper.py RUN [--per-task]

``--per-task`` adds, per (policy, site), the baseline SR of each task and each ranking's mean SR
over its K zero-outs on that task, with the mean steps to success: where a policy sits at 100% or
near 0% on a task, no edit can show there, and where the steps to success do not change either, the
edits did not change how the task was done.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

# tab:causal-results-summary: baseline SR and ΔSR (pp) per ranking.
PAPER = {
    "OpenVLA residual, layer 31": {"baseline": 70.0, "event_aligned": -21.2, "window_mean": -6.2, "task_mean": -6.5,
                                   "random_alive": -1.3},
    "pi0.5 PG backbone, layers 0/5/11/16": {"baseline": 96.8, "event_aligned": "-0.7..-2.7", "window_mean": "0.0..-2.2",
                                            "task_mean": "-0.2..-2.8", "random_alive": "-0.3..-1.0"},
    "pi0.5 action expert, layers 0/5/11/17": {"baseline": 96.4, "event_aligned": "-81.2..-96.4", "window_mean": "-96.2..-96.4",
                                              "task_mean": "-96.2..-96.4", "random_alive": "-0.7..-23.4"},
}
RANKINGS = ["event_aligned", "window_mean", "task_mean", "random_alive"]


def paper_row(policy: str, site: str) -> str:
    if site.startswith("expert"):
        return "pi0.5 action expert, layers 0/5/11/17"
    if "flow" in policy:
        return "pi0.5 PG backbone, layers 0/5/11/16"
    return "OpenVLA residual, layer 31"


def pct(v, lo, hi, signed=False) -> str:
    f = "{:+.1f}" if signed else "{:.1f}"
    return f"{f.format(100 * v)} [{f.format(100 * lo)}, {f.format(100 * hi)}]"


def per_task(sub: Path, zero_out_dir: Path) -> None:
    """Baseline and each ranking's zero-outs per task: SR (%) and mean steps to success of the successes."""
    from eventsae.experiments.db import TrialDB

    layout = pd.DataFrame(json.loads((zero_out_dir / "plan.json").read_text())["layout"])
    with TrialDB.open(sub / "experiments" / "trials.sqlite") as db:
        df = db.trials()
    rows = {"baseline": df[df["condition"] == "baseline"]}
    for n in RANKINGS:
        conds = set(layout.loc[layout["ranking"] == n, "condition"])
        if conds:
            rows[f"{n} (K = {len(conds)})"] = df[df["condition"].isin(conds)]
    tasks = sorted(df["task"].unique())
    print("| condition | " + " | ".join(tasks) + " |")
    print("|---|" + "---|" * len(tasks))
    for name, d in rows.items():
        cells = []
        for t in tasks:
            x = d[d["task"] == t]
            steps = x["steps_to_success"].dropna()
            cells.append(f"{100 * x['success'].mean():.0f}% ({steps.mean():.0f})" if len(steps) else f"{100 * x['success'].mean():.0f}% (-)")
        print(f"| {name} | " + " | ".join(cells) + " |")
    print("\nCells: SR over the task's trials (mean steps to success of the successful ones).\n")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--per-task", action="store_true", help="add the per-task SR of the baseline and each ranking")
    args = ap.parse_args()
    for sub in sorted(p for p in args.run.iterdir() if (p / "experiments").is_dir()):
        for d in sorted((sub / "experiments").glob("zero_out*")):
            if not (d / "zero_out_summary.csv").exists():
                continue
            site = json.loads((d / "plan.json").read_text())["meta"]["site"]
            t = pd.read_csv(d / "zero_out_summary.csv").set_index("ranking")
            ref = PAPER[paper_row(sub.name, site)]
            r0 = t.iloc[0]
            print(f"### {sub.name} at {site} (paper: {paper_row(sub.name, site)})\n")
            print(f"Baseline SR {pct(r0['baseline_sr'], r0['baseline_sr_lo'], r0['baseline_sr_hi'])} "
                  f"(paper {ref['baseline']}), {int(round(r0['detectable_drop'] * 100))} pp detectable drop per ranking "
                  "(80% power, one-sided 5%).\n")
            print("| ranking | K | SR (%) | ΔSR (pp) | paper ΔSR (pp) | p vs baseline | p vs random (seeds) | "
                  "edit reach (forwards %) | ‖Δx‖/‖x‖ | ‖Δa‖ per step | path divergence (mm) |")
            print("|---|---|---|---|---|---|---|---|---|---|---|")
            for n in RANKINGS:
                if n not in t.index:
                    continue
                r = t.loc[n]
                reach = r.get("forward_reach", float("nan"))
                delta = "no reach" if reach == 0 else pct(r["delta_sr"], r["delta_sr_lo"], r["delta_sr_hi"], signed=True)
                p_rand = r.get("p_vs_random_seeds")
                print(f"| {n} | {int(r['K'])} | {pct(r['sr'], r['sr_lo'], r['sr_hi'])} | {delta} | {ref[n]} | "
                      f"{r['p_vs_baseline']:.3g} | {'—' if pd.isna(p_rand) else f'{p_rand:.3g}'} | {100 * reach:.1f} | "
                      f"{r['rel_update']:.3f} | {r['action_change']:.4f} | {1000 * r['path_divergence']:.1f} |")
            print()
            if args.per_task:
                print(f"Per task ({sub.name} at {site}):\n")
                per_task(sub, d)
        jd = sub / "experiments" / "joint_dropout" / "joint_dropout.csv"
        if jd.exists():
            t = pd.read_csv(jd)
            print(f"### {sub.name}: joint dropout\n")
            print("| site | features | draws | baseline SR (%) | dropout SR (%) | ΔSR (pp) | p vs baseline | edit reach (forwards %) | ‖Δx‖/‖x‖ |")
            print("|---|---|---|---|---|---|---|---|---|")
            for _, r in t.iterrows():
                print(f"| {r['site']} | {int(r['n_features'])} | {int(r['n_seeds'])} | "
                      f"{pct(r['baseline_sr'], r['baseline_sr_lo'], r['baseline_sr_hi'])} | {100 * r['dropout_sr_mean']:.1f} | "
                      f"{pct(r['delta_sr'], r['delta_sr_lo'], r['delta_sr_hi'], signed=True)} | {r['p_vs_baseline']:.3g} | "
                      f"{100 * r['forward_reach']:.1f} | {r['rel_update']:.3f} |")
            print()
        fid = sub / "experiments" / "fidelity" / "fidelity.csv"
        if fid.exists():
            t = pd.read_csv(fid)
            print(f"### {sub.name}: fidelity\n")
            print("| site | FVE | alive % | L0 | raw SR (%) | hooked SR (%) | ΔSR (pp) |")
            print("|---|---|---|---|---|---|---|")
            for _, r in t.iterrows():
                print(f"| {r['site']} | {r['fve']:.3f} | {r['alive_pct']:.1f} | {r['l0']:.1f} | "
                      f"{pct(r['raw_sr'], r['raw_sr_lo'], r['raw_sr_hi'])} | {pct(r['hooked_sr'], r['hooked_sr_lo'], r['hooked_sr_hi'])} | "
                      f"{pct(r['delta_sr'], r['delta_sr_lo'], r['delta_sr_hi'], signed=True)} |")
            print()


if __name__ == "__main__":
    main()
