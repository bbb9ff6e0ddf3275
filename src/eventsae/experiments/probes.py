"""Success-prediction probes (paper Appendix L, tab:predictive-fidelity).

For each rollout, its per-timestep codes are mean-pooled over t; an L2-regularised
logistic regression predicts the rollout's binary success under 5-fold stratified
cross-validation, scored by balanced accuracy. Compared inputs: mean-pooled SAE codes,
mean-pooled raw hidden states (same token aggregation), task identity (one-hot), and
the SAE codes with shuffled labels (a chance reference). Features are standardised
inside each training fold.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import StratifiedKFold, cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler


def probe_balanced_accuracy(X: np.ndarray, y: np.ndarray, *, folds: int = 5, C: float = 1.0, seed: int = 0) -> np.ndarray:
    """Balanced accuracy of each of ``folds`` stratified CV folds, [folds]."""
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y).astype(int)
    counts = np.bincount(y, minlength=2)
    if X.shape[0] != y.shape[0]:
        raise ValueError(f"{X.shape[0]} rows of features for {y.shape[0]} labels")
    if counts.min() < folds:
        raise ValueError(f"success probes need at least {folds} successes and {folds} failures for {folds}-fold "
                         f"stratified CV; got {counts[1]} successes and {counts[0]} failures")
    model = make_pipeline(StandardScaler(), LogisticRegression(C=C, max_iter=2000))  # default penalty: L2
    cv = StratifiedKFold(n_splits=folds, shuffle=True, random_state=seed)
    from threadpoolctl import threadpool_limits

    # Small problems: BLAS threads only add contention on shared cores.
    with threadpool_limits(limits=1):
        return cross_val_score(model, X, y, cv=cv, scoring="balanced_accuracy")


def success_probes(sae_codes: np.ndarray, raw_hidden: np.ndarray | None, tasks, success, *, folds: int = 5, C: float = 1.0,
                   seed: int = 0) -> pd.DataFrame:
    """One row per probe input: input, balanced_accuracy (mean over folds), std, n_episodes.

    ``sae_codes`` [E, m] and ``raw_hidden`` [E, d] are mean-pooled per episode; ``tasks``
    [E] task names; ``success`` [E] bool.
    """
    y = np.asarray(success).astype(int)
    tasks = np.asarray(tasks)
    task_ids = pd.get_dummies(pd.Series(tasks)).to_numpy(dtype=np.float64)
    y_shuffled = np.random.default_rng(seed).permutation(y)
    rows = []
    inputs = [("SAE", sae_codes, y), ("Raw hidden", raw_hidden, y), ("Task-id only", task_ids, y),
              ("Shuffled labels", sae_codes, y_shuffled)]
    for name, X, labels in inputs:
        if X is None:
            continue
        scores = probe_balanced_accuracy(X, labels, folds=folds, C=C, seed=seed)
        rows.append({"input": name, "balanced_accuracy": float(scores.mean()), "std": float(scores.std()),
                     "n_episodes": int(len(labels)), "n_success": int(labels.sum())})
    return pd.DataFrame(rows)


__all__ = ["probe_balanced_accuracy", "success_probes"]
