"""The planted circuit's features in a planted run's SAE and their ranks, read from a finished rank stage.

    python scripts/plant_ranks.py RUN SPEC [--site SITE] [--member-cos 0.4] [--top 6]

RUN is a policy's folder of a study (``<run>/<label>``, e.g. ``runs/standard/flow-vla-planted``) and SPEC the
planted policy it recorded (``planted:flow-vla?amplitude=0.6``). Prints the plant's features as the calibration
reads them (every alive decoder row at cos >= ``--member-cos`` to u, ``eventsae.policies.planted.matching_features``)
with each one's event-aligned and task-mean rank and R_event, their span's |cos| with u, the decoy's best match
with its ranks, and the event-aligned top features (R_event, task-mean rank). Nothing is written; no trial runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from eventsae.layout import RunLayout
from eventsae.policies.planted import PlantedFlowVLA, matching_feature, matching_features, span_cos
from eventsae.policies.resolve import open_policy
from eventsae.ranking.scoring import RankingResult
from eventsae.sae import load_sae


def ranks(score: np.ndarray, alive: np.ndarray) -> dict[int, int]:
    """Feature -> its 1-based rank among the alive features by ``score`` [m] (descending)."""
    order = np.argsort(-np.where(alive, score, -np.inf), kind="stable")
    return {int(f): i + 1 for i, f in enumerate(order)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("spec")
    ap.add_argument("--site", default=None, help="the plant's site (default: the planted policy's)")
    ap.add_argument("--member-cos", type=float, default=0.4)
    ap.add_argument("--top", type=int, default=6)
    args = ap.parse_args()
    policy = open_policy(args.spec)
    if not isinstance(policy, PlantedFlowVLA):
        raise SystemExit(f"{args.spec} is not a planted policy")
    site = args.site or policy.plant_site
    lay = RunLayout(args.run)
    sae = load_sae(lay.sae(site))
    rk = RankingResult.open(lay.rankings(site))
    ea, tm = ranks(rk.R_event, rk.alive), ranks(rk.R_task, rk.alive)
    members = matching_features(sae, policy.plant_direction, rk.alive, args.member_cos)
    print(f"{site}: {int(rk.alive.sum())} alive features")
    print("plant's features (feature, cos, event-aligned rank, task-mean rank, R_event):",
          [(f, round(c, 2), ea[f], tm[f], round(float(rk.R_event[f]), 3)) for f, c in members])
    if members:
        print(f"  their span's |cos| with u: {span_cos(sae, [f for f, _ in members], policy.plant_direction):.2f}")
    f, c = matching_feature(sae, policy.decoy_direction)
    print(f"decoy's best match: feature {f} (cos {c:.3f}), event-aligned rank {ea[f]}, task-mean rank {tm[f]}")
    top = sorted(ea, key=ea.__getitem__)[: args.top]
    print("event-aligned top (feature, R_event, task-mean rank):",
          [(g, round(float(rk.R_event[g]), 3), tm[g]) for g in top])


if __name__ == "__main__":
    main()
