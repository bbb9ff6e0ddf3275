"""The study's calibration against a known circuit: does the whole pipeline find a planted, event-locked feature?

It runs on a planted policy (:mod:`eventsae.policies.planted`: ``--policy planted:flow-vla``, or a saved checkpoint
of kind ``planted-flow``; in the study every other policy records that it was not run, and why), which carries a plant u (active only in the grasp window, read downstream, so removing
it breaks the grasp) and an inert high-mass decoy v at one site. In the run's SAE at that site it finds the
decoder rows closest to u and v (:func:`eventsae.policies.planted.matching_feature`, with their cosines) and the
SAE's features for the plant: every alive decoder row with cos >= ``member_cos`` (default 0.4;
:func:`~eventsae.policies.planted.matching_features`). An SAE can tile one large direction with several features that
fire together, each holding part of it (the plant on the standard profile's recordings: 1 to 4 such features, the
best at cos 0.59-0.88), so the plant is read as that set: its rank in every ranking of
``rankings/<site>/`` is its best member's (1-based over the alive features, ties by lower index as
:func:`eventsae.ranking.stability.top_k` orders them; random-alive: the position in its draw, else none), and its
zero-out zeroes every member at once, in closed loop on the study's trial engine, on the baseline's own episode seeds
(paired; a one-member set is the zero-out experiment's single-feature edit, so trials already run are reused). Beside
them it gives the zero-out of the event-aligned and task-mean top-K themselves (the zero-out experiment's trials),
since a magnitude ranking's ΔSR at this site is large too.

It runs at the plant's site whatever the fidelity experiment's Hooked SR gate said there (the row's ``site_gate``):
its zero-outs are residual-preserving (x + Dec(z') - Dec(z)), so the SAE's reconstruction error, which lowers Hooked
SR at the flow VLA's last expert block with or without a plant (and which the planted reader, by construction, reads
where it lies along u), is not part of them.

The check passes when every criterion of :data:`CRITERIA` holds:

=========================  ===============================================================================
features_found             the decoder rows matching u and v are alive and have |cos| >= ``min_cos`` (the SAE learned them)
plant_event_aligned_topk   one of the plant's features is in the event-aligned top-K
plant_not_task_mean_topk   none of the plant's features is in the task-mean top-K
plant_lowers_sr            the zero-out of the plant's features has a paired 95% ΔSR interval wholly below 0
decoy_inert                the decoy feature's zero-out has a ΔSR interval that contains 0
=========================  ===============================================================================

With the plant made phase-independent (``planted:flow-vla?phase=always``) its removal breaks the grasp as much, but
it is no longer event-locked: the check is expected to fail there (on the event-aligned criterion), and a pass on
it would mean the event-aligned ranking does not need event alignment to find the plant.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import stats
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import BASELINE, Condition, EngineConfig
from eventsae.experiments.registry import (
    ExperimentError,
    ExperimentPlan,
    ExperimentSkipped,
    ExperimentSpec,
    ReportSection,
    Seed,
    TokenSet,
    register_experiment,
    study_default,
)
from eventsae.experiments.run import run_planned
from eventsae.experiments.tables import (
    arm_phase_columns,
    condition_trials,
    edit_reach,
    paired_outcomes,
    site_rankings,
    sr_columns,
    top_ranked,
    zero_condition,
)
from eventsae.ranking import RANKINGS, ranking_def
from eventsae.ranking.scoring import RankingResult

CRITERIA = {
    "features_found": "the SAE's decoder rows closest to the plant and the decoy are alive and have |cos| >= {min_cos:g}",
    "plant_event_aligned_topk": "one of the plant's features is in the event-aligned top-{k}",
    "plant_not_task_mean_topk": "none of the plant's features is in the task-mean top-{k}",
    "plant_lowers_sr": "the zero-out of the plant's features lowers SR: its paired 95% ΔSR interval lies below 0",
    "decoy_inert": "the decoy feature's zero-out is inert: its paired 95% ΔSR interval contains 0",
}
ARMS = ("plant", "decoy", "event_aligned", "task_mean")  # the zero-outs: the two features, then the two top-Ks


class CalibrationConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str = Field(description="the planted policy's plant site (expert.blocks.<L>.hook_resid_post)")
    k: int | None = Field(default=None, gt=0, description="top-K of the rank criteria (default: the rankings' K)")
    min_cos: float = Field(default=0.5, gt=0, le=1, description=(
        "least |cos| between the plant (decoy) direction and its matching decoder row for the SAE to have learned it"))
    member_cos: float = Field(default=0.4, gt=0, le=1, description=(
        "least cos between the plant direction and an alive decoder row for the row to be one of the plant's "
        "features (ranked by the best, zeroed together)"))
    token_kind: TokenSet = Field(default=None, description="edit only tokens of this kind (default: all)")
    seed: Seed = Field(default=study_default("seed"), description="seed of the top-K mean intervals and the p-values")


def is_planted(spec: str | Path) -> bool:
    """Whether a ``--policy`` value opens a planted policy: ``planted:...``, or a checkpoint folder of kind
    ``planted-flow`` (read from its config.json, without opening it)."""
    if str(spec).startswith("planted:"):
        return True
    cfg = Path(spec) / "config.json"
    try:
        return json.loads(cfg.read_text()).get("policy", {}).get("kind") == "planted-flow"
    except (OSError, ValueError, AttributeError):
        return False


def feature_ranks(rk: RankingResult, f: int) -> dict[str, float]:
    """``rank_<ranking>`` of feature ``f`` in every ranking: its 1-based place among the alive features by that
    ranking's score (ties: lower index first, as top_k), NaN for a dead feature; random-alive (a seeded draw, not a
    score): its place in the draw, else NaN."""
    every = rk.scores()
    alive = np.asarray(rk.alive, bool)
    out: dict[str, float] = {}
    for name in RANKINGS:
        score = ranking_def(name).score
        if score is not None:
            if not alive[f]:
                out[f"rank_{name}"] = np.nan
                continue
            got = score(every)
            if got is None:  # an optional ranking this run lacks (the attribution)
                out[f"rank_{name}"] = np.nan
                continue
            s = np.asarray(got, np.float64)
            cand = np.flatnonzero(alive)
            ahead = (s[cand] > s[f]) | ((s[cand] == s[f]) & (cand < f))
            out[f"rank_{name}"] = float(1 + int(ahead.sum()))
        else:
            drawn = list(rk.rankings.get(name, []))
            out[f"rank_{name}"] = float(drawn.index(f) + 1) if f in drawn else np.nan
    return out


def set_ranks(rk: RankingResult, features: list[int]) -> dict[str, float]:
    """``rank_<ranking>`` of a set of features: its best member's (:func:`feature_ranks`; NaN when none ranks)."""
    per = [feature_ranks(rk, f) for f in features]
    out = {}
    for name in RANKINGS:
        got = [r[f"rank_{name}"] for r in per if np.isfinite(r[f"rank_{name}"])]
        out[f"rank_{name}"] = float(min(got)) if got else np.nan
    return out


