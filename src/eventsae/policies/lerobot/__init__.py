"""LeRobot policies as eventsae policies: ``--policy lerobot:<folder>`` or ``lerobot:smolvla`` (a tiny random model).

Needs the LeRobot environment (``scripts/lerobot_env.sh``: Python 3.12, LeRobot 0.7.1; docs/real_vlas.md).
:mod:`~eventsae.policies.lerobot.adapter` wraps LeRobot's ``SmolVLAPolicy`` and its processors;
:mod:`~eventsae.policies.lerobot.tiny` writes tiny checkpoints with LeRobot's classes.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from eventsae.policies.base import PolicyError

TYPES = ("smolvla",)
_TINY: dict[str, Path] = {}


def load(target: str):
    """``--policy lerobot:<target>``: a LeRobot checkpoint folder, or a type name for a tiny random model of it."""
    try:
        from eventsae.policies.lerobot.adapter import load_lerobot
        from eventsae.policies.lerobot.tiny import write_tiny_smolvla
    except ImportError as exc:
        raise PolicyError(f"lerobot:{target}: LeRobot is not installed in this environment ({exc}); make the LeRobot "
                          "environment with scripts/lerobot_env.sh (docs/real_vlas.md)") from exc
    if target in TYPES:
        if target not in _TINY:  # one tiny checkpoint per process, the same weights every time (seeded)
            _TINY[target] = write_tiny_smolvla(Path(tempfile.mkdtemp(prefix="eventsae-tiny-")) / f"tiny-{target}")
        return load_lerobot(_TINY[target])
    if not Path(target).is_dir():
        raise PolicyError(f"lerobot:{target}: not a checkpoint folder, nor a tiny type ({', '.join(TYPES)})")
    return load_lerobot(target)


__all__ = ["TYPES", "load"]
