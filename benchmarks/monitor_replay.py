"""Replay recorded episodes through ``eventsae serve --monitor`` and compare the served failure scores with the
monitor's probe on the codes ``eventsae codes`` wrote for the same steps (docs/serve.md, "Failure monitor").

    python benchmarks/monitor_replay.py --run runs/mon --site backbone.blocks.1.hook_resid_post --episodes 0,1,40
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from eventsae.layout import RunLayout
from eventsae.monitor.probe import LinearProbe
from eventsae.monitor.stage import PROBE_FILE
from eventsae.ranking.codes import AggregationConfig, CodesStore
from eventsae.rollouts import Rollouts
from eventsae.serve import BackgroundServer, ServeConfig
from eventsae.serve.client import ServeClient


def replay(client: ServeClient, rec: Rollouts, episode: int) -> np.ndarray:
    """The served scores of one recorded episode, sent step by step with its recorded frames and states."""
    steps = rec.steps([episode]).reset_index(drop=True)
    frames = rec.frames(episode)
    served = []
    for t, row in steps.iterrows():
        ee = row[["ee_x", "ee_y", "ee_z"]].to_numpy(np.float32)
        out = client.infer({
            "image": frames[t], "prompt": row["instruction"], "proprio": np.append(ee, np.float32(row["gripper"])),
            "goal_pos": row[["goal_x", "goal_y", "goal_z"]].to_numpy(np.float32),
            "obj_pos": row[["obj_x", "obj_y", "obj_z"]].to_numpy(np.float32), "step": int(row["t"]),
            "episode": episode, "seed": int(row["seed"]), "variation": int(row["variation"]), "task": row["task"]})
        served.append(out["monitor"]["score"])
    client.infer({"eventsae": {"op": "end_episode"}})
    return np.asarray(served)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--site", required=True)
    ap.add_argument("--episodes", default="0")
    ap.add_argument("--policy", default="token-vla")
    ap.add_argument("--aggregation", default="kind_mean:action")
    args = ap.parse_args()
    torch.set_num_threads(1)
    layout = RunLayout(args.run)
    probe = LinearProbe.load(layout.monitor(args.site) / PROBE_FILE)
    codes = CodesStore(RunLayout(args.run).codes(args.site, AggregationConfig.parse(args.aggregation).tag))
    rec = Rollouts.open(args.run)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = ServeConfig(run=Path(tmp) / "served", port=0, saes=[layout.sae(args.site)], policy=args.policy,
                          monitor=layout.monitor(args.site))
        with BackgroundServer(cfg) as srv:
            client = ServeClient(port=srv.port)
            for e in (int(x) for x in args.episodes.split(",")):
                diff = np.abs(replay(client, rec, e) - probe.score(codes.episode_codes(e)))
                off = np.flatnonzero(diff > 0.01)
                print(f"episode {e}: {len(diff)} steps, max |served - offline| {diff.max():.3g}, steps off by more "
                      f"than 0.01: {off.tolist()}, largest difference at the others "
                      f"{np.delete(diff, off).max() if len(off) < len(diff) else float('nan'):.3g}")


if __name__ == "__main__":
    main()
