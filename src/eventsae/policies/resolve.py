"""One function from a ``--policy`` value to a policy: :func:`open_policy`.

Every stage that runs a policy (record, sites, policy eval, the experiments and their workers) resolves
its ``--policy`` value here, so a new family reaches all of them at once:

* ``openvla:<folder>``: a Hugging Face ``OpenVLAForActionPrediction`` checkpoint folder
  (:mod:`eventsae.policies.openvla`);
* ``lerobot:<folder>``: a LeRobot ``smolvla`` / ``pi0`` / ``pi05`` checkpoint folder, or
  ``lerobot:<type>`` (one of those types) for a tiny random-initialised model of the type, to try the
  pipeline without weights (:mod:`eventsae.policies.lerobot`; needs the LeRobot environment, see
  docs/real_vlas.md);
* ``planted:<flow checkpoint>[?key=value&...]``: a flow VLA with a known circuit planted in its action
  expert, an event-locked plant and an inert decoy (:mod:`eventsae.policies.planted`; e.g. ``planted:flow-vla``);
* anything else: a built-in policy name or a checkpoint folder of a registered kind
  (:func:`eventsae.policies.base.load_policy`).

The families are rows of the one policy registry (:data:`eventsae.policies.base.FAMILIES`; another package adds
one with :func:`eventsae.policies.base.register_family`). Their modules are imported only when their prefix is
used, so the built-in path imports nothing more.
"""

from __future__ import annotations

from pathlib import Path

import eventsae.policies.base as policy_base
from eventsae.policies.base import FAMILIES
from eventsae.protocols import PolicyLike, config_field, policy_name
from eventsae.refs import resolve_ref


def split_policy_spec(spec: str | Path) -> tuple[str | None, str]:
    """``"openvla:/ckpt"`` -> ``("openvla", "/ckpt")``; a value without a known prefix -> ``(None, value)``."""
    text = str(spec)
    family, sep, target = text.partition(":")
    if sep and family in FAMILIES:
        if not target:
            raise policy_base.PolicyError(f"--policy {text!r}: give a folder (or a type) after '{family}:'")
        return family, target
    return None, text


def open_policy(spec: str | Path) -> PolicyLike:
    """The policy a ``--policy`` value names (see the module docstring); PolicyError if it cannot be opened."""
    family, target = split_policy_spec(spec)
    if family is None:
        # looked up at call time, so that a test's replacement of load_policy is seen here too
        return policy_base.load_policy(target)
    try:
        load = resolve_ref(FAMILIES[family])
    except ImportError as exc:
        raise policy_base.PolicyError(f"--policy {spec}: the {family} adapter cannot be imported ({exc}); see "
                                      "docs/real_vlas.md for its install") from exc
    return load(target)


def policy_label(policy: PolicyLike, spec: str | Path) -> str:
    """A short name for a policy: its declared ``name`` (a built-in's config's, an adapter's), else ``spec``."""
    return policy_name(policy, str(spec))


def policy_suite(policy: PolicyLike, default: str = "default") -> str:
    """The task suite a policy was made for (built-ins record it in their config), else ``default``."""
    suite = config_field(policy, "suite")
    return suite if isinstance(suite, str) and suite else default


__all__ = ["FAMILIES", "open_policy", "policy_label", "policy_suite", "split_policy_spec"]
