"""The experiment definitions on the toy world, with rankings planted so that the answers are known.

Rankings come from ``rank()`` on synthetic codes in which feature 0 (+x) pulses at the
reach-right events and feature 2 (+y) at the reach-up events (so they top the
event-aligned ranking), while features 9 and 13 are constant and high (so they top
task-mean and window-mean). In the toy policy +x carries all motion on reach-right and
+y on reach-up; features 9 and 13 never fire on the real hidden states.
"""

import json

import numpy as np
import pandas as pd
import pytest

from eventsae.experiments.defs.alpha_sweep import AlphaSweepConfig, plan_alpha_sweep
from eventsae.experiments.defs.fidelity import FidelityConfig, plan_fidelity
from eventsae.experiments.defs.hook_sites import HookSitesConfig, plan_hook_sites
from eventsae.experiments.defs.joint_dropout import JointDropoutConfig, plan_joint_dropout
from eventsae.experiments.defs.steering import SteeringConfig, plan_steering
from eventsae.experiments.defs.target_offtarget import TargetOffTargetConfig, plan_target_offtarget
from eventsae.experiments.defs.zero_out import ZeroOutConfig, plan_zero_out
from eventsae.experiments.engine.db import TrialDB, db_path
from eventsae.experiments.run import run_experiment
from eventsae.experiments.toy import TOY_SITE, toy_engine, toy_factories
from eventsae.layout import RunLayout
from eventsae.ranking.codes import AggregationConfig, write_codes
from eventsae.ranking.scoring import RankConfig, RankingResult, rank

MLP_SITE = "backbone.blocks.0.hook_mlp_out"


def _write_events(run, rows):
    ev = pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"])
    ev["rank"] = 0
    (run / "events").mkdir(parents=True, exist_ok=True)
    ev.to_parquet(run / "events" / "clusters.parquet", index=False)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    rng = np.random.default_rng(0)
    m, T = 32, 40
    eps, rows = {}, []
    for e in range(8):
        task = "reach-right" if e < 4 else "reach-up"
        z = (rng.random((T, m)) < 0.2) * rng.gamma(1.0, 0.05, (T, m))
        t = np.arange(T)
        f = 0 if task == "reach-right" else 2
        for te in (10, 28):
            z[:, f] += 2.0 * np.exp(-0.5 * (t - te) ** 2)
            rows.append((e, task, te, f"{task}-c{te}", True))
        z[:, 9] += 5.0
        z[:, 13] += 4.0
        eps[e] = z.astype(np.float32)
    _write_events(run, rows)
    for site in (TOY_SITE, MLP_SITE):
        write_codes(RunLayout(run).codes(site, AggregationConfig().tag), eps)
        rank(run, RankConfig(site=site, k=2), progress=False)
    rk = RankingResult.open(RunLayout(run).rankings(TOY_SITE))
    assert set(rk.rankings["event_aligned"]) == {0, 2}
    assert rk.rankings["task_mean"] == [9, 13] and rk.rankings["window_mean"] == [9, 13]
    engine = toy_engine(n_seeds=10, tasks=("reach-right", "reach-up"), batch_size=10)
    return {"run": run, "rk": rk, "engine": engine}


def _run(world, plan, **kw):
    return run_experiment(world["run"], plan, world["engine"], progress=False, **toy_factories(), **kw)


