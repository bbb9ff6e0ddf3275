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
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from eventsae import rundir
from eventsae.envs.worlds import WorldName, WorldSuiteName
from eventsae.layout import RunLayout, episode_file
from eventsae.limits import MAX_BATCH, MAX_EPISODE_STEPS, MAX_EPISODES_PER_TASK, Seed
from eventsae.protocols import PolicyLike, RolloutEnv, RolloutEnvFactory
from eventsae.rundir import LOCK_FILE, RunDirError, completion_problem, mark_complete, prepare_stage
from eventsae.sites import ForwardInfo, SiteError

if TYPE_CHECKING:
    from eventsae.envs.libero_protocol import EvalProtocol

log = logging.getLogger(__name__)

RECORD_VARIATION_OFFSET = 50_000  # record episodes use held-out variations apart from the policy-eval ones
PlannedEpisode = tuple[int, str, int, int]  # (episode id, task, variation, seed)


class RecordConfig(BaseModel):
    """What ``eventsae record`` records. Every value is checked here, before anything is written."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    policy: str = "token-vla"
    world: WorldName = Field(default="metaworld", description="Simulated world: metaworld, libero, or another of the "
                                                              "table of eventsae.envs.worlds")
    suite: WorldSuiteName | None = Field(default=None, description=(
        "Task suite (default: the policy's own, the suite a built-in was trained on; else the world's first suite)"))
    tasks: list[str] | None = Field(None, min_length=1, description="Subset of the suite's tasks (default: all)")
    episodes_per_task: int = Field(10, gt=0, le=MAX_EPISODES_PER_TASK)
    sites: list[str] = Field(default_factory=list, description="Hook sites to capture (empty: none)")
    token_kinds: list[str] | None = Field(None, description=(
        "Only store rows of these token sets: token kinds or predicts_action (default: all)"))
    activation_dtype: Literal["float16", "float32"] = "float16"
    batch_size: int = Field(10, gt=0, le=MAX_BATCH)
    image_size: int = Field(64, gt=0, le=1024)
    seed: Seed = 0
    max_steps: int | None = Field(None, gt=0, le=MAX_EPISODE_STEPS, description="Cap on episode length (default: the task's max_steps)")
    threads: int = Field(2, gt=0)
    device: str | None = Field(default=None, pattern=r"^(auto|cpu|cuda(:\d+)?)$", description=(
        "Where a real VLA (openvla:, lerobot:) runs: cuda, cuda:<i>, cpu or auto (None: auto, CUDA when there is one). "
        "Built-ins run on the CPU. Not part of the recording's identity: a resume may run on another device"))

    @field_validator("tasks")
    @classmethod
    def _tasks_of_the_suite(cls, v: list[str] | None, info: ValidationInfo) -> list[str] | None:
        from eventsae.envs.worlds import suite_tasks as tasks_of

        if v is None or "suite" not in info.data:  # a bad suite is reported by itself
            return v
        if info.data["suite"] is None:  # settled later (with_suite); a task of no suite of the world is wrong already
            from eventsae.envs.worlds import world_tasks

            known = world_tasks(info.data.get("world", "metaworld"))
            unknown = [t for t in v if t not in known]
            if unknown:
                raise ValueError(f"tasks {unknown} are not tasks of the {info.data.get('world', 'metaworld')} world")
            return v
        suite_tasks = tasks_of(info.data["suite"])
        unknown = [t for t in v if t not in suite_tasks]
        if unknown:
            raise ValueError(f"tasks {unknown} are not in suite {info.data['suite']!r} ({', '.join(suite_tasks)})")
        return v

    @model_validator(mode="after")
    def _suite_of_the_world(self) -> "RecordConfig":
        from eventsae.envs.worlds import check_suite_world

        if self.suite is not None:
            check_suite_world(self.world, self.suite)  # ValueError naming the world's suites
        return self

    def with_suite(self, policy) -> "RecordConfig":
        """This config with its suite settled: the given one, else the policy's own (:func:`policy_suite`; a policy
        made for another world's suite, or without one, gets the world's first suite); validated again."""
        from eventsae.envs.worlds import suite_tasks, suite_world, world_suites
        from eventsae.policies.resolve import policy_suite

        if self.suite is not None:
            return self
        own = policy_suite(policy, default="")
        try:
            fits = bool(own) and suite_world(own) == self.world
        except ValueError:
            fits = False
        suite = own if fits else world_suites(self.world)[0]
        unknown = [t for t in self.tasks or [] if t not in suite_tasks(suite)]
        if unknown:
            raise ValueError(f"tasks {unknown} are not in suite {suite!r}, the policy's own "
                             f"({', '.join(suite_tasks(suite))}); name their suite with --suite")
        return RecordConfig.model_validate({**self.model_dump(), "suite": suite})

    @field_validator("token_kinds")
    @classmethod
    def _known_token_sets(cls, v: list[str] | None) -> list[str] | None:
        from eventsae.store import TOKEN_SETS

        bad = [k for k in v or [] if k not in TOKEN_SETS]
        if bad:
            raise ValueError(f"{bad} are not token sets; valid: {', '.join(TOKEN_SETS)}")
        return v


RECORD_RUN_KEYS = ("threads", "device")
"""Fields of a RecordConfig that say how a recording runs, not what it records: a resume may change them."""


def pinned_config(cfg: RecordConfig) -> dict:
    """The config a recording pins in ``rollouts/config.json`` (and a resume or the study compares): the fields,
    the default world left out, so that runs recorded before worlds existed still match."""
    out = cfg.model_dump()
    if out["world"] == "metaworld":
        del out["world"]
    return out


def episode_plan(cfg: RecordConfig, tasks: list[str]) -> list[PlannedEpisode]:
    """(episode id, task, variation, seed) for every episode of the run, in order."""
    from eventsae.envs.suites import EVAL_VARIATIONS

    plan = []
    for ti, task in enumerate(tasks):
        for i in range(cfg.episodes_per_task):
            ep = ti * cfg.episodes_per_task + i
            var = EVAL_VARIATIONS[(RECORD_VARIATION_OFFSET + cfg.seed * 1_000_003 + ep) % len(EVAL_VARIATIONS)]
            plan.append((ep, task, int(var), int(cfg.seed * 1_000_003 + 20_000 + ep)))
    return plan


class SiteBuffers:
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
        h = hidden.detach().to("cpu", torch.float32).numpy().astype(self.dtype)  # [B, S, d], from any device
        pos, offs = info.positions(), np.asarray(info.action_offsets)
        if keep is not None:
            h, pos, offs, kinds, predicts = h[:, keep], pos[keep], offs[keep], kinds[keep], predicts[keep]
        step = info.step if info.row_steps is None else np.asarray(info.row_steps)  # per row when rows differ
        self.blocks[site].append((np.asarray(info.batch_slots), h, pos, kinds, offs, predicts, step, info.call,
                                  info.denoise_step))

    def pop(self, site: str, slot: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        rows, ix = [], defaultdict(list)
        remaining = []
        for block in self.blocks.get(site, []):
            slots, h, pos, kinds, offs, predicts, step, call, dstep = block
            hit = np.flatnonzero(slots == slot)
            if hit.size:
                S = len(kinds)
                if np.ndim(step):
                    step = int(step[hit[0]])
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


def _check_inputs(cfg: RecordConfig, policy: PolicyLike) -> None:
    """Raise SiteError/ValueError on sites, token sets or a dtype the run cannot record."""
    from eventsae.sites import resolve_site
    from eventsae.store import TOKEN_SETS

    for site in cfg.sites:
        resolve_site(policy, site)  # SiteError listing the valid streams and sites
    bad_sets = [k for k in cfg.token_kinds or [] if k not in TOKEN_SETS]
    if bad_sets:
        raise ValueError(f"token kinds {bad_sets} are not token sets; valid: {', '.join(TOKEN_SETS)}")
    if cfg.activation_dtype not in ("float16", "float32"):
        raise ValueError(f"activation_dtype must be float16 or float32, got {cfg.activation_dtype!r}")


def _step_table(ep: int, task: str, variation: int, seed: int, instruction: str, sb: dict[str, list]) -> dict:
    """The step table of one finished episode (T rows) from its per-step buffers."""
    T = len(sb["t"])
    ee, obj, goal = np.stack(sb["ee"]), np.stack(sb["obj"]), np.stack(sb["goal"])
    act = np.stack(sb["action"]).astype(np.float32)
    return {"episode": np.full(T, ep, np.int32), "task": [task] * T, "instruction": [instruction] * T,
            "variation": np.full(T, variation, np.int64), "seed": np.full(T, seed, np.int64),
            "t": np.asarray(sb["t"], np.int32), "ee_x": ee[:, 0], "ee_y": ee[:, 1], "ee_z": ee[:, 2],
            "gripper": np.asarray(sb["gripper"], np.float32), "gripper_action": act[:, -1], "action": act,
            "success": np.asarray(sb["success"]), "obj_x": obj[:, 0], "obj_y": obj[:, 1], "obj_z": obj[:, 2],
            "goal_x": goal[:, 0], "goal_y": goal[:, 1], "goal_z": goal[:, 2]}


class _BatchRecorder:
    """Buffers of one batch of episodes (one per env slot); writes each episode as soon as it ends.

    ``on_step`` / ``on_end`` are the callbacks of :func:`eventsae.rollout_loop.run_episodes`.
    """

    def __init__(self, run: _RunRecorder, batch: list[PlannedEpisode], bufs: SiteBuffers):
        self.run, self.batch, self.bufs = run, batch, bufs
        self.steps: dict[int, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        self.frames: dict[int, list[np.ndarray]] = defaultdict(list)
        self.states: dict[int, list[np.ndarray]] = defaultdict(list)

    def on_step(self, obs, actions, active, states, success_after) -> None:
        for r, slot in enumerate(active):
            sb = self.steps[slot]
            sb["t"].append(obs.step)
            sb["ee"].append(obs.ee_pos[r])
            sb["gripper"].append(float(obs.gripper[r]))
            sb["obj"].append(obs.obj_pos[r])
            sb["goal"].append(obs.goal_pos[r])
            sb["action"].append(actions[r])
            sb["success"].append(bool(success_after[r]))
            self.frames[slot].append(obs.image[r])
            self.states[slot].append(states[r])

    def on_end(self, slot, result) -> None:
        run = self.run
        ep, task, var, seed = self.batch[slot]
        sb = self.steps.pop(slot, None)
        frames = self.frames.pop(slot, [])
        states = self.states.pop(slot, [])
        run.done_eps += 1
        if sb is None or not sb["t"]:
            raise RunDirError(f"episode {ep} ({task}) ended without a single step")
        run.n_steps += len(sb["t"])
        try:
            if not run.writer.has_episode(ep):
                steps = _step_table(ep, task, var, seed, result.instruction, sb)
                run.writer.write_episode(ep, steps, np.stack(frames).astype(np.uint8), np.stack(states))
                run.n_new += 1
            for site, w in run.site_writers.items():
                rows, index = self.bufs.pop(site, slot)
                if not w.has_episode(ep):
                    if rows.shape[0] == 0:
                        raise SiteError(f"site {site} never fired during episode {ep} ({task})")
                    w.write_episode(ep, rows, index)
        except OSError as exc:
            raise RunDirError(
                f"writing episode {ep} ({task}) into {run.run_dir} failed: {exc}. Episodes already recorded are intact "
                "and this one is not visible; fix the cause (e.g. free disk space) and re-run to resume."
            ) from exc
        run.report(task)


class _RunRecorder:
    """The writers of one record run and its counters; records batch after batch."""

    def __init__(self, run_dir: Path, cfg: RecordConfig, policy: PolicyLike, writer, site_writers: dict, n_planned: int,
                 progress):
        self.run_dir, self.cfg, self.policy = run_dir, cfg, policy
        self.writer, self.site_writers = writer, site_writers
        self.n_planned, self.progress = n_planned, progress
        self.kinds = set(cfg.token_kinds) if cfg.token_kinds else None
        self.n_steps = self.n_new = self.done_eps = 0

    def report(self, task: str) -> None:
        if self.progress:
            self.progress(self.done_eps, self.n_planned, task)

    def needs(self, batch: list[PlannedEpisode]) -> bool:
        """Whether some episode of the batch is missing from the rollouts or a site's store."""
        return any(not self.writer.has_episode(ep) or any(not w.has_episode(ep) for w in self.site_writers.values())
                   for ep, *_ in batch)

    def skip(self, batch: list[PlannedEpisode], task: str) -> None:
        self.done_eps += len(batch)
        self.report(task)

    def record_batch(self, env: RolloutEnv, batch: list[PlannedEpisode]) -> None:
        """Roll the whole batch out on ``env`` (of len(batch) envs) and write what is missing."""
        from eventsae.rollout_loop import run_episodes
        from eventsae.sites import capture

        self.writer.state_dim = env.state_dim  # the simulator state's size differs between tasks
        bufs = SiteBuffers(self.cfg.sites, self.kinds, np.dtype(self.cfg.activation_dtype))
        rec = _BatchRecorder(self, batch, bufs)
        with capture(self.policy, self.cfg.sites, bufs):
            run_episodes(env, self.policy, [p[2] for p in batch], [p[3] for p in batch],
                         on_step=rec.on_step, on_episode_end=rec.on_end, want_states=True,
                         max_steps=self.cfg.max_steps)


