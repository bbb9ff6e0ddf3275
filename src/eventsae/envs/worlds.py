"""The simulated worlds: one table of :class:`World` rows, the one place that turns a world name into an env factory.

Every stage that builds environments (``record``, ``evaluate`` and the study's experiments) asks
:func:`world_env_factory` for its ``(task, n) -> env`` factory, so a world is chosen by name (``--world``) in one
place. A row carries everything about its world: the env factory, its suites and tasks, its action width, whether
its envs apply a policy's evaluation protocol, and (a self-contained world) its own policy and SAEs.
:func:`register_world` adds a row; :data:`WORLDS` is a live view of the names. The built-in rows:

* ``metaworld`` (the default): :class:`~eventsae.envs.metaworld.MetaWorldBatchEnv`, suites
  ``default`` and ``mt10``, 4-d actions;
* ``libero``: :class:`~eventsae.envs.libero.LiberoBatchEnv`, suites ``libero_spatial``,
  ``libero_object``, ``libero_goal`` and ``libero_10`` (install the ``libero`` extra), 7-d or 4-d actions;
* ``toy``: the experiment engine's point-robot test world (:mod:`eventsae.experiments.toy`), which brings its own
  policy and SAE, so ``eventsae evaluate --world toy`` needs no recorded activations.

The factories are ``functools.partial`` objects of module-level functions, so Ray workers
rebuild them by reference.

A real VLA's adapter carries its evaluation protocol per world (``policy.eval_protocol(world)``,
:mod:`eventsae.envs.libero_protocol`): :func:`policy_protocol` reads it, :func:`policy_action_dim`
takes the protocol's action width, and :func:`world_env_factory` with ``protocol=`` states the
protocol in the log, refuses a combination upstream never evaluated (a 4-d env for a 7-d policy, a
LIBERO fine-tune without its centre crop) and builds envs that apply it where the world does (LIBERO).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Callable

from pydantic import AfterValidator

from eventsae.protocols import EvalProtocolCarrier, RolloutEnvFactory, supports
from eventsae.protocols import policy_action_dim as declared_action_dim
from eventsae.refs import Ref, resolve_ref

if TYPE_CHECKING:
    from eventsae.envs.libero_protocol import EvalProtocol

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class WorldKit:
    """What a self-contained world brings besides its envs: the engine's factories (``env_factory``,
    ``policy_factory``, ``sae_factory``), the trial database's identities of its policy and SAE, and the tasks
    ``eventsae evaluate`` runs when none are given."""

    factories: dict
    policy: str
    sae: str
    tasks: list[str]


@dataclass(frozen=True)
class World:
    """One simulated world.

    ``make_env(task, n, *, image_size, [action_dim], [protocol])``: a batch env (a module-level function, or its
    ``"module:name"``); ``suites()``: suite name -> its tasks; ``action_dim``: the fixed width of the env's actions
    (Meta-World's 4), None: the env takes the policy's (``default_action_dim`` when the policy states none);
    ``applies_protocol``: the envs apply a policy's evaluation protocol (cameras, image pipeline: LIBERO), else it
    is only checked and logged; ``kit()``: a self-contained world's own policy and SAEs (:class:`WorldKit`), None: a
    world whose runs are recorded with a policy (evaluate reads the run's policy and SAEs); ``tasks()``: every task
    (default: those of its suites).
    """

    name: str
    make_env: Ref
    suites: Callable[[], Mapping[str, Sequence[str]]]
    action_dim: int | None = None
    default_action_dim: int = 7
    applies_protocol: bool = False
    kit: Ref | None = None
    tasks: Callable[[], Sequence[str]] | None = None
    summary: str = field(default="", compare=False)

    def task_names(self) -> list[str]:
        """Every task of the world, sorted."""
        if self.tasks is not None:
            return sorted(self.tasks())
        return sorted({t for tasks in self.suites().values() for t in tasks})


_WORLDS: dict[str, World] = {}


def register_world(world: World) -> World:
    """Add ``world`` to the table (after those registered before it); returns it."""
    if world.name in _WORLDS and _WORLDS[world.name] != world:
        raise ValueError(f"world {world.name!r} is registered already")
    _WORLDS[world.name] = world
    return world


def unregister_world(name: str) -> None:
    """Take world ``name`` out of the table again (a plugin's or a test's own world)."""
    _WORLDS.pop(name, None)


class _WorldNames(Sequence[str]):
    """The registered worlds' names, default first (a live view of the table)."""

    def __getitem__(self, i):  # pyright: ignore[reportIncompatibleMethodOverride]
        return tuple(_WORLDS)[i]

    def __len__(self) -> int:
        return len(_WORLDS)

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(_WORLDS))

    def __contains__(self, name: object) -> bool:
        return name in _WORLDS

    def __repr__(self) -> str:
        return repr(tuple(_WORLDS))


WORLDS: Sequence[str] = _WorldNames()
"""The simulated worlds, default first (a live view of the table)."""

DEFAULT_WORLD = "metaworld"


def get_world(name: str) -> World:
    """The row of world ``name``; a ValueError listing the worlds otherwise."""
    if name not in _WORLDS:
        raise ValueError(f"unknown world {name!r}; valid worlds: {', '.join(WORLDS)}")
    return _WORLDS[name]


def known_world(name: str) -> str:
    """``name`` when it is a world (a ValueError listing the worlds otherwise): a pydantic ``AfterValidator``."""
    get_world(name)
    return name


WorldName = Annotated[str, AfterValidator(known_world)]


def world_suites(world: str) -> list[str]:
    """The suite names of ``world``."""
    return list(get_world(world).suites())


def suite_tasks(suite: str) -> list[str]:
    """The tasks of ``suite``, of whichever world it belongs to (a ValueError listing the suites otherwise)."""
    return list(get_world(suite_world(suite)).suites()[suite])


def known_world_suite(suite: str) -> str:
    """``suite`` when it is a suite of some world (a ValueError listing the suites otherwise): an AfterValidator."""
    suite_world(suite)
    return suite


WorldSuiteName = Annotated[str, AfterValidator(known_world_suite)]


def suite_world(suite: str) -> str:
    """The world a suite belongs to (a ValueError listing the suites for an unknown one)."""
    every: list[str] = []
    for w in _WORLDS.values():
        names = w.suites()
        if suite in names:
            return w.name
        every += list(names)
    raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(sorted(every))}")