def test_zero_out_tables(world):
    plan = plan_zero_out(ZeroOutConfig(site=TOY_SITE, token_kind="action"), world["engine"], world["rk"])
    t = _run(world, plan)
    per = t["zero_out_per_feature"].drop_duplicates("feature").set_index("feature")  # 9, 13 are in two rankings
    assert per.loc[0, "delta_sr"] == pytest.approx(-0.5) and per.loc[0, "delta_sr_hi"] < 0
    assert per.loc[2, "delta_sr"] == pytest.approx(-0.5)
    assert per.loc[9, "delta_sr"] == 0 and per.loc[9, "delta_sr_lo"] < 0 < per.loc[9, "delta_sr_hi"]
    assert per.loc[0, "final_obj_goal_dist"] > per.loc[9, "final_obj_goal_dist"] + 0.1
    assert per.loc[0, "path_divergence"] > 0.05 and per.loc[9, "path_divergence"] == 0
    s = t["zero_out_summary"].set_index("ranking")
    assert s.loc["event_aligned", "sr"] == pytest.approx(0.5) and s.loc["event_aligned", "baseline_sr"] == 1.0
    assert s.loc["event_aligned", "delta_sr"] == pytest.approx(-0.5)
    assert s.loc["event_aligned", "delta_sr_hi"] < 0
    assert s.loc["task_mean", "delta_sr"] == 0 and s.loc["random_alive", "delta_sr"] == 0
    assert s.loc["event_aligned", "p_vs_random_features"] == pytest.approx(1 / 6)  # exact: C(4, 2) = 6 assignments
    assert s.loc["event_aligned", "p_vs_random_seeds"] < 0.01
    assert np.isnan(s.loc["random_alive", "p_vs_random_features"])
    out = RunLayout(world["run"]).experiment("zero_out")
    md = (out / "zero_out_summary.md").read_text()
    assert "Event-aligned" in md and "-50.0 [" in md
    assert json.loads((out / "plan.json").read_text())["layout"][0]["ranking"] == "event_aligned"


def test_zero_out_matched_controls_have_the_size_they_claim(world):
    """On the state token (whose edits at blocks.0 never reach the action, so every condition replays the baseline's
    states) the random-direction row edits exactly as much as event-aligned's zero-outs, where random-alive never
    fires; the matched-random row zeroes alive features outside every informed top-K."""
    rk = world["rk"]
    cfg = ZeroOutConfig(site=TOY_SITE, token_kind="state", rankings=["event_aligned", "task_mean", "random_alive"],
                        matched_controls=["event_aligned"])
    plan = plan_zero_out(cfg, world["engine"], rk)
    rows = list(dict.fromkeys(i["ranking"] for i in plan.layout))
    assert rows == ["event_aligned", "task_mean", "random_alive", "matched_random:event_aligned",
                    "random_direction:event_aligned"]
    matched = [i for i in plan.layout if i["ranking"] == "matched_random:event_aligned"]
    informed = set().union(*(rk.rankings[r] for r in ("event_aligned", "window_mean", "task_mean")))
    assert [i["target_feature"] for i in matched] == rk.rankings["event_aligned"]
    assert not {i["feature"] for i in matched} & informed and rk.alive[[i["feature"] for i in matched]].all()
    redirect = [i for i in plan.layout if i["ranking"] == "random_direction:event_aligned"]
    assert [i["feature"] for i in redirect] == rk.rankings["event_aligned"]
    assert all(i["condition"].startswith("redirect|") and i["matched_to"] == "event_aligned" for i in redirect)
    t = _run(world, plan)
    s = t["zero_out_summary"].set_index("ranking")
    ea, rd = s.loc["event_aligned"], s.loc["random_direction:event_aligned"]
    assert ea["rel_update"] > 1e-3 and rd["rel_update"] == pytest.approx(ea["rel_update"], rel=1e-6)
    assert rd["forward_reach"] == ea["forward_reach"] > 0.1 and rd["row_reach"] == ea["row_reach"]
    assert rd["path_divergence"] == 0 and ea["path_divergence"] == 0  # the same states: the sizes are comparable
    assert s.loc["random_alive", "rel_update"] < 0.01 * ea["rel_update"]  # the uniform control barely edits
    assert rd["matched_to"] == "event_aligned" and s.loc["event_aligned", "matched_to"] == ""
    assert np.isnan(s.loc["task_mean", "p_vs_random_direction_seeds"])  # no controls asked for task-mean
    assert list(t["zero_out_per_feature"]["ranking"].unique()) == ["event_aligned", "task_mean", "random_alive"]
    ctl = t["zero_out_controls_per_feature"]
    assert len(ctl) == 4 and set(ctl["matched_to"]) == {"event_aligned"}
    assert list(ctl.loc[ctl["ranking"] == "random_direction:event_aligned", "target_feature"]) == rk.rankings["event_aligned"]


