"""Task suites of the embedded Meta-World world, with language instructions.

:func:`get_suite` and :func:`task_spec` also answer for the LIBERO world's suites and tasks
(:mod:`eventsae.envs.libero_suites`: LIBERO's own instruction, one per task, and its suite's
evaluation horizon); :data:`SUITES` and :func:`task_names` are Meta-World's alone.

Each task has a :class:`TaskSpec`: a few paraphrased instructions, the episode length
``max_steps`` and a skill label. ``max_steps`` was chosen from the clean scripted
expert on held-out variations (docs/benchmarks.md, section "Simulator"): a margin over
the slowest successful expert episode, so episodes stay short.

Variations
----------
A *variation index* ``v >= 0`` fixes a task's object and goal placement. It is mapped
to Meta-World's own random reset vector (``rand_vec``) by running the task's own
sampling code (uniform over ``_random_reset_space``, with the task's rejection rule)
on a generator seeded with ``SeedSequence([crc32(task name), v])``. Any non-negative
index works, so there are as many held-out variations as wanted; the same index gives
the same placement on every machine. Indices are split into disjoint ranges:
``TRAIN_VARIATIONS`` (demonstrations, policy training) and ``EVAL_VARIATIONS``
(held-out: success rates, recording, interventions).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from pydantic import AfterValidator

TRAIN_VARIATIONS = range(0, 100_000)
"""Variation indices used for demonstrations and training."""

EVAL_VARIATIONS = range(100_000, 200_000)
"""Held-out variation indices (never used for training)."""


@dataclass(frozen=True)
class TaskSpec:
    """A task of the embedded world."""

    name: str                      # Meta-World task name, e.g. "push-v3"
    instructions: tuple[str, ...]  # >= 3 paraphrases; instruction_for picks one by seed
    max_steps: int                 # episode length (env steps), the horizon
    skill: str                     # reach / push / pick-place / drawer / button / window / door / insert / ...
    success_tolerance: float | None = None  # success: Meta-World's obj_to_target <= this (m); None: its own flag
    phases: tuple[str, ...] = ()   # the PHASES (envs.base) the task's success hinges on, in order


# max_steps = max_steps_for(slowest successful clean-expert episode over 100 held-out
# variations, measured with `eventsae demos expert-stats`); figures in docs/benchmarks.md.
# The tasks of the "phase" suite are calibrated instead (max_steps and success_tolerance chosen so
# that both built-in policies' SR sits nearest 50-85% on the study's episodes; docs/suites.md).
_SPECS: dict[str, TaskSpec] = {
    s.name: s
    for s in (
        TaskSpec("reach-v3", (
            "reach the red goal",
            "move the gripper to the goal position",
            "put the gripper at the target",
            "go to the red target point",
        ), 130, "reach"),
        TaskSpec("push-v3", (
            "push the puck to the goal",
            "slide the puck onto the green target",
            "shove the puck over to the goal",
            "move the puck to the target by pushing it",
        ), 120, "push"),
        TaskSpec("pick-place-v3", (
            "pick up the puck and place it at the goal",
            "grasp the puck and put it on the blue target",
            "lift the puck and move it to the goal",
            "pick the puck up and set it at the target",
        ), 58, "pick-place", success_tolerance=0.065, phases=("reached", "grasped", "lifted", "placed")),
        TaskSpec("drawer-open-v3", (
            "open the drawer",
            "pull the drawer open",
            "slide the drawer out",
            "grab the handle and pull out the drawer",
        ), 140, "drawer"),
        TaskSpec("drawer-close-v3", (
            "close the drawer",
            "push the drawer shut",
            "slide the drawer closed",
            "push the open drawer back in",
        ), 120, "drawer", phases=("reached", "placed")),
        TaskSpec("button-press-topdown-v3", (
            "press the button from the top",
            "push the red button down",
            "press down on the button",
            "hit the button from above",
        ), 120, "button"),
        TaskSpec("window-open-v3", (
            "open the window",
            "slide the window open",
            "push the window sideways to open it",
            "move the window handle to open the window",
        ), 150, "window"),
        TaskSpec("window-close-v3", (
            "close the window",
            "slide the window shut",
            "push the window sideways to close it",
            "move the window handle to close the window",
        ), 140, "window"),
        TaskSpec("door-open-v3", (
            "open the door",
            "pull the door open",
            "swing the door open by its handle",
            "grab the handle and open the door",
        ), 82, "door", phases=("reached", "placed")),
        TaskSpec("assembly-v3", (
            "put the ring on the peg",
            "pick up the nut and place it over the peg",
            "grab the ring and drop it onto the peg",
            "assemble the nut onto the peg",
        ), 94, "assembly", phases=("reached", "grasped", "lifted", "placed")),
        TaskSpec("basketball-v3", (
            "put the ball in the hoop",
            "pick up the ball and dunk it into the basket",
            "grab the ball and drop it through the hoop",
            "score with the basketball",
        ), 126, "basketball", success_tolerance=0.037, phases=("reached", "grasped", "lifted", "placed")),
        TaskSpec("pick-out-of-hole-v3", (
            "pick the peg out of the hole",
            "lift the peg out of the hole",
            "grab the peg and pull it out of the hole",
            "take the peg out of its hole",
        ), 164, "pick-out", success_tolerance=0.052, phases=("reached", "grasped", "lifted", "placed")),
        TaskSpec("peg-insert-side-v3", (
            "insert the peg into the hole",
            "put the peg in the hole from the side",
            "pick up the peg and push it into the hole",
            "slide the peg sideways into the hole",
        ), 390, "insert"),
    )
}

def max_steps_for(slowest_expert_steps: int) -> int:
    """Episode length rule: 1.5x the slowest successful expert episode, rounded up to 10 steps
    (learned policies are slower than the expert; shorter episodes keep everything fast)."""
    return 10 * -(-3 * int(slowest_expert_steps) // 20)  # ceil(1.5 n / 10) * 10 in integers


SUITES: dict[str, list[str]] = {
    # One task per skill family: reach, push, pick-place, drawer, button, window.
    "default": [
        "reach-v3",
        "push-v3",
        "pick-place-v3",
        "drawer-open-v3",
        "button-press-topdown-v3",
        "window-open-v3",
    ],
    # Tasks whose success hinges on a phase: a grasp and lift (pick-place, assembly, basketball,
    # pick-out-of-hole) or a hooked pull (door-open); each task's TaskSpec states its calibration
    # (horizon max_steps, success tolerance) and the phases it needs; docs/suites.md gives how each
    # was chosen. drawer-close-v3 was tried and left out: both built-ins close the drawer in 77-79
    # steps on every variation, so no horizon or tolerance puts its SR between 0% and 100% robustly.
    "phase": [
        "pick-place-v3",
        "assembly-v3",
        "basketball-v3",
        "pick-out-of-hole-v3",
        "door-open-v3",
    ],
    # Meta-World's MT10 task set.
    "mt10": [
        "reach-v3",
        "push-v3",
        "pick-place-v3",
        "door-open-v3",
        "drawer-open-v3",
        "drawer-close-v3",
        "button-press-topdown-v3",
        "peg-insert-side-v3",
        "window-open-v3",
        "window-close-v3",
    ],
}


def task_names() -> list[str]:
    """Every task of the embedded (Meta-World) world, sorted (the LIBERO tasks: ``libero_suites.LIBERO_SUITES``)."""
    return sorted(_SPECS)


def get_suite(name: str) -> list[str]:
    """Task names of suite ``name`` (a Meta-World suite or a LIBERO one); an unknown suite is a ValueError listing
    the valid ones."""
    from eventsae.envs.libero_suites import LIBERO_SUITES

    if name in LIBERO_SUITES:
        return list(LIBERO_SUITES[name])
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; valid suites: {', '.join(sorted([*SUITES, *LIBERO_SUITES]))}")
    return list(SUITES[name])


def known_suite(name: str) -> str:
    """``name`` when it is a suite (a ValueError listing the suites otherwise): a pydantic ``AfterValidator``."""
    get_suite(name)
    return name


SuiteName = Annotated[str, AfterValidator(known_suite)]


def task_spec(task: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``task``; an unknown task is a ValueError listing the valid ones."""
    from eventsae.envs.libero_suites import LIBERO_TASK_SUITE

    if task in _SPECS:
        return _SPECS[task]
    if task in LIBERO_TASK_SUITE:
        return _libero_spec(task)
    raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(task_names())} (and the tasks of the LIBERO "
                     "suites libero_spatial, libero_object, libero_goal, libero_10)")


def _libero_spec(task: str) -> TaskSpec:
    """A LIBERO task's spec: its one instruction, its suite's evaluation horizon, and the suite as the skill."""
    from eventsae.envs.libero_suites import LIBERO_MAX_STEPS, LIBERO_TASK_SUITE, LIBERO_TASKS

    suite = LIBERO_TASK_SUITE[task]
    instruction = dict(LIBERO_TASKS[suite])[task]
    return TaskSpec(task, (instruction,), LIBERO_MAX_STEPS[suite], suite)


def instruction_index(task: str, seed: int) -> int:
    """Index of the paraphrase that episode ``seed`` of ``task`` uses (``seed mod #paraphrases``)."""
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"{task}: episode seed must be >= 0, got {seed}")
    return seed % len(task_spec(task).instructions)


def instruction_for(task: str, seed: int) -> str:
    """The instruction of episode ``seed`` of ``task``: paraphrases cycle with the seed."""
    return task_spec(task).instructions[instruction_index(task, seed)]


def all_instructions(tasks: list[str] | None = None) -> dict[str, list[str]]:
    """task -> its paraphrases (for building tokenizers), for ``tasks`` or every task."""
    return {t: list(task_spec(t).instructions) for t in (tasks if tasks is not None else task_names())}
