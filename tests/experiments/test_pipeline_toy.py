"""The analysis core end to end on the toy world: record per-token activations with capture
hooks, encode them with the planted SAE, rank features against events, zero out the ranked
features in closed loop, and probe success from mean-pooled codes."""

import numpy as np
import pandas as pd
import pytest

from eventsae.experiments.defs.fidelity import sae_offline_metrics
from eventsae.experiments.defs.probes import ProbesConfig, run_probes
from eventsae.experiments.defs.zero_out import ZeroOutConfig, plan_zero_out
from eventsae.experiments.run import run_experiment
from eventsae.experiments.toy import (
    FEATURE_PLUS_X,
    TOY_D,
    TOY_SITE,
    ToyEnv,
    ToyPolicy,
    toy_engine,
    toy_factories,
    toy_sae,
)
from eventsae.layout import RunLayout
from eventsae.ranking.codes import CodesConfig, CodesStore, RawActivations, compute_codes
from eventsae.ranking.scoring import RankConfig, RankingResult, rank
from eventsae.sites import capture
from eventsae.store import ActivationStore, ActivationWriter


def _record(run, n_eps=40, max_steps=7):
    """Record toy rollouts (short horizon: some succeed, some time out) -> activation store + episode table."""
    env, pol = ToyEnv("reach-right", n_eps, max_steps=max_steps), ToyPolicy()
    per_step = []

    def sink(site, hidden, info):
        per_step.append(hidden.numpy().copy())  # [B, 3, d]

    obs = env.reset([0] * n_eps, list(range(n_eps)))
    pol.reset(n_eps)
    done = np.zeros(n_eps, bool)
    length = np.full(n_eps, max_steps)
    with capture(pol, [TOY_SITE], sink):
        for t in range(max_steps):
            obs = env.step(pol.act(obs))
            new = obs.success & ~done
            length[new] = t + 1
            done |= obs.success
    w = ActivationWriter(RunLayout(run).activations(TOY_SITE), site=TOY_SITE, dim=TOY_D, dtype="float32")
    kinds = np.array(["state", "text", "action"])
    for e in range(n_eps):
        T = int(length[e])
        rows = np.concatenate([per_step[t][e] for t in range(T)])
        step = np.repeat(np.arange(T), 3)
        w.write_episode(e, rows, {"step": step, "call": np.zeros_like(step), "denoise_step": np.full_like(step, -1),
                                  "token_pos": np.tile(np.arange(3), T), "token_kind": np.tile(kinds, T),
                                  "action_offset": np.full_like(step, -1), "aligned_step": step})
    return pd.DataFrame({"episode": np.arange(n_eps), "task": "reach-right", "success": done, "length": length})


def test_record_codes_rank_zero_out_probe(tmp_path):
    run = tmp_path
    episodes = _record(run)
    assert 8 <= episodes["success"].sum() <= 32  # both outcomes present
    store = ActivationStore.open(RunLayout(run).activations(TOY_SITE))
    off = sae_offline_metrics(store, toy_sae(TOY_SITE))
    assert off["fve"] > 0.999 and 0 < off["alive_frac"] < 1 and off["l0"] > 3

    codes = CodesStore(compute_codes(run, toy_sae(TOY_SITE), CodesConfig(site=TOY_SITE), progress=False))
    assert codes.n_steps == int(episodes["length"].sum())
    assert codes.alive[FEATURE_PLUS_X] and not codes.alive[2 * 12]  # dims 9..15 are empty at block 0: dead
    ev = pd.DataFrame([(e, "reach-right", t, c, True) for e, T in zip(episodes["episode"], episodes["length"])
                       for t, c in ((1, "early"), (int(T) - 1, "late"))], columns=["episode", "task", "t", "cluster", "recurring"])
    (run / "events").mkdir()
    ev.to_parquet(run / "events" / "clusters.parquet", index=False)
    rank(run, RankConfig(site=TOY_SITE, k=3), progress=False)
    rk = RankingResult.open(RunLayout(run).rankings(TOY_SITE))
    assert 2 * 4 in rk.rankings["task_mean"]  # +e4: the constant action-query direction has the largest mean
    assert FEATURE_PLUS_X in rk.rankings["task_mean"]  # the goal-offset direction is the next largest

    engine = toy_engine(n_seeds=8)
    t = run_experiment(run, plan_zero_out(ZeroOutConfig(site=TOY_SITE, token_kind="action"), engine, rk), engine,
                       progress=False, **toy_factories())
    per = t["zero_out_per_feature"]
    plus_x = per[per["feature"] == FEATURE_PLUS_X].iloc[0]
    assert plus_x["sr"] == 0.0 and plus_x["delta_sr"] == -1.0
    assert (per[per["feature"] != FEATURE_PLUS_X]["delta_sr"] == 0).all()  # other ranked features are not causal

    raw = CodesStore(compute_codes(run, RawActivations(TOY_D, TOY_SITE), CodesConfig(site=TOY_SITE),
                                   out=run / "codes" / TOY_SITE / "raw", progress=False))
    probes = run_probes(run, TOY_SITE, codes, raw, episodes, ProbesConfig()).set_index("input")
    assert probes.loc["SAE", "balanced_accuracy"] > 0.8
    assert probes.loc["Raw hidden", "balanced_accuracy"] > 0.8
    assert probes.loc["Task-id only", "balanced_accuracy"] == pytest.approx(0.5)  # one task: no information
    assert probes.loc["Shuffled labels", "balanced_accuracy"] < probes.loc["SAE", "balanced_accuracy"] - 0.15
    assert (run / "experiments" / "probes" / f"{TOY_SITE}.md").exists()