def test_zero_out_lowers_sr_where_its_random_direction_of_the_same_size_does_not(world):
    """On the action token +x and +y carry all motion: zeroing them fails every reach of their task, while the same
    edits turned to a random direction fire on the same tokens and leave every reach successful. (Their closed-loop
    ‖Δx‖/‖x‖ differ: the zero-out stalls the robot where its features stay large, the redirected edit reaches the
    goal; per token the sizes are equal, as tests/test_interventions.py checks.)"""
    cfg = ZeroOutConfig(site=TOY_SITE, token_kind="action", rankings=["event_aligned", "random_alive"],
                        matched_controls=["event_aligned"])
    s = _run(world, plan_zero_out(cfg, world["engine"], world["rk"]))["zero_out_summary"].set_index("ranking")
    ea, rd, mr = s.loc["event_aligned"], s.loc["random_direction:event_aligned"], s.loc["matched_random:event_aligned"]
    assert ea["delta_sr"] == pytest.approx(-0.5) and ea["delta_sr_hi"] < 0
    assert rd["delta_sr"] == 0 and rd["forward_reach"] > 0.5 and rd["rel_update"] > 0.05
    assert mr["delta_sr"] == 0
    assert ea["p_vs_random_direction_seeds"] < 0.01 and ea["p_vs_matched_random_seeds"] < 0.01
    assert np.isnan(rd["p_vs_random_direction_seeds"]) and np.isnan(s.loc["random_alive", "p_vs_matched_random_seeds"])
    md = (RunLayout(world["run"]).experiment("zero_out") / "zero_out_summary.md").read_text()
    assert "Random-direction (event-aligned)" in md and "Matched-random (event-aligned)" in md


def test_primary_contrast_verdicts_on_planted_features(world):
    """Event-aligned's top features (+x, +y) carry all motion on the action token, task-mean's (9, 13) never fire:
    the contrast is supported; turned round it is contradicted; on the state token (edits never reach the action) it is
    not detected, and says how large a difference its trials could have seen. Its conditions are the zero-out's."""
    from eventsae.experiments.defs.primary_contrast import PrimaryContrastConfig, describe, plan_primary, verdict

    rk, engine = world["rk"], world["engine"]
    plan = plan_primary(PrimaryContrastConfig(site=TOY_SITE, token_kind="action"), engine, rk)
    zero = plan_zero_out(ZeroOutConfig(site=TOY_SITE, token_kind="action"), engine, rk)
    assert {i["condition"] for i in plan.layout} <= {i["condition"] for i in zero.layout}
    row = _run(world, plan)["primary_contrast"].iloc[0]
    assert row["verdict"] == "supported" and row["delta_contrast"] == pytest.approx(-0.5) and row["p_primary"] < 0.05
    assert row["delta_contrast_hi"] < 0 and "supported" in describe(row)
    back = plan_primary(PrimaryContrastConfig(site=TOY_SITE, token_kind="action", ranking="task_mean",
                                              against="event_aligned"), engine, rk)
    assert _run(world, back)["primary_contrast"].iloc[0]["verdict"] == "contradicted"
    assert verdict(-0.5, 0.001, 0.05, 0.0) == "no reach"  # an arm whose edits never fired says nothing
    state = plan_primary(PrimaryContrastConfig(site=TOY_SITE, token_kind="state"), engine, rk)
    row = _run(world, state)["primary_contrast"].iloc[0]
    assert row["verdict"] == "not detected" and row["delta_contrast"] == 0 and row["p_primary"] == 1
    assert 0 < row["detectable_difference"] <= 1 and "80% power" in describe(row)
    assert row["overlap"] == 0
    # window-mean and task-mean pick the same two features (9, 13): both arms run the same edits, a contrast of
    # zero by construction, which must not read as a null result with power
    same = plan_primary(PrimaryContrastConfig(site=TOY_SITE, token_kind="action", ranking="window_mean"), engine, rk)
    row = _run(world, same)["primary_contrast"].iloc[0]
    assert row["overlap"] == 1 and row["delta_contrast"] == 0 and row["verdict"] == "same features"
    assert "cannot test the claim" in describe(row) and "80% power" not in describe(row)
    assert verdict(0.0, 1.0, 0.05, 0.3, overlap=0.5) == "not detected"  # a partial overlap still tests something
    with pytest.raises(ValueError, match="two different rankings"):
        PrimaryContrastConfig(site=TOY_SITE, ranking="task_mean")


