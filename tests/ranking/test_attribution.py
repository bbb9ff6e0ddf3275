"""Action-space attribution on the toy world, whose planted effect it must recover: the action reads dims 0..2 of the
action token, so features +x (0) and +y (2) carry the action on reach-right and reach-up; the busy dims 5..8 and the
constant action-query dim 4 fire but nothing reads them, and dims 9..15 never fire at block 0."""

from __future__ import annotations

import numpy as np
import pytest

from eventsae import rundir
from eventsae.experiments.toy import FEATURE_PLUS_X, FEATURE_PLUS_Y, TOY_D, TOY_SITE, ToyEnv, ToyPolicy, toy_sae
from eventsae.layout import RunLayout
from eventsae.ranking.attribution import (
    Attribution,
    AttributionConfig,
    edit_packs,
    feature_changes,
    recorded_observations,
    run_attribution,
    sample_rows,
)
from eventsae.rollouts import Rollouts, RolloutWriter
from eventsae.sites import capture
from eventsae.store import ActivationWriter

TASKS = ("reach-right", "reach-up")
UNREAD = [2 * 4] + [2 * k for k in range(5, 9)] + [2 * k + 1 for k in range(5, 9)]  # fire, nothing reads them
NEVER = [2 * k + s for k in range(9, TOY_D) for s in (0, 1)]  # dims 9..15 are empty at block 0


def record_toy_rollouts(run, n_eps: int = 6, max_steps: int = 8, sites: tuple[str, ...] = (TOY_SITE,)) -> None:
    """Toy rollouts of both tasks -> <run>/rollouts (episode tables, frames, states) and the activations at ``sites``,
    as `record` writes them."""
    lay = RunLayout(run)
    rundir.prepare_stage(lay.rollouts, {"policy": "toy", "suite": "toy", "tasks": list(TASKS)})
    writer = RolloutWriter(lay.rollouts, frame_shape=(8, 8, 3), state_dim=6)
    acts = {s: ActivationWriter(RunLayout(run).activations(s), site=s, dim=TOY_D, dtype="float32") for s in sites}
    ep = 0
    for task in TASKS:
        env, pol = ToyEnv(task, n_eps, max_steps=max_steps), ToyPolicy()
        obs = env.reset([0] * n_eps, list(range(n_eps)))
        pol.reset(n_eps)
        hist, hidden = [], {s: [] for s in sites}
        with capture(pol, list(sites), lambda site, h, info, _buf=hidden: _buf[site].append(h.numpy().copy())):
            for _ in range(max_steps):
                a = pol.act(obs)
                hist.append((obs, a, env.get_states()))
                obs = env.step(a)
                hist[-1] += (obs.success.copy(),)
        for i in range(n_eps):
            st = np.repeat(np.arange(max_steps), 3)
            for s in sites:
                acts[s].write_episode(ep, np.concatenate([h[i] for h in hidden[s]]), {
                    "step": st, "call": np.zeros_like(st), "denoise_step": np.full_like(st, -1),
                    "token_pos": np.tile(np.arange(3), max_steps), "token_kind": np.tile(["state", "text", "action"], max_steps),
                    "action_offset": np.full_like(st, -1), "aligned_step": st})
            T = max_steps
            o = [h[0] for h in hist]
            steps = {"episode": np.full(T, ep, np.int32), "task": [task] * T, "instruction": [o[0].instruction[i]] * T,
                     "variation": np.zeros(T, np.int64), "seed": np.full(T, i, np.int64), "t": np.arange(T, dtype=np.int32),
                     **{f"ee_{c}": np.array([x.ee_pos[i, j] for x in o]) for j, c in enumerate("xyz")},
                     "gripper": np.array([x.gripper[i] for x in o], np.float32),
                     "gripper_action": np.array([h[1][i, 3] for h in hist], np.float32),
                     "action": np.stack([h[1][i] for h in hist]).astype(np.float32),
                     "success": np.array([h[3][i] for h in hist]),
                     **{f"obj_{c}": np.array([x.obj_pos[i, j] for x in o]) for j, c in enumerate("xyz")},
                     **{f"goal_{c}": np.array([x.goal_pos[i, j] for x in o]) for j, c in enumerate("xyz")}}
            writer.write_episode(ep, steps, np.stack([x.image[i] for x in o]), np.stack([h[2][i] for h in hist]))
            ep += 1
    rundir.mark_complete(lay.rollouts, {"episodes": ep})