def members(found: dict, who: str) -> list[int]:
    """The features of ``who`` (plant / decoy) in ``found``: its ``<who>_features`` when given, else its best match."""
    return [int(f) for f in found.get(f"{who}_features") or [found[f"{who}_feature"]]]


def plan_calibration(cfg: CalibrationConfig, engine: EngineConfig, rankings: RankingResult, found: dict) -> ExperimentPlan:
    """The zero-outs of the plant's and the decoy's features (``found``: ``<who>_feature`` and ``<who>_cos``, the best
    match, and ``<who>_features``, the SAE's features for it, default the best match alone; each set zeroed at once)
    and of the event-aligned and task-mean top-K, with each set's ranks (its best member's) in the plan's meta."""
    k = cfg.k or rankings.k
    ranked = top_ranked(rankings, ["event_aligned", "task_mean"], k)
    reqs, layout = [], []
    for arm in ARMS:
        if arm in ("plant", "decoy"):
            feats = members(found, arm)
            c = Condition(kind="latent_edit", site=cfg.site, features=tuple(feats), alpha=0.0, token_kind=cfg.token_kind)
            reqs.append(c)
            layout.append({"arm": arm, "feature": int(found[f"{arm}_feature"]), "features": feats, "condition": c.id})
            continue
        for f in ranked[arm]:
            c = zero_condition(cfg.site, f, cfg.token_kind)
            reqs.append(c)
            layout.append({"arm": arm, "feature": int(f), "condition": c.id})
    meta: dict[str, Any] = {"site": cfg.site, "k": k, "min_cos": cfg.min_cos, "member_cos": cfg.member_cos,
                            "policy": engine.policy, "top_k": {n: [int(f) for f in v] for n, v in ranked.items()}}
    for who in ("plant", "decoy"):
        meta[f"{who}_feature"], meta[f"{who}_cos"] = int(found[f"{who}_feature"]), float(found[f"{who}_cos"])
        meta[f"{who}_features"] = members(found, who)
        meta[f"{who}_span_cos"] = float(found.get(f"{who}_span_cos", found[f"{who}_cos"]))
        meta[f"{who}_ranks"] = set_ranks(rankings, meta[f"{who}_features"])
    return ExperimentPlan("calibration", reqs, layout, meta)