def test_zero_out_controls_need_firing_rates(world):
    import dataclasses

    from eventsae.rundir import RunDirError

    old = dataclasses.replace(world["rk"], rate=None)  # rankings written before firing rates were recorded
    with pytest.raises(RunDirError, match="re-run `eventsae rank"):
        plan_zero_out(ZeroOutConfig(site=TOY_SITE), world["engine"], old)
    plan = plan_zero_out(ZeroOutConfig(site=TOY_SITE, matched_controls=[]), world["engine"], old)
    assert {i["ranking"] for i in plan.layout} == {"event_aligned", "window_mean", "task_mean", "random_alive"}
    with pytest.raises(ValueError, match="not informed rankings"):
        ZeroOutConfig(site=TOY_SITE, matched_controls=["random_alive"])


def test_alpha_sweep_is_monotone_and_reuses_baseline(world):
    plan = plan_alpha_sweep(AlphaSweepConfig(site=TOY_SITE, token_kind="action", alphas=[0.0, 0.1, 0.5, 1.0],
                                             rankings=["event_aligned", "random_alive"]), world["engine"], world["rk"])
    assert {item["condition"] for item in plan.layout if item["alpha"] == 1.0} == {"baseline"}
    t = _run(world, plan)["alpha_sweep"]
    ev = t[t["ranking"] == "event_aligned"].sort_values("alpha")
    assert list(ev["delta_sr"].round(3)) == sorted(ev["delta_sr"].round(3))  # SR recovers as alpha -> 1
    assert ev["delta_sr"].iloc[0] == pytest.approx(-0.5) and ev["delta_sr"].iloc[-1] == 0
    assert (RunLayout(world["run"]).experiment("alpha_sweep") / "alpha_sweep.png").stat().st_size > 1000


def test_target_offtarget(world):
    plan = plan_target_offtarget(TargetOffTargetConfig(site=TOY_SITE, token_kind="action"), world["engine"], world["rk"])
    assert {(i["task"], i["feature"]) for i in plan.layout} == {("reach-right", 0), ("reach-up", 2)}
    t = _run(world, plan)
    s = t["target_offtarget"].iloc[0]
    assert s["event_clusters"] == 4 and s["target_sr"] == 0.0 and s["offtarget_sr"] == 1.0
    assert s["delta_target_hi"] < 0


def test_joint_dropout_and_steering(world):
    plan = plan_joint_dropout(JointDropoutConfig(sites=[TOY_SITE], n_features=6, seeds=[0, 1, 2]), world["engine"],
                              {TOY_SITE: world["rk"].alive})
    feats = [tuple(i["features"]) for i in plan.layout]
    assert len(set(feats)) == 3 and all(len(f) == 6 for f in feats)
    jd = _run(world, plan)["joint_dropout"].iloc[0]
    assert jd["n_seeds"] == 3 and 0 <= jd["dropout_sr_mean"] <= 1 and jd["delta_sr_lo"] <= jd["delta_sr"] <= jd["delta_sr_hi"]
    plan = plan_steering(SteeringConfig(site=TOY_SITE, feature=0, alpha=2.0, random_seeds=[0, 1], token_kind="action"),
                         world["engine"])
    st = _run(world, plan)["steering"].set_index("intervention")
    dv, rnd = st.loc["Decoder vector d_i"], st.loc["Random unit vector r"]
    assert dv["rho"] > 1 and dv["cos_after"] > dv["cos_before"]
    assert rnd["cos_after"] > rnd["cos_before"]
    assert dv["sr"] < 1.0  # pushing +x breaks reach-up


