"""A small but complete run directory built by the real stage functions in the toy world.

The toy world (:mod:`eventsae.experiments.toy`) has a planted causal feature: zeroing
SAE feature 0 (+x) on the action token stops every ``reach-right`` rollout while
leaving ``reach-up`` alone. The fixture records toy rollouts (with frames that draw
the end effector and the goal), runs the real keyframes stage, clusters keyframes by
their rank (a stand-in for the events stage's clustering), computes codes, ranks, and
runs every closed-loop experiment plus the paired-rollout gallery with the real
engine, so the report reads exactly what the stages write.
"""

from __future__ import annotations

import functools
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from eventsae import rundir
from eventsae.experiments.defs.alpha_sweep import AlphaSweepConfig, plan_alpha_sweep
from eventsae.experiments.defs.fidelity import FidelityConfig, plan_fidelity, sae_offline_metrics
from eventsae.experiments.defs.joint_dropout import JointDropoutConfig, plan_joint_dropout
from eventsae.experiments.defs.probes import ProbesConfig, run_probes
from eventsae.experiments.defs.steering import SteeringConfig, plan_steering
from eventsae.experiments.defs.target_offtarget import TargetOffTargetConfig, plan_target_offtarget
from eventsae.experiments.defs.zero_out import ZeroOutConfig, plan_zero_out
from eventsae.experiments.run import run_experiment
from eventsae.experiments.toy import TOY_D, TOY_SITE, ToyEnv, ToyPolicy, make_toy_policy, toy_engine, toy_sae
from eventsae.io import atomic_write_json
from eventsae.layout import RunLayout

TASKS = ["reach-right", "reach-up"]
IMG = 24
KINDS = np.array(["state", "text", "action"])


class DotToyEnv(ToyEnv):
    """ToyEnv whose image shows the end effector (white) and the goal (red) seen from above."""

    def _obs(self):
        obs = super()._obs()
        img = np.full((self.n, IMG, IMG, 3), 40, np.uint8)

        def px(p):
            return np.clip(((np.asarray(p)[:, :2] + 0.2) / 0.8 * (IMG - 1)).round().astype(int), 0, IMG - 1)

        for i, (g, e) in enumerate(zip(px(self.goal), px(self.ee))):
            img[i, g[1], g[0]] = (220, 40, 40)
            img[i, e[1], e[0]] = (240, 240, 240)
        obs.image = img
        return obs


def make_dot_env(task: str, n: int) -> DotToyEnv:
    return DotToyEnv(task, n, max_steps=9)


