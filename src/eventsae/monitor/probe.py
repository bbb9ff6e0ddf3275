"""Per-step failure monitors: linear probes on per-step codes, a threshold calibrated by split conformal prediction.

A monitor scores each step t of an episode with the log-odds, from a logistic regression on that step's code, that
the episode fails (does not succeed before its end or time limit). Episodes are split, stratified by outcome
and task, into a training, a calibration and a test part. The threshold is a split-conformal quantile of scores of
the calibration part's successful episodes: with n such scores, the ceil((n + 1)(1 - alpha))-th smallest, so that a
new score exchangeable with them is above it with probability at most alpha (and at least alpha - 1 / (n + 1)); the
monitor fires at a step whose score is above it. Two calibrations (``calibrate``):

* ``episode`` (the default): the scores are each successful episode's highest step score, so alpha bounds the share
  of successful episodes in which the monitor ever fires. Episodes drawn alike are exchangeable, so the bound holds
  as stated; this is what an alarm that holds the arm needs.
* ``step``: the scores are the successful episodes' step scores, so alpha is the share of successful steps on which
  it fires. Steps of one episode are not independent: the rate holds on average over episodes drawn like the
  calibration ones; and at 5 % of steps, most long successful episodes see an alarm at some step.

Three probes are compared on the same split (:func:`fit_monitors`):

* ``sae``: the per-step SAE codes;
* ``raw``: the per-step raw activations of the same site, aggregated over tokens as the codes are;
* ``app_l``: the success-prediction probe of App. L (:mod:`eventsae.experiments.probes`): a logistic regression on
  each training episode's mean code, scored at step t on the mean of the codes of steps 0..t (what is known then).

Each is measured on the test episodes (:func:`evaluate`): per-step AUROC (failed-episode steps against successful
ones), episode AUROC (an episode's highest score), the false-alarm rate on successful steps and episodes, the share
of failed episodes it fires in, and the lead time: the steps from its first alarm to the episode's end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

PROBES = ("sae", "raw", "app_l")


@dataclass
class LinearProbe:
    """A standardised logistic regression: P(failure | x) = sigmoid(((x - mean) / scale) . coef + intercept)."""

    mean: np.ndarray  # float64 [m]
    scale: np.ndarray  # float64 [m]
    coef: np.ndarray  # float64 [m]
    intercept: float

    @classmethod
    def fit(cls, X: np.ndarray, y: np.ndarray, *, C: float = 1.0, seed: int = 0) -> LinearProbe:
        from sklearn.linear_model import LogisticRegression
        from threadpoolctl import threadpool_limits

        X = np.asarray(X, np.float64)
        y = np.asarray(y).astype(int)
        if len(np.unique(y)) < 2:
            raise ValueError(f"a probe needs steps of failed and of successful episodes; got only label {y[0]}")
        mean = X.mean(axis=0)
        scale = X.std(axis=0)
        scale[scale < 1e-12] = 1.0
        with threadpool_limits(limits=1):  # small problems: BLAS threads only add contention
            lr = LogisticRegression(C=C, max_iter=2000, random_state=seed).fit((X - mean) / scale, y)
        return cls(mean, scale, lr.coef_[0].astype(np.float64), float(lr.intercept_[0]))

    def score(self, X: np.ndarray) -> np.ndarray:
        """The log-odds of failure of each row (a probability would round to 1 for the confident ones, and the
        conformal quantile then could not tell them apart)."""
        return ((np.asarray(X, np.float64) - self.mean) / self.scale) @ self.coef + self.intercept

    def save(self, path: Path) -> None:
        from eventsae.io import atomic_write_npz

        atomic_write_npz(path, mean=self.mean, scale=self.scale, coef=self.coef,
                         intercept=np.asarray([self.intercept]))

    @classmethod
    def load(cls, path: Path) -> LinearProbe:
        with np.load(path) as f:
            return cls(f["mean"], f["scale"], f["coef"], float(f["intercept"][0]))


def conformal_threshold(scores: np.ndarray, alpha: float) -> float:
    """The split-conformal threshold of calibration scores of successful steps at false-alarm rate ``alpha``
    (inf when there are too few scores for that rate)."""
    s = np.sort(np.asarray(scores, np.float64))
    n = len(s)
    if not 0 < alpha < 1:
        raise ValueError(f"the false-alarm rate must be in (0, 1), got {alpha}")
    k = math.ceil((n + 1) * (1 - alpha))
    return math.inf if k > n else float(s[k - 1])


def split_episodes(episodes: pd.DataFrame, *, calibration: float = 0.25, test: float = 0.25, seed: int = 0
                   ) -> dict[str, np.ndarray]:
    """{train, calibration, test: episode ids}, each outcome of each task dealt round-robin in a seeded order."""
    rng = np.random.default_rng(seed)
    parts: dict[str, list[int]] = {"train": [], "calibration": [], "test": []}
    for _, group in episodes.groupby(["task", "success"], sort=True):
        eps = rng.permutation(group["episode"].to_numpy())
        n = len(eps)
        n_test, n_cal = int(round(n * test)), int(round(n * calibration))
        if n >= 3:
            n_test, n_cal = max(n_test, 1), max(n_cal, 1)
        parts["test"] += eps[:n_test].tolist()
        parts["calibration"] += eps[n_test:n_test + n_cal].tolist()
        parts["train"] += eps[n_test + n_cal:].tolist()
    return {k: np.asarray(sorted(v), np.int64) for k, v in parts.items()}


def prefix_means(codes: np.ndarray) -> np.ndarray:
    """Row t: the mean of rows 0..t (what the App. L probe reads at step t)."""
    c = np.cumsum(np.asarray(codes, np.float64), axis=0)
    return c / np.arange(1, len(c) + 1)[:, None]


def first_alarm(scores: np.ndarray, threshold: float) -> int | None:
    hit = np.flatnonzero(np.asarray(scores) > threshold)
    return int(hit[0]) if hit.size else None


def evaluate(scores: dict[int, np.ndarray], failed: dict[int, bool], threshold: float) -> dict[str, float]:
    """The test metrics of one probe's per-step scores (see the module docstring)."""
    from sklearn.metrics import roc_auc_score

    eps = sorted(scores)
    y_step = np.concatenate([np.full(len(scores[e]), failed[e]) for e in eps]).astype(int)
    s_step = np.concatenate([scores[e] for e in eps])
    y_ep = np.asarray([failed[e] for e in eps], int)
    s_ep = np.asarray([scores[e].max() for e in eps])
    ok = [e for e in eps if not failed[e]]
    bad = [e for e in eps if failed[e]]
    leads = [len(scores[e]) - a for e in bad if (a := first_alarm(scores[e], threshold)) is not None]
    both = len(np.unique(y_ep)) == 2
    return {
        "auroc_step": float(roc_auc_score(y_step, s_step)) if both else math.nan,
        "auroc_episode": float(roc_auc_score(y_ep, s_ep)) if both else math.nan,
        "false_alarm_step": float(np.mean(np.concatenate([scores[e] for e in ok]) > threshold)) if ok else math.nan,
        "false_alarm_episode": float(np.mean([first_alarm(scores[e], threshold) is not None for e in ok]))
        if ok else math.nan,
        "detection_rate": float(len(leads) / len(bad)) if bad else math.nan,
        "lead_steps_mean": float(np.mean(leads)) if leads else math.nan,
        "lead_steps_median": float(np.median(leads)) if leads else math.nan,
        "n_test_episodes": len(eps), "n_test_failed": len(bad),
    }


