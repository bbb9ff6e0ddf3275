"""Action-space attribution: how much zeroing each alive SAE feature changes the policy's action, offline.

For a sample of recorded steps (rows), the policy's own forward is re-run on the observation it saw there (rebuilt
from the episode table and ``frames.zarr``), once as it is and once per feature f with f zeroed at the site (the
closed-loop zero-out's :class:`~eventsae.interventions.LatentEdit`, alpha 0, which keeps the SAE's error term, on
the same token set). The feature's score is the mean over the rows of the change of the action output:

* a policy that exposes its action-token logits (``decode_logits``, the built-in token VLA): the KL divergence
  KL(p_base || p_edit) of each action token's bin distribution, averaged over the action tokens, with the edited
  decode fed the unedited greedy tokens (teacher forcing), so every token's distribution is compared given the
  same earlier tokens;
* a policy that denoises action chunks (``sample_chunks``, the built-in flow VLA, the planted policy): the L2 norm
  of the change of the denoised chunk [H, A], the sampler's noise seeded identically for both (``reset`` with the
  same seeds, one per row);
* any other policy (``act``): the L2 norm of the change of the action, both runs from the same ``reset`` seeds.

Nothing is simulated, and nothing is run whose change is known: the unedited pass (``row_batch`` rows per forward)
also notes which features are non-zero on an edited token of each row; a (row, feature) pair where the feature is
zero there changes nothing (zeroing a zero code adds exactly 0 to the hidden state, at every call), so its change is
exactly 0 and it is not run. Every other pair is one row of an edited forward of up to ``pack_rows`` rows, the rows
of each feature edited at that feature only (a :class:`~eventsae.interventions.SlotRouter` over their slots). With
a sparse SAE (L0 of ~10 of ~1000 features per token) that is a few dozen forwards for a few hundred rows. Rows are
drawn (seeded) evenly over the recorded tasks, uniformly among each task's steps.

Output ``<run>/attribution/<site>/``: ``attribution.npz`` (``score`` [m], the mean over rows, NaN for a feature not
alive; ``rows`` [n, m] float32 per-row changes; ``episode``, ``t`` [n]: the rows; ``alive`` [m]) with the stage's
config and a COMPLETE marker fingerprinting it and its inputs (the SAE, the codes' alive mask, the episode
tables), and the wall time in the marker's summary. ``eventsae rank`` reads it when it is complete: the
``attribution`` ranking (:mod:`eventsae.ranking`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd
import torch
from pydantic import BaseModel, ConfigDict, Field

from eventsae import devices, rundir
from eventsae.envs.base import Observation
from eventsae.interventions import LatentEdit, SlotRouter, check_token_kind
from eventsae.io import atomic_write_npz
from eventsae.layout import ATTRIBUTION_FILE, RunLayout
from eventsae.protocols import ChunkSampler, TokenLogits, supports
from eventsae.rollout_loop import take_rows
from eventsae.rollouts import Rollouts
from eventsae.rundir import RunDirError
from eventsae.sites import ForwardInfo, capture, patch

log = logging.getLogger(__name__)

ATTRIBUTION_OUTPUTS = (ATTRIBUTION_FILE,)
MEASURES = {"kl": "KL over action bins", "chunk_l2": "L2 change of the denoised chunk", "action_l2": "L2 change of the action"}


class AttributionConfig(BaseModel):
    """One site's action-space attribution."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    site: str
    policy: str = Field(default="", description="the policy's spec (recorded: attributions of another policy are made again)")
    rows: int = Field(default=256, gt=0, description="recorded steps scored, drawn evenly over the tasks (seeded)")
    token_kind: str | None = Field(default=None, description="edit only tokens of this set (the zero-out's; None: all)")
    row_batch: int = Field(default=64, gt=0, description="rows per forward of the unedited pass")
    pack_rows: int = Field(default=512, gt=0, description="(row, feature) pairs per forward of the edited pass")
    seed: int = Field(default=0, description="seed of the row sample and of the samplers' noise")


# ---------------------------------------------------------------------------------------
# Rows and their observations