def check_suite_world(world: str, suite: str) -> None:
    """A ValueError when ``suite`` is not a suite of ``world`` (naming the world's suites)."""
    if suite_world(suite) != world:
        raise ValueError(f"suite {suite!r} is not a {world} suite; the {world} suites: {', '.join(world_suites(world))}")


def world_tasks(world: str) -> list[str]:
    """Every task of ``world``, sorted."""
    return get_world(world).task_names()


def task_world(task: str) -> str:
    """The world a task belongs to (task names are disjoint across worlds); ValueError for an unknown task."""
    for w in _WORLDS.values():
        if task in w.task_names():
            return w.name
    raise ValueError(f"unknown task {task!r}; no world ({', '.join(WORLDS)}) has it")


def world_env_factory(world: str = DEFAULT_WORLD, *, image_size: int = 64, action_dim: int | None = None,
                      protocol: EvalProtocol | None = None) -> RolloutEnvFactory:
    """``(task, n) ->`` a batch env of ``world`` rendering ``image_size`` x ``image_size`` frames.

    ``action_dim``: the width of the actions the policy sends (the env's ``action_dim``, which the
    rollout loop allocates). A world with a fixed width (Meta-World's 4) ignores it; LIBERO takes its own 7 (delta
    position, delta rotation, gripper) or 4 (dx, dy, dz, gripper), mapped to 7 with zero rotation
    (:mod:`eventsae.envs.libero`); None: the world's default (7), or the protocol's.

    ``protocol``: a real policy's evaluation protocol for this world. It is logged, checked
    (:func:`~eventsae.envs.libero_protocol.check_protocol`: a ProtocolError for a combination upstream
    never evaluated, each warning logged) and, in a world that applies it (LIBERO), applied by the envs (cameras,
    image pipeline, state, settle steps).
    """
    w = get_world(world)
    if protocol is not None:
        from eventsae.envs.libero_protocol import check_protocol

        width = action_dim if action_dim is not None else protocol.action_dim
        env_width = w.action_dim if w.action_dim is not None else width
        warnings = check_protocol(protocol, world=world, env_action_dim=env_width)
        log.info("%s", protocol.describe())
        for warning in warnings:
            log.warning("%s", warning)
    make_env = resolve_ref(w.make_env)
    if w.action_dim is not None:
        return functools.partial(make_env, image_size=image_size)
    width = action_dim or (protocol.action_dim if protocol is not None else w.default_action_dim)
    if protocol is None or not w.applies_protocol:
        return functools.partial(make_env, image_size=image_size, action_dim=width)
    return functools.partial(make_env, image_size=image_size, action_dim=width, protocol=protocol)