@pytest.fixture(scope="module")
def toy_rollouts(tmp_path_factory):
    run = tmp_path_factory.mktemp("attr")
    record_toy_rollouts(run)
    return run


def test_recorded_observations_reproduce_the_recorded_actions(toy_rollouts):
    ro = Rollouts.open(toy_rollouts)
    rows = sample_rows(ro.steps(), 40, seed=0)
    assert set(rows["task"]) == set(TASKS) and (rows.groupby("task").size() == 20).all()
    obs = recorded_observations(ro, rows)
    pol = ToyPolicy()
    pol.reset(len(rows))
    np.testing.assert_allclose(pol.act(obs), np.stack(rows["action"].to_numpy()), atol=1e-6)


def test_attribution_recovers_the_planted_action_features(toy_rollouts):
    cfg = AttributionConfig(site=TOY_SITE, rows=48, row_batch=10, pack_rows=7)
    alive = np.ones(2 * TOY_D, bool)
    out = run_attribution(toy_rollouts, cfg, ToyPolicy, toy_sae(TOY_SITE), alive)
    a = Attribution.open(out)
    assert a.summary["measure"] == "action_l2" and a.rows.shape == (48, 2 * TOY_D)
    order = list(np.argsort(-a.score, kind="stable"))
    assert set(order[:2]) == {FEATURE_PLUS_X, FEATURE_PLUS_Y}
    assert a.score[FEATURE_PLUS_X] > 0.3 and a.score[FEATURE_PLUS_Y] > 0.3
    # the edit is applied where the feature fires, and only there: features that fire unread change nothing
    assert np.all(a.score[UNREAD] < 1e-6) and np.all(a.score[NEVER] == 0)
    # +x carries reach-right's action, +y reach-up's
    right = np.isin(a.episode, range(6))
    assert a.rows[right, FEATURE_PLUS_X].mean() > 5 * a.rows[right, FEATURE_PLUS_Y].mean()
    assert a.rows[~right, FEATURE_PLUS_Y].mean() > 5 * a.rows[~right, FEATURE_PLUS_X].mean()
    # complete: skipped; its output deleted: made again
    mtime = (out / "attribution.npz").stat().st_mtime_ns
    assert run_attribution(toy_rollouts, cfg, ToyPolicy, toy_sae(TOY_SITE), alive) == out
    assert (out / "attribution.npz").stat().st_mtime_ns == mtime
    (out / "attribution.npz").unlink()
    run_attribution(toy_rollouts, cfg, ToyPolicy, toy_sae(TOY_SITE), alive)
    np.testing.assert_allclose(Attribution.open(out).score, a.score)


def test_packed_changes_match_one_pair_at_a_time(toy_rollouts):
    """Packing (row, feature) pairs into one forward (and skipping the pairs whose feature is zero on the row) gives
    the changes of running each pair alone."""
    ro = Rollouts.open(toy_rollouts)
    rows = sample_rows(ro.steps(), 12, seed=3)
    obs, seeds = recorded_observations(ro, rows), np.arange(12)
    feats = [0, 1, 2, 3, 6, 8]
    packed, _, n_fw = feature_changes(ToyPolicy(), toy_sae(TOY_SITE), TOY_SITE, obs, seeds, feats, row_batch=5,
                                      pack_rows=9)
    single, _, _ = feature_changes(ToyPolicy(), toy_sae(TOY_SITE), TOY_SITE, obs, seeds, feats, row_batch=1, pack_rows=1)
    np.testing.assert_allclose(packed, single, atol=1e-6)
    assert n_fw <= 3 + int(np.ceil(12 * len(feats) / 9))


def test_edit_packs_cover_every_active_pair_once():
    active = np.zeros((5, 4), bool)
    active[[0, 2, 4], 1] = True
    active[:, 3] = True
    packs = edit_packs(active, np.array([1, 2, 3]), 3)
    assert [[(f, r.tolist()) for f, r in p] for p in packs] == [[(1, [0, 2, 4])], [(3, [0, 1, 2])], [(3, [3, 4])]]