def record_toy(sub: Path, n_eps: int = 12, max_steps: int = 7, seed0: int = 0) -> pd.DataFrame:
    """Toy rollouts -> <sub>/rollouts (episode tables, frames, states) and <sub>/activations/<TOY_SITE>."""
    from eventsae.rollouts import RolloutWriter, rollouts_dir
    from eventsae.sites import capture
    from eventsae.store import ActivationWriter

    rundir.prepare_stage(rollouts_dir(sub), {"policy": "toy", "policy_name": "toy", "suite": "toy", "tasks": TASKS,
                                             "image_size": IMG})
    writer = RolloutWriter(rollouts_dir(sub), frame_shape=(IMG, IMG, 3), state_dim=3)
    acts = ActivationWriter(RunLayout(sub).activations(TOY_SITE), site=TOY_SITE, dim=TOY_D, dtype="float32", extra_meta={"policy": "toy"})
    rows = []
    ep = 0
    for task in TASKS:
        env, pol = DotToyEnv(task, n_eps, max_steps=max_steps), ToyPolicy()
        seeds = list(range(seed0, seed0 + n_eps))
        per_step = []

        def sink(site, hidden, info, _buf=per_step):
            _buf.append(hidden.numpy().copy())

        obs = env.reset([0] * n_eps, seeds)
        pol.reset(n_eps)
        hist = {k: [] for k in ("ee", "obj", "goal", "img", "act", "succ")}
        with capture(pol, [TOY_SITE], sink):
            for _ in range(max_steps):
                a = pol.act(obs)
                hist["ee"].append(obs.ee_pos.copy())
                hist["obj"].append(obs.obj_pos.copy())
                hist["goal"].append(obs.goal_pos.copy())
                hist["img"].append(obs.image.copy())
                hist["act"].append(a.copy())
                obs = env.step(a)
                hist["succ"].append(obs.success.copy())
        H = {k: np.stack(v) for k, v in hist.items()}  # [T, B, ...]
        for i in range(n_eps):
            done = np.flatnonzero(H["succ"][:, i])
            T = int(done[0]) + 1 if done.size else max_steps
            steps = {"episode": np.full(T, ep, np.int32), "task": [task] * T, "instruction": [obs.instruction[i]] * T,
                     "variation": np.zeros(T, np.int64), "seed": np.full(T, seeds[i], np.int64), "t": np.arange(T, dtype=np.int32),
                     "ee_x": H["ee"][:T, i, 0], "ee_y": H["ee"][:T, i, 1], "ee_z": H["ee"][:T, i, 2],
                     "gripper": np.ones(T, np.float32), "gripper_action": H["act"][:T, i, 3], "action": H["act"][:T, i],
                     "success": H["succ"][:T, i], "obj_x": H["obj"][:T, i, 0], "obj_y": H["obj"][:T, i, 1],
                     "obj_z": H["obj"][:T, i, 2], "goal_x": H["goal"][:T, i, 0], "goal_y": H["goal"][:T, i, 1],
                     "goal_z": H["goal"][:T, i, 2]}
            writer.write_episode(ep, steps, H["img"][:T, i], H["ee"][:T, i].astype(np.float64))
            x = np.concatenate([per_step[t][i] for t in range(T)])
            st = np.repeat(np.arange(T), 3)
            acts.write_episode(ep, x, {"step": st, "call": np.zeros_like(st), "denoise_step": np.full_like(st, -1),
                                       "token_pos": np.tile(np.arange(3), T), "token_kind": np.tile(KINDS, T),
                                       "action_offset": np.full_like(st, -1), "aligned_step": st})
            rows.append({"episode": ep, "task": task, "success": bool(H["succ"][T - 1, i]), "length": T})
            ep += 1
    rundir.mark_complete(rollouts_dir(sub), {"episodes": ep})
    return pd.DataFrame(rows)


def cluster_by_rank(sub: Path) -> None:
    """Events stand-in: keyframe rank r -> cluster "<task>:k<r>"; recurring at >= 50% episode coverage."""
    kf = pd.read_parquet(sub / "events" / "keyframes.parquet")
    ev = kf[["episode", "task", "t", "rank", "ee_x", "ee_y", "ee_z", "progress"]].copy()
    ev["cluster"] = [f"{t}:k{min(r, 2)}" for t, r in zip(ev["task"], ev["rank"])]
    n_task = ev.groupby("task")["episode"].nunique()
    table = ev.groupby(["task", "cluster"]).agg(n_events=("t", "size"), n_episodes=("episode", "nunique")).reset_index()
    table["coverage"] = table["n_episodes"] / table["task"].map(n_task)
    table["recurring"] = table["coverage"] >= 0.5
    ev = ev.merge(table[["task", "cluster", "recurring"]], on=["task", "cluster"])
    ev.to_parquet(sub / "events" / "clusters.parquet", index=False)
    table.to_parquet(sub / "events" / "cluster_table.parquet", index=False)
    phases = ["pre_grasp", "contact", "post_grasp"]
    labels = {c: {"phrase": f"{c.split(':')[0]} waypoint {c[-1]}", "phase": phases[int(c[-1])]} for c in table["cluster"]}
    atomic_write_json(sub / "events" / "labels.json", labels)


def write_sae_diagnostics(sub: Path, alive: np.ndarray) -> None:
    atomic_write_json(sub / "sae" / TOY_SITE / "diagnostics.json", {
        "site": TOY_SITE, "d_in": TOY_D, "d_sae": 2 * TOY_D, "k": 4, "fve": 1.0, "alive_fraction": float(alive.mean()),
        "l0_inference": 5.0, "l0_train": 5.0, "dead_fraction": 0.0})


