"""What the experiments' tables share: pairing with the baseline, interval and power columns, formatting, writing.

Beyond the paper's bare means every success rate carries a 95% Wilson interval (``*_lo``/``*_hi`` columns),
every delta SR a paired 95% interval over the shared episode seeds, and every ranking a p-value against
random-alive; trials also report steps to success (successful trials), the rate of and mean step to each behavioural
phase (:func:`phase_columns`), final object-goal distance and divergence of the end-effector path from the paired
baseline rollout.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Sequence, cast

import numpy as np
import pandas as pd

from eventsae import stats
from eventsae.envs.base import PHASES
from eventsae.experiments.engine.trials import BASELINE, Condition
from eventsae.experiments.registry import ExperimentError
from eventsae.io import atomic_write_bytes, atomic_write_text, format_interval, markdown_table
from eventsae.layout import RunLayout
from eventsae.ranking import ranking_def
from eventsae.ranking.scoring import RankingResult
from eventsae.rundir import RunDirError

log = logging.getLogger(__name__)


def paired_outcomes(trials: pd.DataFrame, conds: Sequence[str], tasks: Sequence[str] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, pd.MultiIndex]:
    """(Y [len(conds), n], y_base [n], keys): outcomes of each condition and of the baseline on shared keys.

    Raises when a condition lacks any (task, seed, variation) the baseline has on those tasks
    (the paired design requires every condition on every baseline seed).
    """
    # pandas' own annotations leave a row selection's type open: each one is cast to what it is
    df = trials if tasks is None else cast(pd.DataFrame, trials[trials["task"].isin(list(tasks))])
    base = (cast(pd.DataFrame, df[df["condition"] == BASELINE.id])
            .set_index(["task", "seed", "variation"])["success"].sort_index())
    if base.empty:
        raise RunDirError(f"no baseline trials on tasks {list(tasks) if tasks else 'any'}")
    rows = []
    for c in conds:
        s = cast(pd.DataFrame, df[df["condition"] == c]).set_index(["task", "seed", "variation"])["success"]
        missing = base.index.difference(s.index)
        if len(missing):
            raise RunDirError(f"condition {c} lacks {len(missing)} of the baseline's trials (e.g. {missing[0]}); "
                              "run the experiment to completion first")
        rows.append(s.reindex(base.index).to_numpy())
    Y = np.array(rows, dtype=int).reshape(len(conds), len(base))
    return Y, base.to_numpy().astype(int), cast(pd.MultiIndex, base.index)


def finer_columns(trials_p: pd.DataFrame, cond: str | Sequence[str], tasks: Sequence[str] | None = None) -> dict:
    """Mean steps to success (successful trials), the phases' rates and steps, final distances, path divergence from
    the paired baseline, the edit's reach; last, the paired baseline's own phase rates (``<phase>_rate_baseline``, on
    the same tasks), so that a reader compares an arm's grasp rate with the unedited one."""
    conds = [cond] if isinstance(cond, str) else list(cond)
    df = trials_p if tasks is None else cast(pd.DataFrame, trials_p[trials_p["task"].isin(list(tasks))])
    base = cast(pd.DataFrame, df[df["condition"] == BASELINE.id]).set_index(["task", "seed", "variation"])
    sub = cast(pd.DataFrame, df[df["condition"].isin(conds)])
    div = [stats.path_divergence(p, base.loc[(t, s, v), "ee_path"])[0]
           for t, s, v, p in sub[["task", "seed", "variation", "ee_path"]].itertuples(index=False)]
    dact = []
    if "actions" in sub:
        for t, s, v, a in sub[["task", "seed", "variation", "actions"]].itertuples(index=False):
            b = base.loc[(t, s, v), "actions"]
            if a is not None and b is not None:
                dact.append(stats.action_change(a, b))
    sts = sub["steps_to_success"].dropna()
    # a Series' mean is a scalar (pandas annotates it as NDFrame's, Series or scalar)
    return {"steps_to_success": float(sts.mean()) if len(sts) else np.nan,  # pyright: ignore[reportArgumentType]
            **phase_columns(sub),
            "final_obj_goal_dist": float(sub["final_obj_goal_dist"].mean()),  # pyright: ignore[reportArgumentType]
            "final_ee_goal_dist": float(sub["final_ee_goal_dist"].mean()),  # pyright: ignore[reportArgumentType]
            "path_divergence": float(np.mean(div)) if div else np.nan,
            "action_change": float(np.nanmean(dact)) if dact and np.isfinite(dact).any() else np.nan,
            **edit_reach(sub),
            **arm_phase_columns(cast(pd.DataFrame, df[df["condition"] == BASELINE.id]), "baseline")}


