"""Threshold calibration, offline SAE diagnostics (paper tab:setup) and their files.

Diagnostics, all on raw activations with the saved (inference) SAE unless noted:

fve             1 - sum||x - x_hat||^2 / sum||x - mean(x)||^2 over the evaluation rows
fve_batch_topk  the same with batch top-k codes (k * batch rows kept per batch)
l0_inference    mean number of active features per evaluation row at the threshold
l0_train        mean L0 of the training batches (batch top-k) over the last 10% of steps
alive_fraction  features active in at least one row of at least one episode of the store
alive_fraction_batch_topk  features batch top-k selects on the shuffled training stream (batches of
                the training batch size, one epoch, at most BATCH_TOPK_ALIVE_ROWS rows): the
                features training uses
dead_fraction   features that did not fire in training's last dead window (AuxK's notion)

Both the calibration and the diagnostics run where ``device`` says (the training device at the end of
``sae train``, ``sae eval --device``): a copy of the SAE and each batch move there, the sums and the per-feature
counts come back to the host; the SAE passed in stays where it is.
"""

from __future__ import annotations

import copy
import io
import json
import math
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, cast

import numpy as np
import torch

from eventsae import __version__, devices
from eventsae.io import atomic_write_bytes, atomic_write_json, atomic_write_text
from eventsae.layout import DIAGNOSTICS_FILE, FEATURE_STATS_FILE, TRAIN_LOG_FILE
from eventsae.rundir import git_sha
from eventsae.sae.config import ResolvedSAEConfig
from eventsae.sae.data import SiteRows
from eventsae.sae.model import BatchTopKSAE
from eventsae.sae.sparse import batch_topk_select

BATCH_TOPK_ALIVE_ROWS = 2_000_000


