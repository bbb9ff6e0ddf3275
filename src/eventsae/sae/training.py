"""BatchTopK SAE training (paper Section 3.1, Appendix A).

Model, in normalised units x_n = x / s with s chosen so that E||x_n||^2 = d::

    pre   = (x_n - b_dec) @ W_enc.T + b_enc          W_enc [m, d]
    z     = top k*B entries of relu(pre) over the batch (zeros elsewhere)
    x_hat = z @ W_dec + b_dec                         W_dec [m, d], unit-norm rows

Loss = mean_b ||x_n - x_hat||^2 + lambda_aux * AuxK (see :func:`sparse.sparse_step`).
Adam with linear warm-up and linear decay to 0 from ``decay_start`` of training,
gradient-norm clipping; the decoder gradient's component parallel to each row is
removed before the step and rows are renormalised after it. b_dec starts at the
geometric median of a sample. The inference threshold theta is an EMA of the
batch's smallest kept activation after warm-up, then calibrated on a sample of
training rows spread over the training episodes so that their mean L0 is k. On export, s is folded into the weights (raw inputs,
z in raw units; see :mod:`eventsae.sae.model`).
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from eventsae import devices, rundir
from eventsae.io import atomic_write_bytes, atomic_write_json
from eventsae.layout import DIAGNOSTICS_FILE, FEATURE_STATS_FILE, TRAIN_LOG_FILE, RunLayout
from eventsae.rundir import (
    RunDirError,
    is_complete,
    mark_complete,
    prepare_stage,
    read_json,
    reopen_stage,
    require_recording,
)
from eventsae.sae.config import ResolvedSAEConfig, SAETrainConfig, resolve_config
from eventsae.sae.data import SAEDataError, SiteRows
from eventsae.sae.files import SAELENS_CFG, SAELENS_WEIGHTS
from eventsae.sae.model import BatchTopKSAE
from eventsae.sae.sparse import StepBuffers, sparse_step

log = logging.getLogger("eventsae.sae")

CHECKPOINT = "checkpoint.pt"
# what a finished SAE folder holds (verified by its COMPLETE marker)
SAE_OUTPUTS = (SAELENS_WEIGHTS, SAELENS_CFG, DIAGNOSTICS_FILE, FEATURE_STATS_FILE)
CHECKPOINT_FORMAT = "eventsae-batchtopk-checkpoint"
CHECKPOINT_VERSION = 1
# checkpoint.pt = magic + SHA-256 of the payload + torch.save payload, so damage anywhere is detected.
CHECKPOINT_MAGIC = b"EVSAECK1"
PARAM_NAMES = ("W_enc", "b_enc", "W_dec", "b_dec")


class CheckpointError(RunDirError):
    """A training checkpoint that cannot be resumed (corrupt, or from another config)."""


def geometric_median(points: torch.Tensor, iters: int = 100, tol: float = 1e-6) -> torch.Tensor:
    """Weiszfeld iterations on points [n, d] -> [d]."""
    guess = points.mean(0)
    for _ in range(iters):
        w = 1.0 / (points - guess).norm(dim=1).clamp_min(1e-8)
        new = (w[:, None] * points).sum(0) / w.sum()
        if (new - guess).norm() <= tol * (1.0 + guess.norm()):
            return new
        guess = new
    return guess


class Adam:
    """Adam (Kingma & Ba, bias-corrected): the update torch.optim.Adam makes with its defaults.

    Not torch.optim.Adam itself: constructing a torch.optim optimiser imports
    torch._dynamo, seconds per process on these CPUs. The update runs torch's fused
    kernel (``torch._fused_adam_``, one pass over p, g, m, v; it also takes the
    gradient-clipping factor) when this torch has it, else the same update in
    separate tensor ops; the tests check both against torch.optim.Adam."""

    def __init__(self, params: dict[str, torch.Tensor], betas: tuple[float, float], eps: float = 1e-8, *, fused: bool | None = None):
        self.betas, self.eps, self.t = betas, eps, 0
        self.fused = hasattr(torch, "_fused_adam_") if fused is None else fused
        self.m = {n: torch.zeros_like(p) for n, p in params.items()}
        self.v = {n: torch.zeros_like(p) for n, p in params.items()}

    @torch.no_grad()
    def step(self, params: dict[str, torch.Tensor], grads: dict[str, torch.Tensor], lr: float, grad_scale: float = 1.0) -> None:
        """p -= Adam(grad_scale * g); the grads may be overwritten."""
        b1, b2 = self.betas
        self.t += 1
        names = list(params)
        if self.fused:
            first = params[names[0]]  # the fused kernel wants its step counts and scale on the parameters' device
            steps = [first.new_tensor(float(self.t)) for _ in names]  # the step count after this update
            # the fused kernel torch.optim.AdamW(fused=True) calls; torch does not export it
            torch._fused_adam_([params[n] for n in names], [grads[n] for n in names], [self.m[n] for n in names],  # pyright: ignore[reportPrivateImportUsage]
                               [self.v[n] for n in names], [], steps, lr=lr, beta1=b1, beta2=b2, weight_decay=0.0,
                               eps=self.eps, amsgrad=False, maximize=False,
                               grad_scale=None if grad_scale == 1.0 else first.new_tensor(1.0 / grad_scale), found_inf=None)
            return
        c1, c2 = 1 - b1**self.t, 1 - b2**self.t
        for n in names:
            g = grads[n]
            if grad_scale != 1.0:
                g.mul_(grad_scale)
            self.m[n].mul_(b1).add_(g, alpha=1 - b1)
            self.v[n].mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (self.v[n] / c2).sqrt_().add_(self.eps)
            params[n].addcdiv_(self.m[n], denom, value=-lr / c1)

    def state_dict(self) -> dict[str, Any]:
        return {"t": self.t, "m": {n: t.detach().cpu().clone() for n, t in self.m.items()},
                "v": {n: t.detach().cpu().clone() for n, t in self.v.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.t = int(state["t"])
        for key in ("m", "v"):
            for n, t in getattr(self, key).items():
                if tuple(state[key][n].shape) != tuple(t.shape):
                    raise ValueError(f"Adam state {key}[{n}] has shape {tuple(state[key][n].shape)}, expected {tuple(t.shape)}")
                t.copy_(devices.to_device(state[key][n], devices.device_of(t)))


class BatchTopKTrainer:
    """Parameters, optimiser and running statistics of one SAE; ``step`` trains on a raw batch.

    ``device``: where the parameters, the optimiser state and each batch live (initialised on the CPU from the seed,
    then moved, so every device starts from the same SAE); checkpoints and the exported SAE are host tensors."""

    def __init__(self, cfg: ResolvedSAEConfig, *, scale: float, b_dec_init: torch.Tensor | None = None,
                 device: str | torch.device = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.scale = float(scale)
        m, d = cfg.d_sae, cfg.d_in
        gen = torch.Generator().manual_seed(cfg.seed)
        W_dec = torch.randn(m, d, generator=gen)
        W_dec /= W_dec.norm(dim=1, keepdim=True)
        self.params: dict[str, torch.Tensor] = {
            "W_enc": W_dec.clone(),
            "b_enc": torch.zeros(m),
            "W_dec": W_dec,
            "b_dec": torch.zeros(d) if b_dec_init is None else b_dec_init.to(torch.float32).clone(),
        }
        self.params = {n: devices.to_device(t, self.device) for n, t in self.params.items()}
        self.optimizer = Adam(self.params, cfg.adam_betas)
        self.step_count = 0
        self.tokens_since_fired = devices.to_device(torch.zeros(m, dtype=torch.int64), self.device)
        self.threshold_ema = -1.0  # normalised units; < 0 until the EMA starts
        self.history: list[dict[str, float]] = []
        self.pending: list[dict[str, float]] = []  # per-step stats since the last history row
        self.buffers = StepBuffers()  # the step's pre-activations and weight gradients, reused from step to step

    def lr_at(self, step: int) -> float:
        c = self.cfg
        f = min(1.0, (step + 1) / c.warmup_steps) if c.warmup_steps > 0 else 1.0
        if step >= c.decay_start_step and c.steps > c.decay_start_step:
            f *= max(0.0, (c.steps - step) / (c.steps - c.decay_start_step))
        return c.lr * f

    def dead_mask(self) -> torch.Tensor:
        return self.tokens_since_fired >= self.cfg.dead_window_tokens

    def step(self, x_raw: torch.Tensor | np.ndarray) -> dict[str, float]:
        """One optimiser step on a raw batch [B, d]; returns the batch's statistics."""
        c = self.cfg
        x = devices.to_device(torch.as_tensor(x_raw, dtype=torch.float32), self.device) / self.scale
        B = x.shape[0]
        p = self.params
        dead = self.dead_mask()
        res = sparse_step(p, x, c.k, dead=dead, aux_coef=c.aux_coef, k_aux=c.k_aux, buffers=self.buffers)
        loss = res.sse / B + res.aux_loss
        if not math.isfinite(loss):
            raise FloatingPointError(f"site {c.site}: training loss became {loss} at step {self.step_count}; lower the lr")
        g = res.grads
        W_dec = p["W_dec"]
        g["W_dec"].addcmul_(W_dec, (g["W_dec"] * W_dec).sum(1, keepdim=True), value=-1.0)  # keep rows on the unit sphere
        scale = 1.0
        if c.grad_clip is not None:
            norm = math.sqrt(sum(float(torch.linalg.vector_norm(g[n])) ** 2 for n in PARAM_NAMES))
            if norm > c.grad_clip:
                scale = c.grad_clip / (norm + 1e-6)
        lr = self.lr_at(self.step_count)
        self.optimizer.step(self.params, g, lr, grad_scale=scale)
        with torch.no_grad():
            W_dec.div_(W_dec.norm(dim=1, keepdim=True).clamp_min(1e-12))
        self.tokens_since_fired += B
        self.tokens_since_fired[res.fired] = 0
        if self.step_count >= c.threshold_start and res.nnz:
            b = c.threshold_beta
            self.threshold_ema = res.min_kept if self.threshold_ema < 0 else b * self.threshold_ema + (1 - b) * res.min_kept
        self.step_count += 1
        return {
            "step": self.step_count,
            "loss": loss,
            "mse": res.sse / (B * c.d_in),
            "aux": res.aux_loss,
            "fve": 1.0 - res.sse / max(res.total_ss, 1e-30),
            "l0": res.nnz / B,
            "dead_fraction": res.n_dead / c.d_sae,
            "lr": lr,
            "threshold": self.threshold_ema,
        }

    # ---- checkpoints -----------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": self.cfg.model_dump(mode="json"),
            "step": self.step_count,
            "scale": self.scale,
            "params": {n: self.params[n].detach().cpu().clone() for n in PARAM_NAMES},
            "optimizer": self.optimizer.state_dict(),
            "tokens_since_fired": self.tokens_since_fired.cpu().clone(),
            "threshold_ema": self.threshold_ema,
            "history": list(self.history),
            "pending": list(self.pending),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], cfg: ResolvedSAEConfig, where: Path, *,
                        device: str | torch.device = "cpu") -> "BatchTopKTrainer":
        try:
            if state.get("format") != CHECKPOINT_FORMAT or state.get("version") != CHECKPOINT_VERSION:
                raise CheckpointError(f"{where} is not an eventsae SAE checkpoint (format {state.get('format')!r})")
            if state["config"] != cfg.model_dump(mode="json"):
                diff = sorted(k for k in cfg.model_dump(mode="json") if state["config"].get(k) != cfg.model_dump(mode="json")[k])
                raise CheckpointError(f"{where} was written with another config (keys differ: {', '.join(diff)})")
            trainer = cls(cfg, scale=float(state["scale"]), device=device)
            shapes = {"W_enc": (cfg.d_sae, cfg.d_in), "b_enc": (cfg.d_sae,), "W_dec": (cfg.d_sae, cfg.d_in), "b_dec": (cfg.d_in,)}
            for n, shape in shapes.items():
                t = state["params"][n]
                if tuple(t.shape) != shape:
                    raise CheckpointError(f"{where}: {n} has shape {tuple(t.shape)}, the site needs {shape}")
                if not torch.isfinite(t).all():
                    raise CheckpointError(f"{where}: {n} holds NaN or inf")
                trainer.params[n].copy_(devices.to_device(t, trainer.device))
            trainer.optimizer.load_state_dict(state["optimizer"])
            trainer.step_count = int(state["step"])
            trainer.tokens_since_fired = devices.to_device(state["tokens_since_fired"].to(torch.int64).clone(), trainer.device)
            trainer.threshold_ema = float(state["threshold_ema"])
            trainer.history = list(state["history"])
            trainer.pending = list(state["pending"])
        except CheckpointError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise CheckpointError(f"{where} is damaged ({type(exc).__name__}: {exc}); delete it to restart training") from exc
        return trainer

    def save(self, path: Path) -> None:
        buf = io.BytesIO()
        torch.save(self.state_dict(), buf)
        payload = buf.getvalue()
        atomic_write_bytes(path, CHECKPOINT_MAGIC + hashlib.sha256(payload).digest() + payload)

    @classmethod
    def load(cls, path: Path, cfg: ResolvedSAEConfig, *, device: str | torch.device = "cpu") -> "BatchTopKTrainer":
        data = Path(path).read_bytes()
        head = len(CHECKPOINT_MAGIC)
        payload = data[head + 32:]
        if data[:head] != CHECKPOINT_MAGIC or hashlib.sha256(payload).digest() != data[head:head + 32]:
            raise CheckpointError(f"{path} is damaged (checksum mismatch or not an eventsae checkpoint); "
                                  "delete it to restart training")
        try:
            state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
        except Exception as exc:  # unpickling a damaged file raises many types
            raise CheckpointError(f"{path} is damaged and cannot be read ({type(exc).__name__}: {exc}); "
                                  "delete it to restart training") from exc
        if not isinstance(state, dict):
            raise CheckpointError(f"{path} is damaged: holds {type(state).__name__}, not a checkpoint")
        return cls.from_state_dict(state, cfg, path, device=device)

    # ---- export ----------------------------------------------------------------

    def export(self, threshold_norm: float, metadata: dict[str, Any] | None = None) -> BatchTopKSAE:
        """The inference SAE in raw units: s folded into biases and threshold, z scaled by s."""
        c, s = self.cfg, self.scale
        sae = BatchTopKSAE(c.d_in, c.d_sae, c.k, metadata=metadata)
        with torch.no_grad():
            host = {n: t.detach().cpu() for n, t in self.params.items()}
            sae.W_enc.copy_(host["W_enc"].t())
            sae.b_enc.copy_(host["b_enc"] * s)
            sae.W_dec.copy_(host["W_dec"])
            sae.b_dec.copy_(host["b_dec"] * s)
            sae.threshold.fill_(max(threshold_norm, 0.0) * s)
        return sae.eval()