PHASE_TABLE_COLUMNS = [c for ph in PHASES for c in (f"{ph}_rate", f"{ph}_step")]
"""The columns :func:`phase_columns` adds to every experiment table, per phase: its rate and mean step."""


@functools.lru_cache(maxsize=None)
def task_phases(task: str) -> tuple[str, ...]:
    """The phases ``task``'s success hinges on (``TaskSpec.phases``); () for a task outside the suites (toy worlds)."""
    from eventsae.envs.suites import task_spec

    try:
        return tuple(task_spec(task).phases)
    except ValueError:
        return ()


def phase_columns(trials: pd.DataFrame) -> dict:
    """Per phase of PHASES: ``<phase>_rate``, the fraction of trials that reached it among those whose env reported
    phases (``phases_known``) and whose task lists it (:func:`task_phases`), and ``<phase>_step``, the mean first step
    to it among those that reached it; NaN where no such trial (or the frame has no phase columns: older tables)."""
    out = {c: np.nan for c in PHASE_TABLE_COLUMNS}
    if "phases_known" not in trials.columns or not len(trials):
        return out
    known = np.nan_to_num(np.asarray(pd.to_numeric(trials["phases_known"], errors="coerce"), dtype=float)) > 0
    tasks = trials["task"].to_numpy()
    for ph in PHASES:
        if f"{ph}_step" not in trials.columns:
            continue
        listed = known & np.array([ph in task_phases(str(t)) for t in tasks], bool)
        if not listed.any():
            continue
        steps = np.asarray(pd.to_numeric(trials[f"{ph}_step"], errors="coerce"), dtype=float)[listed]
        seen = np.isfinite(steps)
        out[f"{ph}_rate"] = float(seen.mean())
        out[f"{ph}_step"] = float(steps[seen].mean()) if seen.any() else np.nan
    return out


def condition_trials(trials: pd.DataFrame, conds: str | Sequence[str], tasks: Sequence[str] | None = None
                     ) -> pd.DataFrame:
    """The trials of condition(s) ``conds`` (on ``tasks``; default: every task)."""
    conds = [conds] if isinstance(conds, str) else list(conds)
    keep = trials["condition"].isin(conds)
    if tasks is not None:
        keep &= trials["task"].isin(list(tasks))
    return cast(pd.DataFrame, trials[keep])


def arm_phase_columns(trials: pd.DataFrame, arm: str = "") -> dict:
    """:func:`phase_columns` of ``trials`` (one arm of a table: a condition or a pool of them), each column named
    ``<phase>_rate_<arm>`` / ``<phase>_step_<arm>`` (as :func:`phase_columns` without ``arm``)."""
    return {(f"{k}_{arm}" if arm else k): v for k, v in phase_columns(trials).items()}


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


STATED_EFFECT = 0.15
"""The SR drop (a fraction) at which every table states its power: the effect size the standard profile was
designed around."""

POWER_MODEL = ("two-sided exact McNemar (sign-flip test on the per-seed K-mean) at 5%; the K features assumed to flip "
               "the same seeds (the least favourable case: independent features would give more power); each baseline "
               "success lost with probability q, each baseline failure gained at the run's reverse-flip rate")


def reverse_flip_rate(Y, base) -> tuple[float, str]:
    """The reverse-flip rate of a table's conditions: the fraction of (condition, baseline-failure seed) pairs in
    which the condition succeeded, pooled over the conditions Y [K, n] against base [n]; with no baseline
    failure to observe it is :data:`eventsae.stats.ASSUMED_REVERSE_RATE` ("assumed")."""
    Y = np.atleast_2d(np.asarray(Y))
    fails = np.asarray(base) == 0
    if not fails.any() or Y.size == 0:
        return stats.ASSUMED_REVERSE_RATE, "assumed"
    return float(Y[:, fails].mean()), "observed"