def criteria(row: dict) -> list[dict]:
    """One entry per criterion of :data:`CRITERIA` (``criterion``, ``requirement``, ``measured``, ``passed``) from a
    calibration row (the columns of :func:`calibration_row`), then ``overall``: passed when every one passed, its
    ``measured`` naming those that failed."""
    k, min_cos = int(row["K"]), float(row["min_cos"])

    def interval(arm: str) -> str:
        d, lo, hi = (100 * float(row[f"delta_sr_{arm}{s}"]) for s in ("", "_lo", "_hi"))
        return f"ΔSR {d:+.1f} pp [{lo:+.1f}, {hi:+.1f}]"

    def place(x) -> str:
        return "dead" if not np.isfinite(float(x)) else f"rank {int(x)}"

    def alive(who: str) -> bool:  # a dead feature has no rank in the score rankings
        return bool(np.isfinite(float(row[f"{who}_rank_task_mean"])))

    ea, tm = float(row["plant_rank_event_aligned"]), float(row["plant_rank_task_mean"])
    checks = {
        "features_found": (min(float(row["plant_cos"]), float(row["decoy_cos"])) >= min_cos
                           and all(alive(w) for w in ("plant", "decoy")),
                           "; ".join(f"{w} feature {int(row[f'{w}_feature'])} |cos| {float(row[f'{w}_cos']):.2f}"
                                     + ("" if alive(w) else " (dead)") + _others(row, w) for w in ("plant", "decoy"))),
        "plant_event_aligned_topk": (bool(np.isfinite(ea) and ea <= k), place(ea)),
        "plant_not_task_mean_topk": (not (np.isfinite(tm) and tm <= k), place(tm)),
        "plant_lowers_sr": (float(row["delta_sr_plant_hi"]) < 0, interval("plant")),
        "decoy_inert": (float(row["delta_sr_decoy_lo"]) <= 0 <= float(row["delta_sr_decoy_hi"]), interval("decoy")),
    }
    out = [{"criterion": name, "requirement": CRITERIA[name].format(k=k, min_cos=min_cos), "measured": text,
            "passed": bool(ok)} for name, (ok, text) in checks.items()]
    failed = [c["criterion"] for c in out if not c["passed"]]
    out.append({"criterion": "overall", "requirement": "every criterion above",
                "measured": "all passed" if not failed else "failed: " + ", ".join(failed), "passed": not failed})
    return out


def _others(row: dict, who: str) -> str:
    """", with features a b (span |cos| x)" when ``who``'s set has more than its best match."""
    feats = str(row.get(f"{who}_features", "")).split()
    if len(feats) < 2:
        return ""
    return f", with features {' '.join(feats[1:])} (span |cos| {float(row[f'{who}_span_cos']):.2f})"


def verdict(row: dict) -> str:
    """``pass``, or ``fail: <criteria>`` naming each criterion that failed."""
    failed = [c["criterion"] for c in criteria(row)[:-1] if not c["passed"]]
    return "pass" if not failed else "fail: " + ", ".join(failed)


def arm_numbers(Y: np.ndarray, base: np.ndarray, seed: int) -> dict:
    """SR, ΔSR with its paired 95% interval and the two-sided sign-flip p of outcomes Y [K, n] against base [n]
    (K = 1: Newcombe's paired interval and the exact McNemar test; K > 1: the K-feature mean)."""
    d = (stats.paired_delta_interval(Y[0], base) if len(Y) == 1
         else stats.paired_mean_delta_interval(Y, base, seed=seed))
    return {**sr_columns("sr", Y), **d.as_dict("delta_sr"),
            "p_vs_baseline": stats.paired_change_pvalue(Y, base, alternative="two-sided", seed=seed)}