def env_identity(world: str, image_size: int, action_dim: int | None = None) -> str:
    """The trial database's identity of a world's env factory, e.g. ``metaworld:image_size=64`` (a self-contained
    world's: its name)."""
    w = get_world(world)
    if w.kit is not None:
        return w.name
    ident = f"{world}:image_size={image_size}"
    fixed = w.action_dim is not None or action_dim in (None, w.default_action_dim)
    return ident if fixed else f"{ident}:action_dim={action_dim}"


def _metaworld_suites() -> dict[str, list[str]]:
    from eventsae.envs.suites import SUITES

    return {name: list(tasks) for name, tasks in SUITES.items()}


def _metaworld_tasks() -> list[str]:
    from eventsae.envs.suites import task_names

    return task_names()


def _libero_suites() -> dict[str, list[str]]:
    from eventsae.envs.libero_suites import LIBERO_SUITES

    return {name: list(tasks) for name, tasks in LIBERO_SUITES.items()}


def _toy_suites() -> dict[str, list[str]]:
    # eventsae.experiments.toy.TOY_TASKS, and FETCH_TASKS (an object and a gripper: the phase gate's planted check)
    return {"toy": ["reach-right", "reach-up"], "toy_fetch": ["fetch-up"]}


register_world(World("metaworld", "eventsae.envs:make_env", _metaworld_suites, action_dim=4, tasks=_metaworld_tasks,
                     summary="Meta-World 3 (MuJoCo), 4-d actions"))
register_world(World("libero", "eventsae.envs.libero:make_libero_env", _libero_suites, applies_protocol=True,
                     summary="LIBERO (robosuite 1.4; the libero extra), 7-d or 4-d actions"))
register_world(World("toy", "eventsae.experiments.toy:make_toy_env", _toy_suites, action_dim=4,
                     kit="eventsae.experiments.toy:toy_kit", summary="the experiment engine's built-in test world"))


def policy_protocol(policy, world: str) -> EvalProtocol | None:
    """The evaluation protocol a policy's adapter carries for ``world`` (``policy.eval_protocol(world)``), else None
    (the built-in policies have none)."""
    known_world(world)
    from eventsae.envs.libero_protocol import EvalProtocol

    protocol = policy.eval_protocol(world) if supports(policy, EvalProtocolCarrier) else None
    if protocol is not None and not isinstance(protocol, EvalProtocol):
        raise TypeError(f"{type(policy).__name__}.eval_protocol({world!r}) returned a {type(protocol).__name__}, "
                        "not an EvalProtocol")
    return protocol


def episode_horizon(task: str, protocol: EvalProtocol | None = None, max_steps: int | None = None) -> int:
    """The policy steps an episode of ``task`` runs at most, as its env runs it: ``max_steps`` when given (the user's
    cap), else, for a task of a LIBERO suite, the protocol's horizon for that suite (upstream's, e.g. LeRobot's 280
    for libero_spatial), else the task's table horizon (its spec's ``max_steps``); ``MAX_EPISODE_STEPS`` for a task of
    a registered world without a spec. Meta-World's envs do not apply a protocol, so its table horizon holds."""
    from eventsae.envs.libero_protocol import episode_steps
    from eventsae.envs.libero_suites import LIBERO_TASK_SUITE
    from eventsae.envs.suites import task_spec
    from eventsae.limits import MAX_EPISODE_STEPS

    if max_steps is not None:
        return int(max_steps)
    try:
        table = task_spec(task).max_steps
    except ValueError:  # a task of a registered world without a spec here: the cap on any episode
        return MAX_EPISODE_STEPS
    suite = LIBERO_TASK_SUITE.get(task)
    return table if suite is None else episode_steps(protocol, suite, table)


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
    """The width of a policy's actions: its protocol's for ``world`` where it carries one, else its declared
    ``action_dim`` (:func:`eventsae.protocols.policy_action_dim`: an object that declares none, its config's), else
    None."""
    protocol = policy_protocol(policy, world) if world is not None else None
    if protocol is not None:
        return int(protocol.action_dim)
    return declared_action_dim(policy)


__all__ = ["WORLDS", "DEFAULT_WORLD", "World", "WorldKit", "WorldName", "WorldSuiteName", "register_world", "unregister_world", "get_world",
           "known_world", "known_world_suite", "world_suites", "suite_tasks", "suite_world",
           "check_suite_world", "world_tasks", "task_world", "world_env_factory", "env_identity",
           "episode_horizon", "policy_action_dim", "policy_protocol", "spec_protocol"]
