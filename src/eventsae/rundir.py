"""Run-directory bookkeeping shared by every stage.

Each stage writes ``<run>/<stage>/config.json`` holding the resolved config, the
package version, the git SHA and the format version. A stage re-run with the same
config resumes or skips; a stage whose directory was written by another version of
the on-disk format, or with a different config, is refused with an error naming the
directory and the differing keys. Files are written to a temporary name and renamed
so that a killed process never leaves a half-written file under its final name.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any, Iterable

from eventsae import __version__
from eventsae.io import atomic_write_bytes, atomic_write_json, atomic_write_text  # noqa: F401 (until callers move)

FORMAT_VERSION = 1


class RunDirError(RuntimeError):
    """A run directory cannot be used as asked (other version, other config, corrupt)."""


def git_sha() -> str | None:
    """The SHA of the eventsae checkout, or None when not run from a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def read_json(path: Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise RunDirError(f"{path} is not valid JSON ({exc}); the file is corrupt") from exc


def diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for key in sorted(set(a) | set(b)):
            sub = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                out.append(sub)
            else:
                out.extend(diff_keys(a[key], b[key], sub))
        return out
    return [] if a == b else [prefix or "<root>"]


def prepare_stage(
    stage_dir: Path,
    config: dict[str, Any],
    *,
    ignore_keys: Iterable[str] = (),
    seeds: dict[str, int] | None = None,
) -> bool:
    """Create or validate ``stage_dir/config.json``.

    Returns True when the directory already held a matching config (resume), False
    when it was new. Raises :class:`RunDirError` when it holds another format version
    or a config that differs in any key not listed in ``ignore_keys``.
    """
    stage_dir = Path(stage_dir)
    meta_path = stage_dir / "config.json"
    ignore = set(ignore_keys)
    if meta_path.exists():
        meta = read_json(meta_path)
        if meta.get("format_version") != FORMAT_VERSION:
            raise RunDirError(
                f"{stage_dir} was written by eventsae format version {meta.get('format_version')} "
                f"(package {meta.get('eventsae_version')}); this is format {FORMAT_VERSION}. "
                "Use a new run directory."
            )
        old = {k: v for k, v in meta.get("config", {}).items() if k not in ignore}
        new = {k: v for k, v in json.loads(json.dumps(config, default=str)).items() if k not in ignore}
        diff = diff_keys(old, new)
        if diff:
            raise RunDirError(
                f"{stage_dir} was written with a different config (keys differ: {', '.join(diff)}). "
                "Use a new run directory or the original config."
            )
        return True
    atomic_write_json(
        meta_path,
        {
            "format_version": FORMAT_VERSION,
            "eventsae_version": __version__,
            "git_sha": git_sha(),
            "config": config,
            "seeds": seeds or {},
        },
    )
    return False


def mark_complete(stage_dir: Path, summary: dict[str, Any] | None = None) -> None:
    """Write ``stage_dir/COMPLETE.json``; later runs of the stage skip when it exists."""
    atomic_write_json(Path(stage_dir) / "COMPLETE.json", summary or {})


def is_complete(stage_dir: Path) -> bool:
    return (Path(stage_dir) / "COMPLETE.json").exists()
