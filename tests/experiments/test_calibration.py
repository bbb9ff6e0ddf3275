"""The calibration experiment's ranks, numbers and verdict on planted numbers, and the control profile."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from eventsae.experiments.defs.calibration import (
    CRITERIA,
    arm_numbers,
    calibration_row,
    criteria,
    feature_ranks,
    is_planted,
    verdict,
)
from eventsae.ranking.scoring import RankingResult

N = 30  # 6 tasks x 5 seeds, as the control profile


def _rankings(R_event, R_task, alive, random_alive=(7,), k=3) -> RankingResult:
    R_event, R_task, alive = np.asarray(R_event, float), np.asarray(R_task, float), np.asarray(alive, bool)
    return RankingResult(path=Path("."), rankings={"event_aligned": [], "window_mean": [], "task_mean": [],
                                                    "random_alive": list(random_alive)}, k=k, A=np.zeros((1, alive.size)),
                         B=np.zeros((1, alive.size)), R_event=R_event, R_window=R_event[::-1].copy(), R_task=R_task,
                         alive=alive, clusters=pd.DataFrame())


def test_ranks_count_the_alive_features_ahead_with_ties_to_the_lower_index():
    #                 f0   f1   f2   f3   f4   f5   f6   f7
    R_event = [0.9, 0.5, 0.5, 0.1, 2.0, 0.5, 0.0, 0.3]
    R_task = [9.0, 1.0, 1.0, 5.0, 0.5, 0.2, 0.1, 3.0]
    alive = [1, 1, 1, 1, 0, 1, 1, 1]  # f4 is dead: its large score counts for nothing
    rk = _rankings(R_event, R_task, alive)
    assert feature_ranks(rk, 0)["rank_event_aligned"] == 1  # f4 (2.0) is dead
    assert feature_ranks(rk, 2)["rank_event_aligned"] == 3  # f0, then f1 (a tie, lower index)
    assert feature_ranks(rk, 5)["rank_event_aligned"] == 4
    assert feature_ranks(rk, 2)["rank_task_mean"] == 5  # f0, f3, f7, f1
    got = feature_ranks(rk, 4)
    assert np.isnan(got["rank_event_aligned"]) and np.isnan(got["rank_task_mean"])
    assert feature_ranks(rk, 7)["rank_random_alive"] == 1 and np.isnan(feature_ranks(rk, 0)["rank_random_alive"])
    # the ranks agree with the rankings' own order (top_k) over every alive feature
    from eventsae.ranking.stability import top_k

    order = top_k(rk.R_task, rk.alive, int(rk.alive.sum()))
    assert [feature_ranks(rk, f)["rank_task_mean"] for f in order] == list(range(1, len(order) + 1))


def _outcomes(lost: int, base_fail: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Baseline [N] with ``base_fail`` failures; a condition losing ``lost`` of the baseline's successes."""
    base = np.ones(N, int)
    base[:base_fail] = 0
    y = base.copy()
    y[base_fail:base_fail + lost] = 0
    return y[None, :], base


def _meta(**over):
    meta = {"site": "expert.blocks.3.hook_resid_post", "policy": "planted:flow-vla", "k": 3, "min_cos": 0.5,
            "plant_feature": 11, "plant_cos": 0.92, "decoy_feature": 4, "decoy_cos": 0.95,
            "plant_ranks": {"rank_event_aligned": 2.0, "rank_window_mean": 5.0, "rank_task_mean": 24.0,
                            "rank_random_alive": np.nan},
            "decoy_ranks": {"rank_event_aligned": 40.0, "rank_window_mean": 3.0, "rank_task_mean": 1.0,
                            "rank_random_alive": np.nan}}
    for key, v in over.items():
        if isinstance(v, dict):
            meta[key] = {**meta[key], **v}
        else:
            meta[key] = v
    return meta