def test_without_the_edit_every_score_is_zero(toy_rollouts, monkeypatch):
    """The check that fails were the edit not applied: with the patch a no-op, +x scores 0 too."""
    import contextlib

    import eventsae.ranking.attribution as attr

    monkeypatch.setattr(attr, "patch", lambda *a, **k: contextlib.nullcontext())
    ro = Rollouts.open(toy_rollouts)
    rows = sample_rows(ro.steps(), 8, seed=0)
    ch, _, _ = feature_changes(ToyPolicy(), toy_sae(TOY_SITE), TOY_SITE, recorded_observations(ro, rows), np.arange(8),
                               [FEATURE_PLUS_X, FEATURE_PLUS_Y])
    assert np.all(ch == 0)


def test_token_kind_restricts_the_edit(toy_rollouts):
    """On the state token alone (read by nothing after block 0), zeroing +x changes nothing."""
    ro = Rollouts.open(toy_rollouts)
    rows = sample_rows(ro.steps(), 8, seed=0)
    obs = recorded_observations(ro, rows)
    ch, _, _ = feature_changes(ToyPolicy(), toy_sae(TOY_SITE), TOY_SITE, obs, np.arange(8), [FEATURE_PLUS_X],
                               token_kind="state")
    act, _, _ = feature_changes(ToyPolicy(), toy_sae(TOY_SITE), TOY_SITE, obs, np.arange(8), [FEATURE_PLUS_X],
                                token_kind="action")
    assert np.all(ch == 0) and act.mean() > 0.3


def test_attribution_ranking_in_the_zero_out_tables(tmp_path):
    """rank reads the attribution (the fifth ranking, +x and +y first); the zero-out zeroes its top-K and reports its
    rank correlation with the per-feature closed-loop ΔSR and its cost beside one rollout."""
    from eventsae.experiments.defs.zero_out import ZeroOutConfig, plan_zero_out
    from eventsae.experiments.run import run_experiment
    from eventsae.experiments.toy import toy_engine, toy_factories
    from eventsae.ranking.codes import CodesConfig, CodesStore, compute_codes
    from eventsae.ranking.scoring import RankConfig, RankingResult, rank

    run = tmp_path
    record_toy_rollouts(run)
    codes = CodesStore(compute_codes(run, toy_sae(TOY_SITE), CodesConfig(site=TOY_SITE), progress=False))
    run_attribution(run, AttributionConfig(site=TOY_SITE, rows=40, token_kind="action"), ToyPolicy, toy_sae(TOY_SITE),
                    codes.alive)
    steps = Rollouts.open(run).steps()
    ev = steps[steps["t"].isin([1, 6])][["episode", "task", "t"]].assign(recurring=True)
    ev["cluster"] = ev["task"] + ":" + ev["t"].astype(str)
    (run / "events").mkdir(exist_ok=True)
    ev.to_parquet(run / "events" / "clusters.parquet", index=False)
    rk = RankingResult.open(rank(run, RankConfig(site=TOY_SITE, k=3), progress=False))
    assert set(rk.rankings["attribution"][:2]) == {FEATURE_PLUS_X, FEATURE_PLUS_Y}
    engine = toy_engine(n_seeds=6, tasks=TASKS, batch_size=6, max_steps=12)
    t = run_experiment(run, plan_zero_out(ZeroOutConfig(site=TOY_SITE, token_kind="action"), engine, rk), engine,
                       progress=False, **toy_factories())
    summary = t["zero_out_summary"].set_index("ranking")
    assert "attribution" in summary.index and summary.loc["attribution", "ranking_title"] == "Action attribution"
    per = t["zero_out_per_feature"]
    assert per["attribution"].notna().all()
    screen = t["zero_out_attribution"].iloc[0]
    assert screen["measure"] == "action_l2" and screen["n_rows"] == 40
    assert screen["n_features_zeroed"] == per["feature"].nunique() >= 3
    assert screen["spearman_rho"] < 0  # the features that move the action most are the ones whose zero-out fails
    assert screen["attribution_s"] > 0 and screen["rollout_s"] > 0
    assert screen["one_rollout_per_feature_s"] == pytest.approx(screen["rollout_s"] * int(codes.alive.sum()))


