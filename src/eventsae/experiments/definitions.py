"""The paper's closed-loop experiments as functions that plan trials and build tables.

Each experiment has a typed config, a ``plan_*`` function returning an
:class:`ExperimentPlan` (the trial requests plus a ``layout``: one row per table entry
naming the condition it reads), and a ``tables_*`` function that turns the trial
database into tables. :func:`run_experiment` plans, runs the trials (resumably, on the
given executor), writes ``<run>/experiments/<name>/plan.json`` and the tables as CSV
(numbers) and Markdown (formatted), and returns the tables.

Beyond the paper's bare means every success rate carries a 95% Wilson interval
(``*_lo``/``*_hi`` columns), every delta SR a paired 95% interval over the shared
episode seeds, and every ranking a p-value against random-alive; trials also report
steps to success (successful trials), final object-goal distance and divergence of
the end-effector path from the paired baseline rollout.

1. ``fidelity``          tab:setup                 FVE, alive %, L0, raw SR, hooked SR per site
2. ``zero_out``          tab:causal-results-summary, tab:pi05-topk
3. ``alpha_sweep``       fig:ae-libero10-alpha-sweep
4. ``target_offtarget``  tab:target-offtarget-zeroout
5. ``joint_dropout``     tab:pg-active-drop16
6. ``steering``          tab:dvec-random-control
7. ``hook_sites``        fig:hook-site-zeroout
8. ``probes``            tab:predictive-fidelity   (no trials; see :mod:`.probes`)
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pandas as pd
import torch
from pydantic import BaseModel, ConfigDict, Field

from eventsae import rundir, stats
from eventsae.experiments.db import TrialDB, db_path
from eventsae.experiments.executors import Executor
from eventsae.experiments.runner import run_trials
from eventsae.experiments.trials import BASELINE, Condition, EngineConfig, Request
from eventsae.ranking.scoring import RANKING_TITLES, RANKINGS, RankingResult, markdown_table, rankings_dir
from eventsae.rundir import RunDirError

log = logging.getLogger(__name__)


@dataclass
class ExperimentPlan:
    name: str
    requests: list[Request]
    layout: list[dict]  # one entry per table cell group; each has "condition" (id) and labels
    meta: dict = field(default_factory=dict)


def experiment_dir(run_dir: Path, name: str) -> Path:
    return Path(run_dir) / "experiments" / name


# ---------------------------------------------------------------------------------------
# Pairing and summaries


def _key_index(df: pd.DataFrame) -> pd.MultiIndex:
    return pd.MultiIndex.from_frame(df[["task", "seed", "variation"]])


def paired_outcomes(trials: pd.DataFrame, conds: Sequence[str], tasks: Sequence[str] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, pd.MultiIndex]:
    """(Y [len(conds), n], y_base [n], keys): outcomes of each condition and of the baseline on shared keys.

    Raises when a condition lacks any (task, seed, variation) the baseline has on those tasks
    (the paired design requires every condition on every baseline seed).
    """
    df = trials if tasks is None else trials[trials["task"].isin(list(tasks))]
    base = df[df["condition"] == BASELINE.id].set_index(["task", "seed", "variation"])["success"].sort_index()
    if base.empty:
        raise RunDirError(f"no baseline trials on tasks {list(tasks) if tasks else 'any'}")
    rows = []
    for c in conds:
        s = df[df["condition"] == c].set_index(["task", "seed", "variation"])["success"]
        missing = base.index.difference(s.index)
        if len(missing):
            raise RunDirError(f"condition {c} lacks {len(missing)} of the baseline's trials (e.g. {missing[0]}); "
                              "run the experiment to completion first")
        rows.append(s.reindex(base.index).to_numpy())
    Y = np.array(rows, dtype=int).reshape(len(conds), len(base))
    return Y, base.to_numpy().astype(int), base.index


def _finer(trials_p: pd.DataFrame, cond: str | Sequence[str], tasks: Sequence[str] | None = None) -> dict:
    """Mean steps to success (successful trials), final distances, path divergence from the paired baseline."""
    conds = [cond] if isinstance(cond, str) else list(cond)
    df = trials_p if tasks is None else trials_p[trials_p["task"].isin(list(tasks))]
    base = df[df["condition"] == BASELINE.id].set_index(["task", "seed", "variation"])
    sub = df[df["condition"].isin(conds)]
    div = [stats.path_divergence(p, base.loc[(t, s, v), "ee_path"])[0]
           for t, s, v, p in sub[["task", "seed", "variation", "ee_path"]].itertuples(index=False)]
    dact = []
    if "actions" in sub:
        for t, s, v, a in sub[["task", "seed", "variation", "actions"]].itertuples(index=False):
            b = base.loc[(t, s, v), "actions"]
            if a is not None and b is not None:
                dact.append(stats.action_change(a, b))
    sts = sub["steps_to_success"].dropna()
    return {"steps_to_success": float(sts.mean()) if len(sts) else np.nan,
            "final_obj_goal_dist": float(sub["final_obj_goal_dist"].mean()),
            "final_ee_goal_dist": float(sub["final_ee_goal_dist"].mean()),
            "path_divergence": float(np.mean(div)) if div else np.nan,
            "action_change": float(np.nanmean(dact)) if dact and np.isfinite(dact).any() else np.nan,
            **edit_reach(sub)}


def edit_reach(trials: pd.DataFrame) -> dict:
    """How far an intervention reached, over trials' per-trial diagnostics.

    forward_reach: fraction of intervened forward passes (per env row) in which the edit changed
    a token; row_reach: fraction of edited token rows it changed; rel_update: mean ||x' - x|| / ||x||
    over edited token rows. NaN for conditions that record no diagnostics (the baseline).
    """
    diags = [d for d in trials["diagnostics"] if d]
    if not diags:
        return {"forward_reach": np.nan, "row_reach": np.nan, "rel_update": np.nan}
    nf = np.array([d.get("n_forwards", 0) for d in diags], float)
    fr = np.array([d.get("forward_reach", np.nan) for d in diags], float)
    nt = np.array([d.get("n_tokens", 0) for d in diags], float)
    rr = np.array([d.get("mean_edited", np.nan) for d in diags], float)
    ru = np.array([d.get("mean_rel_update", np.nan) for d in diags], float)

    def wmean(v, w):
        ok = np.isfinite(v) & (w > 0)
        return float((v[ok] * w[ok]).sum() / w[ok].sum()) if ok.any() else 0.0

    return {"forward_reach": wmean(fr, nf), "row_reach": wmean(rr, nt), "rel_update": wmean(ru, nt)}


def _power_cols(Y, base, seed: int = 0) -> dict:
    """p-value of the change against the paired baseline (sign-flip; exact McNemar for one condition)
    and the smallest drop the design detects (80% power, one-sided 5%)."""
    base = np.asarray(base)
    return {"p_vs_baseline": stats.paired_change_pvalue(Y, base, alternative="two-sided", seed=seed),
            "detectable_drop": stats.detectable_drop(int(base.size), int(base.sum())) if base.size else np.nan}


def _sr_cols(name: str, y) -> dict:
    """SR with its Wilson interval; for [K, n] outcomes the mean over K with Wilson at the n seeds."""
    y = np.asarray(y)
    if y.ndim == 2 and y.shape[0] > 1:
        return stats.mean_success_rate(y).as_dict(name)
    return stats.success_rate(y.ravel()).as_dict(name)


def _pct(est, lo, hi) -> str:
    if not np.isfinite(est):
        return "n/a"
    return f"{100 * est:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def _pp(est, lo, hi) -> str:
    if not np.isfinite(est):
        return "n/a"
    return f"{100 * est:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def formatted(df: pd.DataFrame) -> pd.DataFrame:
    """Collapse (x, x_lo, x_hi) column triples into one "value [lo, hi]" string column (in %, pp for deltas)."""
    out = pd.DataFrame(index=df.index)
    skip = set()
    for c in df.columns:
        if c in skip:
            continue
        if f"{c}_lo" in df.columns and f"{c}_hi" in df.columns:
            f = _pp if c.startswith("delta") else _pct
            out[c] = [f(a, b, d) for a, b, d in zip(df[c], df[f"{c}_lo"], df[f"{c}_hi"])]
            skip |= {f"{c}_lo", f"{c}_hi"}
        else:
            out[c] = df[c]
    return out


def write_table(out_dir: Path, name: str, df: pd.DataFrame, title: str = "") -> None:
    """``<name>.csv`` (numbers) and ``<name>.md`` (formatted), written atomically."""
    rundir.atomic_write_text(Path(out_dir) / f"{name}.csv", df.to_csv(index=False))
    md = (f"### {title}\n\n" if title else "") + markdown_table(formatted(df), floatfmt=".3g")
    rundir.atomic_write_text(Path(out_dir) / f"{name}.md", md)


def _zero(site: str, f: int, token_kind: str | None, alpha: float = 0.0) -> Condition:
    return Condition(kind="latent_edit", site=site, features=(int(f),), alpha=float(alpha), token_kind=token_kind)


def _load_rankings(run_dir: Path, site: str) -> RankingResult:
    return RankingResult.open(rankings_dir(run_dir, site))


# ---------------------------------------------------------------------------------------
# 1. SAE fidelity


class FidelityConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sites: list[str]
    token_kind: str | None = None
    offline_rows: int = Field(200_000, gt=0, description="activation rows sampled for FVE / L0 / alive")
    seed: int = 0


def sae_offline_metrics(store, sae, *, max_rows: int = 200_000, seed: int = 0, batch: int = 8192) -> dict:
    """FVE, alive fraction and mean L0 of ``sae`` on (a seeded sample of) a store's rows.

    FVE = 1 - sum ||x - x_hat||^2 / sum ||x - mean(x)||^2; alive = fires on >= 1 sampled row.
    """
    n = store.n_rows
    if n == 0:
        raise RunDirError(f"{store.path}: no activation rows")
    rows = np.arange(n) if n <= max_rows else np.sort(np.random.default_rng(seed).choice(n, max_rows, replace=False))
    sse = 0.0
    s1 = np.zeros(store.dim)
    s2 = 0.0
    l0 = 0.0
    fired = np.zeros(int(sae.d_sae), bool)
    with torch.inference_mode():
        for i in range(0, rows.size, batch):
            x = torch.from_numpy(store.read_rows(rows[i : i + batch]))
            z = sae.encode(x)
            xh = sae.decode(z)
            sse += float(((x - xh) ** 2).sum())
            s1 += x.double().sum(0).numpy()
            s2 += float((x.double() ** 2).sum())
            nz = z > 0
            l0 += float(nz.sum())
            fired |= nz.any(0).numpy()
    sst = s2 - float((s1 ** 2).sum()) / rows.size
    return {"fve": 1.0 - sse / sst if sst > 0 else np.nan, "alive_frac": float(fired.mean()), "l0": l0 / rows.size,
            "n_rows": int(rows.size)}


def plan_fidelity(cfg: FidelityConfig, engine: EngineConfig) -> ExperimentPlan:
    reqs, layout = [], []
    for site in cfg.sites:
        c = Condition(kind="reconstruction", site=site, token_kind=cfg.token_kind)
        reqs.append(c)
        layout.append({"site": site, "condition": c.id})
    return ExperimentPlan("fidelity", reqs, layout)


def tables_fidelity(db: TrialDB, plan: ExperimentPlan, offline: dict[str, dict] | None = None) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    rows = []
    for item in plan.layout:
        Y, base, _ = paired_outcomes(trials, [item["condition"]])
        d = stats.paired_delta_interval(Y[0], base)
        off = (offline or {}).get(item["site"], {})
        rows.append({"site": item["site"], "fve": off.get("fve", np.nan), "alive_pct": 100 * off.get("alive_frac", np.nan),
                     "l0": off.get("l0", np.nan), **_sr_cols("raw_sr", base), **_sr_cols("hooked_sr", Y[0]),
                     **d.as_dict("delta_sr"), "n": int(base.size), **_power_cols(Y, base)})
    return {"fidelity": pd.DataFrame(rows)}


# ---------------------------------------------------------------------------------------
# 2. Zero-out per ranking, 3. alpha sweep


class ZeroOutConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    site: str
    k: int | None = Field(None, gt=0, description="top-K per ranking (default: the rankings' K)")
    token_kind: str | None = None
    rankings: list[str] = Field(default_factory=lambda: list(RANKINGS))
    seed: int = Field(0, description="seed of the bootstrap and permutation tests")


def _ranked(rk: RankingResult, names: Sequence[str], k: int | None) -> dict[str, list[int]]:
    kk = k or rk.k
    if kk > rk.k:
        raise ValueError(f"asked for top-{kk} but {rk.path} holds top-{rk.k} rankings")
    return {n: rk.rankings[n][:kk] for n in names}


def plan_zero_out(cfg: ZeroOutConfig, engine: EngineConfig, rankings: RankingResult) -> ExperimentPlan:
    ranked = _ranked(rankings, cfg.rankings, cfg.k)
    reqs, layout = [], []
    for name, feats in ranked.items():
        for r, f in enumerate(feats, 1):
            c = _zero(cfg.site, f, cfg.token_kind)
            reqs.append(c)
            layout.append({"ranking": name, "rank": r, "feature": int(f), "condition": c.id})
    return ExperimentPlan("zero_out", reqs, layout, {"site": cfg.site})


def _ranking_summary(trials: pd.DataFrame, trials_p: pd.DataFrame, layout: list[dict], seed: int,
                     group_keys: Sequence[str] = ("ranking",)) -> pd.DataFrame:
    lay = pd.DataFrame(layout)
    rows = []
    per_feature_delta: dict[tuple, np.ndarray] = {}
    per_seed_mean: dict[tuple, np.ndarray] = {}
    for key, g in lay.groupby(list(group_keys), sort=False):
        key = key if isinstance(key, tuple) else (key,)
        Y, base, _ = paired_outcomes(trials, list(g["condition"]))
        per_feature_delta[key] = Y.mean(axis=1) - base.mean()
        per_seed_mean[key] = Y.mean(axis=0)
        d = stats.paired_mean_delta_interval(Y, base, seed=seed)
        rows.append({**dict(zip(group_keys, key)), "K": len(g), **_sr_cols("baseline_sr", base), **_sr_cols("sr", Y),
                     **d.as_dict("delta_sr"), **_power_cols(Y, base, seed), **_finer(trials_p, list(g["condition"]))})
    out = pd.DataFrame(rows)
    # p-values against random-alive (at the same values of the other group keys)
    p_feat, p_seed = [], []
    for row in rows:
        key = tuple(row[k] for k in group_keys)
        rnd = ("random_alive",) + key[1:]
        if key[0] == "random_alive" or rnd not in per_feature_delta:
            p_feat.append(np.nan)
            p_seed.append(np.nan)
            continue
        p_feat.append(stats.feature_permutation_pvalue(per_feature_delta[key], per_feature_delta[rnd], seed=seed))
        p_seed.append(stats.paired_signflip_pvalue(per_seed_mean[key], per_seed_mean[rnd], seed=seed))
    out["p_vs_random_features"] = p_feat
    out["p_vs_random_seeds"] = p_seed
    if "ranking" in out:
        out.insert(0, "ranking_title", out["ranking"].map(RANKING_TITLES))
    return out


def tables_zero_out(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    trials_p = db.trials(with_paths=True)
    summary = _ranking_summary(trials, trials_p, plan.layout, seed)
    per = []
    for item in plan.layout:
        Y, base, _ = paired_outcomes(trials, [item["condition"]])
        per.append({"ranking": item["ranking"], "rank": item["rank"], "feature": item["feature"], **_sr_cols("sr", Y[0]),
                    **stats.paired_delta_interval(Y[0], base).as_dict("delta_sr"), **_power_cols(Y[0], base, seed),
                    **_finer(trials_p, item["condition"])})
    return {"zero_out_summary": summary, "zero_out_per_feature": pd.DataFrame(per)}


class AlphaSweepConfig(ZeroOutConfig):
    alphas: list[float] = Field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 1.0])


def plan_alpha_sweep(cfg: AlphaSweepConfig, engine: EngineConfig, rankings: RankingResult) -> ExperimentPlan:
    ranked = _ranked(rankings, cfg.rankings, cfg.k)
    reqs, layout = [], []
    for a in cfg.alphas:
        for name, feats in ranked.items():
            for r, f in enumerate(feats, 1):
                # alpha = 1 is the identity edit: bit-identical to the baseline (short-circuit, tested), so read it.
                c = BASELINE if float(a) == 1.0 else _zero(cfg.site, f, cfg.token_kind, a)
                reqs.append(c)
                layout.append({"ranking": name, "alpha": float(a), "rank": r, "feature": int(f), "condition": c.id})
    return ExperimentPlan("alpha_sweep", reqs, layout, {"site": cfg.site})


def tables_alpha_sweep(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    lay = pd.DataFrame(plan.layout)
    rows = []
    for (name, a), g in lay.groupby(["ranking", "alpha"], sort=False):
        Y, base, _ = paired_outcomes(trials, list(g["condition"]))
        rows.append({"ranking": name, "alpha": a, **_sr_cols("sr", Y),
                     **stats.paired_mean_delta_interval(Y, base, seed=seed).as_dict("delta_sr")})
    return {"alpha_sweep": pd.DataFrame(rows).sort_values(["ranking", "alpha"]).reset_index(drop=True)}


def figure_alpha_sweep(table: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for name, g in table.groupby("ranking", sort=False):
        ax.plot(g["alpha"], 100 * g["delta_sr"], marker="o", label=RANKING_TITLES.get(name, name))
        ax.fill_between(g["alpha"], 100 * g["delta_sr_lo"], 100 * g["delta_sr_hi"], alpha=0.15)
    ax.axhline(0, color="gray", lw=0.8)
    ax.set_xlabel("alpha (0 = zero-out, 1 = identity)")
    ax.set_ylabel("ΔSR (pp), 95% CI")
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save_fig(fig, path)


def _save_fig(fig, path: Path) -> None:
    import io

    bio = io.BytesIO()
    fig.savefig(bio, format=Path(path).suffix.lstrip(".") or "png", dpi=150)
    rundir.atomic_write_bytes(Path(path), bio.getvalue())
    import matplotlib.pyplot as plt

    plt.close(fig)


# ---------------------------------------------------------------------------------------
# 4. Target / off-target


class TargetOffTargetConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    site: str
    clusters_per_task: int = Field(3, gt=0)
    token_kind: str | None = None
    seed: int = 0


def plan_target_offtarget(cfg: TargetOffTargetConfig, engine: EngineConfig, rankings: RankingResult) -> ExperimentPlan:
    if len(engine.tasks) < 2:
        raise ValueError("the target/off-target probe needs at least two tasks")
    rng = np.random.default_rng(cfg.seed)
    cl = rankings.clusters.reset_index(drop=True)
    reqs, layout = [], []
    alive = np.flatnonzero(rankings.alive)
    for task in engine.tasks:
        rows = cl.index[cl["task"].astype(str) == task].to_numpy()
        if rows.size == 0:
            continue
        pick = np.sort(rng.choice(rows, size=min(cfg.clusters_per_task, rows.size), replace=False))
        for r in pick:
            f = int(alive[np.argmax(rankings.A[r, alive])])
            off = str(rng.choice([t for t in engine.tasks if t != task]))
            c = _zero(cfg.site, f, cfg.token_kind)
            reqs.append((c, [task, off]))
            layout.append({"cluster": str(cl.loc[r, "cluster"]), "task": task, "off_task": off, "feature": f,
                           "score": float(rankings.A[r, f]), "condition": c.id})
    if not layout:
        raise RunDirError(f"no ranked clusters belong to the engine's tasks {engine.tasks}")
    return ExperimentPlan("target_offtarget", reqs, layout, {"site": cfg.site})


def tables_target_offtarget(db: TrialDB, plan: ExperimentPlan) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    per, tgt_y, tgt_b, off_y, off_b = [], [], [], [], []
    for item in plan.layout:
        Yt, bt, _ = paired_outcomes(trials, [item["condition"]], [item["task"]])
        Yo, bo, _ = paired_outcomes(trials, [item["condition"]], [item["off_task"]])
        tgt_y.append(Yt[0]); tgt_b.append(bt); off_y.append(Yo[0]); off_b.append(bo)
        per.append({k: item[k] for k in ("cluster", "task", "off_task", "feature", "score")} | _sr_cols("target_sr", Yt[0])
                   | _sr_cols("offtarget_sr", Yo[0]) | stats.paired_delta_interval(Yt[0], bt).as_dict("delta_target")
                   | stats.paired_delta_interval(Yo[0], bo).as_dict("delta_offtarget"))
    yt, bt, yo, bo = map(np.concatenate, (tgt_y, tgt_b, off_y, off_b))
    summary = pd.DataFrame([{"event_clusters": len(plan.layout), **_sr_cols("target_sr", yt), **_sr_cols("offtarget_sr", yo),
                             **stats.paired_delta_interval(yt, bt).as_dict("delta_target"),
                             **stats.paired_delta_interval(yo, bo).as_dict("delta_offtarget")}])
    return {"target_offtarget": summary, "target_offtarget_per_cluster": pd.DataFrame(per)}


# ---------------------------------------------------------------------------------------
# 5. Joint dropout


class JointDropoutConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sites: list[str]
    n_features: int = Field(16, gt=0)
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2])
    token_kind: str | None = None


def plan_joint_dropout(cfg: JointDropoutConfig, engine: EngineConfig, active: dict[str, np.ndarray]) -> ExperimentPlan:
    """``active[site]``: bool [m], the features active in the recorded rollouts (the alive set)."""
    from eventsae.interventions import sample_active_features

    reqs, layout = [], []
    for site in cfg.sites:
        for s in cfg.seeds:
            feats = tuple(sample_active_features(active[site], cfg.n_features, s))
            c = Condition(kind="dropout", site=site, features=feats, alpha=0.0, token_kind=cfg.token_kind, seed=s)
            reqs.append(c)
            layout.append({"site": site, "seed": s, "features": list(feats), "condition": c.id})
    return ExperimentPlan("joint_dropout", reqs, layout)


def tables_joint_dropout(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    trials_p = db.trials(with_paths=True)
    lay = pd.DataFrame(plan.layout)
    rows = []
    for site, g in lay.groupby("site", sort=False):
        Y, base, _ = paired_outcomes(trials, list(g["condition"]))
        per_seed = Y.mean(axis=1)
        rows.append({"site": site, "n_features": len(g["features"].iloc[0]), "n_seeds": len(g), **_sr_cols("baseline_sr", base),
                     "dropout_sr_mean": float(per_seed.mean()), "dropout_sr_sd": float(per_seed.std(ddof=1)) if len(g) > 1 else np.nan,
                     **_sr_cols("dropout_sr_pooled", Y), **stats.paired_mean_delta_interval(Y, base, seed=seed).as_dict("delta_sr"),
                     **_power_cols(Y, base, seed), "per_seed_sr": json.dumps([round(float(v), 4) for v in per_seed]),
                     **_finer(trials_p, list(g["condition"]))})
    return {"joint_dropout": pd.DataFrame(rows)}


# ---------------------------------------------------------------------------------------
# 6. Decoder-vector steering vs the random control


class SteeringConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    site: str
    feature: int | None = Field(None, description="default: the top event-aligned feature")
    alpha: float = 150.0
    random_seeds: list[int] = Field(default_factory=lambda: [0])
    token_kind: str | None = None


def plan_steering(cfg: SteeringConfig, engine: EngineConfig, rankings: RankingResult | None = None) -> ExperimentPlan:
    f = cfg.feature
    if f is None:
        if rankings is None:
            raise ValueError("steering needs a feature or rankings to take the top event-aligned feature from")
        f = rankings.rankings["event_aligned"][0]
    reqs = [Condition(kind="steer", site=cfg.site, features=(int(f),), alpha=cfg.alpha, token_kind=cfg.token_kind)]
    layout = [{"intervention": "Decoder vector d_i", "feature": int(f), "condition": reqs[0].id}]
    for s in cfg.random_seeds:
        c = Condition(kind="steer_random", site=cfg.site, features=(int(f),), alpha=cfg.alpha, token_kind=cfg.token_kind, seed=s)
        reqs.append(c)
        layout.append({"intervention": "Random unit vector r", "feature": int(f), "seed": s, "condition": c.id})
    return ExperimentPlan("steering", reqs, layout, {"site": cfg.site, "alpha": cfg.alpha})


def tables_steering(db: TrialDB, plan: ExperimentPlan, seed: int = 0) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    trials_p = db.trials(with_paths=True)
    lay = pd.DataFrame(plan.layout)
    rows = []
    for name, g in lay.groupby("intervention", sort=False):
        conds = list(g["condition"])
        Y, base, _ = paired_outcomes(trials, conds)
        sub = trials[trials["condition"].isin(conds)]
        diag = pd.DataFrame(list(sub["diagnostics"]))

        def m(col):
            return float(diag[col].mean()) if col in diag else np.nan

        rows.append({"intervention": name, **_sr_cols("sr", Y), **stats.paired_mean_delta_interval(Y, base, seed=seed).as_dict("delta_sr"),
                     "rho": m("mean_rho"), "cos_before": m("mean_cos_before"), "cos_after": m("mean_cos_after"),
                     "norm_x": m("mean_norm_before"), "norm_x_after": m("mean_norm_after"), **_finer(trials_p, conds)})
    return {"steering": pd.DataFrame(rows)}


# ---------------------------------------------------------------------------------------
# 7. Hook-site comparison


class HookSitesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sites: list[str] = Field(description="e.g. backbone.blocks.L.hook_resid_post and backbone.blocks.L.hook_mlp_out")
    k: int | None = Field(5, gt=0)
    token_kind: str | None = None


def plan_hook_sites(cfg: HookSitesConfig, engine: EngineConfig, rankings: dict[str, RankingResult]) -> ExperimentPlan:
    reqs, layout = [], []
    for site in cfg.sites:
        rec = Condition(kind="reconstruction", site=site, token_kind=cfg.token_kind)
        reqs.append(rec)
        layout.append({"site": site, "rank": 0, "feature": -1, "condition": rec.id})
        for r, f in enumerate(_ranked(rankings[site], ["event_aligned"], cfg.k)["event_aligned"], 1):
            c = _zero(site, f, cfg.token_kind)
            reqs.append(c)
            layout.append({"site": site, "rank": r, "feature": int(f), "condition": c.id})
    return ExperimentPlan("hook_sites", reqs, layout)


def tables_hook_sites(db: TrialDB, plan: ExperimentPlan) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    lay = pd.DataFrame(plan.layout)
    per, summ = [], []
    for site, g in lay.groupby("site", sort=False):
        rec = g[g["rank"] == 0]
        zo = g[g["rank"] > 0]
        Yr, base, _ = paired_outcomes(trials, list(rec["condition"]))
        Y, _, _ = paired_outcomes(trials, list(zo["condition"]))
        for (r, f), y in zip(zo[["rank", "feature"]].itertuples(index=False), Y):
            per.append({"site": site, "rank": r, "feature": f, **_sr_cols("sr", y),
                        **stats.paired_delta_interval(y, base).as_dict("delta_sr")})
        feat_sr = Y.mean(axis=1)
        summ.append({"site": site, **_sr_cols("baseline_sr", base), **_sr_cols("hooked_sr", Yr[0]),
                     "topk_sr_mean": float(feat_sr.mean()), "topk_sr_sd_features": float(feat_sr.std(ddof=0)),
                     **stats.paired_mean_delta_interval(Y, base).as_dict("delta_sr")})
    return {"hook_sites": pd.DataFrame(summ), "hook_sites_per_rank": pd.DataFrame(per)}


def figure_hook_sites(per_rank: pd.DataFrame, summary: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for site, g in per_rank.groupby("site", sort=False):
        ax.errorbar(g["rank"], 100 * g["sr"], yerr=[100 * (g["sr"] - g["sr_lo"]), 100 * (g["sr_hi"] - g["sr"])], marker="o",
                    capsize=3, label=site.split(".")[-1])
    ax.axhline(100 * summary["baseline_sr"].iloc[0], color="gray", ls="--", lw=1, label="no intervention")
    ax.set_xlabel("event-aligned rank")
    ax.set_ylabel("SR under zero-out (%), 95% CI")
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save_fig(fig, path)


# ---------------------------------------------------------------------------------------
# Running


PLANNERS: dict[str, Callable] = {"fidelity": plan_fidelity, "zero_out": plan_zero_out, "alpha_sweep": plan_alpha_sweep,
                                 "target_offtarget": plan_target_offtarget, "joint_dropout": plan_joint_dropout,
                                 "steering": plan_steering, "hook_sites": plan_hook_sites}


def tables_for(db: TrialDB, plan: ExperimentPlan, **kw) -> dict[str, pd.DataFrame]:
    fn = {"fidelity": tables_fidelity, "zero_out": tables_zero_out, "alpha_sweep": tables_alpha_sweep,
          "target_offtarget": tables_target_offtarget, "joint_dropout": tables_joint_dropout, "steering": tables_steering,
          "hook_sites": tables_hook_sites}[experiment_kind(plan.name)]
    return fn(db, plan, **kw)


def experiment_kind(name: str) -> str:
    """The experiment an instance name runs: ``zero_out__expert`` (a zero-out at another stream's site) -> ``zero_out``."""
    return name.split("__", 1)[0]


TITLES = {"fidelity": "SAE fidelity (tab:setup)", "zero_out_summary": "Zero-out per ranking (tab:causal-results-summary)",
          "zero_out_per_feature": "Per-feature top-K zero-out (tab:pi05-topk)", "alpha_sweep": "Soft sweep of alpha",
          "target_offtarget": "Target / off-target zero-out", "target_offtarget_per_cluster": "Target / off-target per cluster",
          "joint_dropout": "Joint dropout of random active features", "steering": "Decoder-vector steering vs random control",
          "hook_sites": "Hook-site comparison", "hook_sites_per_rank": "Hook-site comparison per rank"}


def run_experiment(run_dir: Path, plan: ExperimentPlan, engine: EngineConfig, *, env_factory, policy_factory, sae_factory=None,
                   executor: Executor | None = None, progress: bool = True, table_kwargs: dict | None = None,
                   offline: dict | None = None) -> dict[str, pd.DataFrame]:
    """Run a plan's trials into ``<run>/experiments/trials.sqlite`` and write its tables (and figure)."""
    out = experiment_dir(run_dir, plan.name)
    run_trials(db_path(run_dir), engine, plan.requests, env_factory=env_factory, policy_factory=policy_factory,
               sae_factory=sae_factory, executor=executor, progress=progress)
    rundir.atomic_write_json(out / "plan.json", {"name": plan.name, "layout": plan.layout, "meta": plan.meta})
    with TrialDB.open(db_path(run_dir), engine) as db:
        kw = dict(table_kwargs or {})
        if experiment_kind(plan.name) == "fidelity":
            kw["offline"] = offline
        tables = tables_for(db, plan, **kw)
    for name, df in tables.items():
        write_table(out, name, df, TITLES.get(name, name))
    if plan.name == "alpha_sweep":
        figure_alpha_sweep(tables["alpha_sweep"], out / "alpha_sweep.png")
    if plan.name == "hook_sites":
        figure_hook_sites(tables["hook_sites_per_rank"], tables["hook_sites"], out / "hook_sites.png")
    return tables


# ---------------------------------------------------------------------------------------
# 8. Probes (no trials)


class ProbesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    folds: int = 5
    C: float = 1.0
    seed: int = 0


def run_probes(run_dir: Path, name: str, sae_codes, raw_codes, episodes: pd.DataFrame, cfg: ProbesConfig) -> pd.DataFrame:
    """Probe table from two :class:`~eventsae.ranking.codes.CodesStore` (SAE codes, raw hidden) and an episode table
    (episode, task, success), written to ``<run>/experiments/probes/<name>.{csv,md}``."""
    from eventsae.experiments.probes import success_probes

    eps_s, Xs = sae_codes.episode_means()
    eps_r, Xr = (None, None) if raw_codes is None else raw_codes.episode_means()
    ep = episodes.set_index("episode").loc[eps_s]
    if eps_r is not None:
        if not np.array_equal(eps_r, eps_s):
            raise RunDirError("SAE codes and raw hidden codes cover different episodes")
    df = success_probes(Xs, Xr, ep["task"].to_numpy(), ep["success"].to_numpy(), folds=cfg.folds, C=cfg.C, seed=cfg.seed)
    write_table(experiment_dir(run_dir, "probes"), name, df, "Success-prediction probes (balanced accuracy)")
    return df


__all__ = ["ExperimentPlan", "FidelityConfig", "ZeroOutConfig", "AlphaSweepConfig", "TargetOffTargetConfig",
           "JointDropoutConfig", "SteeringConfig", "HookSitesConfig", "ProbesConfig", "plan_fidelity", "plan_zero_out",
           "plan_alpha_sweep", "plan_target_offtarget", "plan_joint_dropout", "plan_steering", "plan_hook_sites",
           "tables_for", "run_experiment", "run_probes", "sae_offline_metrics", "paired_outcomes", "write_table",
           "experiment_dir", "PLANNERS"]