# ---- the stage --------------------------------------------------------------------


def open_site(run_dir: Path, site: str):
    """The activation store of ``site`` in ``run_dir``, checked against the site name."""
    from eventsae.store import ActivationStore

    path = RunLayout(run_dir).activations(site)
    if not (path / "meta.json").exists():
        raise SAEDataError(f"{path}: no activation store for site {site!r} (run the record stage first)")
    store = ActivationStore.open(path)
    if store.site != site:
        raise SAEDataError(f"{path}: store records site {store.site!r}, not {site!r}")
    return store


def site_rows(store, cfg: ResolvedSAEConfig | SAETrainConfig, *, expected_dim: int | None = None) -> SiteRows:
    return SiteRows(store, token_kind=cfg.token_kind, eval_fraction=cfg.eval_fraction, max_eval_rows=cfg.max_eval_rows,
                    block_rows=cfg.block_rows, shuffle_bytes=cfg.shuffle_bytes, seed=cfg.seed, expected_dim=expected_dim)


@contextmanager
def _log_to(path: Path) -> Iterator[None]:
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    old = log.level
    if log.getEffectiveLevel() > logging.INFO:
        log.setLevel(logging.INFO)
    try:
        yield
    finally:
        log.removeHandler(handler)
        handler.close()
        log.setLevel(old)


