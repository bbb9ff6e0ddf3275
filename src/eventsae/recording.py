"""``eventsae record``: closed-loop rollouts with per-token activations.

For every task of the suite, episodes run in batches on a vectorised env with one
batched policy forward per step (see :mod:`eventsae.rollout_loop`). Each finished
episode is written at once: its step table, frames and simulator states to
``rollouts/`` and, for every requested site, its per-token activation rows to
``activations/<site>/`` (see :mod:`eventsae.store`). Memory therefore holds at most
one batch of episodes. Re-running resumes: episodes already complete everywhere are
skipped, and a batch that was cut off is replayed (episodes are deterministic in
(task, variation, seed)) writing only what is missing.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, Field

from eventsae.rundir import RunDirError, is_complete, mark_complete, prepare_stage
from eventsae.sites import ForwardInfo, SiteError

log = logging.getLogger(__name__)

RECORD_VARIATION_OFFSET = 50_000  # record episodes use held-out variations apart from the policy-eval ones


class RecordConfig(BaseModel):
    """What ``eventsae record`` records."""

    policy: str = "token-vla"
    suite: str = "default"
    tasks: list[str] | None = Field(None, description="Subset of the suite's tasks (default: all)")
    episodes_per_task: int = 10
    sites: list[str] = Field(default_factory=list, description="Hook sites to capture (empty: none)")
    token_kinds: list[str] | None = Field(None, description=(
        "Only store rows of these token sets: token kinds or predicts_action (default: all)"))
    activation_dtype: str = "float16"
    batch_size: int = 10
    image_size: int = 64
    seed: int = 0
    max_steps: int | None = Field(None, description="Cap on episode length (default: the task's max_steps)")
    threads: int = 2


def episode_plan(cfg: RecordConfig, tasks: list[str]) -> list[tuple[int, str, int, int]]:
    """(episode id, task, variation, seed) for every episode of the run, in order."""
    from eventsae.envs.suites import EVAL_VARIATIONS

    plan = []
    for ti, task in enumerate(tasks):
        for i in range(cfg.episodes_per_task):
            ep = ti * cfg.episodes_per_task + i
            var = EVAL_VARIATIONS[(RECORD_VARIATION_OFFSET + cfg.seed * 1_000_003 + ep) % len(EVAL_VARIATIONS)]
            plan.append((ep, task, int(var), int(cfg.seed * 1_000_003 + 20_000 + ep)))
    return plan


class _SiteBuffers:
    """Captured rows of one batch, kept as one block per hook firing.

    A firing appends its whole [B, S, d] block (one cheap append on the hot path); rows
    are split per environment slot only once, when that slot's episode ends.
    """

    def __init__(self, sites: list[str], kinds: set[str] | None, dtype: np.dtype):
        self.sites = sites
        self.kinds = kinds
        self.dtype = dtype
        self.blocks: dict[str, list[tuple]] = defaultdict(list)

    def __call__(self, site: str, hidden: torch.Tensor, info: ForwardInfo) -> None:
        kinds = np.asarray(info.token_kinds)
        predicts = (np.zeros(len(kinds), bool) if info.predicts_action is None
                    else np.asarray(info.predicts_action, dtype=bool))
        keep = None if self.kinds is None else np.logical_or.reduce([info.kind_mask(k) for k in self.kinds])
        if keep is not None and not keep.any():
            return
        h = hidden.detach().to(torch.float32).numpy().astype(self.dtype)  # [B, S, d]
        pos, offs = info.positions(), np.asarray(info.action_offsets)
        if keep is not None:
            h, pos, offs, kinds, predicts = h[:, keep], pos[keep], offs[keep], kinds[keep], predicts[keep]
        self.blocks[site].append((np.asarray(info.batch_slots), h, pos, kinds, offs, predicts, info.step, info.call,
                                  info.denoise_step))

    def pop(self, site: str, slot: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        rows, ix = [], defaultdict(list)
        remaining = []
        for block in self.blocks.get(site, []):
            slots, h, pos, kinds, offs, predicts, step, call, dstep = block
            hit = np.flatnonzero(slots == slot)
            if hit.size:
                S = len(kinds)
                rows.append(h[hit[0]])
                ix["step"].append(np.full(S, step))
                ix["call"].append(np.full(S, call))
                ix["denoise_step"].append(np.full(S, dstep))
                ix["token_pos"].append(pos)
                ix["token_kind"].append(kinds)
                ix["action_offset"].append(offs)
                ix["aligned_step"].append(step + np.maximum(offs, 0))
                ix["predicts_action"].append(predicts)
            if (slots != slot).any():
                remaining.append(block)
        self.blocks[site] = remaining  # blocks no slot needs any more are freed
        if not rows:
            return np.zeros((0, 0), self.dtype), {}
        return np.concatenate(rows), {k: np.concatenate(v) for k, v in ix.items()}


def record(run_dir: Path, cfg: RecordConfig, progress=None) -> dict:
    """Record the run; returns a summary. Raises RunDirError/SiteError before any rollout on bad input."""
    from eventsae.envs.metaworld import MetaWorldBatchEnv
    from eventsae.envs.suites import get_suite
    from eventsae.policies.base import load_policy
    from eventsae.rollout_loop import run_episodes
    from eventsae.rollouts import RolloutWriter, rollouts_dir
    from eventsae.sites import capture, resolve_site
    from eventsae.store import ActivationWriter, site_dir

    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)
    run_dir = Path(run_dir)
    suite_tasks = get_suite(cfg.suite)
    tasks = cfg.tasks or suite_tasks
    unknown = [t for t in tasks if t not in suite_tasks]
    if unknown:
        raise ValueError(f"tasks {unknown} are not in suite {cfg.suite!r} ({', '.join(suite_tasks)})")
    policy = load_policy(cfg.policy)
    for site in cfg.sites:
        resolve_site(policy, site)  # SiteError listing the valid sites
    from eventsae.store import TOKEN_SETS

    bad_sets = [k for k in cfg.token_kinds or [] if k not in TOKEN_SETS]
    if bad_sets:
        raise ValueError(f"token kinds {bad_sets} are not token sets; valid: {', '.join(TOKEN_SETS)}")
    if cfg.activation_dtype not in ("float16", "float32"):
        raise ValueError(f"activation_dtype must be float16 or float32, got {cfg.activation_dtype!r}")
    root = rollouts_dir(run_dir)
    stage_cfg = cfg.model_dump()
    stage_cfg["policy_name"] = policy.config.name or str(cfg.policy)
    prepare_stage(root, stage_cfg, ignore_keys=("threads", "batch_size"))
    if is_complete(root):
        log.info("record: %s is complete, skipping", root)
        from eventsae.rundir import read_json
        return read_json(root / "COMPLETE.json")
    plan = episode_plan(cfg, tasks)
    probe = MetaWorldBatchEnv(tasks[0], 1, image_size=cfg.image_size)
    state_dim = probe.state_dim
    probe.close()
    writer = RolloutWriter(root, frame_shape=(cfg.image_size, cfg.image_size, 3), state_dim=state_dim)
    site_writers = {s: ActivationWriter(site_dir(run_dir, s), site=s, dim=policy.site_dim(s), dtype=cfg.activation_dtype,
                                        extra_meta={"policy": stage_cfg["policy_name"]}) for s in cfg.sites}
    kinds = set(cfg.token_kinds) if cfg.token_kinds else None
    t0 = time.time()
    n_steps = 0
    n_new = 0
    done_eps = 0
    envs: dict[int, object] = {}

    def env_for(task: str, n: int):
        # Building Meta-World envs costs seconds: reuse one per (task, batch size).
        if n not in envs:
            envs[n] = MetaWorldBatchEnv(task, n, image_size=cfg.image_size)
        return envs[n]

    for task in tasks:
        for e in envs.values():
            e.close()
        envs.clear()
        task_plan = [p for p in plan if p[1] == task]
        for b0 in range(0, len(task_plan), cfg.batch_size):
            batch = task_plan[b0:b0 + cfg.batch_size]
            todo = [p for p in batch if not writer.has_episode(p[0]) or any(not w.has_episode(p[0]) for w in site_writers.values())]
            if not todo:
                done_eps += len(batch)
                if progress:
                    progress(done_eps, len(plan), task)
                continue
            # Replay the whole batch so that the batch composition (and so every number) is the same as in an uninterrupted run.
            env = env_for(task, len(batch))
            writer.state_dim = env.state_dim  # the simulator state's size differs between tasks
            bufs = _SiteBuffers(cfg.sites, kinds, np.dtype(cfg.activation_dtype))
            steps_buf: dict[int, dict[str, list]] = defaultdict(lambda: defaultdict(list))
            frames_buf: dict[int, list[np.ndarray]] = defaultdict(list)
            states_buf: dict[int, list[np.ndarray]] = defaultdict(list)

            def on_step(obs, actions, active, states, success_after, _batch=batch):
                for r, slot in enumerate(active):
                    ep, _task, var, seed = _batch[slot]
                    sb = steps_buf[slot]
                    sb["t"].append(obs.step)
                    sb["ee"].append(obs.ee_pos[r])
                    sb["gripper"].append(float(obs.gripper[r]))
                    sb["obj"].append(obs.obj_pos[r])
                    sb["goal"].append(obs.goal_pos[r])
                    sb["action"].append(actions[r])
                    sb["success"].append(bool(success_after[r]))
                    frames_buf[slot].append(obs.image[r])
                    states_buf[slot].append(states[r])

            def on_end(slot, result, _batch=batch):
                nonlocal n_new, n_steps, done_eps
                ep, task_, var, seed = _batch[slot]
                sb = steps_buf.pop(slot, None)
                frames = frames_buf.pop(slot, [])
                states = states_buf.pop(slot, [])
                done_eps += 1
                if sb is None or not sb["t"]:
                    raise RunDirError(f"episode {ep} ({task_}) ended without a single step")
                T = len(sb["t"])
                n_steps += T
                try:
                    if not writer.has_episode(ep):
                        ee, obj, goal = np.stack(sb["ee"]), np.stack(sb["obj"]), np.stack(sb["goal"])
                        act = np.stack(sb["action"]).astype(np.float32)
                        steps = {"episode": np.full(T, ep, np.int32), "task": [task_] * T, "instruction": [result.instruction] * T,
                                 "variation": np.full(T, var, np.int64), "seed": np.full(T, seed, np.int64),
                                 "t": np.asarray(sb["t"], np.int32), "ee_x": ee[:, 0], "ee_y": ee[:, 1], "ee_z": ee[:, 2],
                                 "gripper": np.asarray(sb["gripper"], np.float32), "gripper_action": act[:, -1], "action": act,
                                 "success": np.asarray(sb["success"]), "obj_x": obj[:, 0], "obj_y": obj[:, 1], "obj_z": obj[:, 2],
                                 "goal_x": goal[:, 0], "goal_y": goal[:, 1], "goal_z": goal[:, 2]}
                        writer.write_episode(ep, steps, np.stack(frames).astype(np.uint8), np.stack(states))
                        n_new += 1
                    for site, w in site_writers.items():
                        rows, index = bufs.pop(site, slot)
                        if not w.has_episode(ep):
                            if rows.shape[0] == 0:
                                raise SiteError(f"site {site} never fired during episode {ep} ({task_})")
                            w.write_episode(ep, rows, index)
                except OSError as exc:
                    raise RunDirError(
                        f"writing episode {ep} ({task_}) into {run_dir} failed: {exc}. Episodes already recorded are intact "
                        "and this one is not visible; fix the cause (e.g. free disk space) and re-run to resume."
                    ) from exc
                if progress:
                    progress(done_eps, len(plan), task_)

            with capture(policy, cfg.sites, bufs):
                run_episodes(env, policy, [p[2] for p in batch], [p[3] for p in batch],
                             on_step=on_step, on_episode_end=on_end, want_states=True,
                             max_steps=cfg.max_steps)
    for e in envs.values():
        e.close()
    summary = {"episodes": len(plan), "new_episodes": n_new, "env_steps_recorded_this_run": n_steps,
               "seconds": time.time() - t0, "sites": cfg.sites, "policy": stage_cfg["policy_name"]}
    mark_complete(root, summary)
    return summary