def test_joint_dropout_dose_response_at_one_site(world):
    """Dose levels (fractions of the alive features) run at dose_site only; dropping every alive feature removes +x
    and +y, so every reach fails, while one random feature (seed 0 draws neither) leaves SR at 100%."""
    from eventsae.experiments.defs.joint_dropout import dose_count

    assert dose_count(0.25, 992) == 248 and dose_count(0.001, 100) == 1 and dose_count(1.0, 7) == 7
    alive = world["rk"].alive
    n_alive = int(alive.sum())
    cfg = JointDropoutConfig(sites=[MLP_SITE, TOY_SITE], n_features=1, dose_fractions=[1.0], dose_site=TOY_SITE,
                             seeds=[0])
    plan = plan_joint_dropout(cfg, world["engine"], {MLP_SITE: alive, TOY_SITE: alive})
    assert [(i["site"], i["n_features"], i["intervention"]) for i in plan.layout] == [
        (MLP_SITE, 1, "dropout"), (TOY_SITE, 1, "dropout"), (TOY_SITE, n_alive, "dropout"),
        (TOY_SITE, n_alive, "random_direction")]  # the dose draw has its random-direction control, the probe none
    assert plan.layout[3]["features"] == plan.layout[2]["features"] and plan.layout[3]["condition"].startswith("redirect|")
    no_ctl = plan_joint_dropout(cfg.model_copy(update={"dose_controls": False}), world["engine"],
                                {MLP_SITE: alive, TOY_SITE: alive})
    assert [i["intervention"] for i in no_ctl.layout] == ["dropout"] * 3
    with pytest.raises(ValueError, match="dose_site"):
        JointDropoutConfig(sites=[TOY_SITE], dose_fractions=[0.5], dose_site=MLP_SITE)
    with pytest.raises(ValueError):
        JointDropoutConfig(sites=[TOY_SITE], dose_fractions=[1.5])
    one = plan.layout[1]["features"]
    assert not {0, 2} & set(one)
    plan = plan_joint_dropout(cfg.model_copy(update={"sites": [TOY_SITE]}), world["engine"], {TOY_SITE: alive})
    table = _run(world, plan)["joint_dropout"]
    jd = table[table["intervention"] == "dropout"].set_index("n_features")
    assert list(jd.index) == [1, n_alive] and jd.loc[n_alive, "fraction_of_alive"] == 1.0
    assert jd.loc[1, "delta_sr"] == 0.0 and jd.loc[1, "forward_reach"] < jd.loc[n_alive, "forward_reach"]
    assert jd.loc[n_alive, "delta_sr"] == -1.0 and jd.loc[n_alive, "delta_sr_hi"] < 0
    # the dose's control moves the same tokens by as much, in a random direction
    ctl = table[table["intervention"] == "random_direction"].set_index("n_features")
    assert list(ctl.index) == [n_alive]
    assert ctl.loc[n_alive, "rel_update"] == pytest.approx(jd.loc[n_alive, "rel_update"], rel=1e-6)
    assert ctl.loc[n_alive, "rel_update"] > 0.1
    assert ctl.loc[n_alive, "forward_reach"] == jd.loc[n_alive, "forward_reach"]
    assert 0 <= jd.loc[n_alive, "p_vs_control_seeds"] <= 1
    assert np.isnan(jd.loc[1, "p_vs_control_seeds"]) and np.isnan(ctl.loc[n_alive, "p_vs_control_seeds"])