def _row(meta=None, plant_lost=6, decoy_lost=0, topk_lost=(0, 6)):
    """A calibration row from planted outcomes: the plant's zero-out loses ``plant_lost`` of 26 successes."""
    base = _outcomes(0)[1]
    arms = {}
    for arm, lost in (("plant", plant_lost), ("decoy", decoy_lost), ("event_aligned", topk_lost[0]),
                      ("task_mean", topk_lost[1])):
        Y = _outcomes(lost)[0]
        if arm in ("event_aligned", "task_mean"):  # K = 3 features, the first carries the loss
            Y = np.vstack([Y, np.repeat(base[None], 2, axis=0)])
        arms[arm] = {**arm_numbers(Y, base, seed=0), "forward_reach": 0.5}
    return calibration_row(meta or _meta(), arms, N, float(base.mean()))


def test_a_plant_found_event_aligned_and_causal_beside_an_inert_decoy_passes():
    row = _row()
    assert row["verdict"] == "pass" and verdict(row) == "pass"
    assert row["delta_sr_plant"] == pytest.approx(-6 / N) and row["delta_sr_plant_hi"] < 0
    assert row["delta_sr_decoy"] == 0 and row["delta_sr_decoy_lo"] < 0 < row["delta_sr_decoy_hi"]
    assert row["p_plant"] < 0.05 and row["p_decoy"] == 1.0
    assert row["delta_sr_task_mean"] == pytest.approx(-6 / N / 3)  # the K-feature mean
    assert (row["plant_feature"], row["plant_rank_task_mean"], row["decoy_rank_task_mean"]) == (11, 24.0, 1.0)
    crit = criteria(row)
    assert [c["criterion"] for c in crit] == [*CRITERIA, "overall"] and all(c["passed"] for c in crit)
    assert all(row[f"criterion_{c}"] == "pass" for c in CRITERIA)
    assert "top-3" in crit[1]["requirement"] and crit[1]["measured"] == "rank 2"


@pytest.mark.parametrize("case, failing", [
    (dict(meta=_meta(plant_cos=0.3)), "features_found"),
    (dict(meta=_meta(decoy_cos=0.2)), "features_found"),
    (dict(meta=_meta(plant_ranks={"rank_event_aligned": 4.0})), "plant_event_aligned_topk"),
    (dict(meta=_meta(decoy_ranks={"rank_event_aligned": np.nan, "rank_window_mean": np.nan, "rank_task_mean": np.nan})),
     "features_found"),  # a dead decoy feature was not learned
    (dict(meta=_meta(plant_ranks={"rank_task_mean": 3.0})), "plant_not_task_mean_topk"),
    (dict(plant_lost=1), "plant_lowers_sr"),  # one lost pair: the interval reaches 0
    (dict(plant_lost=0), "plant_lowers_sr"),
    (dict(decoy_lost=8), "decoy_inert"),
])
def test_each_criterion_fails_alone_and_the_verdict_names_it(case, failing):
    row = _row(**case)
    assert row["verdict"] == f"fail: {failing}", row["verdict"]
    crit = {c["criterion"]: c for c in criteria(row)}
    assert not crit[failing]["passed"] and not crit["overall"]["passed"]
    assert crit["overall"]["measured"] == f"failed: {failing}"
    assert all(c["passed"] for name, c in crit.items() if name not in (failing, "overall"))


def test_a_dead_plant_feature_is_neither_found_nor_event_aligned():
    row = _row(meta=_meta(plant_ranks={"rank_event_aligned": np.nan, "rank_window_mean": np.nan,
                                       "rank_task_mean": np.nan}))
    assert row["verdict"] == "fail: features_found, plant_event_aligned_topk"
    crit = {c["criterion"]: c for c in criteria(row)}
    assert "plant feature 11 |cos| 0.92 (dead)" in crit["features_found"]["measured"]
    assert crit["plant_event_aligned_topk"]["measured"] == "dead" and crit["plant_not_task_mean_topk"]["passed"]