def build_toy_subrun(sub: Path, *, experiments: bool = True) -> None:
    from eventsae.events.keyframes import KeyframesConfig, run_keyframes
    from eventsae.experiments.defs.gallery import GalleryConfig, build_gallery
    from eventsae.ranking.attribution import AttributionConfig, run_attribution
    from eventsae.ranking.codes import CodesConfig, CodesStore, RawActivations, compute_codes
    from eventsae.ranking.scoring import RankConfig, RankingResult, rank
    from eventsae.rollouts import Rollouts
    from eventsae.store import ActivationStore

    record_toy(sub)
    run_keyframes(sub, KeyframesConfig(eta=0.01))
    cluster_by_rank(sub)
    codes = CodesStore(compute_codes(sub, toy_sae(TOY_SITE), CodesConfig(site=TOY_SITE), progress=False))
    write_sae_diagnostics(sub, codes.alive)
    # the action-space attribution ranking (the rank stage of a study runs it beside the codes)
    run_attribution(sub, AttributionConfig(site=TOY_SITE, rows=48, token_kind="action"), make_toy_policy, toy_sae(TOY_SITE),
                    codes.alive, inputs=[codes.path / "features.npz"])
    rank(sub, RankConfig(site=TOY_SITE, k=3), progress=False)
    if not experiments:
        return
    rk = RankingResult.open(RunLayout(sub).rankings(TOY_SITE))
    engine = toy_engine(n_seeds=6, tasks=TASKS, batch_size=6, max_steps=9)
    facts = {"env_factory": make_dot_env, "policy_factory": make_toy_policy, "sae_factory": toy_sae}
    run = functools.partial(run_experiment, sub, engine=engine, progress=False, **facts)
    off = {TOY_SITE: sae_offline_metrics(ActivationStore.open(RunLayout(sub).activations(TOY_SITE)), toy_sae(TOY_SITE))}
    run(plan_fidelity(FidelityConfig(sites=[TOY_SITE]), engine), offline=off)
    run(plan_zero_out(ZeroOutConfig(site=TOY_SITE, token_kind="action"), engine, rk), table_kwargs={"seed": 0})
    run(plan_alpha_sweep(AlphaSweepConfig(site=TOY_SITE, token_kind="action", alphas=[0, 0.5, 1]), engine, rk),
        table_kwargs={"seed": 0})
    run(plan_target_offtarget(TargetOffTargetConfig(site=TOY_SITE, clusters_per_task=1, token_kind="action"), engine, rk))
    run(plan_joint_dropout(JointDropoutConfig(sites=[TOY_SITE], n_features=3, seeds=[0, 1]), engine, {TOY_SITE: rk.alive}),
        table_kwargs={"seed": 0})
    run(plan_steering(SteeringConfig(site=TOY_SITE, alpha=0.5), engine, rk), table_kwargs={"seed": 0})
    raw = CodesStore(compute_codes(sub, RawActivations(TOY_D, TOY_SITE), CodesConfig(site=TOY_SITE),
                                   out=sub / "codes" / TOY_SITE / "raw", progress=False))
    run_probes(sub, TOY_SITE, codes, raw, Rollouts.open(sub).episode_table(), ProbesConfig(folds=2))
    build_gallery(sub, engine, GalleryConfig(n_features=1, n_frames=4), **facts)


@pytest.fixture(scope="session")
def toy_run(tmp_path_factory) -> Path:
    """<run>/demo/config.json listing two sub-runs: toy-a (every stage) and toy-b (no experiments)."""
    root = tmp_path_factory.mktemp("toy_run")
    build_toy_subrun(root / "toy-a")
    build_toy_subrun(root / "toy-b", experiments=False)
    rundir.prepare_stage(root / "demo", {"profile": "test", "policies": [
        {"policy": "toy", "label": "toy-a", "sites": [TOY_SITE]}, {"policy": "toy", "label": "toy-b", "sites": [TOY_SITE]}]})
    atomic_write_json(root / "demo" / "timings.json", {"stages": [
        {"policy": "toy-a", "stage": "record", "seconds": 1.5, "status": "ran"},
        {"policy": "toy-a", "stage": "experiments", "seconds": 4.0, "status": "ran"}]})
    return root


@pytest.fixture
def toy_run_copy(toy_run, tmp_path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(toy_run, dst)
    return dst


def load_browser_helpers():
    """tests/report/browser.py as a module (tests are not a package under --import-mode=importlib)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("eventsae_report_browser", Path(__file__).with_name("browser.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def report_browser():
    return load_browser_helpers()