def test_rank_command_runs_the_attribution_with_the_recorded_policy(tmp_path, monkeypatch):
    """`eventsae rank --attribution-rows N` re-runs the recorded policy (here the toy one, opened by a stand-in for
    open_policy) and ranks by the attribution beside the paper's rankings."""
    import json

    from typer.testing import CliRunner

    import eventsae.cli.rank as cli_rank
    import eventsae.experiments.context as context
    import eventsae.policies.resolve as resolve
    from eventsae.cli import _register_all, app

    _register_all()
    run = tmp_path
    record_toy_rollouts(run)
    opened = []
    monkeypatch.setattr(resolve, "open_policy", lambda spec: opened.append(spec) or ToyPolicy())
    monkeypatch.setattr(context, "load_site_sae", lambda run_dir, site: toy_sae(site))
    monkeypatch.setattr(cli_rank, "ensure_codes", _toy_codes)  # the toy SAE has no folder in the run
    steps = Rollouts.open(run).steps()
    ev = steps[steps["t"].isin([1, 6])][["episode", "task", "t"]].assign(recurring=True)
    ev["cluster"] = ev["task"] + ":" + ev["t"].astype(str)
    (run / "events").mkdir()
    ev.to_parquet(run / "events" / "clusters.parquet", index=False)
    res = CliRunner().invoke(app, ["rank", "--run", str(run), "--site", TOY_SITE, "--k", "2", "--aggregation", "mean",
                                   "--attribution-rows", "30", "--token-kind", "action", "--no-progress"],
                             terminal_width=200)
    assert res.exit_code == 0, (res.output, res.exception)
    assert opened == ["toy"] and "attribution action_l2 over 30 rows" in res.output
    ranks = json.loads((RunLayout(run).rankings(TOY_SITE) / "rankings.json").read_text())
    assert set(ranks["attribution"]) == {FEATURE_PLUS_X, FEATURE_PLUS_Y}


def _toy_codes(run, site, agg, **kwargs):
    from eventsae.ranking.codes import CodesConfig, CodesStore, compute_codes

    return CodesStore(compute_codes(run, toy_sae(site), CodesConfig(site=site, aggregation=agg), progress=False))


def test_rank_attribution_opens_the_policy_on_ranks_device(tmp_path, monkeypatch):
    """`eventsae rank --device D --attribution-rows N` re-runs the policy opened on D (the device its codes use), and
    `--device cuda` where torch sees no GPU is refused naming the option before anything is computed."""
    import torch
    from typer.testing import CliRunner

    import eventsae.cli.rank as cli_rank
    import eventsae.experiments.context as context
    import eventsae.policies.resolve as resolve
    from eventsae import devices
    from eventsae.cli import _register_all, app

    _register_all()
    run = tmp_path
    record_toy_rollouts(run)
    argv = ["rank", "--run", str(run), "--site", TOY_SITE, "--k", "2", "--aggregation", "mean", "--attribution-rows",
            "30", "--token-kind", "action", "--no-progress"]
    with monkeypatch.context() as m:
        m.setattr(torch.cuda, "is_available", lambda: False)
        res = CliRunner().invoke(app, [*argv, "--device", "cuda"], terminal_width=200)
        assert res.exit_code == 2 and "--device" in res.output and "no CUDA device" in res.output, res.output
        assert not RunLayout(run).attribution(TOY_SITE).exists()
    # "cuda" stands for a device this machine has (the toy policy and its SAE run on the host whatever is asked)
    monkeypatch.setattr(devices, "resolve_device", lambda name=None: "cuda" if name == "cuda" else "cpu")
    opened = []
    monkeypatch.setattr(resolve, "open_policy", lambda spec: opened.append((spec, devices.requested_device()))
                        or ToyPolicy())
    monkeypatch.setattr(context, "load_site_sae", lambda run_dir, site: toy_sae(site))
    monkeypatch.setattr(cli_rank, "ensure_codes", _toy_codes)
    _toy_clusters(run)
    res = CliRunner().invoke(app, [*argv, "--device", "cuda"], terminal_width=200)
    assert res.exit_code == 0, (res.output, res.exception)
    assert opened == [("toy", "cuda")] and "attribution action_l2 over 30 rows" in res.output


