"""The LeRobot environment's install lists (scripts/lerobot_env.sh): LeRobot keeps its own pins, eventsae gets the rest.

``python scripts/lerobot_pins.py requirements`` prints eventsae's own dependencies (pyproject.toml) less those LeRobot
pins itself (transformers: LeRobot 0.7.1's pi/smolvla extras pin ``transformers>=5.22,<5.23``, eventsae's own floor
is 5.27), one a line, for ``pip install -r`` under a constraints file of what LeRobot installed. ``python
scripts/lerobot_pins.py check`` reads ``pip check``'s output on stdin and exits 1 on any broken requirement other
than the one override this environment makes, eventsae's transformers range, printing each.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

# packages whose version in the LeRobot environment is LeRobot's pin, not eventsae's requirement
LEROBOT_PINNED = ("transformers",)
LEROBOT_VERSION = "0.7.1"
LEROBOT_TRANSFORMERS = ">=5.22,<5.23"
"""LeRobot 0.7.1's ``transformers-dep`` extra (pulled in by its ``pi`` and ``smolvla`` extras)."""
PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def requirement_name(req: str) -> str:
    """The normalised distribution name of a requirement line (``"Transformers>=5.27"`` -> ``transformers``)."""
    match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req)
    if match is None:
        raise ValueError(f"not a requirement: {req!r}")
    return re.sub(r"[-_.]+", "-", match.group(1)).lower()


def eventsae_requirements(pyproject: Path = PYPROJECT, leave_out: tuple[str, ...] = LEROBOT_PINNED) -> list[str]:
    """eventsae's ``[project] dependencies`` without the packages LeRobot pins (``leave_out``)."""
    deps = tomllib.loads(pyproject.read_text())["project"]["dependencies"]
    skip = {requirement_name(n) for n in leave_out}
    return [d for d in deps if requirement_name(d) not in skip]


def unexpected_conflicts(pip_check: str, allowed: tuple[str, ...] = LEROBOT_PINNED) -> list[str]:
    """The lines of ``pip check``'s output that are broken requirements other than eventsae's own range of an
    ``allowed`` package (the override this environment makes on purpose)."""
    ok = {requirement_name(n) for n in allowed}
    bad = []
    for line in pip_check.splitlines():
        line = line.strip()
        if not line or line.startswith("No broken requirements"):
            continue
        m = re.match(r"(\S+) \S+ (?:has requirement|requires) (\S+?)(?:[<>=!~;, ]|$)", line)
        if m and requirement_name(m.group(1)) == "eventsae" and requirement_name(m.group(2)) in ok:
            continue
        bad.append(line)
    return bad


def main(argv: list[str]) -> int:
    if argv == ["requirements"]:
        print("\n".join(eventsae_requirements()))
        return 0
    if argv == ["check"]:
        bad = unexpected_conflicts(sys.stdin.read())
        for line in bad:
            print(f"lerobot_env.sh: broken requirement: {line}", file=sys.stderr)
        return 1 if bad else 0
    print("usage: lerobot_pins.py requirements | check  (pip check's output on stdin)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
