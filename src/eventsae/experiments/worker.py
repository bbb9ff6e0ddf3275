"""Runs batches of trials: one policy instance, cached envs and SAEs (one per Ray actor)."""

from __future__ import annotations

import contextlib
import inspect
import logging
import time
from typing import cast

import numpy as np
import torch

from eventsae import interventions as iv
from eventsae.experiments.protocol import EnvFactory, EnvLike, PolicyFactory, SAEFactory
from eventsae.experiments.trials import Batch, Condition, EngineConfig, TrialResult
from eventsae.interventions import SlotRouter
from eventsae.protocols import SAELike
from eventsae.rollout_loop import take_rows
from eventsae.sites import patch
from eventsae.stats import final_distance

log = logging.getLogger(__name__)


def build_intervention(cond: Condition, sae, policy) -> iv._Base | None:
    """The intervention callable of a condition, validated against the policy (None for the baseline)."""
    if cond.kind == "baseline":
        return None
    iv.validate_for_policy(sae, policy, cast(str, cond.site))  # every condition but the baseline has a site
    if cond.kind == "reconstruction":
        return iv.Reconstruction(sae, cond.token_kind)
    if cond.kind in ("latent_edit", "dropout"):
        alpha = 0.0 if cond.kind == "dropout" else cond.alpha
        return iv.LatentEdit(sae, cond.features, alpha, cond.token_kind)
    if cond.kind == "steer":
        return iv.DecoderSteering(sae, cond.features[0], cond.alpha, cond.token_kind)
    if cond.kind == "steer_random":
        return iv.DecoderSteering.random_control(sae, cond.features[0], cond.alpha, cond.seed, cond.token_kind)
    raise iv.InterventionError(f"unknown condition kind {cond.kind!r}")