def _record_tasks(run: _RunRecorder, plan: list[PlannedEpisode], tasks: list[str],
                  env_factory: RolloutEnvFactory) -> None:
    """Every batch of every task, on envs built by ``env_factory`` (one per batch size, per task)."""
    cfg = run.cfg
    for task in tasks:
        envs: dict[int, RolloutEnv] = {}  # building an env may cost seconds: reuse one per batch size
        try:
            task_plan = [p for p in plan if p[1] == task]
            for b0 in range(0, len(task_plan), cfg.batch_size):
                batch = task_plan[b0:b0 + cfg.batch_size]
                if not run.needs(batch):
                    run.skip(batch, task)
                    continue
                # Replay the whole batch so that the batch composition (and so every number) is the same as in an
                # uninterrupted run.
                if len(batch) not in envs:
                    envs[len(batch)] = env_factory(task, len(batch))
                run.record_batch(envs[len(batch)], batch)
        finally:
            for e in envs.values():
                e.close()


def frame_bytes_bound(cfg: RecordConfig, plan: list[PlannedEpisode], protocol: EvalProtocol | None = None) -> int:
    """Bytes of the plan's frames before compression, at every episode's longest length (the horizon its env runs,
    :func:`eventsae.envs.worlds.episode_horizon`: ``protocol``'s per-suite horizon on LIBERO): an upper bound on what
    they take on disk (activations come on top)."""
    from eventsae.envs.worlds import episode_horizon

    per_step = cfg.image_size * cfg.image_size * 3
    longest = {task: episode_horizon(task, protocol, cfg.max_steps) for task in {p[1] for p in plan}}
    return sum(per_step * longest[task] for _, task, _, _ in plan)


