"""A built-in policy with a known circuit: an event-locked plant and an inert decoy (kind ``planted-flow``).

Open it with ``--policy planted:flow-vla`` (any stage that opens a policy, through
:func:`eventsae.policies.resolve.open_policy`), options after ``?``::

    planted:flow-vla                                 the plant active in the grasp window
    planted:flow-vla?phase=always                    the phase-independent variant (the negative check)
    planted:flow-vla?amplitude=0.4&layer=2&seed=1    any :class:`PlantConfig` field, ``key=value`` joined by ``&``

or from Python with :func:`open_planted` (``plant_spec`` writes the spec string). The base is a
flow-VLA checkpoint (a built-in name or a folder of kind ``flow``); ``policy.save(folder)`` writes a
self-contained checkpoint of kind ``planted-flow`` that :func:`eventsae.policies.base.load_policy` opens.

The construction, at layer L (``layer``, default 3) of the action expert, on every action token of
every denoising step; x [B, H, d] is the expert's residual stream (d = 64), obs the observation rows:

* **site** ``expert.blocks.<L>.hook_resid_post``. Block L is wrapped (:class:`PlantSite`); its output is
  ``y = block(x) + a g(obs) m(obs) u + b h(obs) v``, so the site's hooks (recording, SAE edits) see both.
* **plant** ``u``: a fixed unit vector in the site's quiet subspace: ``r = randn(d)`` from
  ``torch.Generator().manual_seed(25_000 + 2 seed)``, projected onto the d/2 lowest-variance principal
  directions of the unplanted site's outputs over the calibration batch (below), normalised
  (:func:`quiet_directions`). There the base policy's own component c_u = x.u is nearly constant (on
  flow-vla: mean 0.07 a, std 0.007 a), so the plant is the only thing that moves along u;
  ``a = amplitude * reference_norm``, reference_norm the mean norm of those unplanted outputs.
* **phase** ``g(obs)`` [B], from the observation alone: 1 when the gripper is open (opening >=
  ``open_min``) and the end effector is within ``radius`` metres of the object (the approach-to-grasp
  window, ending when the gripper has closed), else 0 (and 0 for tasks outside ``tasks``, when given). With
  ``window="closing"``, g = 1 while the gripper's opening lies strictly between ``closing_low`` and ``closing_high``
  (it closes or opens there), in every task and wherever the object is: the plant is then on at the gripper-change
  events of every task, the events every task of the phase suite has (docs/results.md, "The plant's window against
  the suite-level score").
  Its strength ``m(obs)`` is uniform in [1 - jitter, 1 + jitter] (default jitter 0.5), drawn per chunk
  from a hash of the observation (:func:`plant_level`): no feature of the state predicts it, so an SAE
  cannot fold the plant into the features that mark the window (without it, a 512-feature SAE's best
  match to u had cos 0.61; with it 0.92). With ``phase="always"``, g = ``always_level`` at every step: the same mean code mass as the window
  plant when always_level is the window's share of the steps (0.19 on flow-vla pick-place rollouts); its m is
  drawn once per episode (from the task and goal), so that this twin has no time course for an event-aligned
  score to find.
* **decoy** ``v``: a second seeded vector (seed 25_001 + 2 seed), projected the same way and
  orthogonalised against u, with coefficient ``b h(obs)``, ``b = decoy_amplitude * reference_norm``.
  ``decoy="episode"`` (default): ``h = 1 + decoy_jitter (2 r - 1)``, r in [0, 1) the CRC-32 of the task name and
  the goal position (constant within an episode, so h is too): present at every step, large (the site's
  highest-mass direction), different from episode to episode so that an SAE's decoder bias cannot absorb it, and
  with no time course at all, so that nothing event-aligned can be read from it. ``decoy="distance"`` (the first
  construction): ``h = clip(|ee - obj| / decoy_scale, 0.25, 2)``, which moves exactly where the events are (the
  approach to the object) and so scores high in the event-aligned ranking by magnitude alone.
* **reader**, at the next module's input (block L+1, or the expert's final norm when L is the last
  block; :class:`PlantReader`). It reads p = x.u - c_u and q = x.v - c_v, where c_u, c_v [B, H] are
  the unplanted block output's own components along u and v (passed from the site to the reader, a
  skip connection of two numbers per token), and feeds the next module ``x - p u - q v + k s w`` with
  ``k = clip((deficit - read_low) / (read_high - read_low), 0, 1)`` (defaults 0.25, 0.5) and
  ``deficit = (a g(obs) m(obs) - p) / a_ref``. Unedited, p = a g m and q = b h: k = 0 and the next
  module gets exactly the base policy's residual, so the planted policy acts as the base one. With the
  plant's component removed at the site (as an SAE zero-out of its feature does) p = 0, deficit = g m
  >= 1 - jitter and k = 1 in the window: there only, w pushes the gripper output to open and the grasp
  never closes. Removing half the plant already gives k >= 0.5 (for m >= 1); edits that move x.u by
  less than a/4 do not push.
  The decoy's component is projected out whatever it is, so editing it changes nothing downstream.
* **push** ``w`` [d]: a unit vector towards "open", minus the mean gradient of the expert's gripper output (action
  dimension 3, positive closes) with respect to the reader's input, with the gradients of the three
  arm outputs projected out, over the calibration batch at the last denoising step; ``s = push *
  reference_norm`` (the default 1 saturates the gripper at -1 on every window row of the calibration
  batch; the arm outputs move too, by 0.09 on average there); ``a_ref`` = a (window) or ``a
  always_level`` (always, so that removal pushes as hard).
* **calibration batch**: the observations of two scripted-expert pick-place-v3 episodes (variations
  EVAL_VARIATIONS[0:2], seeds 0, 1; deterministic), run through the unplanted policy. It is computed
  when the policy is opened from a flow checkpoint (about 2 s, memoised per process) and stored in a
  saved planted checkpoint (``reference_norm`` in config.json, u, v, w in its weights).

Honesty limits. The reader is hand-built, not learned: it compares the plant's coefficient with the
phase it should have, which it computes from the observation itself, so the phase information does not
reach the action through the plant alone; what the plant's removal does is fixed by construction (push
the gripper open in the window), and only an edit along u (or one whose decoder row has a component
along u) reaches the reader. The reader also removes the plant and decoy exactly because the site passes
it the unplanted components c_u, c_v; no edit at the site touches that skip, so it carries nothing
about the edit. The window also fires in other tasks where the expert closes its gripper near the
object (push-v3: 16% of steps); ``tasks`` restricts it. Only the flow VLA is supported.
"""

