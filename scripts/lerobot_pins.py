"""The LeRobot environment's install lists (scripts/lerobot_env.sh): LeRobot keeps its own pins, eventsae gets the rest.

``python scripts/lerobot_pins.py requirements [EXTRA ...]`` prints eventsae's own dependencies (pyproject.toml) and
those of the named extras (the environment takes ``libero``, for ``--world libero``) less those LeRobot pins itself
(transformers: LeRobot 0.7.1's pi/smolvla extras pin ``transformers>=5.22,<5.23``, eventsae's own floor is 5.27), one
a line, for ``pip install -r`` under a constraints file of what LeRobot installed. ``python scripts/lerobot_pins.py
constraints`` turns ``pip list --format=freeze`` (stdin) into that file: every installed version, plus
``opencv-python`` at LeRobot's ``opencv-python-headless`` version (LIBERO's robosuite asks for opencv-python; both
wheels write the one ``cv2`` package, which must stay one version). ``python scripts/lerobot_pins.py check`` reads
``pip check``'s output on stdin and exits 1 on any broken requirement other than the one override this environment
makes, eventsae's transformers range, printing each.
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


def eventsae_requirements(pyproject: Path = PYPROJECT, leave_out: tuple[str, ...] = LEROBOT_PINNED,
                          extras: tuple[str, ...] = ()) -> list[str]:
    """eventsae's ``[project] dependencies``, then those of ``extras`` (a KeyError names an unknown one), without the
    packages LeRobot pins (``leave_out``)."""
    project = tomllib.loads(pyproject.read_text())["project"]
    deps = list(project["dependencies"])
    optional = project.get("optional-dependencies", {})
    for extra in extras:
        if extra not in optional:
            raise KeyError(f"eventsae has no extra {extra!r} (extras: {', '.join(sorted(optional))})")
        deps += [d for d in optional[extra] if d not in deps]
    skip = {requirement_name(n) for n in leave_out}
    return [d for d in deps if requirement_name(d) not in skip]


SAME_VERSION_AS = {"opencv-python": "opencv-python-headless"}
"""A package LeRobot did not install -> the installed one it must match (the two opencv wheels share ``cv2``)."""


def constraints(freeze: str) -> list[str]:
    """A constraints file from ``pip list --format=freeze``: each ``name==version`` as it is, plus each package of
    :data:`SAME_VERSION_AS` at its partner's installed version (where the partner is installed and it is not)."""
    lines = [ln.strip() for ln in freeze.splitlines() if ln.strip() and not ln.startswith("#")]
    versions = {requirement_name(ln): ln.split("==", 1)[1] for ln in lines if "==" in ln}
    extra = [f"{pkg}=={versions[partner]}" for pkg, partner in SAME_VERSION_AS.items()
             if partner in versions and pkg not in versions]
    return lines + extra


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
    if argv[:1] == ["requirements"]:
        print("\n".join(eventsae_requirements(extras=tuple(argv[1:]))))
        return 0
    if argv == ["constraints"]:
        print("\n".join(constraints(sys.stdin.read())))
        return 0
    if argv == ["check"]:
        bad = unexpected_conflicts(sys.stdin.read())
        for line in bad:
            print(f"lerobot_env.sh: broken requirement: {line}", file=sys.stderr)
        return 1 if bad else 0
    print("usage: lerobot_pins.py requirements [EXTRA ...] | constraints (pip freeze on stdin) | check  "
          "(pip check's output on stdin)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