def test_the_phase_independent_plant_fails_naming_every_failed_criterion():
    """The twin's plant: still causal, but not event-locked and heavier than the task-mean top-K's last."""
    row = _row(meta=_meta(plant_ranks={"rank_event_aligned": 57.0, "rank_task_mean": 2.0}))
    assert row["verdict"] == "fail: plant_event_aligned_topk, plant_not_task_mean_topk"
    assert row["criterion_plant_lowers_sr"] == "pass" and row["criterion_decoy_inert"] == "pass"


def test_a_decoy_that_raises_sr_is_not_inert():
    base = np.zeros(N, int)
    base[:10] = 1
    up = base.copy()
    up[10:20] = 1
    d = arm_numbers(up[None], base, seed=0)
    assert d["delta_sr_lo"] > 0
    row = _row()
    row.update({f"delta_sr_decoy{s}": d[f"delta_sr{s}"] for s in ("", "_lo", "_hi")})
    assert verdict(row) == "fail: decoy_inert"


def test_the_site_gate_is_read_not_obeyed(tmp_path):
    """The calibration runs at a site the Hooked SR gate refused (its edits are residual-preserving) and says so."""
    from eventsae.experiments.defs.calibration import site_gate
    from eventsae.io import atomic_write_json
    from eventsae.layout import RunLayout

    assert site_gate(tmp_path, "s") == "not run"
    atomic_write_json(RunLayout(tmp_path).site_choice, {"site": None, "refused": {"s": "Hooked SR 62.5% below"}})
    assert site_gate(tmp_path, "s") == "refused: Hooked SR 62.5% below" and site_gate(tmp_path, "t") == "passed"
    row = _row(meta=_meta(site_gate="refused: Hooked SR 62.5% below"))
    assert row["site_gate"] == "refused: Hooked SR 62.5% below" and row["verdict"] == "pass"


def test_planted_specs_and_checkpoints_are_recognised(tmp_path):
    assert is_planted("planted:flow-vla") and is_planted("planted:flow-vla?phase=always")
    assert not is_planted("flow-vla") and not is_planted(tmp_path / "nothing")
    for kind, want in (("planted-flow", True), ("flow", False)):
        (tmp_path / kind).mkdir()
        (tmp_path / kind / "config.json").write_text(json.dumps({"policy": {"kind": kind}}))
        assert is_planted(tmp_path / kind) is want


