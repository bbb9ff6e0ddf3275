"""A small complete toy run for the fault catalogue (the report tests' toy run, built by the real stages)."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest


def _report_conftest():
    path = Path(__file__).parents[1] / "report" / "conftest.py"
    spec = importlib.util.spec_from_file_location("report_conftest_for_faults", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def toy_sub(tmp_path_factory) -> Path:
    """One sub-run through every stage and experiment in the toy world (see tests/report/conftest.py)."""
    root = tmp_path_factory.mktemp("faults_toy") / "toy"
    _report_conftest().build_toy_subrun(root)
    return root


@pytest.fixture
def toy_copy(toy_sub, tmp_path) -> Path:
    """A copy of the toy sub-run to damage."""
    dst = tmp_path / "toy"
    shutil.copytree(toy_sub, dst)
    return dst


@pytest.fixture
def toy_site():
    return _report_conftest().TOY_SITE
