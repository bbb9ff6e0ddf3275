"""LeRobot policies as eventsae policies: ``--policy lerobot:<folder>`` or ``lerobot:smolvla|pi0|pi05`` (a tiny
random model of the type).

Needs the LeRobot environment (``scripts/lerobot_env.sh``: Python 3.12, LeRobot 0.7.1; docs/real_vlas.md).
:mod:`~eventsae.policies.lerobot.adapter` wraps LeRobot's ``SmolVLAPolicy`` / ``PI0Policy`` / ``PI05Policy`` and their
processors; :mod:`~eventsae.policies.lerobot.tiny` and :mod:`~eventsae.policies.lerobot.tiny_pi` write tiny
checkpoints with LeRobot's classes (pi0/pi0.5 through a documented size shim).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from eventsae.policies.base import PolicyError

TYPES = ("smolvla", "pi0", "pi05")
_TINY: dict[str, Path] = {}


def load(target: str):
    """``--policy lerobot:<target>``: a LeRobot checkpoint folder, or a type name for a tiny random model of it (in the
    features of a LeRobot LIBERO fine-tune: ``tiny.LIBERO_LAYOUT``)."""
    try:
        from eventsae.policies.lerobot.adapter import load_lerobot
        from eventsae.policies.lerobot.tiny import LIBERO_LAYOUT, write_tiny_smolvla
        from eventsae.policies.lerobot.tiny_pi import write_tiny_pi
    except ImportError as exc:
        raise PolicyError(f"lerobot:{target}: LeRobot is not installed in this environment ({exc}); make the LeRobot "
                          "environment with scripts/lerobot_env.sh (docs/real_vlas.md)") from exc
    if target in TYPES:
        if target not in _TINY:  # one tiny checkpoint per process, the same weights every time (seeded)
            folder = Path(tempfile.mkdtemp(prefix="eventsae-tiny-")) / f"tiny-{target}"
            # LeRobot's LIBERO features (7-d actions, 8-d state, agent + wrist view): runs on LIBERO by LeRobot's
            # protocol, and on Meta-World with the first 4 dimensions
            _TINY[target] = (write_tiny_smolvla(folder, **LIBERO_LAYOUT) if target == "smolvla"
                             else write_tiny_pi(folder, target, **LIBERO_LAYOUT))
        return load_lerobot(_TINY[target])
    if not Path(target).is_dir():
        raise PolicyError(f"lerobot:{target}: not a checkpoint folder, nor a tiny type ({', '.join(TYPES)})")
    return load_lerobot(target)


__all__ = ["TYPES", "load"]
