"""Train a built-in policy end to end: demonstrations -> training -> checkpoint -> success rates."""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from eventsae.io import atomic_write_json
from eventsae.policies.train import DemoArrays, TrainConfig, chunk_indices, train_policy

if TYPE_CHECKING:
    from rich.progress import Progress

log = logging.getLogger(__name__)


def demo_arrays(demo_sets: list, cfg: TrainConfig) -> DemoArrays:
    """Concatenate per-task DemoSets into flat training arrays (episode ids made unique)."""
    images, states, actions, chunks, tasks = [], [], [], [], []
    offset = 0
    for ds in demo_sets:
        ep = np.asarray(ds.episode, np.int64)
        order = np.lexsort((np.asarray(ds.t), ep))
        parts = [np.asarray(getattr(ds, key), np.float32).reshape(len(ep), -1)[order] for key in cfg.policy.state_inputs]
        images.append(np.asarray(ds.image)[order])
        states.append(np.concatenate(parts, axis=1))
        actions.append(np.asarray(ds.action, np.float32)[order])
        chunks.append(chunk_indices(ep[order], cfg.policy.action_chunk_len) + offset)
        task = np.asarray(ds.task, dtype=object)
        tasks.append(task[order] if task.ndim and task.shape[0] == len(ep) else np.full(len(ep), str(ds.task), dtype=object))
        offset += len(ep)
    return DemoArrays(image=np.concatenate(images), state_raw=np.concatenate(states), action=np.concatenate(actions),
                      chunk_index=np.concatenate(chunks), task=np.concatenate(tasks))


def collect_suite_demos(cfg: TrainConfig, tasks: list[str], demo_cache: Path | None, progress=None) -> list:
    from eventsae.envs.suites import TRAIN_VARIATIONS
    from eventsae.policies.expert_demos import cached_demos, collect_demos

    sets = []
    for ti, task in enumerate(tasks):
        n = cfg.demos_per_task
        variations = [TRAIN_VARIATIONS[(cfg.seed * 100_003 + 1000 * ti + i) % len(TRAIN_VARIATIONS)] for i in range(n)]
        seeds = [cfg.seed * 100_003 + 1000 * ti + i for i in range(n)]
        kwargs: dict[str, Any] = dict(noise_std=cfg.noise_std, clean_fraction=cfg.clean_fraction, image_size=cfg.policy.image_size)
        if demo_cache is not None:
            sets.append(cached_demos(Path(demo_cache), task, variations, seeds, **kwargs))
        else:
            sets.append(collect_demos(task, variations, seeds, **kwargs))
        if progress is not None:
            progress(ti + 1, len(tasks), task)
    return sets


def train_and_evaluate(cfg: TrainConfig, out: Path, *, demo_cache: Path | None = None,
                       progress: Progress | None = None) -> dict:
    """Collect demos, train, save the checkpoint to ``out`` and measure held-out success rates."""
    from eventsae.envs.suites import all_instructions, get_suite
    from eventsae.policies.evaluate import evaluate_policy

    out = Path(out)
    tasks = get_suite(cfg.policy.suite)
    t0 = time.time()
    bar = progress.add_task("demonstrations", total=len(tasks)) if progress is not None else None
    demo_sets = collect_suite_demos(cfg, tasks, demo_cache,
                                    progress=(lambda i, n, t: progress.update(bar, completed=i, description=f"demos {t}"))
                                    if progress is not None and bar is not None else None)
    demos = demo_arrays(demo_sets, cfg)
    demo_seconds = time.time() - t0
    log.info("demonstrations: %d steps from %d tasks in %.0f s", len(demos.task), len(tasks), demo_seconds)
    tbar = progress.add_task("training", total=cfg.steps) if progress is not None else None

    def train_cb(step, total, loss):
        if progress is not None and tbar is not None and (step % 20 == 0 or step == total):
            progress.update(tbar, completed=step, description=f"training loss {loss:.3f}")

    policy, train_log = train_policy(cfg, demos, all_instructions(tasks), progress=train_cb)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save(tmp, train_config=cfg.model_dump())
    metrics = {"demo_steps": int(len(demos.task)), "demo_seconds": demo_seconds, **train_log}
    if cfg.eval_episodes > 0:
        ebar = progress.add_task("evaluating", total=len(tasks) * cfg.eval_episodes) if progress is not None else None
        done = {}

        def eval_cb(task, n, total):
            done[task] = n
            if progress is not None and ebar is not None:
                progress.update(ebar, completed=sum(done.values()), description=f"eval {task}")

        metrics["eval"] = evaluate_policy(policy, tasks, cfg.eval_episodes, image_size=cfg.policy.image_size, progress=eval_cb)
    atomic_write_json(tmp / "metrics.json", metrics)
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return metrics
