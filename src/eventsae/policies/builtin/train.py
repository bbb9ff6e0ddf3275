"""Behaviour-cloning training of the built-in VLAs on scripted-expert demonstrations, end to end.

:func:`train_and_evaluate` runs demonstrations -> training -> checkpoint -> success rates (the study's train stage,
``eventsae policy train``). Demonstrations come from :func:`eventsae.policies.expert_demos.collect_demos` (expert +
injected noise, every visited state labelled with the clean expert action). Each policy kind defines its loss
(:meth:`~eventsae.policies.base.Policy.imitation_loss`): the token VLA cross-entropy on its 4 action tokens (targets
softened over neighbouring bins so the loss knows that bins are ordered); the flow VLA the flow-matching loss on
action chunks taken from consecutive expert labels of the same episode.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, SerializeAsAny, field_validator

from eventsae.io import atomic_write_json
from eventsae.limits import Seed
from eventsae.policies.base import Policy, PolicyConfig, build_policy, policy_config
from eventsae.policies.builtin.common import (
    ImitationBatch,
    StateScaler,
    build_instruction_tokenizer,
    encode_instructions,
    random_shift,
)

if TYPE_CHECKING:
    from rich.progress import Progress

log = logging.getLogger(__name__)
TRAIN_CONFIGS = Path(__file__).resolve().parent / "configs"  # built-in train configs, <policy name>.json


class TrainConfig(BaseModel):
    """Everything that determines a trained policy."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    policy: SerializeAsAny[PolicyConfig]  # validated by its kind's registered config class
    demos_per_task: int = Field(default=40, gt=0)
    noise_std: float = Field(default=0.3, ge=0)
    clean_fraction: float = Field(default=0.25, ge=0, le=1)
    steps: int = Field(default=6000, gt=0)
    batch_size: int = Field(default=64, gt=0)
    lr: float = Field(default=5e-4, gt=0)
    weight_decay: float = Field(default=0.01, ge=0)
    warmup: int = Field(default=200, ge=0)
    shift_pad: int = Field(default=3, ge=0)
    label_sigma_bins: float = Field(default=1.5, ge=0)
    seed: Seed = 0
    threads: int = Field(default=2, gt=0)
    eval_episodes: int = Field(default=20, ge=0, description="held-out episodes per task for the success rates (0 = skip)")
    demo_cache: str | None = None
    log_every: int = Field(default=100, gt=0)
    max_minutes: float | None = Field(default=None, gt=0, description="Stop early after this many minutes of training")

    @field_validator("policy", mode="before")
    @classmethod
    def _policy_of_its_kind(cls, value):
        return policy_config(value)


class DemoArrays(BaseModel, arbitrary_types_allowed=True):
    """Flat training arrays (N steps): see :func:`demo_arrays`."""

    image: np.ndarray      # uint8 [N, H, W, 3]
    state_raw: np.ndarray  # float32 [N, state_dim]
    action: np.ndarray     # float32 [N, A]
    chunk_index: np.ndarray  # int64 [N, action_chunk_len] rows of the next labels (clamped to episode end)
    task: np.ndarray       # object [N] task names


def chunk_indices(episode: np.ndarray, chunk_len: int) -> np.ndarray:
    """Rows i..i+H-1 for steps sorted by (episode, t), clamped to the last row of i's episode -> int64 [N, H]."""
    N = len(episode)
    ends = np.flatnonzero(np.r_[episode[1:] != episode[:-1], True])
    last_of = np.repeat(ends, np.diff(np.r_[-1, ends]))
    idx = np.arange(N)[:, None] + np.arange(chunk_len)[None, :]
    return np.minimum(idx, last_of[:, None])


def _lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    frac = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))


def train_policy(cfg: TrainConfig, demos: DemoArrays, instruction_sets: dict[str, list[str]],
                 progress=None) -> tuple[Policy, dict]:
    """Train a policy from scratch; returns (policy, training log)."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)
    rng = np.random.default_rng(cfg.seed)
    all_instr = sorted({s for v in instruction_sets.values() for s in v})
    tokenizer = build_instruction_tokenizer(all_instr)
    scaler = StateScaler.fit(demos.state_raw)
    policy = build_policy(cfg.policy, tokenizer, scaler, all_instr)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.95))
    state_all = torch.from_numpy(scaler(demos.state_raw))
    images_all = torch.from_numpy(demos.image)
    actions_all = torch.from_numpy(demos.action.astype(np.float32)).clamp(-1, 1)
    chunk_idx = torch.from_numpy(demos.chunk_index)
    tasks = demos.task
    # Pre-tokenise every paraphrase of every task; sample one per example.
    # keyed by task name, looked up with the elements of the object array demos.task
    tok_cache: dict[Any, torch.Tensor] = {t: encode_instructions(tokenizer, v, cfg.policy.text_len)
                                          for t, v in instruction_sets.items()}
    gen = torch.Generator().manual_seed(cfg.seed)
    N = len(tasks)
    history = []
    t0 = time.time()
    ema = None
    for step in range(cfg.steps):
        if cfg.max_minutes is not None and time.time() - t0 > 60 * cfg.max_minutes:
            log.warning("stopping at step %d after %.1f minutes (max_minutes)", step, cfg.max_minutes)
            break
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, cfg)
        rows = rng.integers(0, N, cfg.batch_size)
        images = random_shift(images_all[rows], cfg.shift_pad, gen)
        text = torch.stack([tok_cache[tasks[r]][rng.integers(len(tok_cache[tasks[r]]))] for r in rows])
        batch = ImitationBatch(images=images, text_ids=text, state=state_all[rows], actions=actions_all[rows],
                               action_chunks=actions_all[chunk_idx[rows, : cfg.policy.action_chunk_len]])
        loss = policy.imitation_loss(batch, cfg, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        if step % cfg.log_every == 0 or step == cfg.steps - 1:
            history.append({"step": step, "loss": float(ema), "lr": _lr_at(step, cfg), "seconds": time.time() - t0})
            log.debug("step %d loss %.4f", step, ema)
        if progress is not None:
            progress(step + 1, cfg.steps, float(ema))
    policy.eval()
    return policy, {"history": history, "train_seconds": time.time() - t0, "steps_done": step + 1, "n_examples": int(N)}


def train_config_path(config: str) -> Path:
    """The file of a train config: ``config`` itself, or the built-in config of that name (a PolicyError naming the
    built-in ones otherwise)."""
    from eventsae.policies.base import PolicyError

    path = Path(config)
    if not path.exists():
        builtin = TRAIN_CONFIGS / f"{config}.json"
        if not builtin.exists():
            names = ", ".join(sorted(p.stem for p in TRAIN_CONFIGS.glob("*.json")))
            raise PolicyError(f"--config: no config file {config!r} and no built-in config of that name (built-in: {names})")
        path = builtin
    return path


def load_train_config(config: str) -> TrainConfig:
    """A train config from a JSON/YAML file, or a built-in one by name (``token-vla``, ``flow-vla``)."""
    import json

    path = train_config_path(config)
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = json.loads(text)
    return TrainConfig(**data)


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