def _chunk_rows(d_sae: int) -> int:
    """Rows per encoder chunk so that a [rows, d_sae] float32 block stays near 128 MiB."""
    return int(max(256, min(65536, 2**25 // d_sae)))


def _rebatch(chunks: Iterable[tuple[np.ndarray, np.ndarray]], size: int) -> Iterator[np.ndarray]:
    """Re-cut (episode of each row, rows) chunks into arrays of ``size`` rows (the last may be shorter)."""
    buf: list[np.ndarray] = []
    n = 0
    for _, x in chunks:
        buf.append(x)
        n += len(x)
        while n >= size:
            allx = np.concatenate(buf)
            yield allx[:size]
            rest = allx[size:]
            buf, n = ([rest] if len(rest) else []), len(rest)
    if n:
        yield np.concatenate(buf)


def sae_on(sae: BatchTopKSAE, device: str | torch.device) -> BatchTopKSAE:
    """``sae`` on the CPU, else a fresh copy of it on ``device`` (not :func:`eventsae.devices.module_on`'s shared
    copy: the threshold is set on the host SAE after calibration, and the diagnostics must see it)."""
    if torch.device(device).type == "cpu":
        return sae
    return cast(BatchTopKSAE, devices.to_device(copy.deepcopy(sae), torch.device(device)))


def _rows_on(x: np.ndarray, device: str | torch.device) -> torch.Tensor:
    """Host rows as a tensor on ``device``."""
    xt = torch.from_numpy(x)
    return xt if torch.device(device).type == "cpu" else devices.to_device(xt, torch.device(device))


def calibrate_threshold(pre_chunks: Callable[[], Iterator[torch.Tensor]], k: int, guess: float, *, bins: int = 4096) -> float:
    """The threshold t with mean_rows #(pre > t) = k over the rows ``pre_chunks()`` yields.

    Two passes over [rows, d_sae] pre-activation chunks: a histogram of log(pre)
    around ``guess`` finds the bin holding the cut, a second pass collects that bin's
    values to place the cut exactly. Returns 0.0 when fewer than k entries per row
    are positive on average (every positive entry is then kept).
    """
    n_rows, n_pos = 0, 0
    for pre in pre_chunks():
        n_rows += pre.shape[0]
        n_pos += int((pre > 0).sum())
    target = k * n_rows
    if n_rows == 0:
        raise ValueError("no calibration rows")
    if n_pos <= target:
        return 0.0
    center = math.log(guess) if guess > 0 else 0.0
    half = 4.0
    while True:
        lo, hi = center - half, center + half
        hist = None  # on the chunks' device
        above = 0
        for pre in pre_chunks():
            v = pre[pre > 0].log()
            above += int((v >= hi).sum())
            inside = v[(v >= lo) & (v < hi)]
            h = torch.histc(inside, bins=bins, min=lo, max=hi).to(torch.float64)
            hist = h if hist is None else hist + h
        assert hist is not None  # n_rows > 0: at least one chunk
        # cum_from_top[j] = number of values >= left edge of bin j
        cum_from_top = above + torch.flip(torch.cumsum(torch.flip(hist, [0]), 0), [0])
        if above >= target:
            center, half = hi, half * 2
            continue
        if float(cum_from_top[0]) < target:
            center, half = lo, half * 2
            continue
        j = int(torch.nonzero(cum_from_top >= target).max())  # highest bin whose left edge still lets >= target through
        edge_lo = lo + (hi - lo) * j / bins
        edge_hi = lo + (hi - lo) * (j + 1) / bins
        n_above_bin = int(cum_from_top[j + 1]) if j + 1 < bins else above
        vals = []
        for pre in pre_chunks():
            v = pre[pre > 0]
            lv = v.log()
            vals.append(v[(lv >= edge_lo) & (lv < edge_hi)])
        in_bin = torch.sort(torch.cat(vals), descending=True).values
        need = target - n_above_bin
        if need <= 0:
            return float(math.exp(edge_hi))
        if need >= in_bin.numel():
            return float(in_bin[-1]) * (1 - 1e-7) if in_bin.numel() else float(math.exp(edge_lo))
        return float(in_bin[need])  # exactly `need` in-bin values are strictly greater


def finalize(trainer, rows: SiteRows, cfg: ResolvedSAEConfig, store, out: Path,
             device: str | torch.device = "cpu") -> BatchTopKSAE:
    """Export the trained SAE (a host module) in raw units with its threshold calibrated on the calibration rows (on
    ``device``)."""
    metadata = {
        "site": cfg.site,
        "policy": store.meta.get("policy"),
        "token_kind": cfg.token_kind,
        "norm_scale": trainer.scale,
        "threshold_ema": trainer.threshold_ema * trainer.scale if trainer.threshold_ema >= 0 else None,
        "n_train_rows": rows.n_train,
        "n_calib_rows": rows.n_calib,
        "trained_steps": trainer.step_count,
        "config": cfg.model_dump(mode="json"),
        "eventsae_version": __version__,
        "git_sha": git_sha(),
    }
    sae = trainer.export(max(trainer.threshold_ema, 0.0), metadata)
    guess = float(sae.threshold[0]) if float(sae.threshold[0]) > 0 else 1.0
    chunk = _chunk_rows(sae.d_sae)
    here = sae_on(sae, device)

    def pre_chunks() -> Iterator[torch.Tensor]:
        for x in _rebatch(rows.iter_spans(rows.calib_spans, chunk), chunk):
            with torch.no_grad():
                yield here.pre_activations(_rows_on(x, device))

    thr = calibrate_threshold(pre_chunks, cfg.k, guess)
    with torch.no_grad():
        sae.threshold.fill_(thr)
    sae.metadata["threshold"] = thr
    return sae


def _feature_counts(sae: BatchTopKSAE, rows: SiteRows, chunk: int, device: str | torch.device
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Over every row of every episode of the store: each feature's active rows, the episodes it fires in and its
    summed activation (host tensors), and the number of rows. ``sae`` is already on ``device``."""
    m = sae.d_sae

    def zeros(dtype: torch.dtype) -> torch.Tensor:
        z = torch.zeros(m, dtype=dtype)
        return z if torch.device(device).type == "cpu" else devices.to_device(z, torch.device(device))

    fires, episodes_fired, act_sum = zeros(torch.int64), zeros(torch.int64), zeros(torch.float64)
    n_all = 0
    current, seen = None, zeros(torch.bool)
    for eps, x in rows.iter_spans(rows.episode_spans, chunk):
        z = sae.encode(_rows_on(x, device))
        active = z > 0
        fires += active.sum(0)
        act_sum += z.sum(0, dtype=torch.float64)
        # rows come in store order, so each episode is one contiguous segment
        cuts = np.flatnonzero(np.diff(eps)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(eps)]):
            if eps[a] != current:
                episodes_fired += seen
                current, seen = int(eps[a]), zeros(torch.bool)
            seen |= active[a:b].any(0)
        n_all += len(x)
    episodes_fired += seen
    return fires.cpu(), episodes_fired.cpu(), act_sum.cpu(), n_all


def evaluate(sae: BatchTopKSAE, rows: SiteRows, cfg: ResolvedSAEConfig, store, *, history: list[dict] | None = None,
             device: str | torch.device = "cpu") -> dict[str, Any]:
    """Diagnostics of ``sae`` on the site's rows (module docstring), computed on ``device``."""
    m = sae.d_sae
    chunk = _chunk_rows(m)
    here = sae_on(sae, device)
    sse = 0.0
    sum_x = np.zeros(sae.d_in, np.float64)
    sum_sq = 0.0
    n_eval, l0_sum = 0, 0
    with torch.no_grad():
        for x in _rebatch(rows.iter_spans(rows.eval_spans, chunk), chunk):
            xt = _rows_on(x, device)
            z = here.encode(xt)
            sse += float((here.decode(z) - xt).double().pow(2).sum())
            sum_x += x.sum(0, dtype=np.float64)
            sum_sq += float(np.square(x, dtype=np.float64).sum())
            l0_sum += int((z > 0).sum())
            n_eval += len(x)
        total_ss = sum_sq - float(np.square(sum_x).sum()) / max(n_eval, 1)
        # Batch top-k on evaluation batches of the training batch size.
        sse_b, l0_b = 0.0, 0
        for x in _rebatch(rows.iter_spans(rows.eval_spans, chunk), cfg.batch_size):
            xt = _rows_on(x, device)
            pre = here.pre_activations(xt)
            r, c, v = batch_topk_select(pre, cfg.k * len(x))
            z = torch.zeros_like(pre)
            z[r, c] = v
            sse_b += float((here.decode(z) - xt).double().pow(2).sum())
            l0_b += int(v.numel())
        # Alive features: active at the threshold in some row of some episode (all episodes of the store).
        fires, episodes_fired, act_sum, n_all = _feature_counts(here, rows, chunk, device)
        # Batch top-k on the shuffled training stream, as training batches it (store-order batches of one
        # episode would hand their k * B slots to latents that no shuffled batch selects).
        selected = torch.zeros(m, dtype=torch.int64)
        for step in range(-(-min(rows.n_train, BATCH_TOPK_ALIVE_ROWS) // cfg.batch_size)):
            pre = here.pre_activations(_rows_on(rows.batch(step, cfg.batch_size), device))
            selected += torch.bincount(batch_topk_select(pre, cfg.k * len(pre))[1], minlength=m).cpu()
    alive = fires > 0
    tail = [h for h in (history or []) if h["step"] > 0.9 * cfg.steps] or list(history or [])
    dead_fraction = float(tail[-1]["dead_fraction"]) if tail else float("nan")
    diag = {
        "site": cfg.site,
        "policy": sae.metadata.get("policy"),
        "token_kind": cfg.token_kind,
        "d_in": sae.d_in,
        "d_sae": m,
        "k": sae.k,
        "fve": 1.0 - sse / total_ss if total_ss > 0 else float("nan"),
        "fve_batch_topk": 1.0 - sse_b / total_ss if total_ss > 0 else float("nan"),
        "alive_fraction": float(alive.float().mean()),
        "n_alive": int(alive.sum()),
        "alive_fraction_batch_topk": float((selected > 0).float().mean()),
        "l0_train": float(np.mean([h["l0"] for h in tail])) if tail else float("nan"),
        "l0_eval_batch_topk": l0_b / max(n_eval, 1),
        "l0_inference": l0_sum / max(n_eval, 1),
        "dead_fraction": dead_fraction,
        "threshold": float(sae.threshold.max()),
        "norm_scale": sae.metadata.get("norm_scale"),
        "n_train_rows": rows.n_train,
        "n_calib_rows": rows.n_calib,
        "n_eval_rows": n_eval,
        "n_store_rows": n_all,
        "n_episodes": len(rows.episode_spans),
        "steps": cfg.steps,
        "batch_size": cfg.batch_size,
        "feature_stats": {
            "fire_count": fires.tolist(),
            "episodes_fired": episodes_fired.tolist(),
            "mean_activation": (act_sum / max(n_all, 1)).tolist(),
        },
    }
    return diag


def write_outputs(out: Path, diag: dict[str, Any], history: list[dict]) -> None:
    """diagnostics.json (without per-feature lists), feature_stats.parquet, train_log.jsonl, training_curve.png."""
    import pandas as pd

    stats = diag.pop("feature_stats")
    df = pd.DataFrame({"feature": np.arange(len(stats["fire_count"])), **stats})
    df["fire_rate"] = df["fire_count"] / max(diag["n_store_rows"], 1)
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    atomic_write_bytes(out / FEATURE_STATS_FILE, buf.getvalue())
    atomic_write_text(out / TRAIN_LOG_FILE, "".join(json.dumps(h) + "\n" for h in history))
    atomic_write_bytes(out / "training_curve.png", plot_history(history, title=f"SAE {diag['site']}"))
    atomic_write_json(out / DIAGNOSTICS_FILE, diag)


def plot_history(history: list[dict], *, title: str = "") -> bytes:
    """PNG bytes of loss, FVE, L0 and dead fraction against the step."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 6))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
    steps = [h["step"] for h in history]
    panels = [("loss", "loss (normalised units)", True), ("fve", "FVE (batch)", False), ("l0", "L0 (batch top-k)", False),
              ("dead_fraction", "dead fraction", False)]
    for ax, (key, label, logy) in zip(axes.flat, panels):
        ax.plot(steps, [h[key] for h in history], lw=1.2)
        ax.set_xlabel("step")
        ax.set_ylabel(label)
        if logy and history and min(h[key] for h in history) > 0:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.09, top=0.92, wspace=0.28, hspace=0.32)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()
