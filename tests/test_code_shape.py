"""The shape of the code base that docs/architecture.md promises, checked on the source itself."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "eventsae"
FILES = sorted(SRC.rglob("*.py"))
# A function longer than this needs a reason written beside it: a comment starting with "long:" on the line of its
# `def` or just above it.
MAX_FUNCTION_LINES = 90


def _module_name(path: Path, root: Path = SRC) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def test_the_scan_sees_the_package():
    names = {_module_name(p) for p in FILES}
    assert {"eventsae.layout", "eventsae.pipeline", "eventsae.io", "eventsae.protocols"} <= names
    assert len(FILES) > 50


def private_imports(path: Path, root: Path = SRC) -> list[str]:
    """``from eventsae.x import _name`` where eventsae.x is another module than ``path``'s."""
    own = _module_name(path, root)
    out = []
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("eventsae"):
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__") and node.module != own:
                    out.append(f"{path.relative_to(root)}:{node.lineno}: {node.module}.{alias.name}")
    return out


def test_no_private_name_is_imported_from_another_module():
    found = [hit for p in FILES for hit in private_imports(p)]
    assert found == [], "private names imported across modules (give them a public name):\n" + "\n".join(found)


def test_private_import_check_catches_one(tmp_path):
    root = tmp_path / "eventsae"
    root.mkdir()
    (root / "rundir.py").write_text("from eventsae.rundir import _own\n")
    (root / "probe.py").write_text("from eventsae.rundir import _secret, public\n")
    assert private_imports(root / "rundir.py", root) == []
    assert private_imports(root / "probe.py", root) == ["probe.py:1: eventsae.rundir._secret"]


RUN_FOLDERS = ("rollouts", "activations", "sae", "events", "codes", "rankings", "experiments", "report", "demo",
               "stages", "bundles")
JOIN = re.compile(r"/\s*[\"'](" + "|".join(RUN_FOLDERS) + r")[\"']")


def test_run_paths_are_joined_only_in_the_layout():
    hits = []
    for p in FILES:
        if p.name == "layout.py":
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if JOIN.search(line.split("#", 1)[0]):
                hits.append(f"{p.relative_to(SRC)}:{i}: {line.strip()}")
    assert hits == [], "run paths joined by hand (use eventsae.layout.RunLayout):\n" + "\n".join(hits)


def test_typer_lives_in_the_cli_package():
    hits = []
    for p in FILES:
        if "cli" in p.relative_to(SRC).parts:
            continue
        for node in ast.walk(_tree(p)):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n == "typer" or n.startswith("typer.") for n in names):
                hits.append(f"{p.relative_to(SRC)}:{node.lineno}")
    assert hits == [], "library modules import typer (raise the project's own errors instead):\n" + "\n".join(hits)


# what runs a policy, an env or a trial: the report package reads a run's outputs and opens none of these
RUNNERS = ("eventsae.experiments.engine", "eventsae.rollout_loop", "eventsae.policies", "eventsae.envs.metaworld",
           "eventsae.envs.libero", "eventsae.envs.worlds")


def runner_imports(files) -> list[str]:
    hits = []
    for p in files:
        for node in ast.walk(_tree(p)):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            hits += [f"{p.name}:{node.lineno}: {n}" for n in names if any(n == r or n.startswith(r + ".") for r in RUNNERS)]
    return hits


def test_the_report_runs_no_policy_env_or_trial():
    """Rollouts (the gallery's replays too) belong to experiments; the report only reads what they wrote."""
    report = [p for p in FILES if p.relative_to(SRC).parts[0] == "report"]
    assert report and runner_imports(report) == []


def test_runner_import_check_catches_one(tmp_path):
    bad = tmp_path / "gallery.py"
    bad.write_text("def f():\n    from eventsae.experiments.engine.worker import TrialWorker\n")
    assert runner_imports([bad]) == ["gallery.py:2: eventsae.experiments.engine.worker"]


def long_functions(path: Path, root: Path = SRC) -> list[str]:
    lines = path.read_text().splitlines()
    out = []
    for node in ast.walk(_tree(path)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno is not None:
            n = node.end_lineno - node.lineno + 1
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            near = " ".join(lines[max(first - 2, 0):node.lineno])
            if n > MAX_FUNCTION_LINES and "# long:" not in near:
                out.append(f"{path.relative_to(root)}:{node.lineno}: {node.name} ({n} lines)")
    return out


def test_no_long_function_without_a_reason():
    found = [hit for p in FILES for hit in long_functions(p)]
    assert found == [], (f"functions over {MAX_FUNCTION_LINES} lines without a '# long: <reason>' comment:\n"
                         + "\n".join(found))


@pytest.mark.parametrize("reason", [False, True])
def test_long_function_check_catches_one(tmp_path, reason):
    probe = tmp_path / "probe.py"
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES + 5))
    probe.write_text(("# long: a table of constants\n" if reason else "") + f"def f():\n{body}\n")
    assert bool(long_functions(probe, tmp_path)) is not reason
