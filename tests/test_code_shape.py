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


def file_constants(path: Path) -> dict[str, str]:
    """{NAME: "file.ext"} of the module-level constants of ``path`` whose value is a file name."""
    out = {}
    for node in _tree(path).body:
        if (isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name)
                and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)
                and re.fullmatch(r"[\w-]+\.\w+", node.value.value)):
            out[node.targets[0].id] = node.value.value
    return out


def stage_file_owners(root: Path = SRC) -> dict[str, str]:
    """{file name: the module that names it}: the files inside stage folders named by eventsae.layout, and the
    COMPLETE marker named by eventsae.rundir (a stage's config.json is rundir.STAGE_CONFIG too, but a policy
    checkpoint's config.json is another file of the same name, so that name is not checked)."""
    owners = {name: "layout.py" for name in file_constants(root / "layout.py").values()}
    owners[file_constants(root / "rundir.py")["COMPLETE_FILE"]] = "rundir.py"
    return owners


def stage_file_literals(files, root: Path = SRC) -> list[str]:
    """Quoted stage file names (``"rankings.json"``) outside the module that names them (comments not counted)."""
    owners = stage_file_owners(root)
    quoted = re.compile(r"[\"'](" + "|".join(map(re.escape, owners)) + r")[\"']")
    hits = []
    for p in files:
        rel = p.relative_to(root).as_posix()
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if any(owners[m.group(1)] != rel for m in quoted.finditer(line.split("#", 1)[0])):
                hits.append(f"{rel}:{i}: {line.strip()}")
    return hits


def test_stage_file_names_are_named_only_in_the_layout():
    owners = stage_file_owners()
    assert {"COMPLETE.json", "rankings.json", "scores.npz", "clusters.parquet", "keyframes.parquet",
            "attribution.npz", "diagnostics.json", "phase_rankings.json"} <= set(owners)
    hits = stage_file_literals(FILES)
    assert hits == [], ("stage file names written out by hand (use the constants of eventsae.layout, and "
                        "eventsae.rundir.COMPLETE_FILE / rundir.marker for the marker):\n" + "\n".join(hits))


def test_stage_file_check_catches_one(tmp_path):
    root = tmp_path / "eventsae"
    (root / "ranking").mkdir(parents=True)
    (root / "layout.py").write_text('RANKINGS_FILE = "rankings.json"\nSCORES_FILE = "scores.npz"\nNOT_A_FILE = "x"\n')
    (root / "rundir.py").write_text('COMPLETE_FILE = "COMPLETE.json"\n\n\ndef marker(d):\n    return d / COMPLETE_FILE\n')
    (root / "ranking" / "probe.py").write_text(
        "from eventsae.layout import RANKINGS_FILE\n"
        "a = out / RANKINGS_FILE  # fine: the constant (and rankings.json named in a comment)\n"
        "b = out / 'scores.npz'\n"
        'c = (out / "COMPLETE.json").exists()\n')
    assert set(stage_file_owners(root)) == {"rankings.json", "scores.npz", "COMPLETE.json"}
    files = sorted(root.rglob("*.py"))
    assert stage_file_literals(files, root) == ["ranking/probe.py:3: b = out / 'scores.npz'",
                                                'ranking/probe.py:4: c = (out / "COMPLETE.json").exists()']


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