def _progress_display(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    TextColumn("{task.fields[stats]}"), disable=not enabled, transient=False)


def train_site(
    run_dir: Path,
    site: str,
    config: SAETrainConfig | None = None,
    *,
    progress: bool = False,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume, or skip when complete) the SAE of ``site``; returns its diagnostics.

    Outputs in ``<run>/sae/<site>/``: cfg.json + sae_weights.safetensors (SAELens),
    checkpoint.pt, diagnostics.json, feature_stats.parquet, training_curve.png,
    train_log.jsonl, train.log, config.json, COMPLETE.json. ``callback(step,
    stats)`` runs after every step (and after that step's checkpoint, if any).
    """
    from eventsae.sae import diagnostics
    from eventsae.sae.files import save_saelens

    config = config or SAETrainConfig()
    device = devices.resolve_device(config.device)  # a ValueError for cuda where torch sees no GPU, before anything is read
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.set_flush_denormal(True)
    run_dir = Path(run_dir)
    require_recording(run_dir)
    store = open_site(run_dir, site)
    rows = site_rows(store, config)
    try:
        cfg = resolve_config(config, site=site, d_in=store.dim, n_train=rows.n_train, policy=store.meta.get("policy"))
        out = RunLayout(run_dir).sae(site)
        prepare_stage(out, cfg.model_dump(mode="json"), seeds={"sae": cfg.seed})
        if is_complete(out):
            log.info("sae %s: complete, skipping", site)
            return read_json(out / DIAGNOSTICS_FILE)
        reopened = reopen_stage(out, [out / n for n in SAE_OUTPUTS] + [out / CHECKPOINT])
        if reopened:
            log.warning("sae %s: training again from scratch: %s", site, reopened)
        if not (out / CHECKPOINT).exists():
            rows.check_heldout()
        with _log_to(out / "train.log"):
            trainer = _train(rows, cfg, out, progress=progress, callback=callback, device=device)
            t0 = time.perf_counter()
            sae = diagnostics.finalize(trainer, rows, cfg, store, out, device=device)
            save_saelens(sae, out)
            diag = diagnostics.evaluate(sae, rows, cfg, store, history=trainer.history, device=device)
            diag["seconds_eval"] = time.perf_counter() - t0
            diagnostics.write_outputs(out, diag, trainer.history)
            log.info("sae %s: FVE %.4f, alive %.3f, L0 %.1f (inference) / %.1f (train), dead %.3f", site, diag["fve"],
                     diag["alive_fraction"], diag["l0_inference"], diag["l0_train"], diag["dead_fraction"])
        mark_complete(out, {"fve": diag["fve"], "alive_fraction": diag["alive_fraction"], "l0_inference": diag["l0_inference"]},
                      outputs=[out / n for n in SAE_OUTPUTS], inputs=[store.path])
        return diag
    finally:
        rows.close()


def _initial_trainer(rows: SiteRows, cfg: ResolvedSAEConfig, device: str = "cpu") -> BatchTopKTrainer:
    sample = torch.from_numpy(rows.sample_rows(cfg.norm_sample_rows))
    ms = float(sample.pow(2).sum(1).mean())
    if ms <= 0:
        raise SAEDataError(f"{rows.path}: sampled activations are all zero; nothing to train on")
    scale = math.sqrt(ms / cfg.d_in)
    b_dec = geometric_median(sample / scale)
    return BatchTopKTrainer(cfg, scale=scale, b_dec_init=b_dec, device=device)


def _train(rows: SiteRows, cfg: ResolvedSAEConfig, out: Path, *, progress: bool,
           callback: Callable[[int, dict[str, float]], None] | None, device: str = "cpu") -> BatchTopKTrainer:
    ckpt = out / CHECKPOINT
    if ckpt.exists():
        trainer = BatchTopKTrainer.load(ckpt, cfg, device=device)
        log.info("sae %s: resuming from step %d of %d on %s", cfg.site, trainer.step_count, cfg.steps, device)
    else:
        trainer = _initial_trainer(rows, cfg, device)
        log.info("sae %s: training d=%d -> m=%d, k=%d, batch %d, %d steps on %d rows (scale %.4g) on %s", cfg.site,
                 cfg.d_in, cfg.d_sae, cfg.k, cfg.batch_size, cfg.steps, rows.n_train, trainer.scale, device)
    t_start, rows_done = time.perf_counter(), 0
    with _progress_display(progress) as bar:
        task = bar.add_task(f"SAE {cfg.site}", total=cfg.steps, completed=trainer.step_count, stats="")
        while trainer.step_count < cfg.steps:
            x = rows.batch(trainer.step_count, cfg.batch_size)
            stats = trainer.step(x)
            rows_done += len(x)
            trainer.pending.append(stats)
            step = trainer.step_count
            if step % cfg.log_every == 0 or step == cfg.steps:  # one history row: the mean since the last one
                row = {key: float(np.mean([a[key] for a in trainer.pending])) for key in stats}
                row.update(step=step, lr=stats["lr"], threshold=stats["threshold"], dead_fraction=stats["dead_fraction"])
                trainer.history.append(row)
                trainer.pending = []
                text = f"loss {row['loss']:.4g}  FVE {row['fve']:.3f}  L0 {row['l0']:.1f}  dead {row['dead_fraction']:.3f}"
                bar.update(task, completed=step, stats=text)
                if step % max(1, cfg.steps // 10) < cfg.log_every or step == cfg.steps:
                    log.info("sae %s: step %d/%d %s", cfg.site, step, cfg.steps, text)
            else:
                bar.update(task, completed=step)
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                trainer.save(out / CHECKPOINT)
            if callback is not None:
                callback(step, stats)
    if rows_done:
        log.info("sae %s: %.0f rows/s", cfg.site, rows_done / (time.perf_counter() - t_start))
    return trainer


def evaluate_site(run_dir: Path, site: str, *, progress: bool = False, device: str | None = "cpu") -> dict[str, Any]:
    """Recompute the diagnostics of the trained SAE of ``site`` on ``device`` (cuda | cpu | auto; rewrites
    diagnostics.json)."""
    from eventsae.sae import diagnostics
    from eventsae.sae.files import load_sae

    where = devices.resolve_device(device)  # a ValueError for cuda where torch sees no GPU, before anything is read
    out = RunLayout(run_dir).sae(site)
    if not (out / rundir.STAGE_CONFIG).exists():
        raise RunDirError(f"{out}: no SAE for site {site!r} (run `eventsae sae train` first)")
    cfg = ResolvedSAEConfig(**read_json(out / rundir.STAGE_CONFIG)["config"])
    sae = load_sae(out, site=site)
    store = open_site(Path(run_dir), site)
    rows = site_rows(store, cfg, expected_dim=sae.d_in)
    try:
        history = []
        if (out / TRAIN_LOG_FILE).exists():
            import json

            history = [json.loads(line) for line in (out / TRAIN_LOG_FILE).read_text().splitlines() if line.strip()]
        diag = diagnostics.evaluate(sae, rows, cfg, store, history=history, device=where)
        atomic_write_json(out / DIAGNOSTICS_FILE, diag)
        return diag
    finally:
        rows.close()
