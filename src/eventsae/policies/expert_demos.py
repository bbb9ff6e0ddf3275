"""Scripted-expert demonstrations for behaviour cloning, with noise injection and relabelling.

:func:`collect_demos` runs Meta-World's scripted expert (``metaworld.policies``) on a
batch of environments. At every visited state it records the *clean* expert action as
the label, but executes that action plus Gaussian noise (per-episode ``noise_std``;
0 gives noise-free episodes). Noisy execution drives the robot off the expert's path
and the labels say how the expert would recover, so a cloned policy learns to recover
from its own mistakes (DART-style relabelling).

A :class:`DemoSet` holds flat per-step arrays (N steps, sorted by episode then t) and
per-episode arrays (E episodes). It saves to one compressed ``.npz`` file (written to a
temporary name and renamed); :func:`cached_demos` keys such files by every input that
changes the data, so training reruns reuse them.

:func:`expert_stats` measures the clean expert's success rate and steps-to-success,
from which each task's ``max_steps`` was chosen (docs/benchmarks.md, "Simulator").
"""

from __future__ import annotations

import hashlib
import inspect
import json
import logging
import os
import tempfile
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Sequence, cast

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from eventsae.envs.base import CameraConfig
from eventsae.envs.suites import SuiteName, instruction_index, task_spec

log = logging.getLogger(__name__)

DEMO_FORMAT_VERSION = 1

_STEP_FIELDS = ("image", "proprio", "obj_pos", "goal_pos", "action", "executed_action", "episode", "t",
                "task", "instruction_index", "success")
_EPISODE_FIELDS = ("episode_task", "episode_variation", "episode_seed", "episode_noise_std",
                   "episode_length", "episode_success", "episode_success_step")


