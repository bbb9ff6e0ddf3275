"""Per-timestep SAE codes z[episode, t, feature] from per-token activations.

An SAE is applied per token (per activation row); the rankings of Appendix D need one
code vector per (episode, env step t). This module encodes the rows of one site's
activation store, streamed from disk in chunks, and aggregates them per step:

``mode="kind_mean"`` (default)
    mean of the codes of the rows of one token set (``token_kind``: a token kind, default
    ``"action"``, or ``"predicts_action"``, every row whose output predicts an action)
    that describe step t;
``mode="mean"``
    mean of the codes of all rows that describe step t;
``mode="last"``
    the code of the latest row that describes step t (largest
    (step, call, denoise_step, token_pos)), i.e. the last token of the last forward.

Which rows describe step t: with ``align="aligned"`` (default) a row describes env
step ``aligned_step``; for action-expert rows that is ``t + j`` for offset j of a
chunk queried at step t (rows whose t + j falls past the episode's last step are
dropped and counted), for every other row it is the step of its forward call. With
``align="step"`` rows describe the step of their forward call. ``denoise_step="last"``
keeps only rows of the final denoising step (plus rows without one); an int keeps
that step only. Steps that no selected row describes (a policy that replans every H
steps, aligned by ``step``) hold the previous step's code (``missing="hold"``; steps
before the first described one take the first code) or raise (``missing="error"``).

The episode's steps are t = 0 .. T_e - 1 with T_e the recorded episode length
(``<run>/rollouts``), or 1 + the largest ``step`` of any of its rows when no rollouts
were recorded. Codes are averaged after encoding (mean of per-token codes, not the
code of a mean activation), so a feature fires at step t exactly when it fires on some
selected row of step t.

Output, ``<run>/codes/<site>/<tag>/`` (tag names the aggregation)::

    config.json, COMPLETE.json
    codes.zarr      float32|float16 [n_steps_total, m], chunks (steps, features)
    index.parquet   row, episode, t   (rows grouped by episode, t ascending)
    episodes.parquet episode, start, length, n_rows_used, n_rows_dropped, n_steps_filled
    features.npz    n_episodes_firing int32 [m], alive bool [m]

A feature is *alive* when it fires (code > 0) at some step of at least one episode.
The array is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Literal, Mapping, cast

import numpy as np
import pandas as pd
import pyarrow as pa
import torch
import zarr
from pydantic import BaseModel, ConfigDict, Field, field_validator

from eventsae import devices, rundir
from eventsae.io import atomic_write_json, atomic_write_npz, atomic_write_parquet
from eventsae.layout import RunLayout
from eventsae.protocols import SAELike
from eventsae.rundir import ZARR_CONFIG, RunDirError, checked_read
from eventsae.store import PREDICTS_ACTION, TOKEN_SETS, ActivationStore, token_set_mask

log = logging.getLogger(__name__)


class AggregationConfig(BaseModel):
    """How per-token codes become one code per env step (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    mode: Literal["kind_mean", "mean", "last"] = "kind_mean"
    token_kind: str | None = "action"
    denoise_step: Literal["all", "last"] | int = "all"
    align: Literal["aligned", "step"] = "aligned"
    missing: Literal["hold", "error"] = "hold"

    @field_validator("token_kind")
    @classmethod
    def _kind(cls, v):
        if v is not None and v not in TOKEN_SETS:
            raise ValueError(f"token_kind must be one of {TOKEN_SETS} or None, got {v!r}")
        return v

    def model_post_init(self, __context) -> None:
        if self.mode == "kind_mean" and self.token_kind is None:
            raise ValueError("aggregation mode 'kind_mean' needs a token_kind")

    @property
    def tag(self) -> str:
        """Folder name: e.g. ``kind_mean-action-aligned-dall``."""
        parts = [self.mode]
        if self.mode == "kind_mean":
            parts.append(str(self.token_kind))
        parts += [self.align, f"d{self.denoise_step}"]
        if self.missing != "hold":
            parts.append(self.missing)
        return "-".join(parts)

    @classmethod
    def parse(cls, text: str) -> "AggregationConfig":
        """From a CLI string: ``kind_mean:action``, ``mean``, ``last`` with optional
        ``,align=step,denoise=last,missing=error``."""
        head, *opts = text.split(",")
        mode, _, kind = head.partition(":")
        kw: dict = {"mode": mode}
        if kind:
            kw["token_kind"] = kind
        elif mode != "kind_mean":
            kw["token_kind"] = None
        for opt in opts:
            key, _, val = opt.partition("=")
            key = {"denoise": "denoise_step"}.get(key, key)
            kw[key] = int(val) if key == "denoise_step" and val.lstrip("-").isdigit() else val
        return cls(**kw)


class CodesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    site: str
    aggregation: AggregationConfig = Field(default_factory=AggregationConfig)
    dtype: Literal["float32", "float16"] = "float32"
    read_rows: int = Field(default=16384, gt=0, description="activation rows read and encoded per pass")
    encode_batch: int = Field(default=4096, gt=0)
    step_chunk: int = Field(default=512, gt=0, description="zarr chunk length along steps")
    feature_chunk: int = Field(default=4096, gt=0, description="zarr chunk width along features")
    device: str | None = Field(default=None, pattern=r"^(auto|cpu|cuda(:\d+)?)$", description=(
        "where the SAE encodes: cuda, cuda:<i>, cpu or auto (None: auto); not part of the codes' identity"))


def sae_fingerprint(sae: SAELike) -> str:
    """Short hash of the SAE's decoder (and encoder when present): codes of another SAE are another stage."""
    import hashlib

    h = hashlib.sha256()
    for name in ("W_dec", "b_dec", "W_enc", "b_enc", "threshold"):
        t = getattr(sae, name, None)
        if isinstance(t, torch.Tensor):
            h.update(name.encode())
            h.update(t.detach().float().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def check_sae_matches_store(sae: SAELike, store: ActivationStore) -> None:
    """Raise a ValueError naming both when the SAE does not belong to the store's site."""
    if int(sae.d_in) != store.dim:
        raise ValueError(f"SAE d_in={sae.d_in} does not match the activations at {store.path} (dim {store.dim})")
    sae_site = (getattr(sae, "metadata", None) or {}).get("site")
    if sae_site is not None and sae_site != store.site:
        raise ValueError(f"SAE was trained at site {sae_site!r}, the activations at {store.path} are of {store.site!r}")


@dataclass
class _EpisodePlan:
    episode: int
    length: int
    rows: np.ndarray  # global rows selected, [n]
    slots: np.ndarray  # step t each selected row contributes to, [n]
    n_dropped: int


def _plan_episode(idx: pd.DataFrame, agg: AggregationConfig, episode: int, length: int | None = None) -> _EpisodePlan:
    last = int(idx["step"].max())  # pyright: ignore[reportArgumentType]
    length = last + 1 if length is None else int(length)
    if last >= length:
        raise RunDirError(f"episode {episode}: activation rows at step {last} but the recorded episode has {length} steps")
    keep = np.ones(len(idx), bool)
    if agg.mode == "kind_mean":
        keep &= token_set_mask(idx, agg.token_kind, where=f"episode {episode}")
    den = idx["denoise_step"].to_numpy()
    if agg.denoise_step == "last":
        has = den >= 0
        if has.any():
            keep &= ~has | (den == den[has].max())
    elif agg.denoise_step != "all":
        keep &= den == int(agg.denoise_step)
    t = (idx["aligned_step"] if agg.align == "aligned" else idx["step"]).to_numpy().astype(np.int64)
    if np.any(t[keep] < 0):
        raise RunDirError(f"episode {episode}: negative {agg.align} step in the activation index")
    beyond = keep & (t >= length)
    n_dropped = int(beyond.sum())
    keep &= ~beyond
    sel = np.flatnonzero(keep)
    rows = idx["row"].to_numpy()[sel].astype(np.int64)
    slots = t[sel]
    if agg.mode == "last" and sel.size:
        # Latest row per step: lexicographic (step, call, denoise_step, token_pos), last wins.
        keys = [idx[c].to_numpy()[sel] for c in ("token_pos", "denoise_step", "call", "step")]
        order = np.lexsort(keys + [slots])
        s_sorted = slots[order]
        last = np.r_[s_sorted[1:] != s_sorted[:-1], True]
        rows, slots = rows[order][last], s_sorted[last]
    return _EpisodePlan(episode, length, rows, slots, n_dropped)


def _encode(sae: SAELike, x: np.ndarray, batch: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """The codes of host rows ``x`` as a host float32 tensor, encoded on ``device`` (off the CPU: a copy of the SAE
    moved there once, :func:`eventsae.devices.module_on`, and each batch moved to it)."""
    device = torch.device(device)
    here: SAELike = sae
    if device.type != "cpu" and isinstance(sae, torch.nn.Module):
        here = cast(SAELike, devices.module_on(sae, device))
    out = []
    with torch.inference_mode():
        for s in range(0, len(x), batch):
            xt = torch.from_numpy(np.ascontiguousarray(x[s : s + batch], dtype=np.float32))
            z = here.encode(xt if device.type == "cpu" else devices.to_device(xt, device))
            out.append(z.float().cpu())
    return torch.cat(out) if out else torch.zeros((0, int(sae.d_sae)))


def _episode_codes(plan: _EpisodePlan, rows_arr: zarr.Array, rows_path: Path, sae: SAELike,
                   cfg: CodesConfig, device: str = "cpu") -> tuple[np.ndarray, int]:
    import scipy.sparse as sp

    m = int(sae.d_sae)
    total = np.zeros((plan.length, m), dtype=np.float32)
    # Rows are sorted; read them in groups of read_rows through zarr's orthogonal
    # selection, which decodes only the chunks that hold a selected row. The per-step sum
    # is a sparse (step x row) indicator product: single-threaded and fast at any size.
    order = np.argsort(plan.rows, kind="stable")
    rows, slots = plan.rows[order], plan.slots[order]
    for s in range(0, rows.size, cfg.read_rows):
        r = rows[s : s + cfg.read_rows]
        x = np.asarray(checked_read(rows_arr, rows_path, r), dtype=np.float32)
        z = _encode(sae, x, cfg.encode_batch, device).numpy()
        sl = slots[s : s + cfg.read_rows]
        ind = sp.csr_matrix((np.ones(sl.size, np.float32), (sl, np.arange(sl.size))), shape=(plan.length, sl.size))
        total += ind @ z
    count = np.bincount(slots, minlength=plan.length)
    codes = total
    have = count > 0
    codes[have] /= count[have, None]
    n_filled = int((~have).sum())
    if n_filled:
        if cfg.aggregation.missing == "error" or not have.any():
            missing = np.flatnonzero(~have)[:10].tolist()
            raise RunDirError(
                f"episode {plan.episode}: steps {missing} have no activation rows under aggregation "
                f"{cfg.aggregation.tag!r}" + ("" if have.any() else " (no step has any)")
            )
        # Hold the last described step; steps before the first described one take the first.
        src = np.where(have, np.arange(plan.length), -1)
        src = np.maximum.accumulate(src)
        src[src < 0] = np.flatnonzero(have)[0]
        codes = codes[src]
    return codes, n_filled


def recorded_lengths(run_dir: Path) -> dict[int, int]:
    """{episode: T} from ``<run>/rollouts`` when the run recorded rollouts (else empty); what
    ``CodesStore(path, recorded=...)`` checks the codes' episodes against.

    A policy that plans every H steps (the flow VLA's action chunks) has no rows at the
    episode's last steps, so 1 + its largest row step would cut the episode short.
    """
    from eventsae.rollouts import Rollouts, rollouts_dir

    if not (rollouts_dir(run_dir) / "episodes").exists():
        return {}
    try:
        table = Rollouts.open(run_dir).episode_table()
    except RunDirError:
        return {}
    return {int(e): int(n) for e, n in zip(table["episode"], table["length"])}


def _codes_config(cfg: CodesConfig, sae: SAELike) -> dict:
    """The codes folder's pinned config: the codes config and the SAE that makes them (its shape and fingerprint)."""
    return cfg.model_dump(mode="json", exclude={"device"}) | {"sae": {"d_in": int(sae.d_in), "d_sae": int(sae.d_sae),
                                                  "site": (getattr(sae, "metadata", None) or {}).get("site"),
                                                  "fingerprint": sae_fingerprint(sae)}}


def _reopen_stale_codes(out: Path, config: dict, cfg: CodesConfig) -> None:
    """Remove codes made from inputs that changed since, or by another SAE than ``config``'s (markers of any age)."""
    products = [out / n for n in CODES_OUTPUTS] + [out / rundir.STAGE_CONFIG]
    reopened = rundir.reopen_stage(out, products)
    if not reopened and rundir.marker(out).exists() and (out / rundir.STAGE_CONFIG).exists():
        made_by = rundir.read_stage_config(out / rundir.STAGE_CONFIG).get("config", {}).get("sae", {}).get("fingerprint")
        if made_by != config["sae"]["fingerprint"]:  # codes of an SAE trained again since
            reopened = rundir.reopen_stage(out, products, force=f"they were made by another SAE than {cfg.site}'s")
    if reopened:
        log.warning("codes for %s (%s) are computed again: %s", cfg.site, cfg.aggregation.tag, reopened)


def compute_codes(run_dir: Path, sae: SAELike, cfg: CodesConfig, *, out: Path | None = None, progress: bool = True,
                  inputs: Iterable[Path] = ()) -> Path:
    """Encode and aggregate one site's activations; returns the codes folder.

    ``out`` overrides the folder (default :meth:`RunLayout.codes <eventsae.layout.RunLayout.codes>`), e.g. for raw hidden states through :class:`RawActivations`.
    Skips when the folder is already complete with the same config and its codes, the activations and ``inputs``
    (the SAE's files) are those it was made from; codes made from other inputs are removed and computed again.
    Raises :class:`RunDirError` when the folder holds another config, or the recording is unfinished.
    """
    device = devices.resolve_device(cfg.device)  # a ValueError for cuda where torch sees no GPU
    rundir.require_recording(run_dir)
    store = ActivationStore.open(RunLayout(run_dir).activations(cfg.site))
    check_sae_matches_store(sae, store)
    out = Path(out) if out is not None else RunLayout(run_dir).codes(cfg.site, cfg.aggregation.tag)
    inputs = [store.path, *inputs]
    config = _codes_config(cfg, sae)
    _reopen_stale_codes(out, config, cfg)
    rundir.prepare_stage(out, config, ignore_keys=("read_rows", "encode_batch"))
    if rundir.is_complete(out):
        log.info("codes for %s (%s) are complete; skipping", cfg.site, cfg.aggregation.tag)
        return out
    episodes = store.episodes()
    if not episodes:
        raise RunDirError(f"{store.path}: no committed episodes to encode")
    cols = ["row", "step", "call", "denoise_step", "token_pos", "token_kind", "aligned_step"]
    if cfg.aggregation.mode == "kind_mean" and cfg.aggregation.token_kind == PREDICTS_ACTION:
        cols.append(PREDICTS_ACTION)
    recorded = recorded_lengths(run_dir)
    lengths = {e: recorded.get(e, int(store.index([e], ["step"])["step"].max()) + 1) for e in episodes}  # pyright: ignore[reportArgumentType]
    n_total = sum(lengths.values())
    m = int(sae.d_sae)
    tmp = out / "codes.zarr.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    arr = zarr.create_array(tmp, shape=(n_total, m), chunks=(min(cfg.step_chunk, n_total), min(cfg.feature_chunk, m)),
                            dtype=cfg.dtype, fill_value=0, config=ZARR_CONFIG)
    rows_arr = store.rows_array()
    fire_eps = np.zeros(m, np.int32)
    ep_rows, idx_ep, idx_t = [], [], []
    buf: list[np.ndarray] = []
    buf_start = written = 0

    def flush(final: bool) -> None:
        nonlocal buf, buf_start, written
        if not buf:
            return
        block = np.concatenate(buf)
        n_write = len(block) if final else (len(block) // cfg.step_chunk) * cfg.step_chunk
        if n_write:
            arr[buf_start : buf_start + n_write] = block[:n_write].astype(cfg.dtype)
            written += n_write
        buf = [block[n_write:]] if n_write < len(block) else []
        buf_start += n_write

    from rich.progress import Progress

    start = 0
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"codes {cfg.site}", total=len(episodes))
        for e in episodes:
            idx = store.index([e], cols)
            plan = _plan_episode(idx, cfg.aggregation, e, lengths[e])
            codes, n_filled = _episode_codes(plan, rows_arr, store.path / "rows.zarr", sae, cfg, device)
            if not np.all(np.isfinite(codes)):
                raise RunDirError(f"episode {e}: SAE codes at {cfg.site} are not finite")
            fire_eps += (codes > 0).any(axis=0)
            buf.append(codes)
            if sum(len(b) for b in buf) >= cfg.step_chunk:
                flush(False)
            ep_rows.append((e, start, plan.length, int(plan.rows.size), plan.n_dropped, n_filled))
            idx_ep.append(np.full(plan.length, e, np.int32))
            idx_t.append(np.arange(plan.length, dtype=np.int32))
            start += plan.length
            bar.advance(task)
    flush(True)
    assert written == n_total, (written, n_total)
    ep_df = pd.DataFrame(ep_rows, columns=["episode", "start", "length", "n_rows_used", "n_rows_dropped", "n_steps_filled"])
    index = pa.table({"row": np.arange(n_total, dtype=np.int64), "episode": np.concatenate(idx_ep), "t": np.concatenate(idx_t)})
    atomic_write_parquet(out / "index.parquet", index)
    atomic_write_parquet(out / "episodes.parquet", pa.Table.from_pandas(ep_df, preserve_index=False))
    atomic_write_npz(out / "features.npz", n_episodes_firing=fire_eps, alive=fire_eps > 0)
    final = out / "codes.zarr"
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    summary = {"n_steps": n_total, "n_episodes": len(episodes), "n_features": m, "n_alive": int((fire_eps > 0).sum()),
               "n_rows_dropped": int(ep_df["n_rows_dropped"].sum()), "n_steps_filled": int(ep_df["n_steps_filled"].sum())}  # pyright: ignore[reportArgumentType]
    rundir.mark_complete(out, summary, outputs=[out / n for n in CODES_OUTPUTS], inputs=inputs)
    log.info("codes %s: %s", cfg.site, summary)
    return out


CODES_OUTPUTS = ("codes.zarr", "index.parquet", "episodes.parquet", "features.npz")
EPISODE_COLUMNS = ("episode", "start", "length", "n_rows_used", "n_rows_dropped", "n_steps_filled")
_RESTORE = "restore it, or delete the folder and compute the codes again"


def _recorded_shape(path: Path) -> tuple[int | None, int | None, str | None]:
    """(n_steps, n_features, dtype) the codes folder's COMPLETE.json (and config.json, for the dtype) records;
    None for what a folder of an older writer does not record."""
    summary = rundir.read_marker(path)
    summary = summary if isinstance(summary, dict) else {}
    dtype = summary.get("dtype")
    if dtype is None and (path / rundir.STAGE_CONFIG).exists():
        dtype = rundir.read_stage_config(path / rundir.STAGE_CONFIG).get("config", {}).get("dtype")
    n_steps, n_features = summary.get("n_steps"), summary.get("n_features")
    return (None if n_steps is None else int(n_steps), None if n_features is None else int(n_features),
            None if dtype is None else str(dtype))


def open_codes_array(path: Path) -> zarr.Array:
    """``path/codes.zarr`` checked against what ``path/COMPLETE.json`` records: a 2-D float16|float32 array
    [n_steps, n_features] of the recorded shape and dtype (an edited zarr.json would reinterpret the bytes or cut
    rows off). RunDirError naming the file and what disagrees otherwise."""
    where = path / "codes.zarr"
    try:
        arr = zarr.open_array(where, mode="r")
    except (FileNotFoundError, ValueError, KeyError, TypeError) as exc:
        raise RunDirError(f"{where} cannot be opened as a zarr array ({exc}); the codes are damaged: {_RESTORE}") from exc
    n_steps, n_features, dtype = _recorded_shape(path)
    got = f"{where}/zarr.json says dtype {arr.dtype}, shape {tuple(arr.shape)}"
    if arr.ndim != 2 or str(arr.dtype) not in ("float16", "float32"):
        raise RunDirError(f"{got}; codes are float16|float32 [n_steps, n_features]: the metadata was changed, {_RESTORE}")
    recorded = (n_steps if n_steps is not None else arr.shape[0], n_features if n_features is not None else arr.shape[1])
    if tuple(arr.shape) != recorded or (dtype is not None and str(arr.dtype) != dtype):
        raise RunDirError(f"{got}, but {path}/COMPLETE.json (and config.json) records {n_steps} steps x {n_features} "
                          f"features of dtype {dtype}: the codes' metadata was changed or the array cut short, {_RESTORE}")
    return arr


def read_codes_episodes(path: Path, n_steps: int) -> pd.DataFrame:
    """``path/episodes.parquet`` (one row per episode: episode, start, length, ...), checked to tile the codes'
    steps [0, n_steps) exactly: distinct episodes of at least one step each, starts ascending from 0, each episode
    starting where the one before it ends, the last ending at n_steps (no gap, no overlap, no step past the array)."""
    where = path / "episodes.parquet"
    ep = rundir.read_tables([where], required=EPISODE_COLUMNS).to_pandas()
    starts, lengths = ep["start"].to_numpy(np.int64), ep["length"].to_numpy(np.int64)
    ends = starts + lengths
    problem = None
    if ep.empty:
        problem = "no episodes"
    elif ep["episode"].duplicated().any():
        problem = f"episode {int(ep.loc[ep['episode'].duplicated(), 'episode'].iloc[0])} more than once"
    elif (lengths < 1).any():
        i = int(np.argmax(lengths < 1))
        problem = f"episode {int(ep['episode'].iloc[i])} with length {int(lengths[i])}"
    elif starts[0] != 0 or (starts[1:] != ends[:-1]).any():
        i = 0 if starts[0] != 0 else 1 + int(np.argmax(starts[1:] != ends[:-1]))
        prev = 0 if i == 0 else int(ends[i - 1])
        how = "a gap" if starts[i] > prev else "an overlap"
        problem = f"{how}: episode {int(ep['episode'].iloc[i])} starts at step {int(starts[i])}, not {prev}"
    elif ends[-1] != n_steps:
        problem = f"episodes that end at step {int(ends[-1])}, but the codes array has {n_steps} steps"
    if problem is not None:
        raise RunDirError(f"{where} holds {problem}; the episodes must cover the codes' steps [0, {n_steps}) exactly "
                          f"once: the file was changed, {_RESTORE}")
    return ep


def check_codes_index(path: Path, episodes: pd.DataFrame) -> None:
    """``path/index.parquet`` (row, episode, t; one row per code step, [n_steps]) must say what ``episodes`` says:
    row r is step t = r - start of the episode whose steps [start, start + length) hold r."""
    where = path / "index.parquet"
    index = rundir.read_tables([where], required=("row", "episode", "t"))
    starts, lengths = episodes["start"].to_numpy(np.int64), episodes["length"].to_numpy(np.int64)
    n = int(lengths.sum())
    if index.num_rows != n:
        raise RunDirError(f"{where} has {index.num_rows} rows, but {path}/episodes.parquet covers {n} steps: the file "
                          f"was changed, {_RESTORE}")
    want_ep = np.repeat(episodes["episode"].to_numpy(np.int64), lengths)
    want_t = np.arange(n, dtype=np.int64) - np.repeat(starts, lengths)
    cols = {c: index.column(c).to_numpy().astype(np.int64) for c in ("row", "episode", "t")}
    bad = (cols["row"] != np.arange(n)) | (cols["episode"] != want_ep) | (cols["t"] != want_t)
    if bad.any():
        r = int(np.argmax(bad))
        raise RunDirError(f"{where} row {r} says (row {cols['row'][r]}, episode {cols['episode'][r]}, t {cols['t'][r]}), "
                          f"but {path}/episodes.parquet puts step {r} at episode {want_ep[r]}, t {want_t[r]}: the file "
                          f"was changed, {_RESTORE}")


def check_codes_recording(path: Path, episodes: pd.DataFrame, recorded: Mapping[int, int]) -> None:
    """The codes' episodes and their lengths (``episodes``: episode, length) must be those of the recording
    (``recorded``: {episode: T_e}, e.g. the rollouts' episode table): codes of another recording, or of a recording
    that was extended or re-recorded since, would give each step another episode's code."""
    have = {int(e): int(n) for e, n in zip(episodes["episode"], episodes["length"])}
    want = {int(e): int(n) for e, n in recorded.items()}
    missing, extra = sorted(set(want) - set(have)), sorted(set(have) - set(want))
    longer = sorted(e for e in set(have) & set(want) if have[e] != want[e])
    if not (missing or extra or longer):
        return
    parts = [f"no codes for recorded episodes {missing[:5]}" if missing else "",
             f"codes for episodes {extra[:5]} that the recording does not have" if extra else "",
             (f"episode {longer[0]} has {have[longer[0]]} steps of codes but {want[longer[0]]} recorded steps"
              + (f" (and {len(longer) - 1} more)" if len(longer) > 1 else "")) if longer else ""]
    raise RunDirError(f"{path}/episodes.parquet does not match the recording: {'; '.join(p for p in parts if p)}; the "
                      "codes are of another recording: delete the folder and compute the codes again")


def read_codes_features(path: Path, n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """(n_episodes_firing int32 [m], alive bool [m]) from ``path/features.npz``, checked to have one entry per
    feature of the codes array (``n_features`` = m)."""
    where = path / "features.npz"
    try:
        with np.load(where) as f:
            firing, alive = np.asarray(f["n_episodes_firing"]), np.asarray(f["alive"])
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise RunDirError(f"{where} is not a readable features file ({type(exc).__name__}: {exc}); {_RESTORE}") from exc
    if firing.shape != (n_features,) or alive.shape != (n_features,):
        raise RunDirError(f"{where} holds n_episodes_firing {firing.shape}, alive {alive.shape}, but the codes array has "
                          f"{n_features} features: the file was changed, {_RESTORE}")
    return firing, alive


class CodesStore:
    """Read access to one folder written by :func:`compute_codes` (or :func:`write_codes`).

    Opening checks the folder: its COMPLETE marker (and the fingerprints it holds), the array against the recorded
    shape and dtype, the episodes tiling the steps, the step index and the features file against the array, and,
    given ``recorded`` ({episode: T_e} of the recording, e.g. from its rollouts), the episodes against the recording.
    A damaged or mismatched folder raises RunDirError naming the file and what disagrees.
    """

    def __init__(self, path: Path, recorded: Mapping[int, int] | None = None):
        self.path = Path(path)
        problem = rundir.completion_problem(self.path)
        if problem is not None:
            raise RunDirError(f"{self.path} holds no complete per-timestep codes ({problem})")
        self.array = open_codes_array(self.path)
        self.episodes = read_codes_episodes(self.path, int(self.array.shape[0]))
        check_codes_index(self.path, self.episodes)
        if recorded is not None:
            check_codes_recording(self.path, self.episodes, recorded)
        self.n_episodes_firing, self.alive = read_codes_features(self.path, int(self.array.shape[1]))

    @property
    def n_steps(self) -> int:
        return int(self.array.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.array.shape[1])

    @property
    def feature_chunk(self) -> int:
        return int(self.array.chunks[1])

    def read(self, start: int, stop: int, f0: int = 0, f1: int | None = None) -> np.ndarray:
        """Codes of steps [start, stop) and features [f0, f1) as float32."""
        block = checked_read(self.array, self.path / "codes.zarr", slice(start, stop), slice(f0, f1))
        if block.dtype == np.float16:
            return torch.from_numpy(np.ascontiguousarray(block)).float().numpy()  # faster than numpy's half cast
        return np.asarray(block, dtype=np.float32)

    def episode_codes(self, episode: int) -> np.ndarray:
        """float32 [T_e, m] codes of one episode."""
        row = self.episodes.loc[self.episodes["episode"] == episode]
        if row.empty:
            raise KeyError(f"{self.path}: no codes for episode {episode}")
        s, n = int(row["start"].iloc[0]), int(row["length"].iloc[0])
        return self.read(s, s + n)

    def episode_means(self, feature_block: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(episodes [E], mean code over each episode's steps [E, m]), streamed by feature block."""
        fb = feature_block or self.feature_chunk
        eps = self.episodes["episode"].to_numpy()
        starts = self.episodes["start"].to_numpy()
        lengths = self.episodes["length"].to_numpy()
        out = np.zeros((len(eps), self.n_features), np.float32)
        for f0 in range(0, self.n_features, fb):
            f1 = min(f0 + fb, self.n_features)
            for s in range(0, self.n_steps, 4096):
                block = self.read(s, min(s + 4096, self.n_steps), f0, f1)
                sel = (starts < s + len(block)) & (starts + lengths > s)
                for i in np.flatnonzero(sel):
                    a, b = max(starts[i], s) - s, min(starts[i] + lengths[i], s + len(block)) - s
                    out[i, f0:f1] += block[a:b].sum(axis=0)
        return eps, out / lengths[:, None]


def write_codes(path: Path, episodes: dict[int, np.ndarray], *, dtype: str = "float32", step_chunk: int = 512,
                feature_chunk: int = 4096, config: dict | None = None) -> Path:
    """Write per-timestep codes given directly as {episode: [T_e, m]} (tests, benchmarks, imports).

    Produces the same layout as :func:`compute_codes`.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    items = sorted(episodes.items())
    m = items[0][1].shape[1]
    n_total = sum(len(v) for _, v in items)
    tmp = path / "codes.zarr.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    arr = zarr.create_array(tmp, shape=(n_total, m), chunks=(min(step_chunk, n_total), min(feature_chunk, m)), dtype=dtype,
                            fill_value=0, config=ZARR_CONFIG)
    start = 0
    rows, fire = [], np.zeros(m, np.int32)
    for e, z in items:
        if z.ndim != 2 or z.shape[1] != m:
            raise ValueError(f"episode {e}: codes shape {z.shape}, expected (T, {m})")
        arr[start : start + len(z)] = z.astype(dtype)
        fire += (z > 0).any(axis=0)
        rows.append((e, start, len(z), 0, 0, 0))
        start += len(z)
    ep_df = pd.DataFrame(rows, columns=["episode", "start", "length", "n_rows_used", "n_rows_dropped", "n_steps_filled"])
    index = pa.table({"row": np.arange(n_total, dtype=np.int64),
                      "episode": np.concatenate([np.full(len(z), e, np.int32) for e, z in items]),
                      "t": np.concatenate([np.arange(len(z), dtype=np.int32) for _, z in items])})
    atomic_write_parquet(path / "index.parquet", index)
    atomic_write_parquet(path / "episodes.parquet", pa.Table.from_pandas(ep_df, preserve_index=False))
    atomic_write_npz(path / "features.npz", n_episodes_firing=fire, alive=fire > 0)
    if (path / "codes.zarr").exists():
        shutil.rmtree(path / "codes.zarr")
    tmp.rename(path / "codes.zarr")
    atomic_write_json(path / rundir.STAGE_CONFIG, {"config": config or {"source": "write_codes"}})
    rundir.mark_complete(path, {"n_steps": n_total, "n_features": m, "dtype": str(np.dtype(dtype))})
    return path


class RawActivations(torch.nn.Module):
    """The identity "SAE": codes are the raw hidden states (for raw-hidden-state probes)."""

    def __init__(self, d: int, site: str | None = None):
        super().__init__()
        self.d_in = self.d_sae = int(d)
        self.W_dec = torch.eye(self.d_in)
        self.metadata = {"site": site} if site else {}

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return z


__all__ = ["AggregationConfig", "CodesConfig", "CodesStore", "RawActivations", "SAELike", "sae_fingerprint",
           "check_sae_matches_store", "compute_codes", "write_codes", "open_codes_array", "read_codes_episodes",
           "check_codes_index", "check_codes_recording", "read_codes_features", "recorded_lengths"]