def test_control_profile_names_the_planted_policy_and_its_twin():
    from eventsae.experiments.study_runner import enabled_experiments
    from eventsae.study import PROFILES, profile_config

    cfg = profile_config("control")
    assert "control" in PROFILES and cfg.profile == "control"
    # on the first phase-suite flow VLA, on which the planted construction was made (docs/policies.md)
    assert [(p.name, p.policy) for p in cfg.policies] == [("flow-vla-planted", "planted:flow-vla-v1"),
                                                           ("flow-vla-planted-always", "planted:flow-vla-v1?phase=always")]
    assert all(p.sites[0] == "expert.blocks.3.hook_resid_post" for p in cfg.policies)
    assert cfg.experiments.primary is None
    for p in cfg.policies:
        assert enabled_experiments(cfg, p) == ["fidelity", "zero_out", "calibration"]
    # the built-in policies of the other profiles are not planted: the calibration records why it did not run
    from types import SimpleNamespace

    from eventsae.experiments.registry import ExperimentSkipped, get_experiment

    quick = profile_config("quick")
    for p in quick.policies:
        assert "calibration" in enabled_experiments(quick, p)
        with pytest.raises(ExperimentSkipped, match=f"{p.policy} is not a planted policy"):
            get_experiment("calibration").study(SimpleNamespace(plan=p))  # pyright: ignore[reportArgumentType]
    # --profile control is a choice of the command, and its config prints as it is
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    _register_all()
    res = CliRunner().invoke(app, ["demo", "--profile", "control", "--print-config"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output) == cfg.model_dump(mode="json")
    assert "control" in CliRunner().invoke(app, ["demo", "--help"], terminal_width=200).output


def test_the_calibration_tables_carry_each_arms_phase_outcomes():
    """Planted trials: the plant's arm never grasps, the decoy's and the baseline grasp on every pick-place trial."""
    from eventsae.envs.base import PHASES
    from eventsae.experiments.defs.calibration import ARMS, tables_calibration
    from eventsae.experiments.registry import ExperimentPlan

    def trial(cond, seed, grasped):
        return {"condition": cond, "task": "pick-place-v3", "seed": seed, "variation": 0, "success": int(grasped),
                "phases_known": True, "diagnostics": {}, "reached_step": 3.0,
                "grasped_step": 5.0 if grasped else np.nan, "lifted_step": np.nan, "placed_step": np.nan}

    conds = {arm: f"latent_edit|s|f={i}|a=0|tk=all" for i, arm in enumerate(ARMS)}
    rows = [trial("baseline", s, True) for s in range(4)]
    rows += [trial(c, s, arm != "plant") for arm, c in conds.items() for s in range(4)]

    class DB:
        def trials(self):
            return pd.DataFrame(rows)

    plan = ExperimentPlan("calibration", [], [{"arm": a, "condition": c} for a, c in conds.items()], _meta())
    row = tables_calibration(DB(), plan)["calibration"].iloc[0]  # pyright: ignore[reportArgumentType]
    assert row["grasped_rate_baseline"] == 1 and row["grasped_step_baseline"] == 5
    assert row["grasped_rate_plant"] == 0 and np.isnan(row["grasped_step_plant"])
    assert row["grasped_rate_decoy"] == 1 and row["reached_rate_plant"] == 1
    cols = list(tables_calibration(DB(), plan)["calibration"].columns)  # pyright: ignore[reportArgumentType]
    assert cols.index("verdict") < cols.index(f"{PHASES[0]}_rate_baseline")  # appended after the verdict
    per_task = tables_calibration(DB(), plan)["calibration_per_task"].set_index("arm")  # pyright: ignore[reportArgumentType]
    assert per_task.loc["plant", "grasped_rate_arm"] == 0 and per_task.loc["plant", "grasped_rate_baseline"] == 1
    assert per_task.loc["decoy", "grasped_rate_arm"] == 1 and per_task.loc["decoy", "grasped_step_arm"] == 5


class _Dictionary:
    """An SAE stand-in: only its decoder rows W_dec [m, d]."""

    def __init__(self, rows):
        import torch

        self.W_dec = torch.as_tensor(np.asarray(rows, np.float32))


def _tiled(d=16):
    """A plant u = e_0 tiled by rows 1, 2, 3 (0.6 u + 0.8 r_i, the r_i at 120 degrees in the e_1, e_2 plane, so the three
    sum to 1.8 u), a dead row 4 along u, a natural row 5 at cos 0.2, a row 6 at cos -0.7 and a row 0 orthogonal to u."""
    u = np.eye(d)[0]
    rows = [np.eye(d)[5]]
    for a in (0, 2 * np.pi / 3, 4 * np.pi / 3):
        rows.append(0.6 * u + 0.8 * (np.cos(a) * np.eye(d)[1] + np.sin(a) * np.eye(d)[2]))
    rows.append(u)  # dead
    rows.append(0.2 * u + np.sqrt(1 - 0.04) * np.eye(d)[3])
    rows[2] = rows[2] * 3.0  # a row's norm does not change its |cos|
    rows[3] = 0.59 * u + np.sqrt(1 - 0.59**2) * (np.cos(4 * np.pi / 3) * np.eye(d)[1] + np.sin(4 * np.pi / 3) * np.eye(d)[2])
    rows.append(-0.7 * u + np.sqrt(1 - 0.49) * np.eye(d)[4])  # subtracts u: not a feature of its presence
    alive = np.array([1, 1, 1, 1, 0, 1, 1], bool)
    return _Dictionary(rows), u, alive


def test_the_saes_features_for_a_tiled_direction_are_its_alive_rows_above_the_threshold_best_first():
    import torch

    from eventsae.policies.planted import matching_feature, matching_features, span_cos

    sae, u, alive = _tiled()
    direction = torch.tensor(u, dtype=torch.float32)
    got = matching_features(sae, direction, alive, 0.4)
    assert [f for f, _ in got] == [1, 2, 3] and [round(c, 2) for _, c in got] == [0.6, 0.6, 0.59]
    assert matching_feature(sae, direction) == (4, pytest.approx(1.0))  # the best row is dead: not a feature
    assert [f for f, _ in matching_features(sae, direction, alive, 0.15)] == [1, 2, 3, 5]
    assert span_cos(sae, [1, 2, 3], direction) == pytest.approx(1.0, abs=1e-6)  # together they hold all of u
    assert span_cos(sae, [1], direction) == pytest.approx(0.6, abs=1e-6) and span_cos(sae, [], direction) == 0.0


def test_a_tiled_plant_is_ranked_by_its_best_member_and_zeroed_as_one_set():
    from eventsae.experiments.defs.calibration import CalibrationConfig, plan_calibration
    from eventsae.experiments.toy import toy_engine

    #                 f0   f1   f2   f3   f4   f5   f6   f7
    R_event = [3.0, 0.9, 2.0, 0.1, 0.2, 2.5, 0.0, 0.3]
    R_task = [9.0, 0.5, 0.6, 0.4, 5.0, 8.0, 7.0, 3.0]
    rk = _rankings(R_event, R_task, [1] * 8)
    found = {"plant_feature": 1, "plant_cos": 0.6, "plant_features": [1, 2, 3], "plant_span_cos": 0.99,
             "decoy_feature": 4, "decoy_cos": 0.98}
    plan = plan_calibration(CalibrationConfig(site="s", k=3), toy_engine(), rk, found)
    plant = [it for it in plan.layout if it["arm"] == "plant"]
    assert len(plant) == 1 and plant[0]["features"] == [1, 2, 3]  # one condition zeroes the whole set
    cond = next(c for c in plan.requests if c.id == plant[0]["condition"])
    assert tuple(cond.features) == (1, 2, 3) and cond.alpha == 0.0
    # the set's ranks are its best member's: f2 is 3rd event-aligned (after f0, f5) and 6th task-mean
    assert plan.meta["plant_ranks"]["rank_event_aligned"] == 3 and plan.meta["plant_ranks"]["rank_task_mean"] == 6
    assert plan.meta["decoy_features"] == [4]  # no set given: the best match alone
    row = _row(meta={**_meta(), **{k: plan.meta[k] for k in ("plant_features", "plant_span_cos", "plant_ranks")}})
    assert row["verdict"] == "pass" and row["plant_features"] == "1 2 3" and row["plant_span_cos"] == 0.99
    assert "with features 2 3 (span |cos| 0.99)" in criteria(row)[0]["measured"]
    # a member in the task-mean top-K fails the magnitude criterion even when the best match is not there
    heavy = plan_calibration(CalibrationConfig(site="s", k=3), toy_engine(), rk, {**found, "plant_features": [1, 2, 7]})
    row = _row(meta={**_meta(), "plant_features": [1, 2, 7], "plant_ranks": heavy.meta["plant_ranks"]})
    assert heavy.meta["plant_ranks"]["rank_task_mean"] == 5 and row["verdict"] == "pass"  # f7 is 5th: out of a top-3
    row = _row(meta={**_meta(k=5), "plant_features": [1, 2, 7], "plant_ranks": heavy.meta["plant_ranks"]})
    assert row["verdict"] == "fail: plant_not_task_mean_topk"