from __future__ import annotations

import functools
import json
import zlib
from pathlib import Path
from typing import Literal, Sequence, cast

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from safetensors.torch import load_file
from tokenizers import Tokenizer
from torch import nn

from eventsae.policies.base import PolicyError, register_policy, resolve_policy_path
from eventsae.policies.builtin.common import StateScaler, encode_instructions
from eventsae.policies.builtin.flow_vla import FlowVLA, FlowVLAConfig

PLANT_SEED_BASE = 25_000
GRIPPER = 3  # action dimension of the gripper (positive closes)
CALIBRATION_TASK = "pick-place-v3"
CALIBRATION_EPISODES = 2


class PlantConfig(BaseModel):
    """The plant, decoy and reader of a planted policy (see the module docstring for each symbol)."""

    model_config = ConfigDict(extra="forbid")

    layer: int = Field(default=3, ge=0, description="expert block L of the site expert.blocks.<L>.hook_resid_post")
    phase: Literal["window", "always"] = "window"
    amplitude: float = Field(default=1.0, ge=0, description="a / reference_norm")
    always_level: float = Field(default=0.5, gt=0, le=1, description="g of the phase='always' variant")
    window: Literal["approach", "closing"] = Field(default="approach", description=(
        "the phase g marks: 'approach' (gripper open within radius of the object, ending when it closes) or 'closing' "
        "(the gripper's opening inside closing_band: while it closes or opens, in every task, wherever the object is)"))
    closing_low: float = Field(default=0.5, ge=0, lt=1, description=(
        "window='closing': opening > closing_low (holding the pick-place puck reads 0.44-0.47)"))
    closing_high: float = Field(default=0.98, gt=0, le=1, description="window='closing': opening < closing_high (open: 1)")
    radius: float = Field(default=0.10, gt=0, description="window: |ee - obj| <= radius (m)")
    open_min: float = Field(default=0.8, ge=0, le=1, description="window: gripper opening >= open_min")
    tasks: list[str] | None = Field(default=None, description="tasks whose observations can be in the window (None: all)")
    decoy_amplitude: float = Field(default=2.0, ge=0, description="b / reference_norm")
    decoy: Literal["episode", "distance"] = Field(default="episode", description="the decoy's level h (module docstring)")
    decoy_jitter: float = Field(default=0.75, ge=0, lt=1, description="episode decoy: h in [1 - decoy_jitter, 1 + decoy_jitter]")
    decoy_scale: float = Field(default=0.10, gt=0, description="distance decoy: h = clip(|ee - obj| / decoy_scale, 0.25, 2)")
    push: float = Field(default=1.0, ge=0, description="s / reference_norm, the reader's push along w")
    jitter: float = Field(default=0.5, ge=0, lt=1, description="plant strength m in [1 - jitter, 1 + jitter], per chunk")
    read_low: float = Field(default=0.25, ge=0, lt=1, description="deficit where the reader's push starts")
    read_high: float = Field(default=0.5, gt=0, le=1, description="deficit where the push is full")
    seed: int = Field(default=0, ge=0, description="seed of u and v")
    reference_norm: float | None = Field(default=None, gt=0, description="set by calibration")

    @model_validator(mode="after")
    def _read_range(self) -> "PlantConfig":
        if self.read_high <= self.read_low:
            raise ValueError(f"read_high ({self.read_high}) must exceed read_low ({self.read_low})")
        if self.closing_high <= self.closing_low:
            raise ValueError(f"closing_high ({self.closing_high}) must exceed closing_low ({self.closing_low})")
        return self


