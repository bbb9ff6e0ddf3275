"""Choose the phase suite's per-task horizon and success tolerance from policies' traces (docs/suites.md).

    python scripts/calibrate_phase_suite.py --policy token-vla --policy flow-vla --episodes 24 --out runs/calib

For every task of the suite and every policy it runs ``--episodes`` of the study's own baseline episodes
(``eventsae.policies.evaluate.episode_set("study", ...)``) and keeps, per episode, Meta-World's ``obj_to_target`` at
every step. Tasks whose ``obj_to_target`` is a real distance run their first horizon with success switched off (so
every step is seen); assembly and door-open, whose ``obj_to_target`` is 0, keep their own success test and run 1.5x
their horizon. Then, for every horizon (steps of 2) and tolerance (2-7 cm, steps of 2.5 mm rounded to the millimetre), SR is computed offline
and the setting whose worse policy is nearest the band's centre is printed, preferring the longer horizon and the
looser tolerance on ties. The traces go to ``<out>/<policy>.json``; ``--from-traces`` chooses from saved ones.

The choice is made on the study's episodes; check it on hidden ones with
``eventsae policy eval --episodes-from hidden --band 0.5,0.85``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

OWN_TEST = ("assembly-v3", "door-open-v3")  # obj_to_target is 0 there: success stays Meta-World's own
BAND_CENTRE = 0.675
TOLERANCES = [round(float(x), 3) for x in np.arange(0.02, 0.0701, 0.0025)]  # 2-7 cm by 2.5 mm, to the mm


def episode_sr(episodes: list[dict], horizon: int, tolerance: float | None) -> float:
    """SR of traced episodes at ``horizon``: the first ``horizon`` steps reach ``obj_to_target <= tolerance``
    (``tolerance`` None: the episode's own success within ``horizon`` steps)."""
    if tolerance is None:
        return float(np.mean([e["success"] and e["steps"] <= horizon for e in episodes]))
    return float(np.mean([any(d <= tolerance for d in e["dist"][:horizon]) for e in episodes]))


def choose(traces: dict[str, dict], task: str) -> tuple[int, float | None, list[float]]:
    """(horizon, tolerance or None, SR per policy) for ``task`` from ``{policy: {task: {"horizon", "episodes"}}}``:
    the worse policy nearest :data:`BAND_CENTRE`, then the longest horizon, then the loosest tolerance."""
    first = next(iter(traces.values()))[task]
    tols: list[float | None] = [None] if task in OWN_TEST else list(TOLERANCES)
    best = None
    for tol in tols:
        for horizon in range(30, int(first["horizon"]) + 1, 2):
            srs = [episode_sr(t[task]["episodes"], horizon, tol) for t in traces.values()]
            key = (round(max(abs(x - BAND_CENTRE) for x in srs), 2), -horizon, -(tol or 0.0))
            if best is None or key < best[0]:
                best = (key, horizon, tol, srs)
    assert best is not None
    return best[1], best[2], best[3]


def trace_policy(policy_spec: str, episodes: int) -> dict:
    """{task: {"horizon", "episodes": [{"success", "steps", "dist": [obj_to_target per step]}]}} of one policy."""
    from eventsae.envs import metaworld as mw
    from eventsae.envs import suites
    from eventsae.envs.base import meta_world_env_factory
    from eventsae.policies.evaluate import episode_set
    from eventsae.policies.resolve import open_policy
    from eventsae.rollout_loop import run_episodes

    placed, step = mw.MetaWorldBatchEnv._placed, mw.MetaWorldBatchEnv.step

    def traced_placed(self, info):
        self._step_dists.append(float(info["obj_to_target"]))
        return placed(self, info)

    def traced_step(self, actions, active=None):
        self._step_dists = []
        obs = step(self, actions, active)
        run = np.ones(self.n, bool) if active is None else np.asarray(active, bool)
        for i, d in zip(np.flatnonzero(run), self._step_dists):
            self.trace[i].append(d)
        return obs

    policy = open_policy(policy_spec)
    out: dict = {}
    tasks = suites.get_suite("phase")
    saved = dict(suites._SPECS)
    mw.MetaWorldBatchEnv._placed, mw.MetaWorldBatchEnv.step = traced_placed, traced_step  # type: ignore[method-assign]
    try:
        for ti, task in enumerate(tasks):
            spec = saved[task]
            by_distance = task not in OWN_TEST
            horizon = spec.max_steps if by_distance else int(spec.max_steps * 1.5)
            if by_distance:  # never succeed: run the whole horizon and keep every step's distance
                suites._SPECS[task] = dataclasses.replace(spec, success_tolerance=-1.0)
            variations, seeds = episode_set("study", ti, episodes)
            rows = []
            for b in range(0, episodes, 12):
                env = meta_world_env_factory(64, max_steps=horizon)(task, len(variations[b:b + 12]))
                env.trace = [[] for _ in range(env.n)]  # type: ignore[attr-defined]
                try:
                    for i, r in enumerate(run_episodes(env, policy, variations[b:b + 12], seeds[b:b + 12])):
                        rows.append({"success": bool(r.success), "steps": int(r.steps), "dist": env.trace[i]})  # type: ignore[attr-defined]
                finally:
                    env.close()
            out[task] = {"horizon": horizon, "episodes": rows}
            print(f"{policy_spec} {task}: {len(rows)} episodes traced", flush=True)
    finally:
        mw.MetaWorldBatchEnv._placed, mw.MetaWorldBatchEnv.step = placed, step  # type: ignore[method-assign]
        suites._SPECS.clear()
        suites._SPECS.update(saved)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--policy", action="append", required=True, help="a policy spec (repeat: the shared choice)")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--out", type=Path, required=True, help="folder of the traces (<policy>.json)")
    ap.add_argument("--from-traces", action="store_true", help="choose from the traces already in --out")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    traces = {}
    for spec in args.policy:
        path = args.out / f"{Path(spec).name}.json"
        if not args.from_traces:
            path.write_text(json.dumps(trace_policy(spec, args.episodes)))
        traces[spec] = json.loads(path.read_text())
    print("| task | horizon | tolerance | " + " | ".join(f"SR {p}" for p in traces) + " |")
    for task in next(iter(traces.values())):
        horizon, tol, srs = choose(traces, task)
        cells = [task, str(horizon), "own test" if tol is None else f"{100 * tol:.2f} cm", *[f"{x:.0%}" for x in srs]]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