def _warn_if_the_disk_may_not_hold(root: Path, cfg: RecordConfig, plan: list[PlannedEpisode],
                                   protocol: EvalProtocol | None = None) -> None:
    import shutil

    need, free = frame_bytes_bound(cfg, plan, protocol), shutil.disk_usage(root).free
    if need > free:
        log.warning("record: %d episodes may need up to %.1f GB for their frames before compression, and %s has %.1f "
                    "GB free; a full disk stops the recording (it resumes once there is room)", len(plan), need / 1e9,
                    root, free / 1e9)


def _missing_episodes(lay: RunLayout, sites: list[str], plan: list[PlannedEpisode]) -> list[str]:
    """What a complete recording of ``plan`` lacks on disk: episode tables, and each site's index files."""
    out = [episode_file(ep) for ep, *_ in plan if not (lay.episodes / episode_file(ep)).exists()]
    for s in sites:
        index = lay.activations(s) / "index"
        out += [f"{s}/index/{episode_file(ep)}" for ep, *_ in plan if not (index / episode_file(ep)).exists()]
    return out


def record(run_dir: Path, cfg: RecordConfig, progress=None, *, env_factory: RolloutEnvFactory | None = None) -> dict:
    """Record the run; returns a summary. Raises RunDirError/SiteError before any rollout on bad input.

    ``env_factory(task, n)`` builds the batch envs (a :class:`~eventsae.protocols.RolloutEnv`
    rendering ``cfg.image_size`` frames); default: the envs of ``cfg.world``
    (:func:`~eventsae.envs.worlds.world_env_factory`, sending the policy's action width and, for a real
    VLA, its evaluation protocol, which is logged and checked before any env is built).
    """
    from eventsae.devices import using
    from eventsae.envs.worlds import policy_action_dim, policy_protocol, world_env_factory
    from eventsae.envs.worlds import suite_tasks as tasks_of
    from eventsae.policies.resolve import open_policy, policy_label
    from eventsae.rollouts import RolloutWriter
    from eventsae.store import ActivationWriter

    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)
    run_dir = Path(run_dir)
    with using(cfg.device):
        policy = open_policy(cfg.policy)
    cfg = cfg.with_suite(policy)  # pinned with the suite it settled on, so a resume compares like with like
    assert cfg.suite is not None
    suite_tasks = tasks_of(cfg.suite)
    tasks = cfg.tasks or suite_tasks
    unknown = [t for t in tasks if t not in suite_tasks]
    if unknown:
        raise ValueError(f"tasks {unknown} are not in suite {cfg.suite!r} ({', '.join(suite_tasks)})")
    _check_inputs(cfg, policy)
    lay = RunLayout(run_dir)
    root = lay.rollouts
    stage_cfg = pinned_config(cfg)
    stage_cfg["policy_name"] = policy_label(policy, cfg.policy)
    # batch_size is pinned: trajectories of batch sizes 1 and 2 differ in the last float bits (batched matmuls),
    # so a resume with another batch size would mix them
    data = [lay.episodes] + [lay.activations(s) / "index" for s in cfg.sites]
    prepare_stage(root, stage_cfg, ignore_keys=RECORD_RUN_KEYS, data=data)
    plan = episode_plan(cfg, tasks)
    protocol = policy_protocol(policy, cfg.world)
    _warn_if_the_disk_may_not_hold(root, cfg, plan, protocol)  # at the horizons the envs will run (the protocol's)
    if rundir.marker(root).exists():
        missing = _missing_episodes(lay, cfg.sites, plan)
        problem = completion_problem(root)
        if not missing and problem is None:
            log.info("record: %s is complete, skipping", root)
            return {**rundir.read_marker(root), "new_episodes": 0, "env_steps_recorded_this_run": 0}
        if not missing:  # a file changed under a complete recording: nothing here can tell which rows are right
            raise RunDirError(f"{problem}: the recording is damaged. Restore the file, or delete {root} and "
                              f"{lay.activations_root} and record again.")
        log.warning("record: %s says complete but %d episodes are missing on disk (%s); recording them again",
                    root, len(missing), ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""))
        rundir.marker(root).unlink()
    env_factory = env_factory or world_env_factory(cfg.world, image_size=cfg.image_size,
                                                   action_dim=policy_action_dim(policy, cfg.world),
                                                   protocol=protocol)
    probe = env_factory(tasks[0], 1)
    try:
        state_dim, image_size = probe.state_dim, probe.image_size
    finally:
        probe.close()
    if image_size != cfg.image_size:
        raise ValueError(f"env_factory builds envs rendering {image_size}x{image_size} frames, but the record config "
                         f"asks for image_size={cfg.image_size}")
    writer = RolloutWriter(root, frame_shape=(cfg.image_size, cfg.image_size, 3), state_dim=state_dim)
    site_writers = {s: ActivationWriter(lay.activations(s), site=s, dim=policy.site_dim(s),
                                        dtype=cfg.activation_dtype, extra_meta={"policy": stage_cfg["policy_name"]})
                    for s in cfg.sites}
    t0 = time.time()
    run = _RunRecorder(run_dir, cfg, policy, writer, site_writers, len(plan), progress)
    _record_tasks(run, plan, tasks, env_factory)
    summary = {"episodes": len(plan), "new_episodes": run.n_new, "env_steps_recorded_this_run": run.n_steps,
               "seconds": time.time() - t0, "sites": cfg.sites, "policy": stage_cfg["policy_name"]}
    outputs = [p for p in root.iterdir() if p.name not in (rundir.COMPLETE_FILE, rundir.STAGE_CONFIG, LOCK_FILE)]
    mark_complete(root, summary, outputs=outputs + [lay.activations(s) for s in cfg.sites])
    return summary