def test_the_study_rank_stage_opens_the_attribution_policy_on_its_device(tmp_path, monkeypatch):
    """The study's rank stage passes its device to the policy its attribution re-runs, as to its codes."""
    import eventsae.experiments.context as context
    import eventsae.policies.resolve as resolve
    from eventsae import devices
    from eventsae.pipeline import RankStageConfig, _rank_run

    record_toy_rollouts(tmp_path)
    _toy_clusters(tmp_path)
    monkeypatch.setattr(devices, "resolve_device", lambda name=None: "cuda" if name == "cuda" else "cpu")
    opened, coded = [], []
    monkeypatch.setattr(resolve, "open_policy", lambda spec: opened.append((spec, devices.requested_device()))
                        or ToyPolicy())
    monkeypatch.setattr(context, "load_site_sae", lambda run_dir, site: toy_sae(site))
    monkeypatch.setattr(context, "ensure_codes", lambda run, site, agg, **kw: coded.append(kw.get("device"))
                        or _toy_codes(run, site, agg))
    cfg = RankStageConfig(sites=[TOY_SITE], k=2, w=2, edge="truncate", seed=0, heatmap_features=0,
                          aggregation={TOY_SITE: "mean"}, token_kind="action", device="cuda", policy="toy",
                          attribution_rows=10)
    out = _rank_run(RunLayout(tmp_path), cfg, None)
    assert coded == ["cuda"] and opened == [("toy", "cuda")]
    assert "attribution action_l2 over 10 rows" in str(out)


def test_the_study_rank_stage_attributes_the_first_site_only_when_asked(tmp_path, monkeypatch):
    """attribution_sites='first' (the quick profile) scores the attribution at a policy's first listed site only: the
    second site's rankings are made without it and count as done without it; 'all' scores both."""
    import eventsae.experiments.context as context
    import eventsae.policies.resolve as resolve
    from eventsae.pipeline import RankStageConfig, _rank_done, _rank_run
    from eventsae.ranking.attribution import attribution_ready

    second = "backbone.blocks.1.hook_resid_post"
    record_toy_rollouts(tmp_path, sites=(TOY_SITE, second))
    _toy_clusters(tmp_path)
    monkeypatch.setattr(resolve, "open_policy", lambda spec: ToyPolicy())
    monkeypatch.setattr(context, "load_site_sae", lambda run_dir, site: toy_sae(site))
    monkeypatch.setattr(context, "ensure_codes", _toy_codes)
    base = dict(sites=[TOY_SITE, second], k=2, w=2, edge="truncate", seed=0, heatmap_features=0,
                aggregation={TOY_SITE: "mean", second: "mean"}, token_kind="action", policy="toy", attribution_rows=10)
    first = RankStageConfig(**base, attribution_sites="first")
    assert (first.attributed(TOY_SITE), first.attributed(second)) == (True, False)
    out = _rank_run(RunLayout(tmp_path), first, None)
    assert "attribution action_l2 over 10 rows" in str(out)
    assert attribution_ready(tmp_path, TOY_SITE) and not attribution_ready(tmp_path, second)
    ranks = {s: rundir.read_json(RunLayout(tmp_path).rankings(s) / "rankings.json") for s in (TOY_SITE, second)}
    assert "attribution" in ranks[TOY_SITE] and "attribution" not in ranks[second]
    assert _rank_done(RunLayout(tmp_path), first)
    every = RankStageConfig(**base, attribution_sites="all")
    assert not _rank_done(RunLayout(tmp_path), every)  # the second site's attribution is missing
    _rank_run(RunLayout(tmp_path), every, None)
    assert attribution_ready(tmp_path, second) and _rank_done(RunLayout(tmp_path), every)
    assert "attribution" in rundir.read_json(RunLayout(tmp_path).rankings(second) / "rankings.json")


def _toy_clusters(run) -> None:
    """Recurring events at t = 1 and t = 6 of every toy episode (one cluster per task and step)."""
    import pandas as pd

    steps = Rollouts.open(run).steps()
    ev = pd.DataFrame(steps.loc[steps["t"].isin([1, 6]), ["episode", "task", "t"]]).assign(recurring=True)
    ev["cluster"] = ev["task"] + ":" + ev["t"].astype(str)
    (run / "events").mkdir()
    ev.to_parquet(run / "events" / "clusters.parquet", index=False)
