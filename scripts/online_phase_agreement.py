"""Agreement of the online phase detector with the offline kinematic labeller at keyframe times (docs/events.md).

    python scripts/online_phase_agreement.py RUN [RUN ...]

For each run (a sub-run with ``rollouts/`` and ``events/keyframes.parquet``) it labels every keyframe with
``eventsae.events.labels.event_phases`` (the whole episode) and with ``eventsae.events.online_phase`` (the steps up
to the keyframe, all episodes as the rows of one detector) and prints the share that agree, per offline phase and
as a confusion table (rows offline, columns online).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from eventsae.events.labels import KinematicConfig
from eventsae.events.online_phase import phase_agreement
from eventsae.layout import RunLayout
from eventsae.rollouts import Rollouts


def agreement(run: Path, cfg: KinematicConfig) -> pd.DataFrame:
    kf = pd.read_parquet(RunLayout(run).keyframes, columns=["episode", "t"])
    steps = Rollouts.open(run).steps(sorted(kf["episode"].unique().tolist()))
    return phase_agreement(steps, kf, cfg)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    args = ap.parse_args()
    cfg = KinematicConfig()
    for run in args.runs:
        df = agreement(run, cfg)
        print(f"{run}: {len(df)} keyframes in {df['episode'].nunique()} episodes, agreement {100 * df['agree'].mean():.1f}%")
        per = df.groupby("offline")["agree"].agg(["size", "mean"]).rename(columns={"size": "n", "mean": "agree"})
        print(per.to_string(float_format=lambda v: f"{v:.3f}"))
        print(pd.crosstab(df["offline"], df["online"]).to_string())


if __name__ == "__main__":
    main()
