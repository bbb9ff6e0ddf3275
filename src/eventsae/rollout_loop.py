"""Closed-loop rollouts of a policy on a batch of environments.

All episodes of a batch start together; each ends at its first success (latched) or
at the env's ``max_steps``. Policy inference runs once per env step on the rows that
are still running (one batched forward), and finished environments receive zero
actions and are ignored from then on.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Sequence, cast

import numpy as np

from eventsae.protocols import PolicyLike, RolloutEnv


def take_rows(obs, rows: Sequence[int] | np.ndarray):
    """An Observation restricted to ``rows`` (every per-row array or list field is indexed)."""
    rows = list(np.asarray(rows, dtype=np.int64))
    n = len(obs.instruction)
    if rows == list(range(n)):
        return obs
    fields = {}
    for f in dataclasses.fields(obs):
        v = getattr(obs, f.name)
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == n:
            fields[f.name] = v[rows]
        elif isinstance(v, list) and len(v) == n:
            fields[f.name] = [v[r] for r in rows]
        else:
            fields[f.name] = v
    return type(obs)(**fields)


@dataclass
class EpisodeResult:
    task: str
    variation: int
    seed: int
    instruction: str
    success: bool
    steps: int                       # env steps executed
    ee_path: np.ndarray              # float32 [steps + 1, 3]
    final_obj_goal_dist: float
    extra: dict = field(default_factory=dict)
    phase_steps: np.ndarray | None = None  # int64 [len(envs.base.PHASES)] first step each phase was seen (-1 never);
    #                                        None when the env reports no phases


StepCallback = Callable[[object, np.ndarray, np.ndarray, "np.ndarray | None", np.ndarray], None]
"""on_step(obs_before, actions [n_active, A], active_rows, states_before [n_active, S] or None,
success_after [n_active] bool): called after every env step for the rows that were running."""
EndCallback = Callable[[int, "EpisodeResult"], None]
"""on_episode_end(slot, result): called once per slot as soon as its episode is over."""


def run_episodes(env: RolloutEnv, policy: PolicyLike, variations: Sequence[int], seeds: Sequence[int], *,
                 on_step: StepCallback | None = None, on_episode_end: EndCallback | None = None,
                 want_states: bool = False, max_steps: int | None = None) -> list[EpisodeResult]:
    """Run one episode per env slot; returns results in slot order."""
    n = len(variations)
    if n != env.n:
        raise ValueError(f"{n} variations for a batch of {env.n} environments")
    obs = env.reset(list(variations), list(seeds))
    policy.reset(n, seeds=list(seeds))
    limit = env.max_steps if max_steps is None else min(max_steps, env.max_steps)
    done = np.zeros(n, bool)
    steps = np.zeros(n, np.int64)
    paths = [[np.asarray(obs.ee_pos[i], np.float32).copy()] for i in range(n)]
    instructions = list(obs.instruction)
    success = np.zeros(n, bool)
    results = np.full(n, None, dtype=object)  # EpisodeResult per env once its episode ends
    flags = getattr(obs, "phases", None)
    phase_steps = None if flags is None else np.full(np.shape(flags), -1, np.int64)
    last_obs = obs
    for _ in range(limit):
        active = np.flatnonzero(~done)
        if active.size == 0:
            break
        sub = take_rows(obs, active)
        actions_active = np.asarray(policy.act(sub, slots=active), np.float32)
        states = env.get_states()[active] if want_states else None
        actions = np.zeros((n, env.action_dim), np.float32)
        actions[active] = actions_active
        obs = env.step(actions)
        last_obs = obs
        steps[active] += 1
        for i in active:
            paths[i].append(np.asarray(obs.ee_pos[i], np.float32).copy())
        success[active] = np.asarray(obs.success)[active]
        flags = getattr(obs, "phases", None)
        if phase_steps is not None and flags is not None:
            seen = np.asarray(flags, bool)[active] & (phase_steps[active] < 0)
            rows, cols = np.nonzero(seen)
            phase_steps[active[rows], cols] = steps[active[rows]]
        if on_step is not None:
            on_step(sub, actions_active, active, states, success[active].copy())
        finished = active[success[active] | (steps[active] >= limit)]
        for i in finished:
            results[i] = _result(env, variations, seeds, instructions, success, steps, paths, obs, i, phase_steps)
            if on_episode_end is not None:
                on_episode_end(int(i), cast(EpisodeResult, results[i]))
        done[finished] = True
    for i in np.flatnonzero(results == None):  # noqa: E711 - limit of 0 steps
        results[i] = _result(env, variations, seeds, instructions, success, steps, paths, last_obs, i, phase_steps)
        if on_episode_end is not None:
            on_episode_end(int(i), cast(EpisodeResult, results[i]))
    return list(results)


def _result(env, variations, seeds, instructions, success, steps, paths, obs, i, phase_steps=None) -> EpisodeResult:
    dist = float(np.linalg.norm(np.asarray(obs.obj_pos[i]) - np.asarray(obs.goal_pos[i])))
    return EpisodeResult(env.task, int(variations[i]), int(seeds[i]), instructions[i], bool(success[i]), int(steps[i]),
                         np.stack(paths[i]), dist,
                         phase_steps=None if phase_steps is None else phase_steps[i].copy())
