"""Interventions on a hook site's hidden state (paper Sections 3.1, 3.5; Appendices H, K).

Each intervention is a callable ``(hidden [B, S, d], info: ForwardInfo) -> hidden'``
for :func:`eventsae.sites.patch`, acting on all tokens or on one token kind
(``token_kind``; other tokens pass through unchanged):

* :class:`Reconstruction`: x' = Dec(Enc(x)) (the "Hooked SR" fidelity hook).
* :class:`IdentityEdit`: x' = Dec(Enc(x)) + (x - Dec(Enc(x))), the reconstruction with its error term: the parity
  check's edit, x up to float32 rounding.
* :class:`LatentEdit`: residual-preserving edit, z'_i = alpha z_i for i in S,
  x' = x + Dec(z') - Dec(z). For the affine SAE decoder Dec(z) = z W_dec + b_dec the
  difference is computed exactly as ((alpha - 1) z_S) W_dec[S], which touches only the
  edited features. alpha = 0 zeroes them, 0 < alpha < 1 suppresses, alpha > 1 amplifies.
  alpha = 1 short-circuits: the hook returns the hidden state object unchanged, so the
  policy's actions are bit-identical to running without a hook (the computed path
  gives x + 0 too; see the tests, which check both).
* :class:`RedirectedEdit`: the latent edit's control of the same size. Per token it computes the
  latent edit's displacement Δ = ((alpha - 1) z_S) W_dec[S] and applies ||Δ|| r instead, r a fixed
  random unit vector (seeded): it fires on the same tokens with the same ||x' - x|| / ||x||, in a
  direction that carries no feature.
* :class:`DecoderSteering`: x' = x + alpha d_i with d_i the decoder row of feature i,
  recording per trial rho = ||alpha d_i|| / ||x||, cos(x, v) before and after, ||x|| and
  ||x'||; :meth:`DecoderSteering.random_control` builds the norm-matched random
  unit-vector control (seeded): x' = x + (|alpha| ||d_i||) r.
* :func:`joint_dropout`: zero N features drawn (seeded) among the active ones together.
* :class:`SlotRouter`: several interventions at one site in one batch, each on its own
  env slots (grouped trials of several conditions share one policy forward).
* :class:`GatedIntervention`: an intervention switched on per env slot, step by step (the trial engine's phase
  gate: on only in the steps a row is in one phase); rows gated off pass through untouched.
* :class:`InjectEdit`: cross-task activation injection. Each row's edited tokens are replaced by another task's
  recorded mean hidden state at the row's matching phase (an :class:`InjectionSource`: one vector per phase bin
  and token position of the token set), or, given features S, only S's SAE codes are swapped for the codes of that
  vector, x' = x + (Enc(v_A)_S - Enc(x)_S) W_dec[S] (the latent edit's residual-preserving form, error term kept).

:class:`InterventionSpec` names one edit (mode, site, features, alpha, token kind, seed) and
:func:`build_intervention` turns it into its hook: the trial engine's conditions
(``Condition.edit``) and the server's ``set`` messages (``eventsae.serve.control``) both go
through them.

Every intervention records per-slot diagnostics (:class:`Diagnostics`): the number of
tokens it edited and the mean relative update ||x' - x|| / ||x||, plus the steering
quantities above. The runner reads them per trial (one env slot = one trial).

Validation happens at construction (feature indices, alpha, token kind) and in
:func:`validate_for_policy` (SAE site and width against the policy's site), before any
rollout starts.

Devices: an intervention runs where the hidden state is (the policy's device). On its first
call on a device it moves its own tensors there and uses one copy of the SAE on that device
(:func:`eventsae.devices.module_on`; the SAE object passed in is left where it was).
"""

from __future__ import annotations

import functools
import hashlib
import io
import logging
import math
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Literal, Sequence, cast

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from eventsae import devices
from eventsae.protocols import SiteWidths, supports
from eventsae.sites import ForwardInfo, Intervention, SiteError
from eventsae.store import TOKEN_SETS

log = logging.getLogger(__name__)


class InterventionError(ValueError):
    """An intervention cannot be built as asked (bad feature, alpha, token kind, SAE/site mismatch)."""


def _sae_site(sae) -> str | None:
    meta = getattr(sae, "metadata", None) or {}
    return meta.get("site") or getattr(sae, "site", None)


