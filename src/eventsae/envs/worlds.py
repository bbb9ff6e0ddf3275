"""The simulated worlds, and the one place that turns a world name into an env factory.

Every stage that builds environments (``record``, ``evaluate`` and the study's experiments)
asks :func:`world_env_factory` for its ``(task, n) -> env`` factory, so a world is chosen by
name (``--world``) in one place:

* ``metaworld`` (the default): :class:`~eventsae.envs.metaworld.MetaWorldBatchEnv`, suites
  ``default`` and ``mt10``;
* ``libero``: :class:`~eventsae.envs.libero.LiberoBatchEnv`, suites ``libero_spatial``,
  ``libero_object``, ``libero_goal`` and ``libero_10`` (install the ``libero`` extra).

The factories are ``functools.partial`` objects of module-level functions, so Ray workers
rebuild them by reference.

A real VLA's adapter carries its evaluation protocol per world (``policy.eval_protocol(world)``,
:mod:`eventsae.envs.libero_protocol`): :func:`policy_protocol` reads it, :func:`policy_action_dim`
takes the protocol's action width, and :func:`world_env_factory` with ``protocol=`` states the
protocol in the log, refuses a combination upstream never evaluated (a 4-d env for a 7-d policy, a
LIBERO fine-tune without its centre crop) and builds LIBERO envs that apply it.
"""

from __future__ import annotations

import functools
import logging
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import AfterValidator

from eventsae.protocols import RolloutEnvFactory

if TYPE_CHECKING:
    from eventsae.envs.libero_protocol import EvalProtocol

log = logging.getLogger(__name__)

WORLDS = ("metaworld", "libero")
"""The simulated worlds, default first."""

DEFAULT_WORLD = "metaworld"


def known_world(name: str) -> str:
    """``name`` when it is a world (a ValueError listing the worlds otherwise): a pydantic ``AfterValidator``."""
    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r}; valid worlds: {', '.join(WORLDS)}")
    return name


WorldName = Annotated[str, AfterValidator(known_world)]


def world_suites(world: str) -> list[str]:
    """The suite names of ``world``."""
    from eventsae.envs.libero_suites import LIBERO_SUITES
    from eventsae.envs.suites import SUITES

    known_world(world)
    return list(LIBERO_SUITES) if world == "libero" else list(SUITES)


def suite_world(suite: str) -> str:
    """The world a suite belongs to (a ValueError listing the suites for an unknown one)."""
    from eventsae.envs.libero_suites import LIBERO_SUITES
    from eventsae.envs.suites import get_suite

    get_suite(suite)
    return "libero" if suite in LIBERO_SUITES else "metaworld"


def check_suite_world(world: str, suite: str) -> None:
    """A ValueError when ``suite`` is not a suite of ``world`` (naming the world's suites)."""
    if suite_world(suite) != world:
        raise ValueError(f"suite {suite!r} is not a {world} suite; the {world} suites: {', '.join(world_suites(world))}")


def world_tasks(world: str) -> list[str]:
    """Every task of ``world``, sorted."""
    from eventsae.envs.libero_suites import LIBERO_TASK_SUITE
    from eventsae.envs.suites import task_names

    known_world(world)
    return sorted(LIBERO_TASK_SUITE) if world == "libero" else task_names()


def task_world(task: str) -> str:
    """The world a task belongs to (task names are disjoint across worlds); ValueError for an unknown task."""
    from eventsae.envs.libero_suites import LIBERO_TASK_SUITE
    from eventsae.envs.suites import task_spec

    task_spec(task)
    return "libero" if task in LIBERO_TASK_SUITE else "metaworld"