def calibration_row(meta: dict, arms: dict[str, dict], n: int, baseline_sr: float) -> dict:
    """The one-row calibration table: the two features (id, cos, rank in every ranking), each arm's SR, ΔSR
    [lo, hi] and p (``arms``: arm -> :func:`arm_numbers` plus forward_reach), one column per criterion and the
    verdict."""
    row: dict[str, Any] = {"site": meta["site"], "site_gate": meta.get("site_gate", "not run"),
                           "policy_spec": meta.get("policy", ""), "K": int(meta["k"]),
                           "min_cos": float(meta["min_cos"]), "n": int(n), "baseline_sr": float(baseline_sr)}
    for who in ("plant", "decoy"):
        row[f"{who}_feature"], row[f"{who}_cos"] = int(meta[f"{who}_feature"]), float(meta[f"{who}_cos"])
        feats = meta.get(f"{who}_features") or [meta[f"{who}_feature"]]
        row[f"{who}_features"] = " ".join(str(int(f)) for f in feats)
        row[f"{who}_span_cos"] = float(meta.get(f"{who}_span_cos", meta[f"{who}_cos"]))
        for name in RANKINGS:
            row[f"{who}_rank_{name}"] = float(meta[f"{who}_ranks"].get(f"rank_{name}", np.nan))
    for arm in ARMS:
        a = arms[arm]
        for col in ("sr", "delta_sr"):
            for s in ("", "_lo", "_hi"):
                row[f"{col}_{arm}{s}"] = float(a[f"{col}{s}"])
        row[f"p_{arm}"] = float(a["p_vs_baseline"])
        row[f"forward_reach_{arm}"] = float(a.get("forward_reach", np.nan))
    for c in criteria(row)[:-1]:
        row[f"criterion_{c['criterion']}"] = "pass" if c["passed"] else "fail"
    row["verdict"] = verdict(row)
    return row