def validate_for_policy(sae, policy, site: str) -> None:
    """Raise :class:`InterventionError` unless ``sae`` belongs to ``policy``'s ``site``.

    Checks that the policy exposes the site, that the SAE was trained at that site (when
    the SAE records its site), and that its d_in equals the site's width (when the policy
    reports it through ``site_dim``).
    """
    sites = policy.sites()
    if site not in sites:
        raise InterventionError(f"policy has no site {site!r}; valid sites: {', '.join(sites)}")
    sae_site = _sae_site(sae)
    if sae_site is None:
        log.warning("SAE for %s does not record its site; only its width is checked", site)
    elif sae_site != site:
        raise InterventionError(f"SAE was trained at site {sae_site!r} but is being applied at {site!r}")
    if supports(policy, SiteWidths):
        d = int(policy.site_dim(site))
        if int(sae.d_in) != d:
            raise InterventionError(f"SAE d_in={sae.d_in} does not match the width {d} of site {site!r}")


def check_features(sae, features: Iterable[int]) -> list[int]:
    feats = [int(f) for f in features]
    m = int(sae.d_sae)
    bad = [f for f in feats if not 0 <= f < m]
    if bad:
        raise InterventionError(f"feature indices {bad[:10]} out of range for an SAE with d_sae={m}")
    if len(set(feats)) != len(feats):
        raise InterventionError(f"feature set {feats} has duplicates")
    return feats


def check_alpha(alpha: float) -> float:
    try:
        a = float(alpha)
    except (TypeError, ValueError) as exc:
        raise InterventionError(f"alpha must be a finite number, got {alpha!r}") from exc
    if not math.isfinite(a):
        raise InterventionError(f"alpha must be finite, got {alpha!r}")
    return a


def check_token_kind(kind: str | None) -> str | None:
    if kind is not None and kind not in TOKEN_SETS:
        raise InterventionError(f"token_kind must be one of {TOKEN_SETS} or None (all tokens), got {kind!r}")
    return kind


EditMode = Literal["latent", "steer", "steer_random", "redirect", "reconstruction", "inject"]
SEEDED_MODES = ("steer_random", "redirect")