def world_env_factory(world: str = DEFAULT_WORLD, *, image_size: int = 64, action_dim: int | None = None,
                      protocol: EvalProtocol | None = None) -> RolloutEnvFactory:
    """``(task, n) ->`` a batch env of ``world`` rendering ``image_size`` x ``image_size`` frames.

    ``action_dim``: the width of the actions the policy sends (the env's ``action_dim``, which the
    rollout loop allocates). LIBERO takes its own 7 (delta position, delta rotation, gripper) or
    4 (dx, dy, dz, gripper), mapped to 7 with zero rotation (:mod:`eventsae.envs.libero`); None:
    7, or the protocol's. Meta-World's envs take their 4 and ignore it.

    ``protocol``: a real policy's evaluation protocol for this world. It is logged, checked
    (:func:`~eventsae.envs.libero_protocol.check_protocol`: a ProtocolError for a combination upstream
    never evaluated, each warning logged) and, on LIBERO, applied by the envs (cameras, image
    pipeline, state, settle steps).
    """
    from eventsae.envs import make_env

    known_world(world)
    if protocol is not None:
        from eventsae.envs.libero_protocol import check_protocol

        width = action_dim if action_dim is not None else protocol.action_dim
        env_width = 4 if world == "metaworld" else width
        warnings = check_protocol(protocol, world=world, env_action_dim=env_width)
        log.info("%s", protocol.describe())
        for w in warnings:
            log.warning("%s", w)
    if world == "metaworld":
        return functools.partial(make_env, image_size=image_size)
    from eventsae.envs.libero import make_libero_env

    width = action_dim or (protocol.action_dim if protocol is not None else 7)
    if protocol is None:
        return functools.partial(make_libero_env, image_size=image_size, action_dim=width)
    return functools.partial(make_libero_env, image_size=image_size, action_dim=width, protocol=protocol)


def env_identity(world: str, image_size: int, action_dim: int | None = None) -> str:
    """The trial database's identity of a world's env factory, e.g. ``metaworld:image_size=64``."""
    known_world(world)
    ident = f"{world}:image_size={image_size}"
    return ident if world == "metaworld" or action_dim in (None, 7) else f"{ident}:action_dim={action_dim}"


def policy_protocol(policy, world: str) -> EvalProtocol | None:
    """The evaluation protocol a policy's adapter carries for ``world`` (``policy.eval_protocol(world)``), else None
    (the built-in policies have none)."""
    known_world(world)
    from eventsae.envs.libero_protocol import EvalProtocol

    get = getattr(policy, "eval_protocol", None)
    protocol = get(world) if callable(get) else None
    if protocol is not None and not isinstance(protocol, EvalProtocol):
        raise TypeError(f"{type(policy).__name__}.eval_protocol({world!r}) returned a {type(protocol).__name__}, "
                        "not an EvalProtocol")
    return protocol


def spec_protocol(spec: str, world: str) -> EvalProtocol | None:
    """The protocol of a ``--policy`` value in ``world`` without loading weights: a real VLA's from its checkpoint
    folder's files (``openvla:<folder>``; ``lerobot:<folder>``), else None (built-ins, tiny LeRobot types)."""
    from pathlib import Path

    known_world(world)
    family, _, target = str(spec).partition(":")
    if family == "openvla" and Path(target).is_dir():
        from eventsae.policies.openvla.protocol import folder_protocol

        return folder_protocol(target, world)
    if family == "lerobot" and Path(target).is_dir():
        from eventsae.policies.lerobot.protocol import folder_protocol as lerobot_folder_protocol

        return lerobot_folder_protocol(target, world)
    if family == "lerobot" and target in ("smolvla", "pi0", "pi05"):  # the tiny types, in LeRobot's LIBERO features
        from eventsae.policies.lerobot.protocol import lerobot_protocol
        from eventsae.policies.lerobot.tiny import LIBERO_LAYOUT

        return lerobot_protocol(world, policy_type=target, action_dim=LIBERO_LAYOUT["action_dim"], n_action_steps=2,
                                visual_keys=LIBERO_LAYOUT["camera_keys"], state_dim=LIBERO_LAYOUT["state_dim"],
                                name=f"tiny-{target}")
    return None


def policy_action_dim(policy, world: str | None = None) -> int | None:
    """The width of a policy's actions: its protocol's for ``world`` where it carries one, else where its config
    says it (``config.action_dim``), else None."""
    protocol = policy_protocol(policy, world) if world is not None else None
    if protocol is not None:
        return int(protocol.action_dim)
    value = getattr(getattr(policy, "config", None), "action_dim", None)
    return int(value) if isinstance(value, int) and not isinstance(value, bool) else None


World = Literal["metaworld", "libero"]

__all__ = ["WORLDS", "DEFAULT_WORLD", "World", "WorldName", "known_world", "world_suites", "suite_world",
           "check_suite_world", "world_tasks", "task_world", "world_env_factory", "env_identity",
           "policy_action_dim", "policy_protocol", "spec_protocol"]
