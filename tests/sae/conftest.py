"""Planted-dictionary activation stores for the SAE tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from eventsae.layout import RunLayout
from eventsae.store import ActivationWriter

SITE = "backbone.blocks.1.hook_resid_post"


def planted(n: int, d: int, m: int, k: int, *, noise: float = 0.01, seed: int = 0, offset: float = 0.0):
    """Rows x = c @ D + offset + noise with unit directions D [m, d] and exactly k
    non-negative active codes per row (magnitudes in [0.5, 1.5]). Returns (x, D, codes)."""
    rng = np.random.default_rng(seed)
    D = rng.standard_normal((m, d))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    active = np.argsort(rng.random((n, m)), axis=1)[:, :k]
    codes = np.zeros((n, m))
    np.put_along_axis(codes, active, rng.uniform(0.5, 1.5, (n, k)), axis=1)
    x = codes @ D + offset + noise * rng.standard_normal((n, d))
    return x.astype(np.float32), D.astype(np.float32), codes.astype(np.float32)


def write_store(run: Path, x: np.ndarray, *, site: str = SITE, episode_len: int = 200, kinds: np.ndarray | None = None,
                dtype: str = "float32", policy: str = "token-vla") -> Path:
    """Write rows as consecutive episodes of ``episode_len`` rows into <run>/activations/<site>."""
    w = ActivationWriter(RunLayout(run).activations(site), site=site, dim=x.shape[1], dtype=dtype, extra_meta={"policy": policy})
    for e, s in enumerate(range(0, len(x), episode_len)):
        rows = x[s:s + episode_len]
        n = len(rows)
        kind = kinds[s:s + n] if kinds is not None else np.array(["action"] * n)
        w.write_episode(e, rows, {"step": np.arange(n), "call": np.zeros(n), "denoise_step": -np.ones(n),
                                  "token_pos": np.zeros(n), "token_kind": kind, "action_offset": -np.ones(n),
                                  "aligned_step": np.arange(n)})
    return RunLayout(run).activations(site)


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    return tmp_path / "run"


@pytest.fixture(scope="session")
def make_planted():
    """The :func:`planted` helper (test modules cannot import conftest under importlib import mode)."""
    return planted


@pytest.fixture(scope="session")
def make_store():
    """The :func:`write_store` helper."""
    return write_store


@pytest.fixture(scope="session")
def site() -> str:
    return SITE