def power_columns(Y, base, seed: int = 0, reverse_rate: float | None = None) -> dict:
    """p-value of the change against the paired baseline (two-sided sign-flip; exact McNemar for one condition),
    the smallest net drop that test detects with 80% power and its power at :data:`STATED_EFFECT`, under
    :data:`POWER_MODEL` with ``reverse_rate`` (default: :func:`reverse_flip_rate` of Y itself)."""
    base = np.asarray(base)
    if not base.size:
        return {"p_vs_baseline": np.nan, "detectable_drop": np.nan, "power": np.nan, "reverse_rate": np.nan}
    r = reverse_flip_rate(Y, base)[0] if reverse_rate is None else float(reverse_rate)
    n, s = int(base.size), int(base.sum())
    return {"p_vs_baseline": stats.paired_change_pvalue(Y, base, alternative="two-sided", seed=seed),
            "detectable_drop": stats.detectable_drop(n, s, reverse_rate=r),
            "power": stats.power_at(STATED_EFFECT, n, s, reverse_rate=r) if s else np.nan, "reverse_rate": r}


def sr_columns(name: str, y) -> dict:
    """SR with its Wilson interval; for [K, n] outcomes the mean over K with Wilson at the n seeds."""
    y = np.asarray(y)
    if y.ndim == 2 and y.shape[0] > 1:
        return stats.mean_success_rate(y).as_dict(name)
    return stats.success_rate(y.ravel()).as_dict(name)


def formatted(df: pd.DataFrame) -> pd.DataFrame:
    """Collapse (x, x_lo, x_hi) column triples into one "value [lo, hi]" string column (in %, pp for deltas)."""
    out = pd.DataFrame(index=df.index)
    skip = set()
    for c in df.columns:
        if c in skip:
            continue
        if f"{c}_lo" in df.columns and f"{c}_hi" in df.columns:
            delta = c.startswith("delta")
            out[c] = [format_interval(a, b, d, delta=delta) for a, b, d in zip(df[c], df[f"{c}_lo"], df[f"{c}_hi"])]
            skip |= {f"{c}_lo", f"{c}_hi"}
        else:
            out[c] = df[c]
    return out


def write_table(out_dir: Path, name: str, df: pd.DataFrame, title: str = "") -> None:
    """``<name>.csv`` (numbers) and ``<name>.md`` (formatted), written atomically."""
    atomic_write_text(Path(out_dir) / f"{name}.csv", df.to_csv(index=False))
    md = (f"### {title}\n\n" if title else "") + markdown_table(formatted(df), floatfmt=".3g")
    atomic_write_text(Path(out_dir) / f"{name}.md", md)


def save_figure(fig, path: Path) -> None:
    """Write a matplotlib figure atomically (format from the suffix, 150 dpi) and close it."""
    import io

    bio = io.BytesIO()
    fig.savefig(bio, format=Path(path).suffix.lstrip(".") or "png", dpi=150)
    atomic_write_bytes(Path(path), bio.getvalue())
    import matplotlib.pyplot as plt

    plt.close(fig)


def zero_condition(site: str, f: int, token_kind: str | None, alpha: float = 0.0, phase: str | None = None) -> Condition:
    """Scale feature ``f`` at ``site`` by ``alpha`` (0: zero-out) on the edited tokens (``phase``: only in that
    phase's steps, ``Condition.phase``)."""
    return Condition(kind="latent_edit", site=site, features=(int(f),), alpha=float(alpha), token_kind=token_kind,
                     phase=phase)


def site_rankings(run_dir: Path, site: str) -> RankingResult:
    """The rank stage's result for ``site`` in ``<run>/rankings/<site>``."""
    return RankingResult.open(RunLayout(run_dir).rankings(site))


def top_ranked(rk: RankingResult, names: Sequence[str], k: int | None) -> dict[str, list[int]]:
    """The top-``k`` features of each ranking in ``names`` (default k: the rankings' own K)."""
    kk = k or rk.k
    if kk > rk.k:
        raise ExperimentError(f"asked for top-{kk} but {rk.path} holds top-{rk.k} rankings")
    absent = [n for n in names if n not in rk.rankings]
    if bad := [n for n in absent if not ranking_def(n).optional]:
        raise ExperimentError(f"{rk.path} holds no {', '.join(bad)} ranking; rank the site again")
    if absent:  # an optional ranking (the attribution) that this run does not have
        log.info("%s has no %s ranking; left out", rk.path, ", ".join(absent))
    return {n: rk.rankings[n][:kk] for n in names if n in rk.rankings}


__all__ = ["STATED_EFFECT", "POWER_MODEL", "PHASE_TABLE_COLUMNS", "reverse_flip_rate", "paired_outcomes", "finer_columns",
           "phase_columns", "task_phases", "condition_trials", "arm_phase_columns", "edit_reach", "power_columns",
           "sr_columns", "formatted", "write_table", "save_figure", "zero_condition", "site_rankings", "top_ranked"]