def sample_rows(steps: pd.DataFrame, n: int, seed: int) -> pd.DataFrame:
    """``n`` rows of a per-step table (episode, t, task, ...), drawn evenly over the tasks (the remainder to the first
    tasks), uniformly without replacement among each task's steps; all of a task's steps where it has fewer. Sorted
    by (episode, t)."""
    rng = np.random.default_rng(seed)
    tasks = sorted(set(steps["task"].astype(str)))
    share = [n // len(tasks) + (1 if i < n % len(tasks) else 0) for i in range(len(tasks))]
    picks = []
    for task, k in zip(tasks, share):
        idx = np.flatnonzero(steps["task"].astype(str).to_numpy() == task)
        picks.append(rng.choice(idx, size=min(k, idx.size), replace=False))
    out = steps.iloc[np.sort(np.concatenate(picks))]
    return out.sort_values(["episode", "t"], kind="stable").reset_index(drop=True)


def recorded_observations(rollouts: Rollouts, rows: pd.DataFrame) -> Observation:
    """The observations the policy saw at ``rows`` (of :meth:`Rollouts.steps`): the recorded frame, end effector,
    gripper, object and goal, proprio (end effector, gripper: every world's), instruction and step (each row's own
    in ``steps``). ``success`` is the latch before the step (the row's recorded success is after it)."""
    episode = rows["episode"].to_numpy(np.int64)
    frames = {int(e): rollouts.frames(int(e)) for e in np.unique(episode)}
    ee = rows[["ee_x", "ee_y", "ee_z"]].to_numpy(np.float32, copy=True)
    grip = rows["gripper"].to_numpy(np.float32)
    t = rows["t"].to_numpy(np.int64)
    steps = rollouts.steps(sorted(frames))
    before = steps.groupby("episode")["success"].shift(1, fill_value=False).astype(bool).to_numpy()
    latch = pd.Series(before, index=pd.MultiIndex.from_arrays([steps["episode"].to_numpy(np.int64),
                                                               steps["t"].to_numpy(np.int64)]))
    success = latch.loc[list(zip(episode.tolist(), t.tolist()))].to_numpy(bool)
    return Observation(
        image=np.stack([frames[int(e)][int(s)] for e, s in zip(episode, t)]),
        proprio=np.concatenate([ee, grip[:, None]], axis=1), ee_pos=ee, gripper=grip,
        obj_pos=rows[["obj_x", "obj_y", "obj_z"]].to_numpy(np.float32, copy=True),
        goal_pos=rows[["goal_x", "goal_y", "goal_z"]].to_numpy(np.float32, copy=True), success=success, step=int(t[0]),
        instruction=[str(i) for i in rows["instruction"]], task=str(rows["task"].iloc[0]), steps=t)


# ---------------------------------------------------------------------------------------
# The policy's action output and its change


@dataclass
class Readout:
    """How one policy's action output is read (``run``) and how two are compared per row (``distance``)."""

    measure: str  # a key of MEASURES
    run: Callable[[Any, Observation, np.ndarray, Any], Any]  # (policy, obs, seeds [B], reference or None) -> output
    distance: Callable[[Any, Any], np.ndarray]  # (reference output of B rows, output of B rows) -> float64 [B]


def _token_run(policy, obs, seeds, reference):
    forced = None if reference is None else reference[1]
    logits, bins = policy.decode_logits(obs, np.arange(len(seeds)), forced_bins=forced)
    return torch.log_softmax(logits.float(), -1), bins


def _token_distance(ref, out) -> np.ndarray:
    lp, lq = ref[0], out[0]  # log-probs [B, A, bins]
    return (lp.exp() * (lp - lq)).sum(-1).mean(-1).double().clamp_min(0.0).numpy()


def _chunk_run(policy, obs, seeds, reference):
    policy.reset(len(seeds), seeds=[int(s) for s in seeds])
    return np.asarray(policy.sample_chunks(obs, np.arange(len(seeds))), np.float64)


def _act_run(policy, obs, seeds, reference):
    policy.reset(len(seeds), seeds=[int(s) for s in seeds])
    return np.asarray(policy.act(obs, np.arange(len(seeds))), np.float64)


def _l2_distance(ref, out) -> np.ndarray:
    diff = np.asarray(out, np.float64) - np.asarray(ref, np.float64)
    return np.sqrt((diff.reshape(diff.shape[0], -1) ** 2).sum(axis=1))


def policy_readout(policy) -> Readout:
    """The readout of ``policy``: action-token KL where it exposes ``decode_logits``, the denoised chunk's L2 where
    it has ``sample_chunks``, else the L2 of ``act``'s action (see the module docstring)."""
    if supports(policy, TokenLogits):
        return Readout("kl", _token_run, _token_distance)
    if supports(policy, ChunkSampler):
        return Readout("chunk_l2", _chunk_run, _l2_distance)
    return Readout("action_l2", _act_run, _l2_distance)


def take_reference(ref, rows: np.ndarray):
    """The rows ``rows`` of a reference output (a tensor, an array or a tuple of them, rows first)."""
    if isinstance(ref, tuple):
        return tuple(take_reference(r, rows) for r in ref)
    if isinstance(ref, torch.Tensor):
        return ref[torch.from_numpy(np.asarray(rows, np.int64)).to(ref.device)]
    return np.asarray(ref)[np.asarray(rows, np.int64)]


def join_references(parts: list):
    """The reference outputs of consecutive row batches as one (rows first)."""
    if isinstance(parts[0], tuple):
        return tuple(join_references([p[i] for p in parts]) for i in range(len(parts[0])))
    if isinstance(parts[0], torch.Tensor):
        return torch.cat(parts)
    return np.concatenate(parts)


# ---------------------------------------------------------------------------------------
# Scoring


class _ActiveSink:
    """Capture sink: which features are non-zero on some edited token of each row (OR over the forward's calls)."""

    def __init__(self, sae, token_kind: str | None, n_rows: int):
        self.sae, self.token_kind = sae, token_kind
        self.active = np.zeros((n_rows, int(sae.W_dec.shape[0])), bool)

    def __call__(self, site: str, hidden: torch.Tensor, info: ForwardInfo) -> None:
        mask = torch.from_numpy(np.asarray(info.kind_mask(self.token_kind), dtype=bool))
        if not bool(mask.any()):
            return
        sae: Any = devices.module_on(self.sae, hidden.device)  # where the hidden state is, as the edit runs it
        with torch.no_grad():
            z = sae.encode(hidden[:, mask.to(hidden.device)].float())
        self.active |= (z != 0).any(dim=1).cpu().numpy()


def reference_pass(policy, sae, site: str, readout: Readout, obs: Observation, seeds: np.ndarray, *,
                   token_kind: str | None, row_batch: int) -> tuple[Any, np.ndarray, int]:
    """(the unedited outputs of every row, active bool [B, m]: the features non-zero on an edited token of each row,
    forwards) in batches of ``row_batch`` rows."""
    refs, active = [], []
    for b0 in range(0, len(seeds), row_batch):
        rows = np.arange(b0, min(b0 + row_batch, len(seeds)))
        sink = _ActiveSink(sae, token_kind, rows.size)
        with torch.inference_mode(), capture(policy, [site], sink):
            refs.append(readout.run(policy, take_rows(obs, rows), seeds[rows], None))
        active.append(sink.active)
    return join_references(refs), np.concatenate(active), len(refs)


def edit_packs(active: np.ndarray, features: np.ndarray, size: int) -> list[list[tuple[int, np.ndarray]]]:
    """The (feature, its rows) groups of every forward: each (row, feature) pair with the feature active on the row,
    grouped by feature and packed in order into forwards of at most ``size`` rows (a feature's rows may be split
    over two forwards)."""
    packs: list[list[tuple[int, np.ndarray]]] = [[]]
    room = size
    for f in features:
        rows = np.flatnonzero(active[:, int(f)])
        while rows.size:
            if room == 0:
                packs.append([])
                room = size
            take, rows = rows[:room], rows[room:]
            packs[-1].append((int(f), take))
            room -= take.size
    return [p for p in packs if p]


def feature_changes(policy, sae, site: str, obs: Observation, seeds: np.ndarray, features: Sequence[int], *,
                    token_kind: str | None = None, row_batch: int = 64, pack_rows: int = 512,
                    progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, str, int]:
    """(changes float32 [B, len(features)], measure, forwards): each row's action change when each feature is zeroed
    at ``site`` (the module docstring); ``seeds`` [B]: each row's sampler seed. The unedited pass runs ``row_batch``
    rows per forward; then every (row, feature) pair whose feature is non-zero on an edited token of the row runs as
    one row of a forward of up to ``pack_rows`` rows (a SlotRouter gives each feature's rows its own edit); every
    other pair's change is exactly 0 (zeroing a zero code adds nothing) and is not run."""
    readout = policy_readout(policy)
    token_kind = check_token_kind(token_kind)
    feats = np.asarray(list(features), np.int64)
    col = {int(f): j for j, f in enumerate(feats)}
    out = np.zeros((len(seeds), feats.size), np.float32)
    ref, active, n_forwards = reference_pass(policy, sae, site, readout, obs, seeds, token_kind=token_kind,
                                             row_batch=row_batch)
    edits: dict[int, LatentEdit] = {}
    packs = edit_packs(active, feats, pack_rows)
    for i, pack in enumerate(packs):
        rows = np.concatenate([r for _, r in pack])
        routes, start = [], 0
        for f, r in pack:
            routes.append((start, r.size, edits.setdefault(f, LatentEdit(sae, [f], 0.0, token_kind))))
            start += r.size
        want = take_reference(ref, rows)
        with torch.inference_mode(), patch(policy, site, SlotRouter(routes)):
            got = readout.run(policy, take_rows(obs, rows), seeds[rows], want)
        n_forwards += 1
        d = readout.distance(want, got)
        out[rows, np.concatenate([np.full(r.size, col[f]) for f, r in pack])] = d
        if progress is not None:
            progress(i + 1, len(packs))
    return out, readout.measure, n_forwards


@dataclass
class Attribution:
    """A complete attribution folder, read."""

    path: Path
    score: np.ndarray  # [m] mean change over the rows; NaN where not alive
    rows: np.ndarray  # float32 [n, m]
    episode: np.ndarray  # [n]
    t: np.ndarray  # [n]
    alive: np.ndarray  # bool [m]
    summary: dict

    @classmethod
    def open(cls, path: Path) -> "Attribution":
        path = Path(path)
        problem = rundir.completion_problem(path)
        if problem is not None:
            raise RunDirError(f"{path} holds no complete attribution ({problem}); run `eventsae rank` on it again")
        with np.load(path / ATTRIBUTION_FILE) as a:
            arrays = {k: a[k] for k in ("score", "rows", "episode", "t", "alive")}
        return cls(path=path, summary=rundir.read_marker(path), **arrays)


def attribution_ready(run_dir: Path, site: str) -> bool:
    """Whether ``<run>/attribution/<site>`` is complete and verifies."""
    return rundir.is_complete(RunLayout(run_dir).attribution(site))


def run_attribution(run_dir: Path, cfg: AttributionConfig, policy_factory: Callable[[], Any], sae, alive: np.ndarray, *,
                    inputs: Sequence[Path] = (), progress: Callable[[int, int], None] | None = None) -> Path:
    """Score every alive feature of ``cfg.site`` (``alive`` [m], the codes' mask); writes and returns
    ``<run>/attribution/<site>/``, skipping when it is complete and its ``inputs`` (what the caller fingerprints: the
    SAE, the codes) and the episode tables are unchanged. ``policy_factory()`` opens the policy, only when the
    attribution is computed."""
    lay = RunLayout(run_dir)
    out = lay.attribution(cfg.site)
    rundir.require_recording(run_dir)
    inputs = [*inputs, lay.episodes]
    reopened = rundir.reopen_stage(out, [out / n for n in ATTRIBUTION_OUTPUTS])
    if reopened:
        log.warning("the attribution of %s is made again: %s", cfg.site, reopened)
    rundir.prepare_stage(out, cfg.model_dump(mode="json"), ignore_keys=("row_batch", "pack_rows"),
                         seeds={"rows": cfg.seed})
    if rundir.is_complete(out):
        return out
    rollouts = Rollouts.open(run_dir)
    rows = sample_rows(rollouts.steps(), cfg.rows, cfg.seed)
    obs = recorded_observations(rollouts, rows)
    seeds = cfg.seed * 1_000_003 + np.arange(len(rows), dtype=np.int64)  # one sampler seed per row, both runs alike
    alive = np.asarray(alive, bool)
    policy = policy_factory()
    t0 = time.perf_counter()
    changes, measure, n_forwards = feature_changes(
        policy, sae, cfg.site, obs, seeds, [int(f) for f in np.flatnonzero(alive)], token_kind=cfg.token_kind, row_batch=cfg.row_batch,
        pack_rows=cfg.pack_rows, progress=progress)
    seconds = time.perf_counter() - t0
    full = np.zeros((len(rows), alive.size), np.float32)
    full[:, alive] = changes
    score = np.where(alive, full.astype(np.float64).mean(axis=0), np.nan)
    atomic_write_npz(out / ATTRIBUTION_FILE, score=score, rows=full, episode=rows["episode"].to_numpy(np.int64),
                     t=rows["t"].to_numpy(np.int64), alive=alive)
    summary = {"measure": measure, "measure_title": MEASURES[measure], "n_rows": len(rows),
               "n_episodes": int(np.unique(rows["episode"].to_numpy()).size), "n_features": int(alive.sum()), "n_forwards": n_forwards,
               "seconds": seconds}
    rundir.mark_complete(out, summary, outputs=[out / n for n in ATTRIBUTION_OUTPUTS], inputs=inputs)
    log.info("attribution %s: %s over %d rows of %d features in %.1f s", cfg.site, measure, len(rows),
             int(alive.sum()), seconds)
    return out


__all__ = ["AttributionConfig", "Attribution", "Readout", "MEASURES", "ATTRIBUTION_OUTPUTS", "sample_rows",
           "recorded_observations", "policy_readout", "take_reference", "join_references", "reference_pass",
           "edit_packs", "feature_changes", "run_attribution", "attribution_ready"]