def test_hook_sites_and_fidelity(world):
    rks = {s: RankingResult.open(RunLayout(world["run"]).rankings(s)) for s in (TOY_SITE, MLP_SITE)}
    plan = plan_hook_sites(HookSitesConfig(sites=[TOY_SITE, MLP_SITE], k=2, token_kind="action"), world["engine"], rks)
    t = _run(world, plan)
    hs = t["hook_sites"].set_index("site")
    assert hs.loc[TOY_SITE, "topk_sr_mean"] < hs.loc[MLP_SITE, "topk_sr_mean"]  # +x/+y never appear in the MLP output
    assert hs.loc[MLP_SITE, "hooked_sr"] == 1.0
    assert (RunLayout(world["run"]).experiment("hook_sites") / "hook_sites.png").exists()
    fid = _run(world, plan_fidelity(FidelityConfig(sites=[TOY_SITE]), world["engine"]),
               offline={TOY_SITE: {"fve": 0.99, "alive_frac": 0.5, "l0": 7.0}})["fidelity"].iloc[0]
    assert fid["raw_sr"] == 1.0 and fid["hooked_sr"] == 1.0 and fid["raw_sr_lo"] < 1.0 and fid["alive_pct"] == 50.0
    with TrialDB.open(db_path(world["run"])) as db:
        df = db.trials()
    assert not df.duplicated(["condition", "task", "seed", "variation"]).any()
    # the baseline was run once and shared by every experiment
    assert (df["condition"] == "baseline").sum() == 20


def test_pooled_primary_contrast_finds_a_drop_no_single_replicate_can():
    """Three replicates (training seeds) with a planted 20 pp difference on 30 pairs each: each alone is
    underpowered, pooled the sign-flip test over all 90 pairs detects it; without the difference it does not."""
    from eventsae.experiments.defs.primary_contrast import contrast_numbers, pooled_contrast

    rng = np.random.default_rng(5)

    def replicate(q_extra):
        base = (rng.random(30) < 0.8).astype(int)
        y_a = np.where(base == 1, rng.random(30) >= 0.05, rng.random(30) < 0.05).astype(float)
        y_r = np.where(base == 1, rng.random(30) >= 0.05 + q_extra, rng.random(30) < 0.05).astype(float)
        row = {"ranking": "event_aligned", "against": "task_mean", "K": 1,
               **contrast_numbers(y_r[None], y_a[None], base, 0.05, 0, 0.3)}
        pairs = pd.DataFrame({"task": "t", "seed": np.arange(30), "variation": 0, "y_ranking": y_r, "y_against": y_a,
                              "base": base})
        return row, pairs

    reps = [replicate(0.25) for _ in range(3)]
    pooled = pooled_contrast([p for _, p in reps], [r for r, _ in reps], 0.05)
    assert pooled["replicates"] == 3 and pooled["n"] == 90
    assert pooled["verdict"] == "supported" and pooled["delta_contrast_hi"] < 0
    assert pooled["detectable_difference"] < min(r["detectable_difference"] for r, _ in reps)
    assert sum(r["verdict"] == "supported" for r, _ in reps) < 3  # not every replicate alone
    null = [replicate(0.0) for _ in range(3)]
    assert pooled_contrast([p for _, p in null], [r for r, _ in null], 0.05)["verdict"] == "not detected"
    same = [({**r, "overlap": 1.0}, p) for r, p in null]
    assert pooled_contrast([p for _, p in same], [r for r, _ in same], 0.05)["verdict"] == "same features"
    mixed = [same[0], *null[1:]]  # one replicate's rankings coincide, the others' do not: still a test
    assert pooled_contrast([p for _, p in mixed], [r for r, _ in mixed], 0.05)["verdict"] == "not detected"
    with pytest.raises(ValueError, match="at least two"):
        pooled_contrast([reps[0][1]], [reps[0][0]], 0.05)