class TrialWorker:
    """Holds one policy; ``run_group`` rolls batches of one task out together on a vectorised env."""

    def __init__(self, env_factory: EnvFactory, policy_factory: PolicyFactory, sae_factory: SAEFactory | None,
                 engine: EngineConfig, torch_threads: int | None = None):
        if torch_threads:
            torch.set_num_threads(int(torch_threads))
        self.env_factory, self.policy_factory, self.sae_factory = env_factory, policy_factory, sae_factory
        self.engine = engine
        self._policy = None
        self._saes: dict[str, SAELike] = {}
        self._envs: dict[tuple[str, int], EnvLike] = {}

    @property
    def policy(self):
        if self._policy is None:
            self._policy = self.policy_factory()
        return self._policy

    def sae(self, site: str):
        if site not in self._saes:
            if self.sae_factory is None:
                raise iv.InterventionError(f"a condition at {site!r} needs an SAE but no SAE factory was given")
            self._saes[site] = self.sae_factory(site)
        return self._saes[site]

    def validate(self, conditions: list[Condition]) -> int:
        """Build every condition's intervention once (raises on bad input); returns how many."""
        for c in conditions:
            build_intervention(c, self.sae(c.site) if c.site else None, self.policy)
        return len(conditions)

    def _env(self, task: str, n: int):
        key = (task, n)
        if key not in self._envs:
            while len(self._envs) >= self.MAX_CACHED_ENVS:  # groups of many sizes: keep memory bounded
                old_key = next(iter(self._envs))
                old = self._envs.pop(old_key)
                if hasattr(old, "close"):
                    old.close()
            self._envs[key] = self.env_factory(task, n)
        return self._envs[key]

    # Enough for every task of the default suite at one batch size (a study reuses one worker across sweeps).
    MAX_CACHED_ENVS = 8

    def close(self) -> None:
        """Close the cached envs."""
        for env in self._envs.values():
            if hasattr(env, "close"):
                env.close()
        self._envs.clear()

    @staticmethod
    def _takes(fn, name: str) -> bool:
        try:
            return name in inspect.signature(fn).parameters
        except (TypeError, ValueError):
            return False

    def _reset_policy(self, n: int, seeds: list[int]) -> None:
        reset = self.policy.reset
        reset(n, seeds=seeds) if self._takes(reset, "seeds") else reset(n)

    def run_batch(self, batch: Batch) -> list[TrialResult]:
        return self.run_group([batch])[0]

    def run_group(self, batches: list[Batch]) -> list[list[TrialResult]]:
        """Roll out batches of one task together (rows in order); returns each batch's results.

        One vectorised env holds every row; each step is one policy forward for all of them,
        with each batch's intervention applied to its own rows at its site
        (:class:`~eventsae.interventions.SlotRouter`).
        """
        t0 = time.perf_counter()
        if not batches:
            return []
        task = batches[0].task
        if any(b.task != task for b in batches):
            raise ValueError(f"a group runs batches of one task; got {sorted({b.task for b in batches})}")
        sizes = [len(b.seeds) for b in batches]
        starts = np.cumsum([0] + sizes[:-1])
        n = int(sum(sizes))
        seeds = [int(s) for b in batches for s in b.seeds]
        variations = [int(v) for b in batches for v in b.variations]
        ivs = [build_intervention(b.condition, self.sae(b.condition.site) if b.condition.site else None, self.policy)
               for b in batches]
        routes: dict[str, list] = {}
        for b, start, size, fn in zip(batches, starts, sizes, ivs):
            if fn is not None:
                routes.setdefault(cast(str, b.condition.site), []).append((int(start), size, fn))  # not the baseline
        env = self._env(task, n)
        max_steps = self.engine.max_steps or int(env.max_steps)
        obs = env.reset(variations, seeds)
        self._reset_policy(n, seeds)
        ee = [np.asarray(obs.ee_pos, np.float64)]
        obj = [np.asarray(obs.obj_pos, np.float64)]
        goal = [np.asarray(obs.goal_pos, np.float64)]
        success = np.asarray(obs.success, bool).copy()
        first = np.where(success, 0, -1)
        steps_run = 0
        acts: list[np.ndarray] = []
        # Rows whose outcome is decided (success latched) leave the policy batch and the
        # simulation when the policy takes slots and the env an active mask.
        subset_policy = self._takes(self.policy.act, "slots")
        subset_env = self._takes(env.step, "active")
        with contextlib.ExitStack() as stack:
            for site, rs in routes.items():
                stack.enter_context(patch(self.policy, site, rs[0][2] if len(rs) == 1 and n == rs[0][1] else SlotRouter(rs)))
            for t in range(max_steps):
                if success.all():
                    break
                for start, size, fn in zip(starts, sizes, ivs):
                    if fn is not None:
                        fn.diagnostics.active_slots = {int(i) for i in np.flatnonzero(~success[start : start + size])}
                live = np.flatnonzero(~success)
                if subset_policy and live.size < n:
                    part = np.asarray(self.policy.act(take_rows(obs, live), slots=live))
                    actions = np.zeros((n, part.shape[1]), part.dtype)  # decided rows: not simulated
                    actions[live] = part
                else:
                    actions = np.asarray(self.policy.act(obs))
                if not np.all(np.isfinite(actions)):
                    bad = int(np.flatnonzero(~np.isfinite(actions).all(axis=1))[0])
                    b = int(np.searchsorted(starts, bad, side="right") - 1)
                    raise RuntimeError(f"policy returned non-finite actions under {batches[b].condition.id} on {task} "
                                       f"(seed {seeds[bad]}, step {t})")
                acts.append(np.asarray(actions, np.float32))
                obs = env.step(actions, active=~success) if subset_env else env.step(actions)
                steps_run = t + 1
                ee.append(np.asarray(obs.ee_pos, np.float64))
                obj.append(np.asarray(obs.obj_pos, np.float64))
                goal.append(np.asarray(obs.goal_pos, np.float64))
                now = np.asarray(obs.success, bool)
                first[now & ~success] = t + 1
                success |= now
        ee_a, obj_a, goal_a = np.stack(ee), np.stack(obj), np.stack(goal)  # [T+1, n, 3]
        act_a = np.stack(acts) if acts else np.zeros((0, n, int(getattr(env, "action_dim", 0) or 0)), np.float32)  # [T, n, A]
        elapsed = time.perf_counter() - t0
        out = []
        for b, start, fn in zip(batches, starts, ivs):
            diag = fn.diagnostics.summary() if fn is not None else {}
            res = []
            for j, (seed, var) in enumerate(zip(b.seeds, b.variations)):
                i = int(start) + j
                end = int(first[i]) if first[i] >= 0 else steps_run
                res.append(TrialResult(
                    condition=b.condition.id, task=task, seed=int(seed), variation=int(var), success=bool(first[i] >= 0),
                    steps=end, steps_to_success=int(first[i]) if first[i] >= 0 else None,
                    final_ee_goal_dist=final_distance(ee_a[end, i], goal_a[end, i]),
                    final_obj_goal_dist=final_distance(obj_a[end, i], goal_a[end, i]),
                    ee_path=ee_a[: end + 1, i].astype(np.float32), diagnostics=diag.get(j, {}), batch=b.key,
                    actions=act_a[:end, i].astype(np.float32),
                    elapsed_s=elapsed / n,
                ))
            out.append(res)
        return out


__all__ = ["TrialWorker", "build_intervention"]
