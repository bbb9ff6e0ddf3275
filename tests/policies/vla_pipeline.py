"""The pipeline on a real-VLA adapter's tiny model, through the command line: record -> sae train -> codes -> rank
-> one zero-out trial, plus the edit checks on live observations (an edit changes the actions; reconstruction
through an exact SAE leaves them unchanged)."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from typer.testing import CliRunner

from eventsae.cli import _register_all, app
from eventsae.envs import make_env
from eventsae.experiments.toy import ToySAE, signed_basis
from eventsae.interventions import LatentEdit, Reconstruction
from eventsae.layout import RunLayout
from eventsae.sites import patch

TASK = "reach-v3"


def cli(*args: str) -> str:
    _register_all()
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output + repr(res.exception)
    return res.output


def synthetic_events(run: Path) -> pd.DataFrame:
    """Two recurring events per recorded episode (early, late), the columns rank reads."""
    rows = []
    for path in sorted((run / "rollouts" / "episodes").glob("episode_*.parquet")):
        ep = pd.read_parquet(path, columns=["episode", "task", "t"])
        T = len(ep)
        rows += [(int(ep.episode.iloc[0]), str(ep.task.iloc[0]), 2, "early", True),
                 (int(ep.episode.iloc[0]), str(ep.task.iloc[0]), T - 3, "late", True)]
    ev = pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"])
    RunLayout(run).clusters.parent.mkdir(parents=True, exist_ok=True)
    ev.to_parquet(RunLayout(run).clusters, index=False)
    return ev


def run_pipeline(run: Path, spec: str, site: str, *, aggregation: str, token_kind: str | None = None,
                 episodes: int = 2) -> dict:
    """Every stage on ``spec`` at ``site``; returns what the checks need."""
    kinds = ["--token-kind", token_kind] if token_kind else []
    cli("record", "--run", run, "--policy", spec, "--tasks", TASK, "--episodes", episodes, "--batch-size", episodes,
        "--site", site, *kinds)
    cli("sae", "train", "--run", run, "--site", site, "--steps", 60, "--batch-size", 128, "--d-sae", 64, "--k", 4,
        "--threads", 2, "--no-progress")
    synthetic_events(run)
    cli("codes", "--run", run, "--site", site, "--aggregation", aggregation, "--no-progress")
    cli("rank", "--run", run, "--site", site, "--k", 2, "--aggregation", aggregation, "--no-progress")
    cli("evaluate", "zero-out", "--run", run, "--site", site, "--episodes", 1, "--batch-size", 1, "--max-steps", 6,
        "--rankings", "event_aligned", "--k", 2, "--no-progress", *(["--token-kind", token_kind] if token_kind else []))
    with sqlite3.connect(RunLayout(run).trials_db) as db:
        conditions = [r[0] for r in db.execute("select distinct condition from trials")]
    rankings = json.loads((RunLayout(run).rankings(site) / "rankings.json").read_text())
    return {"conditions": conditions, "rankings": rankings}


def observations(n: int = 2, steps: int = 3, image_size: int = 64):
    """Meta-World observations of ``TASK`` after a few zero actions (the adapter's pre-processing runs on them)."""
    env = make_env(TASK, n, image_size=image_size)
    try:
        obs = [env.reset(list(range(n)), list(range(n)))]
        for _ in range(steps - 1):
            obs.append(env.step(np.zeros((n, env.action_dim), np.float32)))
        return obs
    finally:
        env.close()


def actions_under(policy, obs_seq, site: str | None = None, edit=None) -> np.ndarray:
    """Actions of a fresh episode over ``obs_seq`` (seeds fixed), with ``edit`` patched at ``site`` if given."""
    policy.reset(len(obs_seq[0].instruction), seeds=list(range(len(obs_seq[0].instruction))))
    out = []
    for obs in obs_seq:
        if edit is None:
            out.append(policy.act(obs))
        else:
            with patch(policy, site, edit):
                out.append(policy.act(obs))
    return np.stack(out)


def check_edits(policy, site: str, *, atol: float = 1e-4) -> dict:
    """An all-feature zero-out changes the actions; reconstruction through an exact (signed-basis) SAE does not."""
    obs_seq = observations()
    base = actions_under(policy, obs_seq)
    again = actions_under(policy, obs_seq)
    np.testing.assert_array_equal(base, again)  # acting is deterministic given the seeds
    d = policy.site_dim(site)
    exact = ToySAE(signed_basis(d), threshold=0.0, site=site)
    recon = actions_under(policy, obs_seq, site, Reconstruction(exact))
    np.testing.assert_allclose(recon, base, atol=atol)
    zero = actions_under(policy, obs_seq, site, LatentEdit(exact, list(range(2 * d)), alpha=0.0))
    assert np.abs(zero - base).max() > 1e-3, "zeroing every feature of the site left the actions unchanged"
    assert base.dtype == np.float32 and np.all(np.abs(base) <= 1.0)
    return {"base": base, "zero": zero, "recon": recon}


def fve_of_exact_sae(hidden: torch.Tensor, site: str) -> float:
    d = hidden.shape[-1]
    sae = ToySAE(signed_basis(d), threshold=0.0, site=site)
    x = hidden.reshape(-1, d).float()
    rec = sae.decode(sae.encode(x))
    return float(1 - ((rec - x) ** 2).sum() / ((x - x.mean(0)) ** 2).sum())