def step_rows(codes: dict[int, np.ndarray], eps: np.ndarray, failed: dict[int, bool], max_rows: int, seed: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) of the steps of ``eps``: every step, or ``max_rows`` drawn evenly from each episode's steps."""
    n = sum(len(codes[int(e)]) for e in eps)
    keep = 1.0 if n <= max_rows else max_rows / n
    rng = np.random.default_rng(seed)
    X, y = [], []
    for e in eps:
        c = codes[int(e)]
        rows = np.arange(len(c)) if keep == 1.0 else np.sort(rng.choice(len(c), max(1, int(len(c) * keep)),
                                                                         replace=False))
        X.append(c[rows])
        y.append(np.full(len(rows), failed[int(e)]))
    return np.concatenate(X), np.concatenate(y).astype(int)


@dataclass
class FittedMonitor:
    """One probe fitted on the training episodes, its conformal threshold, and its test metrics."""

    name: str
    probe: LinearProbe
    threshold: float
    metrics: dict[str, float]
    test_scores: dict[int, np.ndarray]


def fit_probe(name: str, codes: dict[int, np.ndarray], failed: dict[int, bool], split: dict[str, np.ndarray],
              *, alpha: float, C: float, seed: int, max_rows: int, calibrate: str = "episode") -> FittedMonitor:
    """Fit probe ``name`` (``sae`` and ``raw`` per step, ``app_l`` on episode means) on ``codes`` {episode: [T, m]}."""
    if name == "app_l":
        tr = split["train"]
        probe = LinearProbe.fit(np.stack([codes[int(e)].mean(axis=0) for e in tr]),
                                np.asarray([failed[int(e)] for e in tr]), C=C, seed=seed)

        def per_step(c: np.ndarray) -> np.ndarray:
            return probe.score(prefix_means(c))
    else:
        probe = LinearProbe.fit(*step_rows(codes, split["train"], failed, max_rows, seed), C=C, seed=seed)

        def per_step(c: np.ndarray) -> np.ndarray:
            return probe.score(c)
    cal_ok = [int(e) for e in split["calibration"] if not failed[int(e)]]
    if not cal_ok:
        raise ValueError("the calibration episodes hold no successful episode to calibrate the threshold on")
    cal = [per_step(codes[e]) for e in cal_ok]
    threshold = conformal_threshold(np.asarray([c.max() for c in cal]) if calibrate == "episode"
                                    else np.concatenate(cal), alpha)
    test_scores = {int(e): per_step(codes[int(e)]) for e in split["test"]}
    return FittedMonitor(name, probe, threshold, evaluate(test_scores, failed, threshold), test_scores)


__all__ = ["PROBES", "LinearProbe", "FittedMonitor", "conformal_threshold", "split_episodes", "prefix_means",
           "first_alarm", "evaluate", "step_rows", "fit_probe"]
