"""A demo run's results as docs/results.md shows them: the primary contrast first, then the exploratory tables.

Reads the report's tables (``<run>/report/tables/*.csv``, written by ``eventsae demo`` or ``eventsae report``),
which carry every p-value raw and Holm-adjusted within its policy's family, and prints Markdown:

1. the pre-registered primary contrast of each policy that declared one (two-sided, at its α, outside the
   Holm families), with its verdict and the difference the test detects with 80% power;
2. per (policy, site), the zero-out of each ranking and of its matched controls (matched-random features,
   the same edits in a random direction) next to the paper's row for the matching stream (token VLA ~ OpenVLA
   layer 31, flow-VLA backbone ~ pi0.5 PG, flow-VLA expert ~ pi0.5 AE), with power under the stated model;
3. the joint dropout with its random-direction controls, and the fidelity table with the site gate.

    python benchmarks/results_vs_paper.py RUN [--per-task]

``--per-task`` adds, per (policy, site), the baseline SR of each task and each ranking's mean SR over its K
zero-outs on that task, with the mean steps to success: where a policy sits at 100% or near 0% on a task, no
edit can show there.
"""

from __future__ import annotations

import argparse
import json
import math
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


def p(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    return f"{v:.3g}"


def pair(r: pd.Series, col: str) -> str:
    """``raw (Holm)`` of a p-value column."""
    return f"{p(r.get(col))} ({p(r.get(f'{col}_holm'))})"


def read(run: Path, name: str) -> pd.DataFrame | None:
    f = run / "report" / "tables" / f"{name}.csv"
    return pd.read_csv(f) if f.exists() else None


def per_task(sub: Path, zero_out_dir: Path) -> None:
    """Baseline and each ranking's zero-outs per task: SR (%) and mean steps to success of the successes."""
    from eventsae.experiments.engine.db import TrialDB

    layout = pd.DataFrame(json.loads((zero_out_dir / "plan.json").read_text())["layout"])
    with TrialDB.open(sub / "experiments" / "trials.sqlite") as db:
        df = db.trials()
    rows = {"baseline": df[df["condition"] == "baseline"]}
    for n in layout["ranking"].unique():
        conds = set(layout.loc[layout["ranking"] == n, "condition"])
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


def primary(run: Path) -> None:
    t = read(run, "primary_contrast")
    if t is None:
        print("No primary contrast in this run.\n")
        return
    print("### Primary contrast (pre-registered; two-sided; outside the Holm families)\n")
    print("| policy | site | contrast | K | seeds | SR ranking (%) | SR against (%) | ΔSR (pp) | p | α | verdict | "
          "detectable difference (pp) | power at 15 pp | reverse-flip rate |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for _, r in t.iterrows():
        print(f"| {r['policy']} | `{r['site']}` | {r['ranking']} − {r['against']} | {int(r['K'])} | {int(r['n'])} | "
              f"{100 * r['sr_ranking']:.1f} | {100 * r['sr_against']:.1f} | "
              f"{pct(r['delta_contrast'], r['delta_contrast_lo'], r['delta_contrast_hi'], signed=True)} | "
              f"{p(r['p_primary'])} | {r['alpha']:g} | **{r['verdict']}** | {100 * r['detectable_difference']:.1f} | "
              f"{100 * r['power']:.0f}% | {100 * r['reverse_rate']:.1f}% |")
    print()


def zero_out(run: Path, per_task_too: bool) -> None:
    t = read(run, "zero_out")
    if t is None:
        return
    for (policy, site), g in t.groupby(["policy", "site"], sort=False):
        ref = PAPER[paper_row(str(policy), str(site))]
        r0 = g.iloc[0]
        print(f"### {policy} at `{site}` (exploratory; paper: {paper_row(str(policy), str(site))})\n")
        print(f"Baseline SR {pct(r0['baseline_sr'], r0['baseline_sr_lo'], r0['baseline_sr_hi'])} (paper {ref['baseline']}); "
              f"per-feature detectable drop {100 * r0['detectable_drop']:.1f} pp, power at 15 pp {100 * r0['power']:.0f}% "
              f"(two-sided, reverse-flip rate {100 * r0['reverse_rate']:.1f}%, the K features flipping the same seeds).\n")
        print("| ranking | K | SR (%) | ΔSR (pp) | paper ΔSR (pp) | p vs baseline (Holm) | p vs random-alive (Holm) | "
              "p vs matched-random (Holm) | p vs random-direction (Holm) | edit reach (forwards %) | ‖Δx‖/‖x‖ | "
              "path divergence (mm) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for _, r in g.iterrows():
            reach = r.get("forward_reach", float("nan"))
            delta = "no reach" if reach == 0 else pct(r["delta_sr"], r["delta_sr_lo"], r["delta_sr_hi"], signed=True)
            print(f"| {r['ranking']} | {int(r['K'])} | {pct(r['sr'], r['sr_lo'], r['sr_hi'])} | {delta} | "
                  f"{ref.get(r['ranking'], '')} | {pair(r, 'p_vs_baseline')} | {pair(r, 'p_vs_random_seeds')} | "
                  f"{pair(r, 'p_vs_matched_random_seeds')} | {pair(r, 'p_vs_random_direction_seeds')} | {100 * reach:.1f} | "
                  f"{r['rel_update']:.3f} | {1000 * r['path_divergence']:.1f} |")
        print()
        if per_task_too:
            sub = run / str(policy)
            for d in sorted((sub / "experiments").glob("zero_out*")):
                plan = d / "plan.json"
                if plan.exists() and json.loads(plan.read_text())["meta"]["site"] == site:
                    print(f"Per task ({policy} at {site}):\n")
                    per_task(sub, d)


def joint_dropout(run: Path) -> None:
    t = read(run, "joint_dropout")
    if t is None:
        return
    print("### Joint dropout (exploratory)\n")
    print("| policy | site | features | intervention | draws | baseline SR (%) | dropout SR (%) | ΔSR (pp) | "
          "p vs baseline (Holm) | p vs its random direction (Holm) | edit reach (forwards %) | ‖Δx‖/‖x‖ |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for _, r in t.iterrows():
        print(f"| {r['policy']} | `{r['site']}` | {int(r['n_features'])} | {r.get('intervention', 'dropout')} | "
              f"{int(r['n_seeds'])} | {pct(r['baseline_sr'], r['baseline_sr_lo'], r['baseline_sr_hi'])} | "
              f"{100 * r['dropout_sr_mean']:.1f} | {pct(r['delta_sr'], r['delta_sr_lo'], r['delta_sr_hi'], signed=True)} | "
              f"{pair(r, 'p_vs_baseline')} | {pair(r, 'p_vs_control_seeds')} | {100 * r['forward_reach']:.1f} | "
              f"{r['rel_update']:.3f} |")
    print()


def fidelity(run: Path) -> None:
    t = read(run, "sae_fidelity")
    if t is None:
        return
    print("### Fidelity and the site gate\n")
    print("| policy | site | FVE | alive % | L0 | raw SR (%) | hooked SR (%) | ΔSR (pp) |")
    print("|---|---|---|---|---|---|---|---|")
    for _, r in t.iterrows():
        print(f"| {r['policy']} | `{r['site']}` | {r['fve']:.3f} | {r['alive_pct']:.1f} | {r['l0']:.1f} | "
              f"{pct(r['raw_sr'], r['raw_sr_lo'], r['raw_sr_hi'])} | "
              f"{pct(r['hooked_sr'], r['hooked_sr_lo'], r['hooked_sr_hi'])} | "
              f"{pct(r['delta_sr'], r['delta_sr_lo'], r['delta_sr_hi'], signed=True)} |")
    print()
    for sub in sorted(x for x in run.iterdir() if (x / "experiments" / "site_choice.json").exists()):
        c = json.loads((sub / "experiments" / "site_choice.json").read_text())
        refused = "; ".join(f"{s}: {why}" for s, why in (c.get("refused") or {}).items()) or "none"
        print(f"- {sub.name}: intervention site `{c['site']}`; refused: {refused}")
    print()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--per-task", action="store_true", help="add the per-task SR of the baseline and each ranking")
    args = ap.parse_args()
    if not (args.run / "report" / "tables").is_dir():
        raise SystemExit(f"{args.run}/report/tables not found: run `eventsae report --run {args.run}` first")
    primary(args.run)
    zero_out(args.run, args.per_task)
    joint_dropout(args.run)
    fidelity(args.run)


if __name__ == "__main__":
    main()