def tables_calibration(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    lay = pd.DataFrame(plan.layout)
    arms, per_task = {}, []
    base = np.zeros(0, int)
    for arm in ARMS:
        conds = list(lay.loc[lay["arm"] == arm, "condition"])
        Y, base, keys = paired_outcomes(trials, conds)
        reach = edit_reach(trials[trials["condition"].isin(conds)])  # pyright: ignore[reportArgumentType]
        arms[arm] = {**arm_numbers(Y, base, seed), "forward_reach": reach["forward_reach"]}
        tasks = keys.get_level_values("task").to_numpy()
        for task in dict.fromkeys(tasks):
            m = tasks == task
            per_task.append({"arm": arm, "task": task, "n": int(m.sum()), **sr_columns("baseline_sr", base[m]),
                             **arm_numbers(Y[:, m], base[m], seed),
                             **arm_phase_columns(condition_trials(trials, BASELINE.id, [task]), "baseline"),
                             **arm_phase_columns(condition_trials(trials, conds, [task]), "arm")})
    row = calibration_row(plan.meta, arms, int(base.size), float(base.mean()))
    # each arm's phase outcomes and the baseline's (a plant that breaks the grasp shows as grasped_rate_plant), after
    # the verdict so that the columns before it keep their places
    row.update(arm_phase_columns(condition_trials(trials, BASELINE.id), "baseline"))
    for arm in ARMS:
        row.update(arm_phase_columns(condition_trials(trials, list(lay.loc[lay["arm"] == arm, "condition"])), arm))
    return {"calibration": pd.DataFrame([row]), "calibration_criteria": pd.DataFrame(criteria(row)),
            "calibration_per_task": pd.DataFrame(per_task)}


def _found(run: Path, site: str, policy_spec: str, alive: np.ndarray, member_cos: float) -> dict:
    """The plant and decoy features of the run's SAE at ``site``: the best match of each planted direction
    (matching_feature), the SAE's features for it (the alive rows with |cos| >= ``member_cos``, the best match first
    when alive) and the |cos| of the direction with their span."""
    from eventsae.experiments.context import load_site_sae
    from eventsae.policies.planted import PlantedFlowVLA, matching_feature, matching_features, span_cos
    from eventsae.policies.resolve import open_policy

    policy = open_policy(policy_spec)
    if not isinstance(policy, PlantedFlowVLA):
        raise ExperimentError(f"the calibration needs a planted policy (planted:<flow checkpoint>), got {policy_spec}")
    if site != policy.plant_site:
        raise ExperimentError(f"the calibration runs at the plant's site {policy.plant_site}, not at {site}")
    sae = load_site_sae(str(run), site)
    matched = matching_features(sae, policy.plant_direction, alive, member_cos)
    best, cos = matched[0] if matched else matching_feature(sae, policy.plant_direction)  # none: the best row, maybe dead
    feats = [f for f, _ in matched] or [best]
    out = {"plant_feature": best, "plant_cos": cos, "plant_features": feats,
           "plant_span_cos": span_cos(sae, feats, policy.plant_direction)}
    # the decoy: its best match alone. Its level moves both ways about its mean, so the SAE learns it as a +v and a -v
    # feature, and rows at |cos| 0.4-0.6 to v can be the policy's own event features (on the retrained flow VLA's
    # standard recording, its event-aligned first at cos -0.48): zeroing those is not an edit of the decoy.
    out["decoy_feature"], out["decoy_cos"] = matching_feature(sae, policy.decoy_direction)
    return out


def _plan(run: Path, cfg: CalibrationConfig, engine: EngineConfig) -> ExperimentPlan:
    rk = site_rankings(run, cfg.site)
    plan = plan_calibration(cfg, engine, rk, _found(run, cfg.site, engine.policy, np.asarray(rk.alive, bool), cfg.member_cos))
    plan.meta["site_gate"] = site_gate(run, cfg.site)
    return plan


def summary(row) -> str:
    """One line: the two features, the plant's ranks, the two ΔSRs and the verdict."""
    def pp(arm):
        return (f"{100 * row[f'delta_sr_{arm}']:+.1f} pp [{100 * row[f'delta_sr_{arm}_lo']:+.1f}, "
                f"{100 * row[f'delta_sr_{arm}_hi']:+.1f}]")

    def rank(x):
        return "dead" if not np.isfinite(x) else str(int(x))

    return (f"plant f{row.get('plant_features', row['plant_feature'])} (best cos {row['plant_cos']:.2f}) event-aligned rank "
            f"{rank(row['plant_rank_event_aligned'])}, task-mean rank {rank(row['plant_rank_task_mean'])} (K "
            f"{int(row['K'])}), ΔSR {pp('plant')}; decoy f{int(row['decoy_feature'])} (cos {row['decoy_cos']:.2f}) "
            f"ΔSR {pp('decoy')}: {row['verdict']}")


def _config(ex) -> CalibrationConfig:
    """At the planted policy's plant site (a policy that is not planted, or not recorded there, is skipped)."""
    if not is_planted(ex.plan.policy):
        raise ExperimentSkipped(f"{ex.plan.policy} is not a planted policy (the calibration runs on planted:<flow "
                                "checkpoint>, as in eventsae demo --profile control)")
    site = _open(str(ex.plan.policy)).plant_site
    if site not in ex.plan.sites:
        raise ExperimentSkipped(f"the plant's site {site} is not among the recorded sites {ex.plan.sites}")
    return CalibrationConfig(site=site, k=ex.plan.k, token_kind=ex.plan.token_kind, seed=ex.x.seed)


def _study(ex) -> str:
    cfg = _config(ex)  # first: a policy that is not planted is skipped before any trial setting is built
    return summary(run_planned(SPEC, ex.trials, cfg)[1]["calibration"].iloc[0])


def _open(spec: str):
    from eventsae.policies.planted import PlantedFlowVLA
    from eventsae.policies.resolve import open_policy

    policy = open_policy(spec)
    if not isinstance(policy, PlantedFlowVLA):
        raise ExperimentSkipped(f"{spec} is not a planted policy")
    return policy


def site_gate(sub: Path, site: str) -> str:
    """The fidelity experiment's Hooked SR gate at ``site``: ``passed``, ``refused: <why>`` or ``not run``."""
    from eventsae import rundir
    from eventsae.layout import RunLayout

    path = RunLayout(sub).site_choice
    if not path.exists():
        return "not run"
    why = rundir.read_json(path).get("refused", {}).get(site)
    return f"refused: {why}" if why else "passed"


SPEC = register_experiment(ExperimentSpec(
    name="calibration", title="Calibration against a planted circuit: the plant ranked and zeroed beside an inert decoy.",
    Config=CalibrationConfig, study_config=_config, plan=_plan, tables=tables_calibration, seeded_tables=True, study=_study,
    table_titles={"calibration": "Calibration: the planted feature and the decoy (one row)",
                  "calibration_criteria": "Calibration: each criterion, then the verdict",
                  "calibration_per_task": "Calibration: each zero-out per task"},
    # on in every study: a policy that is not planted records the reason it was not run (SKIPPED.json)
    enabled=lambda x, plan: True,
    report=[ReportSection("calibration", "Calibration against a planted circuit", 10,
                          tables=[("calibration", "eventsae.report.tables:calibration_table"),
                                  ("calibration_criteria", "eventsae.report.tables:calibration_criteria_table")],
                          not_run="no planted policy in this study (eventsae demo --profile control)")]))