class PlantedFlowVLAConfig(FlowVLAConfig):
    """A flow VLA's architecture plus its plant."""

    kind: Literal["planted-flow"] = "planted-flow"  # type: ignore[assignment]
    plant: PlantConfig = Field(default_factory=PlantConfig)


def plant_directions(d: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The plant u [d] and decoy v [d]: seeded unit vectors, v orthogonal to u."""
    u = torch.randn(d, generator=torch.Generator().manual_seed(PLANT_SEED_BASE + 2 * seed))
    v = torch.randn(d, generator=torch.Generator().manual_seed(PLANT_SEED_BASE + 2 * seed + 1))
    u = u / u.norm()
    v = v - (v @ u) * u
    return u, v / v.norm()


def quiet_directions(hidden: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """u, v [d]: :func:`plant_directions` projected onto the d/2 lowest-variance principal directions of
    ``hidden`` [n, d] (the unplanted site's outputs), v orthogonalised against u; unit vectors."""
    d = hidden.shape[1]
    _, vecs = torch.linalg.eigh(torch.cov(hidden.double().T))
    q = vecs[:, : d // 2].float()  # [d, d/2], ascending variance
    r_u, r_v = plant_directions(d, seed)
    u = q @ (q.T @ r_u)
    u = u / u.norm()
    v = q @ (q.T @ r_v)
    v = v - (v @ u) * u
    return u, v / v.norm()


def phase_indicator(obs, plant: PlantConfig) -> np.ndarray:
    """g(obs) float32 [B]: the window (1/0: ``window`` 'approach' or 'closing'), or ``always_level`` everywhere for
    phase='always'."""
    n = len(obs.instruction)
    if plant.phase == "always":
        return np.full(n, plant.always_level, np.float32)
    opening = np.asarray(obs.gripper, np.float32)
    if plant.window == "closing":
        g = (opening > plant.closing_low) & (opening < plant.closing_high)
    else:
        dist = np.linalg.norm(np.asarray(obs.ee_pos, np.float32) - np.asarray(obs.obj_pos, np.float32), axis=1)
        g = (dist <= plant.radius) & (opening >= plant.open_min)
    if plant.tasks is not None and obs.task not in plant.tasks:
        g[:] = False
    return g.astype(np.float32)


def _goal_hash(obs, salt: int) -> np.ndarray:
    """r float32 [B] in [0, 1): the CRC-32 of the task name, ``salt`` and the row's goal position, over 2^32 (constant
    within an episode: the goal does not move)."""
    goal = np.ascontiguousarray(np.asarray(obs.goal_pos, np.float32))
    key = zlib.crc32(f"{obs.task}:{salt}".encode())
    return np.array([zlib.crc32(row.tobytes(), key) / 2.0**32 for row in goal], np.float32)


def plant_level(obs, plant: PlantConfig) -> np.ndarray:
    """g(obs) m(obs) float32 [B]: the phase indicator times the plant's strength m (1 unless ``jitter``).

    m = 1 + jitter (2 r - 1). In the window, r is the CRC-32 of the row's end-effector position (float32 bytes)
    over 2^32: a deterministic function of the observation that no feature of the state predicts, new at every
    chunk. With ``phase="always"`` r comes from the task and goal (:func:`_goal_hash`), so m is drawn once per
    episode and the phase-independent plant has no time course at all.
    """
    g = phase_indicator(obs, plant)
    if plant.jitter == 0:
        return g
    if plant.phase == "always":
        r = _goal_hash(obs, salt=1)
    else:
        ee = np.ascontiguousarray(np.asarray(obs.ee_pos, np.float32))
        r = np.array([zlib.crc32(row.tobytes()) / 2.0**32 for row in ee], np.float32)
    return (g * (1.0 + plant.jitter * (2.0 * r - 1.0))).astype(np.float32)


def decoy_level(obs, plant: PlantConfig) -> np.ndarray:
    """h(obs) float32 [B]: ``1 + decoy_jitter (2 r - 1)``, r from the task and goal position (``decoy="episode"``), or
    ``clip(|ee - obj| / decoy_scale, 0.25, 2)`` (``decoy="distance"``)."""
    if plant.decoy == "distance":
        dist = np.linalg.norm(np.asarray(obs.ee_pos, np.float32) - np.asarray(obs.obj_pos, np.float32), axis=1)
        return np.clip(dist / plant.decoy_scale, 0.25, 2.0).astype(np.float32)
    return (1.0 + plant.decoy_jitter * (2.0 * _goal_hash(obs, salt=0) - 1.0)).astype(np.float32)


class _PlantState:
    """What one expert forward shares between the site and the reader (set per chunk by the policy)."""

    def __init__(self) -> None:
        self.active = True  # False: the unplanted base (calibration)
        self.g: torch.Tensor | None = None  # [B] phase indicator times the plant's strength, g m
        self.h: torch.Tensor | None = None  # [B] decoy level
        self.c_u: torch.Tensor | None = None  # [B, H] unplanted block output . u
        self.c_v: torch.Tensor | None = None  # [B, H] unplanted block output . v
        self.reader_input: torch.Tensor | None = None  # kept for the calibration gradient
        self.keep_reader_input = False


class PlantSite(nn.Module):
    """Block L of the expert with the plant and decoy added to its output: [B, H, d] -> [B, H, d]."""

    plant_u: torch.Tensor  # [d] buffers
    plant_v: torch.Tensor

    def __init__(self, wrapped: nn.Module, d: int, state: _PlantState):
        super().__init__()
        self.wrapped = wrapped
        self.register_buffer("plant_u", torch.zeros(d))
        self.register_buffer("plant_v", torch.zeros(d))
        self.amplitude = 0.0  # a
        self.decoy_amplitude = 0.0  # b
        self._state = state

    @property
    def mlp(self) -> nn.Module:  # so that the hook_mlp_out site of this block still resolves
        return cast(nn.Module, self.wrapped.mlp)

    def forward(self, hidden_states: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        out = self.wrapped(hidden_states, *args, **kwargs)
        st = self._state
        if not st.active:
            return out
        if st.g is None or st.h is None or st.g.shape[0] != out.shape[0]:
            raise PolicyError("the planted expert ran without its phase indicator (run it through act/sample_chunks)")
        st.c_u, st.c_v = out @ self.plant_u, out @ self.plant_v
        g, h = st.g.to(out.dtype)[:, None, None], st.h.to(out.dtype)[:, None, None]
        return out + self.amplitude * g * self.plant_u + self.decoy_amplitude * h * self.plant_v


class PlantReader(nn.Module):
    """The module after the site, reading the plant at its input x [B, H, d] (see the module docstring)."""

    plant_w: torch.Tensor  # [d] buffer

    def __init__(self, wrapped: nn.Module, d: int, site: PlantSite, state: _PlantState):
        super().__init__()
        self.wrapped = wrapped
        self.register_buffer("plant_w", torch.zeros(d))
        self.push = 0.0  # s
        self.reference = 1.0  # a_ref
        self.read_low, self.read_high = 0.25, 0.5  # the deficits where the push starts and where it is full
        self._site = (site,)  # a tuple: not registered twice as a submodule
        self._state = state

    @property
    def mlp(self) -> nn.Module:
        return cast(nn.Module, self.wrapped.mlp)

    def forward(self, hidden_states: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        st, site = self._state, self._site[0]
        x = hidden_states
        if st.active:
            if st.c_u is None or st.c_v is None or st.g is None or st.c_u.shape != x.shape[:2]:
                raise PolicyError("the plant's reader ran without its site's forward")
            u, v = site.plant_u, site.plant_v
            p, q = x @ u - st.c_u, x @ v - st.c_v  # [B, H]
            deficit = (site.amplitude * st.g.to(x.dtype)[:, None] - p) / self.reference  # [B, H]: 0 unedited
            k = ((deficit - self.read_low) / (self.read_high - self.read_low)).clamp(0.0, 1.0)
            x = x - p[..., None] * u - q[..., None] * v + (k * self.push)[..., None] * self.plant_w
            st.c_u = st.c_v = None
        if st.keep_reader_input:
            st.reader_input = x
        return self.wrapped(x, *args, **kwargs)


@register_policy("planted-flow", config=PlantedFlowVLAConfig)
class PlantedFlowVLA(FlowVLA):
    """A flow VLA with a plant, a decoy and a reader in its action expert (see the module docstring)."""

    streams = ("backbone", "expert")
    config: PlantedFlowVLAConfig

    def __init__(self, config: PlantedFlowVLAConfig, tokenizer, scaler, instructions):
        super().__init__(config, tokenizer, scaler, instructions)
        plant = config.plant
        n = config.n_layers
        if plant.layer >= n:
            raise PolicyError(f"plant layer {plant.layer} out of range: the expert has blocks 0..{n - 1}")
        d = config.flow.expert_d_model
        expert = self.paligemma_with_expert.gemma_expert
        self._plant_state = _PlantState()
        site = PlantSite(expert.layers[plant.layer], d, self._plant_state)
        expert.layers[plant.layer] = site
        if plant.layer + 1 < n:
            expert.layers[plant.layer + 1] = PlantReader(expert.layers[plant.layer + 1], d, site, self._plant_state)
        else:
            expert.norm = PlantReader(expert.norm, d, site, self._plant_state)  # pyright: ignore[reportAttributeAccessIssue]
        u, v = plant_directions(d, plant.seed)
        site.plant_u.copy_(u)
        site.plant_v.copy_(v)
        self._apply_scales()

    # --- the plant's parts, for the study and the tests ---
    @property
    def plant(self) -> PlantConfig:
        return self.config.plant

    @property
    def plant_site(self) -> str:
        """The hook site the plant and decoy are added at: ``expert.blocks.<L>.hook_resid_post``."""
        return f"expert.blocks.{self.plant.layer}.hook_resid_post"

    def _site_module(self) -> PlantSite:
        module = self.paligemma_with_expert.gemma_expert.layers[self.plant.layer]
        assert isinstance(module, PlantSite)
        return module

    def _reader_module(self) -> PlantReader:
        expert = self.paligemma_with_expert.gemma_expert
        module = expert.layers[self.plant.layer + 1] if self.plant.layer + 1 < self.config.n_layers else expert.norm
        assert isinstance(module, PlantReader)
        return module

    @property
    def plant_direction(self) -> torch.Tensor:
        """u [d]."""
        return self._site_module().plant_u.detach().clone()

    @property
    def decoy_direction(self) -> torch.Tensor:
        """v [d]."""
        return self._site_module().plant_v.detach().clone()

    @property
    def push_direction(self) -> torch.Tensor:
        """w [d] (zeros before calibration)."""
        return self._reader_module().plant_w.detach().clone()

    @property
    def plant_amplitude(self) -> float:
        """a, in the site's raw units (the plant's coefficient in the window)."""
        return self._site_module().amplitude

    @property
    def decoy_amplitude(self) -> float:
        """b, in the site's raw units."""
        return self._site_module().decoy_amplitude

    def phase(self, obs) -> np.ndarray:
        """g(obs) float32 [B]."""
        return phase_indicator(obs, self.plant)

    def _apply_scales(self) -> None:
        p, ref = self.plant, self.plant.reference_norm
        site, reader = self._site_module(), self._reader_module()
        scale = 0.0 if ref is None else float(ref)
        site.amplitude = p.amplitude * scale
        site.decoy_amplitude = p.decoy_amplitude * scale
        reader.push = p.push * scale
        level = p.always_level if p.phase == "always" else 1.0
        reader.reference = max(site.amplitude * level, 1e-12)
        reader.read_low, reader.read_high = p.read_low, p.read_high

    def _check_calibrated(self) -> None:
        if self.plant.reference_norm is None or not bool(self._reader_module().plant_w.abs().sum() > 0):
            raise PolicyError("this planted policy is not calibrated (open it with open_planted or planted:<base>)")

    # --- acting ---
    @torch.inference_mode()
    def sample_chunks(self, obs, slots: np.ndarray) -> np.ndarray:
        """As FlowVLA's, with g(obs) and h(obs) of the rows set for the expert's forward passes."""
        st = self._plant_state
        if st.active:
            self._check_calibrated()
            st.g = torch.from_numpy(plant_level(obs, self.plant))
            st.h = torch.from_numpy(decoy_level(obs, self.plant))
        try:
            return super().sample_chunks(obs, slots)
        finally:
            st.g = st.h = st.c_u = st.c_v = None

    def imitation_loss(self, batch, train, generator) -> torch.Tensor:
        raise PolicyError("a planted policy is built from a trained flow VLA, not trained itself")

    # --- calibration ---
    def calibrate(self, obs) -> None:
        """Set reference_norm and w from calibration observations ``obs`` (rows of one task), unplanted."""
        d = self.config.flow.expert_d_model
        st = self._plant_state
        hidden: list[torch.Tensor] = []
        site = self._site_module()

        def record_norm(_mod, _inp, out):
            hidden.append(out.detach().reshape(-1, out.shape[-1]).float())

        st.active = False
        handle = site.register_forward_hook(record_norm)
        try:
            slots = np.arange(len(obs.instruction))
            self.reset(len(slots))
            chunks = self.sample_chunks(obs, slots)  # [B, H, A]
            handle.remove()
            x = torch.cat(hidden)  # [n, d] unplanted site outputs
            ref = float(x.norm(dim=1).mean())
            u, v = quiet_directions(x, self.plant.seed)
            w = self._push_direction(obs, torch.from_numpy(chunks))
        finally:
            handle.remove()
            st.active = True
            st.keep_reader_input = False
            st.reader_input = None
        if w.shape != (d,):
            raise PolicyError(f"calibration gave a push direction of shape {tuple(w.shape)}")
        self._set_calibration(ref, u, v, w)

    def _set_calibration(self, ref: float, u: torch.Tensor, v: torch.Tensor, w: torch.Tensor) -> None:
        self.config.plant.reference_norm = ref
        site = self._site_module()
        site.plant_u.copy_(u)
        site.plant_v.copy_(v)
        self._reader_module().plant_w.copy_(w)
        self._apply_scales()

    def _push_direction(self, obs, chunks: torch.Tensor) -> torch.Tensor:
        """w [d]: minus the gripper output's mean gradient at the reader's input, arm gradients projected out."""
        c = self.config
        st = self._plant_state
        B, H = chunks.shape[:2]
        with torch.no_grad():
            images = torch.from_numpy(np.ascontiguousarray(obs.image))
            text = encode_instructions(self.tokenizer, list(obs.instruction), c.text_len)
            state = self.state_tensor(obs)
            cache = self.prefix_cache(self.embed_prefix(images, text, state))
        t_last = 1.0 / c.flow.denoise_steps
        eps = torch.randn(chunks.shape, generator=torch.Generator().manual_seed(PLANT_SEED_BASE))
        x_t = t_last * eps + (1 - t_last) * chunks
        st.keep_reader_input = True
        with torch.enable_grad():
            self._info["expert"] = self._expert_info(obs, B, H)
            try:
                out = self.expert_output(x_t, torch.full((B,), t_last), cache, state)  # [B, H, A]
            finally:
                self._info.pop("expert", None)
            x_in = st.reader_input
            assert x_in is not None
            grads = [torch.autograd.grad(out[..., j].sum(), x_in, retain_graph=True)[0].reshape(-1, x_in.shape[-1]).mean(0)
                     for j in range(out.shape[-1])]
        arm = torch.stack([g for j, g in enumerate(grads) if j != GRIPPER])  # [A-1, d]
        q, _ = torch.linalg.qr(arm.T)  # [d, A-1] orthonormal basis of the arm gradients
        grip = grads[GRIPPER] - q @ (q.T @ grads[GRIPPER])
        return (-grip / grip.norm().clamp_min(1e-12)).detach().float()  # minus: towards open

    def _expert_info(self, obs, B: int, H: int):
        from eventsae.sites import ForwardInfo, row_steps

        P = self.prefix_len
        return ForwardInfo("expert", int(obs.step), 0, np.array(["action"] * H), np.arange(H), np.arange(B),
                           denoise_step=self.config.flow.denoise_steps - 1, token_positions=np.arange(P, P + H),
                           predicts_action=np.ones(H, dtype=bool), row_steps=row_steps(obs))


def calibration_observations(image_size: int = 64):
    """The observations of the scripted-expert pick-place episodes of the calibration batch (module docstring)."""
    from eventsae.envs.base import Observation
    from eventsae.envs.metaworld import MetaWorldBatchEnv
    from eventsae.envs.suites import EVAL_VARIATIONS

    steps: list[Observation] = []
    with MetaWorldBatchEnv(CALIBRATION_TASK, CALIBRATION_EPISODES, image_size=image_size) as env:
        obs = env.reset([EVAL_VARIATIONS[i] for i in range(CALIBRATION_EPISODES)], list(range(CALIBRATION_EPISODES)))
        while True:
            steps.append(obs)
            if obs.success.all() or obs.step >= env.max_steps - 1:
                break
            obs = env.step(env.expert_actions())
    return _stack_observations(steps)


def _stack_observations(steps: Sequence) -> object:
    """One Observation whose rows are all rows of ``steps`` (of one task)."""
    from dataclasses import fields, replace

    first = steps[0]
    arrays = {f.name: np.concatenate([getattr(o, f.name) for o in steps]) for f in fields(first)
              if isinstance(getattr(first, f.name), np.ndarray)}
    return replace(first, **arrays, instruction=[s for o in steps for s in o.instruction], step=0)


# --- opening ---

def plant_spec(base: str = "flow-vla", **options) -> str:
    """The ``--policy`` value of a planted policy: ``plant_spec(phase="always")`` -> ``planted:flow-vla?phase=always``."""
    PlantConfig(**options)  # validates the options
    if not options:
        return f"planted:{base}"
    return f"planted:{base}?" + "&".join(f"{k}={_spec_value(v)}" for k, v in options.items())


def _spec_value(value) -> str:
    return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def parse_target(target: str) -> tuple[str, PlantConfig]:
    """``"flow-vla?phase=always"`` -> ("flow-vla", PlantConfig(phase="always")); PolicyError on a bad option."""
    base, _, query = target.partition("?")
    options: dict[str, object] = {}
    for item in filter(None, query.split("&")):
        key, sep, value = item.partition("=")
        if not sep or key not in PlantConfig.model_fields:
            raise PolicyError(f"planted:{target}: bad option {item!r}; options are key=value with key in "
                              f"{', '.join(PlantConfig.model_fields)}")
        options[key] = value.split(",") if key == "tasks" else value
    try:
        return base, PlantConfig.model_validate(options)
    except ValidationError as exc:
        raise PolicyError(f"planted:{target}: {exc}") from exc


def open_planted(base: str | Path = "flow-vla", plant: PlantConfig | None = None, **options) -> PlantedFlowVLA:
    """A calibrated planted policy on the flow-VLA checkpoint ``base`` (built-in name or folder)."""
    plant = plant if plant is not None else PlantConfig(**options)
    folder = resolve_policy_path(base).resolve()
    meta = json.loads((folder / "config.json").read_text())
    if meta.get("policy", {}).get("kind") != "flow":
        raise PolicyError(f"{folder}: a planted policy needs a flow-VLA checkpoint (kind 'flow'), "
                          f"got kind {meta.get('policy', {}).get('kind')!r}")
    base_cfg = FlowVLAConfig(**meta["policy"])
    name = f"{base_cfg.name or folder.name}+plant" + ("-always" if plant.phase == "always" else "")
    cfg = PlantedFlowVLAConfig(**{**base_cfg.model_dump(), "kind": "planted-flow", "name": name,
                                  "plant": plant.model_dump()})
    policy = PlantedFlowVLA(cfg, Tokenizer.from_file(str(folder / "tokenizer.json")),
                            StateScaler.from_dict(meta["state_scaler"]), meta.get("instructions", []))
    base_state = load_file(str(folder / "model.safetensors"))
    own = policy.state_dict()
    plant_keys = {k for k in own if k.rsplit(".", 1)[-1] in ("plant_u", "plant_v", "plant_w")}
    state = {k: own[k] for k in plant_keys}
    for k in own:
        if k not in plant_keys:
            src = k.replace(".wrapped.", ".")
            if src not in base_state:
                raise PolicyError(f"{folder}: the base checkpoint has no tensor {src!r}")
            state[k] = base_state[src]
    policy.load_state_dict(state)
    policy.eval()
    if plant.reference_norm is None:
        policy._set_calibration(*_calibration(str(folder), (folder / "model.safetensors").stat().st_mtime_ns,
                                              plant.layer, plant.seed))
    return policy


@functools.lru_cache(maxsize=8)
def _calibration(folder: str, _mtime: int, layer: int, seed: int) -> tuple[float, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(reference_norm, u, v, w) of the base checkpoint in ``folder`` for a plant at ``layer`` (memoised)."""
    base = open_planted(folder, PlantConfig(layer=layer, seed=seed, reference_norm=1.0))
    base.calibrate(calibration_observations(base.config.image_size))
    assert base.plant.reference_norm is not None
    return base.plant.reference_norm, base.plant_direction, base.decoy_direction, base.push_direction


def load(target: str) -> PlantedFlowVLA:
    """The ``planted:`` family of :func:`eventsae.policies.resolve.open_policy`: ``<base>[?key=value&...]``."""
    base, plant = parse_target(target)
    return open_planted(base, plant)


PLANT_FEATURE, DECOY_FEATURE = 0, 1


def oracle_sae(policy: PlantedFlowVLA):
    """A two-feature BatchTopKSAE (jumprelu) at the plant's site whose features are the plant and the decoy.

    Feature 0 (PLANT_FEATURE) encodes z = x.u where x.u exceeds half the plant's least coefficient
    (a (1 - jitter) / 2; times always_level for phase='always'), decoder row u; feature 1 (DECOY_FEATURE)
    z = x.v where x.v exceeds half the decoy's least coefficient, decoder row v. Zeroing a feature with
    :class:`eventsae.interventions.LatentEdit` removes that direction where it fires: what an SAE that
    learned the plant exactly would do. A reference for the study's learned SAEs and the tests' edit.
    """
    from eventsae.sae.model import BatchTopKSAE

    policy._check_calibrated()
    u, v = policy.plant_direction, policy.decoy_direction
    sae = BatchTopKSAE(u.shape[0], 2, 1, metadata={"site": policy.plant_site})
    with torch.no_grad():
        sae.W_enc.copy_(torch.stack([u, v], dim=1))
        sae.W_dec.copy_(torch.stack([u, v]))
        p = policy.plant
        least = (p.always_level if p.phase == "always" else 1.0) * (1.0 - p.jitter)  # least g m where the plant is on
        least_decoy = 0.25 if p.decoy == "distance" else 1.0 - p.decoy_jitter
        sae.threshold.copy_(torch.tensor([policy.plant_amplitude * least / 2, policy.decoy_amplitude * least_decoy / 2]))
    return sae


CONDITIONS = ("baseline", "plant_removed", "decoy_removed")
LIFT = 0.02  # m: an episode "grasped" when the object rose this far above its start


def removal_check(policy: PlantedFlowVLA, task: str = CALIBRATION_TASK, episodes: int = 10, *, batch_size: int = 10,
                  env_factory=None) -> dict[str, dict[str, float]]:
    """Closed-loop success and grasp rates of ``policy`` unedited, with the plant zeroed and with the decoy zeroed.

    The zero-outs are :class:`~eventsae.interventions.LatentEdit` (alpha 0) of :func:`oracle_sae`'s features
    through :func:`eventsae.sites.patch`, on the held-out episodes of ``evaluate_policy`` (task index 0).
    Returns ``{condition: {"episodes", "sr", "grasped"}}``; grasped: the object rose LIFT above its start.
    """
    from eventsae.envs.base import meta_world_env_factory
    from eventsae.envs.suites import EVAL_VARIATIONS
    from eventsae.interventions import LatentEdit
    from eventsae.policies.evaluate import eval_seeds
    from eventsae.rollout_loop import run_episodes
    from eventsae.sites import patch

    factory = env_factory or meta_world_env_factory(policy.config.image_size)
    sae = oracle_sae(policy)
    edits = {"baseline": None, "plant_removed": LatentEdit(sae, [PLANT_FEATURE], 0.0),
             "decoy_removed": LatentEdit(sae, [DECOY_FEATURE], 0.0)}
    seeds = eval_seeds(0, episodes)
    variations = [EVAL_VARIATIONS[i % len(EVAL_VARIATIONS)] for i in range(episodes)]
    out: dict[str, dict[str, float]] = {}
    for name, edit in edits.items():
        success, grasped = [], []
        for b0 in range(0, episodes, batch_size):
            vs, ss = variations[b0:b0 + batch_size], seeds[b0:b0 + batch_size]
            env = factory(task, len(vs))
            start = np.full(len(vs), np.nan)
            top = np.full(len(vs), -np.inf)

            def on_step(obs, _actions, active, _states, _success, start=start, top=top):
                z = np.asarray(obs.obj_pos)[:, 2]
                first = np.isnan(start[active])
                start[active[first]] = z[first]
                top[active] = np.maximum(top[active], z)

            try:
                if edit is None:
                    results = run_episodes(env, policy, vs, ss, on_step=on_step)
                else:
                    with patch(policy, policy.plant_site, edit):
                        results = run_episodes(env, policy, vs, ss, on_step=on_step)
            finally:
                env.close()
            success += [r.success for r in results]
            grasped += list(top - start >= LIFT)
        out[name] = {"episodes": episodes, "sr": float(np.mean(success)), "grasped": float(np.mean(grasped))}
    return out


def main(argv: Sequence[str] | None = None) -> None:
    """Print :func:`removal_check` as JSON: ``python -c "from eventsae.policies.planted import main; main()" --episodes 20``
    (options ``--spec planted:flow-vla``, ``--task pick-place-v3``)."""
    import argparse

    from eventsae.policies.resolve import open_policy

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--spec", default="planted:flow-vla")
    ap.add_argument("--task", default=CALIBRATION_TASK)
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args(argv)
    policy = open_policy(args.spec)
    if not isinstance(policy, PlantedFlowVLA):
        raise SystemExit(f"{args.spec} is not a planted policy")
    print(json.dumps({"spec": args.spec, "task": args.task, **removal_check(policy, args.task, args.episodes)}, indent=1))


def matching_feature(sae, direction: torch.Tensor) -> tuple[int, float]:
    """(index, |cos|) of the SAE decoder row most aligned with ``direction`` [d] (e.g. u or v)."""
    cos = decoder_cos(sae, direction).abs()
    i = int(cos.argmax())
    return i, float(cos[i])


def decoder_cos(sae, direction: torch.Tensor) -> torch.Tensor:
    """float [d_sae]: the signed cosine of every SAE decoder row with ``direction`` [d]."""
    rows = sae.W_dec.detach().float()
    return (rows @ direction.float()) / rows.norm(dim=1).clamp_min(1e-12) / direction.float().norm()


def matching_features(sae, direction: torch.Tensor, alive: np.ndarray, min_cos: float) -> list[tuple[int, float]]:
    """[(index, cos)] of every alive SAE decoder row with cos >= ``min_cos`` to ``direction`` [d] (signed: rows that
    add the direction, as a feature marking the plant's presence does), best first.

    An SAE can tile one large direction with several features that fire together, each a part of it plus a
    component the others cancel (the plant at amplitude 1 on the flow VLA's standard-profile recording: three
    features of cos 0.48-0.63 on SAE seed 0, two on seed 1); these are the SAE's features for the direction."""
    cos = decoder_cos(sae, direction).numpy()
    keep = np.flatnonzero(np.asarray(alive, bool) & (cos >= min_cos))
    return [(int(i), float(cos[i])) for i in keep[np.argsort(-cos[keep], kind="stable")]]


def span_cos(sae, features: Sequence[int], direction: torch.Tensor) -> float:
    """|cos| between ``direction`` [d] and its projection on the span of the decoder rows ``features`` (1: the rows
    together hold all of it; 0 for no rows)."""
    if not len(features):
        return 0.0
    rows = sae.W_dec.detach().double()[list(features)]  # [n, d]
    q, _ = torch.linalg.qr(rows.T)
    d = direction.double() / direction.double().norm()
    return float((q.T @ d).norm())


__all__ = ["PlantConfig", "PlantedFlowVLA", "PlantedFlowVLAConfig", "PlantReader", "PlantSite", "calibration_observations",
           "decoy_level", "load", "removal_check", "CONDITIONS", "matching_feature", "matching_features", "span_cos", "open_planted", "oracle_sae", "PLANT_FEATURE", "DECOY_FEATURE", "parse_target", "phase_indicator", "plant_directions", "quiet_directions",
           "plant_spec"]