@dataclass
class DemoSet:
    """Demonstration steps (N) and episodes (E). Episode ids are 0..E-1 (row e of the episode arrays)."""

    image: np.ndarray             # uint8 [N, H, W, 3]
    proprio: np.ndarray           # float32 [N, 4] end-effector xyz, gripper opening
    obj_pos: np.ndarray           # float32 [N, 3]
    goal_pos: np.ndarray          # float32 [N, 3]
    action: np.ndarray            # float32 [N, 4] clean expert action at the visited state (the label)
    executed_action: np.ndarray   # float32 [N, 4] action actually executed (label + noise, clipped)
    episode: np.ndarray           # int32 [N] episode id
    t: np.ndarray                 # int32 [N] step within the episode
    task: np.ndarray              # str [N]
    instruction_index: np.ndarray  # int16 [N] paraphrase index into task_spec(task).instructions
    success: np.ndarray           # bool [N] latched success at step t
    episode_task: np.ndarray      # str [E]
    episode_variation: np.ndarray  # int64 [E]
    episode_seed: np.ndarray      # int64 [E]
    episode_noise_std: np.ndarray  # float32 [E]
    episode_length: np.ndarray    # int32 [E] recorded steps
    episode_success: np.ndarray   # bool [E] the episode succeeded
    episode_success_step: np.ndarray  # int32 [E] first step t whose observation shows success, -1 if none

    def __post_init__(self) -> None:
        n, e = len(self.t), len(self.episode_task)
        for name in _STEP_FIELDS:
            if len(getattr(self, name)) != n:
                raise ValueError(f"DemoSet: {name} has {len(getattr(self, name))} rows, expected {n}")
        for name in _EPISODE_FIELDS:
            if len(getattr(self, name)) != e:
                raise ValueError(f"DemoSet: {name} has {len(getattr(self, name))} rows, expected {e}")
        if n and (self.episode.min() < 0 or self.episode.max() >= e):
            raise ValueError(f"DemoSet: episode ids outside [0, {e})")

    @property
    def n_steps(self) -> int:
        return len(self.t)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_task)

    @property
    def tasks(self) -> list[str]:
        """Distinct tasks in order of first appearance."""
        return list(dict.fromkeys(self.episode_task.tolist()))

    def instructions(self) -> list[str]:
        """Per-step instruction strings."""
        table = {t: task_spec(t).instructions for t in self.tasks}
        return [table[t][k] for t, k in zip(self.task.tolist(), self.instruction_index.tolist())]

    def select_episodes(self, episodes: Sequence[int]) -> "DemoSet":
        """The given episodes (renumbered 0..len-1 in the given order)."""
        eps = np.asarray(list(episodes), np.int64)
        if len(eps) and (eps.min() < 0 or eps.max() >= self.n_episodes):
            raise ValueError(f"DemoSet: episode ids must lie in [0, {self.n_episodes})")
        order = np.argsort(self.episode, kind="stable")
        starts = np.searchsorted(self.episode[order], eps)
        rows = np.concatenate([order[s:s + self.episode_length[e]] for s, e in zip(starts, eps)]) if len(eps) else np.zeros(0, np.int64)
        step = {k: getattr(self, k)[rows] for k in _STEP_FIELDS}
        remap = np.full(self.n_episodes, -1, np.int32)
        remap[eps] = np.arange(len(eps), dtype=np.int32)
        step["episode"] = remap[step["episode"]]
        ep = {k: getattr(self, k)[eps] for k in _EPISODE_FIELDS}
        return DemoSet(**step, **ep)

    @staticmethod
    def concat(sets: Sequence["DemoSet"]) -> "DemoSet":
        """One DemoSet of all ``sets`` (episode ids shifted so they stay unique)."""
        sets = list(sets)
        if not sets:
            raise ValueError("DemoSet.concat needs at least one DemoSet")
        offsets = np.cumsum([0] + [s.n_episodes for s in sets[:-1]])
        step = {k: np.concatenate([getattr(s, k) for s in sets]) for k in _STEP_FIELDS if k != "episode"}
        step["episode"] = np.concatenate([s.episode + o for s, o in zip(sets, offsets)]).astype(np.int32)
        ep = {k: np.concatenate([getattr(s, k) for s in sets]) for k in _EPISODE_FIELDS}
        return DemoSet(**step, **ep)

    def save(self, path: Path) -> Path:
        """Write to one compressed ``.npz`` (temporary name, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        arrays["format_version"] = np.array(DEMO_FORMAT_VERSION)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez_compressed(fh, **arrays)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: Path) -> "DemoSet":
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
            raise ValueError(f"{path}: cannot read demo file ({exc})") from exc
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not a demo file (a single array, not an .npz archive)")
        with z:
            version = int(z["format_version"]) if "format_version" in z.files else None
            if version != DEMO_FORMAT_VERSION:
                raise ValueError(f"{path}: demo format version {version}, this eventsae reads {DEMO_FORMAT_VERSION}")
            missing = [f.name for f in fields(cls) if f.name not in z.files]
            if missing:
                raise ValueError(f"{path}: not a demo file (lacks {missing})")
            try:
                arrays = {f.name: z[f.name] for f in fields(cls)}
            except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
                raise ValueError(f"{path}: demo file is corrupt ({exc})") from exc
        return cls(**arrays)


def _noise_schedule(n: int, noise_std: float | Sequence[float], clean_fraction: float) -> np.ndarray:
    """Per-episode noise std: a scalar for all, or one per episode; a ``clean_fraction`` of the
    episodes (spread evenly) gets 0."""
    if np.ndim(noise_std) == 0:
        stds = np.full(n, float(cast(float, noise_std)), np.float32)  # a scalar (ndim 0)
    else:
        stds = np.asarray(noise_std, np.float32)
        if stds.shape != (n,):
            raise ValueError(f"noise_std must be a scalar or one value per episode ({n}), got shape {stds.shape}")
    if not np.isfinite(stds).all() or (stds < 0).any():
        raise ValueError("noise_std must be finite and >= 0")
    if not 0.0 <= clean_fraction <= 1.0:
        raise ValueError(f"clean_fraction must lie in [0, 1], got {clean_fraction}")
    k = np.arange(n)
    clean = np.floor((k + 1) * clean_fraction) > np.floor(k * clean_fraction)
    stds[clean] = 0.0
    return stds


def collect_demos(task: str, variations: Sequence[int], seeds: Sequence[int], *, noise_std: float | Sequence[float],
                  image_size: int = 64, camera: CameraConfig | None = None, max_steps: int | None = None,
                  clean_fraction: float = 0.0, steps_after_success: int = 10, n_envs: int = 16,
                  mesh_max_faces: int | None = 1000,
                  progress: Callable[[int], None] | None = None) -> DemoSet:
    """Run the scripted expert on episodes (``variations[k]``, ``seeds[k]``) of ``task``.

    At every step the label is the clean expert action at the visited state; the executed
    action is ``clip(label + noise_std[k] * N(0, 1), -1, 1)`` with noise drawn from a
    generator seeded by (seed, variation) of the episode. An episode stops
    ``steps_after_success`` steps after its first successful observation, or at
    ``max_steps`` (default: the task's). ``progress(k)`` is called with the number of
    episodes finished in each batch.
    """
    from eventsae.envs.metaworld import MetaWorldBatchEnv

    task_spec(task)
    variations, seeds = [int(v) for v in variations], [int(s) for s in seeds]
    if len(variations) != len(seeds):
        raise ValueError(f"{task}: {len(variations)} variations but {len(seeds)} seeds")
    if not variations:
        raise ValueError(f"{task}: no episodes requested")
    if steps_after_success < 0 or n_envs < 1:
        raise ValueError("steps_after_success must be >= 0 and n_envs >= 1")
    n_ep = len(variations)
    stds = _noise_schedule(n_ep, noise_std, clean_fraction)
    chunks: list[dict[str, np.ndarray]] = []
    ep_len = np.zeros(n_ep, np.int32)
    ep_success_step = np.full(n_ep, -1, np.int32)
    env = None
    try:
        for start in range(0, n_ep, n_envs):
            idx = np.arange(start, min(start + n_envs, n_ep))
            if env is None or env.n != len(idx):
                if env is not None:
                    env.close()
                env = MetaWorldBatchEnv(task, len(idx), image_size=image_size, camera=camera, max_steps=max_steps,
                                        mesh_max_faces=mesh_max_faces)
            rngs = [np.random.default_rng([seeds[k], variations[k]]) for k in idx]
            obs = env.reset([variations[k] for k in idx], [seeds[k] for k in idx])
            active = np.ones(len(idx), bool)
            stop_at = np.full(len(idx), env.max_steps - 1)
            while True:
                t = obs.step
                newly = obs.success & (ep_success_step[idx] < 0)
                ep_success_step[idx[newly]] = t
                stop_at[newly] = np.minimum(stop_at[newly], t + steps_after_success)
                label = env.expert_actions()
                noise = np.stack([r.standard_normal(4) for r in rngs]).astype(np.float32)
                executed = np.clip(label + stds[idx, None] * noise, -1.0, 1.0).astype(np.float32)
                rows = np.flatnonzero(active)
                chunks.append(dict(
                    image=obs.image[rows], proprio=obs.proprio[rows], obj_pos=obs.obj_pos[rows],
                    goal_pos=obs.goal_pos[rows], action=label[rows], executed_action=executed[rows],
                    episode=idx[rows].astype(np.int32), t=np.full(len(rows), t, np.int32),
                    success=obs.success[rows],
                ))
                ep_len[idx[rows]] += 1
                active &= t < stop_at
                if not active.any():
                    break
                obs = env.step(executed)
            if progress is not None:
                progress(len(idx))
    finally:
        if env is not None:
            env.close()
    step = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    order = np.lexsort((step["t"], step["episode"]))
    step = {k: v[order] for k, v in step.items()}
    n = len(order)
    step["task"] = np.full(n, task)
    instr = np.array([instruction_index(task, s) for s in seeds], np.int16)
    step["instruction_index"] = instr[step["episode"]]
    return DemoSet(
        **step,
        episode_task=np.full(n_ep, task),
        episode_variation=np.asarray(variations, np.int64),
        episode_seed=np.asarray(seeds, np.int64),
        episode_noise_std=stds,
        episode_length=ep_len,
        episode_success=ep_success_step >= 0,
        episode_success_step=ep_success_step,
    )


_COLLECT_SIGNATURE = inspect.signature(collect_demos)


def demo_cache_key(task: str, variations: Sequence[int], seeds: Sequence[int], **kwargs) -> str:
    """Hex digest of every input that changes collected demos (defaults filled in, plus library versions)."""
    from importlib.metadata import version

    from eventsae import __version__

    bound = _COLLECT_SIGNATURE.bind(task, variations, seeds, **kwargs)
    bound.apply_defaults()
    args = dict(bound.arguments)
    args.pop("progress", None)
    args.pop("n_envs", None)  # batching does not change the data
    args["variations"] = [int(v) for v in variations]
    args["seeds"] = [int(s) for s in seeds]
    args["noise_std"] = np.asarray(args["noise_std"], np.float64).tolist()
    args["camera"] = (args["camera"] or CameraConfig()).model_dump()
    args["max_steps"] = args["max_steps"] or task_spec(task).max_steps
    args.update(format=DEMO_FORMAT_VERSION, eventsae=__version__,
                metaworld=version("metaworld"), mujoco=version("mujoco"))
    return hashlib.sha256(json.dumps(args, sort_keys=True, default=str).encode()).hexdigest()[:20]


def cached_demos(cache_dir: Path, task: str, variations: Sequence[int], seeds: Sequence[int], **kwargs) -> DemoSet:
    """:func:`collect_demos` with a file cache in ``cache_dir`` keyed by :func:`demo_cache_key`."""
    key = demo_cache_key(task, variations, seeds, **kwargs)
    path = Path(cache_dir) / f"demos_{task}_{key}.npz"
    if path.exists():
        log.info("demos for %s from cache %s", task, path)
        return DemoSet.load(path)
    demos = collect_demos(task, variations, seeds, **kwargs)
    demos.save(path)
    log.info("demos for %s: %d episodes, %d steps -> %s", task, demos.n_episodes, demos.n_steps, path)
    return demos


@dataclass
class ExpertStats:
    """Clean scripted expert on some episodes of one task."""

    task: str
    episodes: int
    successes: int
    success_steps: np.ndarray  # int [successes] first step t whose observation shows success

    @property
    def success_rate(self) -> float:
        return self.successes / max(1, self.episodes)

    def summary(self) -> dict:
        s = self.success_steps
        q = (lambda p: float(np.percentile(s, p))) if len(s) else (lambda p: float("nan"))
        return dict(task=self.task, episodes=self.episodes, successes=self.successes,
                    success_rate=self.success_rate, steps_median=q(50), steps_p95=q(95),
                    steps_max=int(s.max()) if len(s) else -1)


def expert_stats(task: str, variations: Sequence[int], *, max_steps: int = 500, n_envs: int = 25) -> ExpertStats:
    """Success rate and steps-to-success of the clean expert (no rendering), one episode per
    variation (seed = variation), each run up to ``max_steps``."""
    from eventsae.envs.metaworld import MetaWorldBatchEnv

    variations = [int(v) for v in variations]
    steps: list[int] = []
    for start in range(0, len(variations), n_envs):
        vs = variations[start:start + n_envs]
        with MetaWorldBatchEnv(task, len(vs), render=False, max_steps=max_steps) as env:
            obs = env.reset(vs, vs)
            first = np.full(len(vs), -1)
            while True:
                first[obs.success & (first < 0)] = obs.step
                if (first >= 0).all() or obs.step >= max_steps:
                    break
                obs = env.step(env.expert_actions())
            steps.extend(int(x) for x in first if x >= 0)
    return ExpertStats(task, len(variations), len(steps), np.asarray(steps, np.int64))


class ExpertDemoConfig(BaseModel):
    """Demonstrations for a suite: ``episodes`` per task on TRAIN_VARIATIONS[first_variation:...],
    episode seeds ``seed + k``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    suite: SuiteName = "default"
    tasks: list[str] | None = Field(default=None, description="Overrides the suite's task list")
    episodes: int = Field(default=40, ge=1)
    first_variation: int = Field(default=0, ge=0)
    seed: int = Field(default=0, ge=0)
    noise_std: float = Field(default=0.3, ge=0)
    clean_fraction: float = Field(default=0.25, ge=0, le=1)
    steps_after_success: int = Field(default=10, ge=0)
    image_size: int = Field(default=64, ge=8)
    camera: CameraConfig | None = None
    n_envs: int = Field(default=16, ge=1)

    @field_validator("tasks")
    @classmethod
    def _known_tasks(cls, v: list[str] | None) -> list[str] | None:
        for t in v or []:
            task_spec(t)  # a ValueError naming the tasks
        return v

    def task_list(self) -> list[str]:
        from eventsae.envs.suites import get_suite

        return list(self.tasks) if self.tasks is not None else get_suite(self.suite)


def suite_demos(cfg: ExpertDemoConfig, cache_dir: Path | None = None,
                progress: Callable[[int], None] | None = None) -> DemoSet:
    """Demonstrations of every task of ``cfg`` in one DemoSet (cached per task when ``cache_dir``)."""
    from eventsae.envs.suites import TRAIN_VARIATIONS

    start = cfg.first_variation
    if start + cfg.episodes > len(TRAIN_VARIATIONS):
        raise ValueError(f"variations {start}..{start + cfg.episodes - 1} leave TRAIN_VARIATIONS")
    variations = list(TRAIN_VARIATIONS[start:start + cfg.episodes])
    seeds = [cfg.seed + k for k in range(cfg.episodes)]
    kw: dict[str, Any] = dict(noise_std=cfg.noise_std, clean_fraction=cfg.clean_fraction, image_size=cfg.image_size,
                              camera=cfg.camera, steps_after_success=cfg.steps_after_success, n_envs=cfg.n_envs, progress=progress)
    sets = []
    for task in cfg.task_list():
        if cache_dir is not None:
            sets.append(cached_demos(cache_dir, task, variations, seeds, **kw))
        else:
            sets.append(collect_demos(task, variations, seeds, **kw))
    return DemoSet.concat(sets)