class InterventionSpec(BaseModel):
    """One edit at a site: what :func:`build_intervention` turns into its hook.

    mode        ``latent``: z'_S = alpha z_S, residual kept (:class:`LatentEdit`; alpha = 0 zeroes);
                ``steer``: x + alpha d_i, one feature (:class:`DecoderSteering`); ``steer_random``: its
                norm-matched random direction drawn with ``seed``; ``redirect``: the latent edit's displacement
                turned to a random direction drawn with ``seed`` (:class:`RedirectedEdit`);
                ``reconstruction``: Dec(Enc(x)), no features (:class:`Reconstruction`); ``inject``: another task's
                recorded activations from ``source`` at the row's phase, every edited token's hidden state (no
                features) or the codes of ``features`` only (:class:`InjectEdit`).
    token_kind  edit only tokens of this kind (None: all tokens).
    source      an ``inject`` edit's source file (:func:`write_injection_source`); no other mode takes one.

    Types are strict (features ints, alpha a finite number); an invalid spec raises a
    ``pydantic.ValidationError`` naming the field.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    site: str
    features: list[int] = Field(default_factory=list)
    mode: EditMode = "latent"
    alpha: float = 0.0
    token_kind: str | None = None
    seed: int | None = None
    source: str | None = None

    @field_validator("token_kind")
    @classmethod
    def _token_kind(cls, v):
        if v is not None and v not in TOKEN_SETS:
            raise ValueError(f"must be one of {TOKEN_SETS} or None (all tokens), got {v!r}")
        return v

    @model_validator(mode="after")
    def _fits_mode(self):
        n = len(self.features)
        if self.mode == "reconstruction" and n:
            raise ValueError(f"features: a reconstruction takes no features, got {self.features}")
        if self.mode in ("latent", "redirect") and not n:
            raise ValueError(f"features: a {self.mode} edit needs at least one feature")
        if self.mode in ("steer", "steer_random") and n != 1:
            raise ValueError(f"features: decoder steering takes exactly one feature, got {n}")
        if self.mode in SEEDED_MODES and self.seed is None:
            raise ValueError(f"seed: a {self.mode} edit draws its direction with a seed; none given")
        if self.mode not in SEEDED_MODES and self.seed is not None:
            raise ValueError(f"seed: only {' and '.join(SEEDED_MODES)} edits take a seed, not {self.mode}")
        if (self.mode == "inject") != (self.source is not None):
            raise ValueError(f"source: an inject edit needs its source file and no other mode takes one ({self.mode})")
        return self


class Diagnostics:
    """Per env slot sums of token-level quantities; :meth:`summary` gives per-slot means."""

    def __init__(self) -> None:
        self._sums: dict[int, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        # Slots whose trial is still running; None = all. The runner sets it before each
        # step so that steps taken after a slot's success (while others run on) don't count.
        self.active_slots: set[int] | None = None

    def reset(self) -> None:
        self._sums.clear()
        self.active_slots = None

    def add(self, slots: np.ndarray | Sequence[int], **per_row: torch.Tensor) -> None:
        """``per_row[name]``: [B, S'] values for the edited tokens of each batch row."""
        slots = [int(s) for s in np.asarray(slots)]
        keep = [i for i, s in enumerate(slots) if self.active_slots is None or s in self.active_slots]
        if not keep:
            return
        for name, val in per_row.items():
            sums = val.double().sum(dim=1).cpu().numpy()
            for i in keep:
                self._sums[slots[i]][name] += float(sums[i])
        n_tok = next(iter(per_row.values())).shape[1]
        for i in keep:
            self._sums[slots[i]]["n_tokens"] += n_tok

    def add_forward(self, slots: np.ndarray, reached: torch.Tensor) -> None:
        """Count one intervened forward pass per batch row; ``reached`` [B] bool: the edit changed a token of it."""
        r = reached.cpu().numpy()
        for i, s in enumerate(int(x) for x in np.asarray(slots)):
            if self.active_slots is None or s in self.active_slots:
                self._sums[s]["_forwards"] += 1
                self._sums[s]["_forwards_reached"] += float(r[i])

    def summary(self) -> dict[int, dict[str, float]]:
        """Per slot: ``n_tokens``, ``mean_<name>`` of every per-token quantity (``mean_edited`` is the
        fraction of edited token rows the edit changed: its row-level reach), and ``n_forwards`` with
        ``forward_reach``, the fraction of intervened forward passes where it changed some token."""
        out = {}
        for slot, sums in self._sums.items():
            n = sums.get("n_tokens", 0.0)
            row = {"n_tokens": int(n), **{f"mean_{k}": (v / n if n else math.nan) for k, v in sums.items()
                                          if k != "n_tokens" and not k.startswith("_")}}
            if "_forwards" in sums:
                nf = sums["_forwards"]
                row["n_forwards"] = int(nf)
                row["forward_reach"] = sums["_forwards_reached"] / nf if nf else math.nan
            out[slot] = row
        return out


class _Base:
    """Token selection, dtype and device handling and diagnostics shared by every intervention."""

    _tensors: tuple[str, ...] = ()  # tensor attributes that follow the hidden state's device

    def __init__(self, token_kind: str | None):
        self.token_kind = check_token_kind(token_kind)
        self.diagnostics = Diagnostics()
        self.device: torch.device | None = None

    def _follow(self, device: torch.device) -> None:
        """Move this intervention's tensors (and use a copy of its SAE) on ``device``, once per device."""
        if self.device == device:
            return
        for name in self._tensors:
            t = getattr(self, name, None)
            if isinstance(t, torch.Tensor):
                setattr(self, name, devices.to_device(t, device))
        sae = getattr(self, "sae", None)
        if isinstance(sae, torch.nn.Module):
            self.sae_here = devices.module_on(sae, device)
        self.device = device

    def _edit(self, x: torch.Tensor) -> torch.Tensor:  # x float32 [B, S', d]
        raise NotImplementedError

    def _record(self, slots: np.ndarray, x: torch.Tensor, new: torch.Tensor) -> None:
        nx = x.norm(dim=-1)
        rel = (new - x).norm(dim=-1) / nx.clamp_min(1e-12)  # [B, S']
        self.diagnostics.add(slots, rel_update=rel, edited=(rel > 0).double())
        self.diagnostics.add_forward(slots, (rel > 0).any(dim=1))

    def __call__(self, hidden: torch.Tensor, info: ForwardInfo) -> torch.Tensor:
        with torch.no_grad():
            self._follow(devices.device_of(hidden))
            slots = np.asarray(info.batch_slots) if info.batch_slots is not None else np.arange(hidden.shape[0])
            if self.token_kind is None:
                x = hidden.float()
                new = self._edit(x)
                self._record(slots, x, new)
                return new.to(hidden.dtype)
            mask = torch.from_numpy(np.asarray(info.kind_mask(self.token_kind), dtype=bool))
            mask = devices.to_device(mask, devices.device_of(hidden))
            if mask.numel() != hidden.shape[1]:
                raise SiteError(f"ForwardInfo lists {mask.numel()} tokens, the hidden state has {hidden.shape[1]}")
            if not bool(mask.any()):
                return hidden
            x = hidden[:, mask].float()
            new = self._edit(x)
            self._record(slots, x, new)
            out = hidden.clone()
            out[:, mask] = new.to(hidden.dtype)
            return out


class Reconstruction(_Base):
    """x' = Dec(Enc(x))."""

    def __init__(self, sae, token_kind: str | None = None):
        super().__init__(token_kind)
        self.sae = self.sae_here = sae

    def _edit(self, x: torch.Tensor) -> torch.Tensor:
        return self.sae_here.decode(self.sae_here.encode(x)).float()


class IdentityEdit(_Base):
    """The parity check's edit: x' = Dec(Enc(x)) + (x - Dec(Enc(x))), the reconstruction with the SAE error term added
    back, computed in float32 (no short cut), so x' = x up to float32 rounding (:mod:`eventsae.experiments.parity`).

    ``x`` [B, S', d] -> x' [B, S', d]."""

    def __init__(self, sae, token_kind: str | None = None):
        super().__init__(token_kind)
        self.sae = self.sae_here = sae

    def _edit(self, x: torch.Tensor) -> torch.Tensor:
        x_hat = self.sae_here.decode(self.sae_here.encode(x)).float()
        return x_hat + (x - x_hat)


class LatentEdit(_Base):
    """Residual-preserving edit x' = x + Dec(z') - Dec(z), z'_S = alpha z_S (see module docstring)."""

    _tensors = ("_idx", "_W")

    def __init__(self, sae, features: Sequence[int], alpha: float, token_kind: str | None = None, *,
                 short_circuit_identity: bool = True):
        super().__init__(token_kind)
        self.sae = self.sae_here = sae
        self.features = check_features(sae, features)
        if not self.features:
            raise InterventionError("a latent edit needs at least one feature")
        self.alpha = check_alpha(alpha)
        self.short_circuit_identity = short_circuit_identity
        self._idx = torch.tensor(self.features, dtype=torch.long)
        self._W = sae.W_dec.detach()[self._idx].float()  # [|S|, d]

    def __call__(self, hidden: torch.Tensor, info: ForwardInfo) -> torch.Tensor:
        if self.alpha == 1.0 and self.short_circuit_identity:
            return hidden
        return super().__call__(hidden, info)

    def _edit(self, x: torch.Tensor) -> torch.Tensor:
        z_s = self.sae_here.encode(x)[..., self._idx].float()  # [B, S', |S|]
        return x + ((self.alpha - 1.0) * z_s) @ self._W


def random_unit(d: int, seed: int) -> torch.Tensor:
    """A unit vector [d] drawn from a standard normal with ``torch.Generator().manual_seed(seed)``."""
    g = torch.Generator().manual_seed(int(seed))
    r = torch.randn(int(d), generator=g)
    return r / r.norm()


class RedirectedEdit(LatentEdit):
    """x' = x + ||Δ|| r with Δ = ((alpha - 1) z_S) W_dec[S] the latent edit's displacement and r a seeded unit vector.

    The latent edit's size control: per token the same ||x' - x|| (hence the same rel_update, edited rows and
    forward reach in the diagnostics), the same tokens touched (Δ = 0 where no feature of S is active), but a
    random direction r in R^d, the same for every token (``random_unit(d_in, seed)``). alpha = 1 is the identity.
    """

    _tensors = ("_idx", "_W", "direction")

    def __init__(self, sae, features: Sequence[int], alpha: float, seed: int, token_kind: str | None = None):
        super().__init__(sae, features, alpha, token_kind)
        self.seed = int(seed)
        self.direction = random_unit(int(sae.d_in), self.seed)  # [d]

    def _edit(self, x: torch.Tensor) -> torch.Tensor:
        z_s = self.sae_here.encode(x)[..., self._idx].float()  # [B, S', |S|]
        size = (((self.alpha - 1.0) * z_s) @ self._W).norm(dim=-1, keepdim=True)  # [B, S', 1]
        return x + size * self.direction


def sample_active_features(active: np.ndarray, n: int, seed: int) -> list[int]:
    """n features drawn uniformly without replacement (seeded) from the boolean mask ``active``."""
    pool = np.flatnonzero(np.asarray(active, dtype=bool))
    if pool.size < n:
        raise InterventionError(f"only {pool.size} active features; cannot drop {n}")
    return sorted(int(f) for f in np.random.default_rng(seed).choice(pool, size=n, replace=False))


def joint_dropout(sae, active: np.ndarray, n: int, seed: int, token_kind: str | None = None) -> LatentEdit:
    """Zero ``n`` active features (drawn with ``seed``) together: a latent edit with alpha = 0."""
    if np.asarray(active).shape != (int(sae.d_sae),):
        raise InterventionError(f"active mask has shape {np.asarray(active).shape}, the SAE has d_sae={sae.d_sae}")
    return LatentEdit(sae, sample_active_features(active, n, seed), 0.0, token_kind)


class DecoderSteering(_Base):
    """x' = x + alpha v with v a feature's decoder row (or, for the control, a scaled random unit vector)."""

    _tensors = ("direction", "_unit")

    def __init__(self, sae, feature: int, alpha: float, token_kind: str | None = None, *, direction: torch.Tensor | None = None):
        super().__init__(token_kind)
        self.feature = check_features(sae, [feature])[0]
        self.alpha = check_alpha(alpha)
        d_i = sae.W_dec.detach()[self.feature].float()
        self.direction = d_i if direction is None else torch.as_tensor(direction, dtype=torch.float32)
        if self.direction.shape != d_i.shape:
            raise InterventionError(f"steering direction has shape {tuple(self.direction.shape)}, expected {tuple(d_i.shape)}")
        self._unit = self.direction / self.direction.norm().clamp_min(1e-12)

    @classmethod
    def random_control(cls, sae, feature: int, alpha: float, seed: int, token_kind: str | None = None) -> "DecoderSteering":
        """Norm-matched control: a random unit vector r (seeded), update (|alpha| ||d_i||) r."""
        alpha = check_alpha(alpha)
        feature = check_features(sae, [feature])[0]
        r = random_unit(int(sae.d_in), seed)
        scale = abs(alpha) * float(sae.W_dec.detach()[feature].float().norm())
        ctl = cls(sae, feature, 1.0, token_kind, direction=scale * r)
        return ctl

    def _edit(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.alpha * self.direction

    def _record(self, slots: np.ndarray, x: torch.Tensor, new: torch.Tensor) -> None:
        nx, nn_ = x.norm(dim=-1), new.norm(dim=-1)
        upd = float((self.alpha * self.direction).norm())
        self.diagnostics.add(
            slots,
            rel_update=torch.full_like(nx, upd) / nx.clamp_min(1e-12),
            rho=torch.full_like(nx, upd) / nx.clamp_min(1e-12),
            cos_before=(x @ self._unit) / nx.clamp_min(1e-12),
            cos_after=(new @ self._unit) / nn_.clamp_min(1e-12),
            norm_before=nx,
            norm_after=nn_,
            edited=torch.ones_like(nx, dtype=torch.float64),
        )
        self.diagnostics.add_forward(slots, torch.ones(nx.shape[0], dtype=torch.bool))


class SlotRouter:
    """Apply each of several interventions to its own rows of a batch; other rows pass through.

    ``routes``: (first slot, number of slots, intervention). Rows are chosen by their env
    slot (``info.batch_slots``); an intervention sees only its rows, with slots renumbered
    from 0, so its diagnostics are per trial of its own batch.
    """

    def __init__(self, routes: Sequence[tuple[int, int, Intervention]]):
        self.routes = [(int(a), int(n), fn) for a, n, fn in routes]

    def __call__(self, hidden: torch.Tensor, info: ForwardInfo) -> torch.Tensor:
        slots = np.asarray(info.batch_slots) if info.batch_slots is not None else np.arange(hidden.shape[0])
        out = hidden
        for start, n, fn in self.routes:
            rows = np.flatnonzero((slots >= start) & (slots < start + n))
            if rows.size == 0:
                continue
            idx = devices.to_device(torch.from_numpy(rows), devices.device_of(hidden))
            sub = hidden.index_select(0, idx)
            new = fn(sub, replace(info, batch_slots=slots[rows] - start))
            if new is sub:
                continue  # identity (e.g. alpha = 1): leave the rows untouched
            if out is hidden:
                out = hidden.clone()
            out[idx] = new.to(hidden.dtype)
        return out


class GatedIntervention:
    """An intervention switched on per env slot: rows whose slot's gate is on get ``inner``'s edit, the others pass
    through untouched (the hidden state object itself when no row is on, so those forwards are bit-identical to an
    unhooked one).

    ``on``: bool [slots] (slots of its own batch, as :class:`SlotRouter` renumbers them; a slot past its end is off),
    set by its caller before each forward: the trial worker sets it from the online phase of each row
    (:class:`eventsae.events.online_phase.OnlinePhaseDetector`) and counts in ``steps_on`` [slots] the env steps
    each slot's gate was on while its trial ran. The gate is read when a forward runs: a policy acting from an action
    chunk (a flow VLA) runs its forward only when a chunk starts, so a chunk computed while the gate was on is
    executed to its end, and one computed while it was off is not edited. ``diagnostics`` are the inner edit's
    (recorded for the rows it edited only).
    """

    def __init__(self, inner: Intervention, n_slots: int = 0):
        self.inner = inner
        self.on = np.zeros(int(n_slots), bool)  # [slots]
        self.steps_on = np.zeros(int(n_slots), np.int64)  # [slots]
        self.diagnostics: Diagnostics = getattr(inner, "diagnostics", None) or Diagnostics()

    def set_gate(self, slots: np.ndarray, on: np.ndarray, running: np.ndarray | None = None) -> None:
        """Gate slots ``slots`` [n] to ``on`` (bool [n]); the slots among them whose trial is ``running`` (bool [n],
        default all) count one step on where on."""
        slots, on = np.asarray(slots, np.int64), np.asarray(on, bool)
        need = int(slots.max()) + 1 if slots.size else 0
        if need > self.on.size:
            self.on = np.concatenate([self.on, np.zeros(need - self.on.size, bool)])
            self.steps_on = np.concatenate([self.steps_on, np.zeros(need - self.steps_on.size, np.int64)])
        self.on[slots] = on
        counted = on if running is None else on & np.asarray(running, bool)
        np.add.at(self.steps_on, slots[counted], 1)

    def __call__(self, hidden: torch.Tensor, info: ForwardInfo) -> torch.Tensor:
        slots = np.asarray(info.batch_slots) if info.batch_slots is not None else np.arange(hidden.shape[0])
        on = np.zeros(slots.shape, bool)
        inside = slots < self.on.size
        on[inside] = self.on[slots[inside]]
        if not on.any():
            return hidden
        if on.all():
            return self.inner(hidden, info)
        rows = np.flatnonzero(on)
        idx = devices.to_device(torch.from_numpy(rows), devices.device_of(hidden))
        sub = hidden.index_select(0, idx)
        sub_info = replace(info, batch_slots=slots[rows],
                           row_steps=None if info.row_steps is None else np.asarray(info.row_steps)[rows])
        new = self.inner(sub, sub_info)
        if new is sub:
            return hidden
        out = hidden.clone()
        out[idx] = new.to(hidden.dtype)
        return out


INJECT_ALIGNS = ("phase", "progress")


@dataclass(frozen=True)
class InjectionSource:
    """Another task's recorded activations at one site, per phase bin: what an :class:`InjectEdit` writes in.

    ``vectors`` float32 [n_bins + 1, n_tok, d]: the mean hidden state of the source task's recorded rows of the token
    set in each bin, per position within the token set (row ``n_bins``: over every bin, for a row whose bin is not
    known); ``counts`` [n_bins + 1] the recorded rows behind each. ``align``: ``phase`` (bin = the online
    phase detector's phase index, :data:`eventsae.events.vlm.PHASES`; the trial worker sets each row's phase) or
    ``progress`` (bin b of ``n_bins`` equal parts of the time-normalised step: a source step t of an episode of T
    steps is at t / T, a target row at env step t at t / ``horizon``, the target task's median recorded length, past
    1 in the last bin). ``task``: the source task; ``target``: the task it is written into.
    """

    vectors: np.ndarray
    counts: np.ndarray
    align: str
    horizon: int
    task: str
    target: str
    site: str
    token_kind: str | None

    @property
    def n_bins(self) -> int:
        return int(self.vectors.shape[0]) - 1

    def bins(self, steps: np.ndarray | None = None, phases: np.ndarray | None = None) -> np.ndarray:
        """int64 [B]: each row's bin from its env step (``progress``) or its phase index (``phase``; -1: unknown,
        the all-bins row)."""
        if self.align == "progress":
            u = np.asarray(steps, np.float64) / max(int(self.horizon), 1)
            return np.minimum((u * self.n_bins).astype(np.int64), self.n_bins - 1)
        ph = np.asarray(phases if phases is not None else np.full(np.shape(np.asarray(steps)), -1), np.int64)
        return np.where((ph >= 0) & (ph < self.n_bins), ph, self.n_bins)


def write_injection_source(folder: Path, source: InjectionSource) -> Path:
    """Write ``source`` as ``<folder>/<task>__<target>__<hash>.npz`` (the hash of its content, so a source recorded
    again differently is a new condition) and return the path."""
    buf = io.BytesIO()
    np.savez(buf, vectors=source.vectors.astype(np.float32), counts=source.counts.astype(np.int64),
             align=np.array(source.align), horizon=np.array(int(source.horizon)), task=np.array(source.task),
             target=np.array(source.target), site=np.array(source.site), token_kind=np.array(source.token_kind or ""))
    data = buf.getvalue()
    digest = hashlib.sha1(data).hexdigest()[:10]
    path = Path(folder) / f"{source.task}__{source.target}__{digest}.npz"
    if not path.exists():
        from eventsae.io import atomic_write_bytes

        atomic_write_bytes(path, data)
    return path


@functools.lru_cache(maxsize=64)
def load_injection_source(path: str) -> InjectionSource:
    """The :class:`InjectionSource` in ``path`` (cached per path: the stem's hash names its content)."""
    if not Path(path).exists():
        raise InterventionError(f"injection source {path} is missing: plan the inject experiment again")
    with np.load(path) as f:
        return InjectionSource(vectors=f["vectors"].astype(np.float32), counts=f["counts"], align=str(f["align"]),
                               horizon=int(f["horizon"]), task=str(f["task"]), target=str(f["target"]),
                               site=str(f["site"]), token_kind=str(f["token_kind"]) or None)


class InjectEdit(_Base):
    """Cross-task activation injection from an :class:`InjectionSource` (see the module docstring).

    ``features`` empty ("all" mode): each edited token's hidden state becomes the source's vector of the row's bin
    (per token position of the set; a token set of another length than the source's gets the mean over the
    source's positions). ``features`` S ("features" mode): x' = x + (Enc(v)_S - Enc(x)_S) W_dec[S], v the source's
    vector: the codes of S are those of the source task's state, everything else (the other codes, the SAE error
    term) the row's own. A row's bin: from its env step (``progress``) or from the phase its caller last set for its
    slot (:meth:`set_phases`; ``phase``; a slot never set: the all-bins vector).
    """

    _tensors = ("_vec", "_idx", "_W")

    def __init__(self, sae, source: InjectionSource, features: Sequence[int] = (), token_kind: str | None = None):
        super().__init__(token_kind)
        self.source = source
        self.sae = self.sae_here = sae
        self._vec = torch.as_tensor(source.vectors, dtype=torch.float32)  # [n_bins + 1, n_tok, d]
        if sae is not None and int(sae.d_in) != int(self._vec.shape[-1]):
            raise InterventionError(f"injection source has width {self._vec.shape[-1]}, the SAE d_in={sae.d_in}")
        if features and sae is None:
            raise InterventionError("a features-mode injection needs the site's SAE")
        self.features = check_features(sae, features) if features else []
        self._idx = torch.tensor(self.features, dtype=torch.long)
        self._W = sae.W_dec.detach()[self._idx].float() if self.features and sae is not None else None  # [|S|, d]
        self.phases = np.full(0, -1, np.int64)  # [slots] phase index last set per slot (-1 unknown)
        self._rows: np.ndarray = np.zeros(0, np.int64)

    def set_phases(self, slots: np.ndarray, phases: np.ndarray) -> None:
        """Slots ``slots`` [n] (of its own batch) are in phases ``phases`` [n] (indices into the labeller's PHASES)."""
        slots = np.asarray(slots, np.int64)
        need = int(slots.max()) + 1 if slots.size else 0
        if need > self.phases.size:
            self.phases = np.concatenate([self.phases, np.full(need - self.phases.size, -1, np.int64)])
        self.phases[slots] = np.asarray(phases, np.int64)

    def __call__(self, hidden: torch.Tensor, info: ForwardInfo) -> torch.Tensor:
        slots = np.asarray(info.batch_slots) if info.batch_slots is not None else np.arange(hidden.shape[0])
        steps = np.array([info.step_of_row(i) for i in range(hidden.shape[0])], np.int64)
        ph = np.full(slots.shape, -1, np.int64)
        inside = slots < self.phases.size
        ph[inside] = self.phases[slots[inside]]
        self._rows = self.source.bins(steps, ph)
        return super().__call__(hidden, info)

    def _edit(self, x: torch.Tensor) -> torch.Tensor:  # x [B, S', d]
        src = self._vec[devices.to_device(torch.from_numpy(self._rows), self._vec.device)]  # [B, n_tok, d]
        if src.shape[1] != x.shape[1]:
            src = src.mean(dim=1, keepdim=True)
        src = src.expand(x.shape[0], x.shape[1], x.shape[2])
        if not self.features:
            return src.clone()
        enc = self.sae_here.encode
        dz = enc(src)[..., self._idx].float() - enc(x)[..., self._idx].float()  # [B, S', |S|]
        return x + dz @ cast(torch.Tensor, self._W)


def build_intervention(spec: InterventionSpec, sae, policy=None) -> _Base:
    """The hook of ``spec`` on ``sae`` (checked against ``policy``'s site when given); InterventionError for a
    feature out of range, a duplicate feature or an SAE that does not fit the site."""
    if policy is not None:
        validate_for_policy(sae, policy, spec.site)
    if spec.mode == "reconstruction":
        return Reconstruction(sae, spec.token_kind)
    if spec.mode == "latent":
        return LatentEdit(sae, spec.features, spec.alpha, spec.token_kind)
    if spec.mode == "steer":
        return DecoderSteering(sae, spec.features[0], spec.alpha, spec.token_kind)
    if spec.mode == "steer_random":  # a seeded mode: the spec has its seed
        return DecoderSteering.random_control(sae, spec.features[0], spec.alpha, cast(int, spec.seed), spec.token_kind)
    if spec.mode == "redirect":
        return RedirectedEdit(sae, spec.features, spec.alpha, cast(int, spec.seed), spec.token_kind)
    if spec.mode == "inject":
        src = load_injection_source(str(spec.source))
        if src.site != spec.site:
            raise InterventionError(f"injection source {spec.source} was recorded at {src.site!r}, not {spec.site!r}")
        return InjectEdit(sae, src, spec.features, spec.token_kind)
    raise InterventionError(f"unknown edit mode {spec.mode!r}")


__all__ = ["InterventionSpec", "EditMode", "SEEDED_MODES", "build_intervention", "InjectEdit", "InjectionSource",
           "INJECT_ALIGNS", "write_injection_source", "load_injection_source",
           "SlotRouter", "GatedIntervention", "InterventionError", "Diagnostics", "Reconstruction", "IdentityEdit", "LatentEdit", "RedirectedEdit", "DecoderSteering",
           "joint_dropout", "random_unit", "sample_active_features", "validate_for_policy", "check_features", "check_alpha",
           "check_token_kind"]
