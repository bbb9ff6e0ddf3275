"""Fixtures of the `eventsae serve` tests (helpers live in serve_helpers.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from eventsae.policies.base import load_policy
from eventsae.serve import BackgroundServer

# the tests run with --import-mode=importlib: make the helper module importable
sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_helpers import config  # noqa: E402


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Plain calls in a test use the server's default thread count, so that both compute bit for bit the same."""
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def token_vla():
    return load_policy("token-vla-default")


@pytest.fixture(scope="session")
def flow_vla():
    return load_policy("flow-vla-default")


@pytest.fixture
def serve(tmp_path):
    """``serve(policy, saes=None, **config)`` -> a started BackgroundServer (closed after the test)."""
    started = []

    def start(policy, saes=None, **over) -> BackgroundServer:
        srv = BackgroundServer(config(tmp_path, **over), policy=policy, saes=saes or {})
        srv.__enter__()
        started.append(srv)
        return srv

    yield start
    for srv in started:
        srv.__exit__(None, None, None)
