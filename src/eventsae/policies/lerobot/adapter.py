"""LeRobot SmolVLA as an eventsae policy, through LeRobot's own policy class and pre/post-processors.

Sites and module paths (``model.vlm_with_expert`` = ``V``):

* ``backbone.blocks.<L>.hook_mlp_out`` -> ``V.vlm.model.text_model.layers.<L>.eventsae_mlp_out``;
* ``backbone.blocks.<L>.hook_resid_post`` -> ``V.vlm.model.text_model.layers.<L>.eventsae_resid_post``;
* ``expert.blocks.<L>...`` -> the same under ``V.lm_expert.layers.<L>``.

SmolVLA runs each decoder layer's parts by hand (``SmolVLMWithExpertModel.forward`` calls ``input_layernorm``,
the projections, ``o_proj``, ``post_attention_layernorm`` and ``mlp`` itself), so a layer module's forward never
runs and a hook on it would never fire. The residual stream after layer L is ``h_mid + mlp(norm(h_mid))`` with
``h_mid`` the input of ``post_attention_layernorm``. Two parameter-free :class:`ResidualTap` modules added to each
layer (outside the state dict) are called from hooks on those two leaf modules: the MLP tap with the MLP's output
``m``, then the residual tap with ``h_mid + m``; the MLP then returns ``tap(h_mid + m) - h_mid``. A hook on a tap
sees the MLP output / the residual stream, and a patch there replaces it. Without a patch the MLP's output is left
as it was, bit for bit. ``tests/policies/lerobot`` proves that the tap's
tensor is the next layer's input (and the final norm's, after the last layer).

The backbone's last layer is not a site: the prefix pass keeps only each layer's keys and values, so its output
never reaches the actions. ``ForwardInfo``: the backbone pass has the prefix's tokens (``image`` per camera,
``text`` for the tokenized task padded to the batch's longest, ``state``, then ``pad`` for the zero embeddings
SmolVLA appends up to ``prefix_length`` when that is longer), call 0, ``denoise_step`` -1; each
denoising step k of the expert has the chunk's ``action`` tokens with offsets r = 0..H-1 (``t_env = t_chunk + r``,
``t_chunk`` the env step the chunk was computed at), positions after the prefix, and ``denoise_step`` k.

Observation -> LeRobot batch, by the evaluation protocol of the observation's world
(:mod:`eventsae.policies.lerobot.protocol`): on LIBERO (LeRobot's ``LiberoEnv`` + ``LiberoProcessorStep``)
``observation.images.image`` gets the agent view and ``observation.images.image2`` the wrist view, both rendered at
256 px and flipped by 180 degrees, and ``observation.state`` the 8-d eef position + axis-angle + finger qpos; the env
gets the policy's 7 action dimensions as they are. On Meta-World (no LeRobot evaluation) every visual input gets the
env image, ``observation.state`` gets ``proprio`` zero-padded or cut to its width, and the env gets the first 4
action dimensions clipped to [-1, 1]. ``task`` is the instruction. The pre-processor then normalises and tokenizes
as in LeRobot; the post-processor un-normalises the chunk. Chunks are replanned per env slot after
``n_action_steps`` actions, with noise from per-episode generators. LeRobot's ``policy.reset()`` runs once per
episode (in :meth:`LeRobotPolicy.reset`), never between chunks, so what a policy keeps across an episode survives;
a pi0.5 with MEM observation memory is refused (LeRobot feeds it every env step of a batch sharing its episodes'
boundaries, which per-slot replanning does not).

pi0 / pi0.5 (``PI0Policy`` / ``PI05Policy``; ``model.paligemma_with_expert`` = ``W``):

* ``backbone.blocks.<L>...`` -> ``W.paligemma.model.language_model.layers.<L>.eventsae_mlp_out|eventsae_resid_post``
  (all but the last layer, as for SmolVLA); ``expert.blocks.<L>...`` -> the same under ``W.gemma_expert.model.layers``.
* At inference LeRobot runs the prefix and each denoising step through ``PiGemmaModel.forward`` (called as
  ``.forward``, so hooks on the model never fire), which calls each decoder layer as a module; the joint layer run
  by hand (``compute_layer_complete``) is the training path. A layer's MLP output reaches the residual stream as
  ``h_mid + mlp(norm(h_mid)) * gate`` (``_gated_residual``), with ``gate`` the second output of
  ``post_attention_layernorm``: None for pi0 and the PaliGemma model, the adaRMS gate of the pi0.5 expert. The taps
  (:func:`attach_gated_taps`) are fed from hooks on ``post_attention_layernorm`` (``h_mid`` and the gate) and
  ``mlp`` (``m``): the MLP tap sees ``m * gate`` (``m`` without a gate), the residual tap ``h_mid + m * gate``, the
  same operations as ``_gated_residual``, so bit for bit the layer's output. A patch on a tap replaces the layer's
  output through a hook on the layer module; without one nothing is replaced.
* ForwardInfo: the prefix has ``image`` tokens per camera then ``text`` (the tokenized prompt padded to
  ``tokenizer_max_length``; pi0.5's prompt holds the discretised state); the expert's suffix is pi0's ``state``
  token then the ``action`` tokens, or pi0.5's ``action`` tokens, with offsets and ``denoise_step`` as above.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence, cast

import numpy as np
import torch
from torch import nn

from eventsae.envs.libero_protocol import EvalProtocol, env_actions
from eventsae.policies.base import PolicyError
from eventsae.policies.lerobot.protocol import STATE_KEY, lerobot_inputs, lerobot_protocol
from eventsae.sites import HOOKS, ForwardInfo, SiteError, check_site, row_steps

TAP = "eventsae_resid_post"
MLP_TAP = "eventsae_mlp_out"
SMOLVLA_STREAMS = {"backbone": "model.vlm_with_expert.vlm.model.text_model",
                   "expert": "model.vlm_with_expert.lm_expert"}
PI_STREAMS = {"backbone": "model.paligemma_with_expert.paligemma.model.language_model",
              "expert": "model.paligemma_with_expert.gemma_expert.model"}
TYPES = ("smolvla", "pi0", "pi05")


class ResidualTap(nn.Identity):
    """Where a hand-run decoder layer's MLP output or residual stream passes as a module call (module docstring)."""


def attach_residual_taps(layers: nn.ModuleList) -> None:
    """Give each decoder layer two :class:`ResidualTap` s, ``eventsae_mlp_out`` and ``eventsae_resid_post``, fed by
    hooks on the leaf modules the model calls (``post_attention_layernorm``'s input and ``mlp``'s output).

    The MLP's output ``m`` goes through the MLP tap, then ``h_mid + m`` through the residual tap; the MLP returns
    what makes the layer's sum the residual tap's output. Untouched taps leave the output object as it was."""
    for layer in layers:
        if hasattr(layer, TAP):
            continue
        mlp_tap, resid_tap = ResidualTap(), ResidualTap()
        object.__setattr__(layer, "_eventsae_mid", None)
        layer.add_module(MLP_TAP, mlp_tap)
        layer.add_module(TAP, resid_tap)

        def keep_mid(_mod, args, _layer=layer):
            object.__setattr__(_layer, "_eventsae_mid", args[0])

        def through_taps(_mod, _args, out, _layer=layer, _mlp=mlp_tap, _resid=resid_tap):
            mid = _layer._eventsae_mid
            object.__setattr__(_layer, "_eventsae_mid", None)
            if mid is None:
                return None
            m = _mlp(out)
            resid = mid + m
            tapped = _resid(resid)
            if tapped is not resid:
                return tapped - mid
            return None if m is out else m

        cast(nn.Module, layer.post_attention_layernorm).register_forward_pre_hook(keep_mid)
        cast(nn.Module, layer.mlp).register_forward_hook(through_taps)


def attach_gated_taps(layers: nn.ModuleList) -> None:
    """Give each pi0/pi0.5 decoder layer the two :class:`ResidualTap` s, with the MLP's gated contribution.

    Hooks: ``post_attention_layernorm`` keeps its input ``h_mid`` and its gate (None without adaRMS); ``mlp`` runs
    the MLP tap on ``m * gate`` (``m``) and the residual tap on ``h_mid`` plus that; when a tap returned something
    else, a hook on the layer module returns ``h_mid + mlp_tap(...)`` through the residual tap as the layer's output.
    Untouched taps leave every output as it was (module docstring)."""
    for layer in layers:
        if hasattr(layer, TAP):
            continue
        mlp_tap, resid_tap = ResidualTap(), ResidualTap()
        object.__setattr__(layer, "_eventsae_mid", None)
        object.__setattr__(layer, "_eventsae_out", None)
        layer.add_module(MLP_TAP, mlp_tap)
        layer.add_module(TAP, resid_tap)

        def keep_mid(_mod, args, out, _layer=layer):
            object.__setattr__(_layer, "_eventsae_mid", (args[0], out[1]))

        def through_taps(_mod, _args, out, _layer=layer, _mlp=mlp_tap, _resid=resid_tap):
            kept = cast(Any, _layer.__dict__.get("_eventsae_mid"))
            object.__setattr__(_layer, "_eventsae_mid", None)
            if kept is None:
                return None
            mid, gate = kept
            contrib = out if gate is None else out * gate
            tapped_mlp = _mlp(contrib)
            resid = mid + tapped_mlp
            tapped = _resid(resid)
            if tapped is not resid or tapped_mlp is not contrib:
                object.__setattr__(_layer, "_eventsae_out", tapped)
            return None

        def replace_output(_mod, _args, out, _layer=layer):
            new = _layer._eventsae_out
            object.__setattr__(_layer, "_eventsae_out", None)
            return new

        cast(nn.Module, layer.post_attention_layernorm).register_forward_hook(keep_mid)
        cast(nn.Module, layer.mlp).register_forward_hook(through_taps)
        layer.register_forward_hook(replace_output)


class LeRobotPolicy:
    """A LeRobot SmolVLA, pi0 or pi0.5 policy with its processors, satisfying :class:`eventsae.protocols.PolicyLike`."""

    streams = ("backbone", "expert")

    def __init__(self, policy, preprocessor, postprocessor, *, name: str = "", env_action_dim: int = 4,
                 action_map: Sequence[int] | None = None):
        self.policy, self.pre, self.post = policy, preprocessor, postprocessor
        cfg = policy.config
        self.config_type = str(getattr(cfg, "type", type(cfg).__name__))
        if self.config_type not in TYPES:
            raise PolicyError(f"LeRobot policy type {self.config_type!r} is not supported by this adapter "
                              f"({', '.join(TYPES)})")
        self.name = name or f"lerobot-{self.config_type}"
        self.cfg = cfg
        self.paths = dict(SMOLVLA_STREAMS if self.config_type == "smolvla" else PI_STREAMS)
        root = self.root_module()
        self.layers: dict[str, nn.ModuleList] = {s: cast(nn.ModuleList, root.get_submodule(p + ".layers"))
                                                 for s, p in self.paths.items()}
        for layers in self.layers.values():
            (attach_residual_taps if self.config_type == "smolvla" else attach_gated_taps)(layers)
        self.dims = {s: int(cast(Any, layers[0]).mlp.down_proj.out_features) for s, layers in self.layers.items()}
        self.n_layers = {"backbone": len(self.layers["backbone"]) - 1, "expert": len(self.layers["expert"])}
        self.action_dim = int(cfg.output_features["action"].shape[0])
        amap = list(action_map) if action_map is not None else list(range(min(env_action_dim, self.action_dim)))
        if any(not 0 <= i < self.action_dim for i in amap):
            raise PolicyError(f"action_map {amap} must index the policy's {self.action_dim} action dimensions")
        self.action_map = amap
        self.action_map_override = None if action_map is None else list(action_map)
        self._protocols: dict[str, EvalProtocol] = {}
        self.visual_keys = [k for k, f in cfg.input_features.items() if str(getattr(f.type, "name", f.type)) == "VISUAL"]
        state = cfg.input_features.get(STATE_KEY)
        self.state_width = int(state.shape[0]) if state is not None else 0
        self.chunk = int(cfg.chunk_size)
        self.prefix_length = int(getattr(cfg, "prefix_length", -1) or -1)
        if getattr(cfg, "use_visual_memory", False) or getattr(cfg, "use_proprioceptive_memory", False):
            raise PolicyError(
                f"{self.name}: a pi0.5 with MEM observation memory (use_visual_memory / use_proprioceptive_memory) is "
                "not supported: LeRobot records one observation per env step for the whole batch, with every row "
                "sharing its episode's boundaries, and this adapter replans each env slot on its own")
        self.execute = int(cfg.n_action_steps)
        self._queues: dict[int, list[np.ndarray]] = {}
        self._gens: dict[int, torch.Generator] = {}
        self._info: dict[str, ForwardInfo] = {}
        self._pass: dict[str, Any] = {}
        model = policy.model
        if self.config_type == "smolvla":
            model.vlm_with_expert.vlm.model.connector.register_forward_hook(self._on_image)
        else:  # the prefix's length is the first backbone layer's input's
            self.layers["backbone"][0].register_forward_pre_hook(self._on_prefix)
        model.action_in_proj.register_forward_pre_hook(self._on_denoise_step)

    # --- hook sites ---
    def sites(self) -> list[str]:
        return [f"{s}.blocks.{layer}.{hook}" for s in self.streams for layer in range(self.n_layers[s]) for hook in HOOKS]

    def site_module_path(self, site: str) -> str:
        p = check_site(self, site)
        return f"{self.paths[p.stream]}.layers.{p.layer}." + (TAP if p.hook == "hook_resid_post" else MLP_TAP)

    def site_dim(self, site: str) -> int:
        return self.dims[check_site(self, site).stream]

    @property
    def action_horizon(self) -> int:
        """The actions of a chunk meant to run open-loop (LeRobot's ``n_action_steps``): what ``eventsae serve`` sends
        per request."""
        return self.execute

    def root_module(self) -> nn.Module:
        return self.policy

    def forward_info(self, stream: str) -> ForwardInfo:
        if stream == "backbone" and "backbone" not in self._info and self._pass:
            self._info["backbone"] = self._prefix_info()
        if stream not in self._info:
            raise SiteError(f"no forward pass of stream {stream!r} is running")
        return self._info[stream]

    # --- ForwardInfo from the passes LeRobot runs ---
    def _on_image(self, _mod, _args, out) -> None:
        if self._pass:
            extra = 2 if getattr(self.cfg, "add_image_special_tokens", False) else 0
            self._pass["image_tokens"].append(int(out.shape[1]) + extra)

    def _on_prefix(self, _mod, args) -> None:
        if self._pass and "backbone" not in self._info:
            n_img = int(args[0].shape[1]) - self._pass["text_len"]
            self._pass["image_tokens"] = [n_img // len(self.visual_keys)] * len(self.visual_keys)
            self._info["backbone"] = self._prefix_info()

    def _prefix_info(self) -> ForwardInfo:
        n_img, n_text = sum(self._pass["image_tokens"]), self._pass["text_len"]
        state = ["state"] if self.config_type == "smolvla" else []  # pi0: in the suffix; pi0.5: in the prompt
        n = n_img + n_text + len(state)
        # SmolVLA's prefix_length > 0: embed_prefix pads a shorter prefix with zero embeddings (masked out of attention)
        pad = max(0, self.prefix_length - n) if self.config_type == "smolvla" else 0
        kinds = np.array(["image"] * n_img + ["text"] * n_text + state + ["pad"] * pad)
        self._pass["prefix_len"] = len(kinds)
        return ForwardInfo("backbone", self._pass["step"], 0, kinds, np.full(len(kinds), -1), self._pass["slots"],
                           predicts_action=np.zeros(len(kinds), dtype=bool), row_steps=self._pass["row_steps"])

    def _on_denoise_step(self, _mod, _args) -> None:
        if not self._pass:
            return
        k = self._pass["denoise"] = self._pass.get("denoise", -1) + 1
        P = self._pass.get("prefix_len") or len(self._prefix_info().token_kinds)
        H = self.chunk
        n_state = 1 if self.config_type == "pi0" else 0  # pi0's expert reads the state as its first token
        kinds = np.array(["state"] * n_state + ["action"] * H)
        offsets = np.concatenate([np.full(n_state, -1), np.arange(H)])
        self._info["expert"] = ForwardInfo("expert", self._pass["step"], 0, kinds, offsets, self._pass["slots"],
                                           denoise_step=k, token_positions=np.arange(P, P + n_state + H),
                                           predicts_action=offsets >= 0, row_steps=self._pass["row_steps"])

    # --- evaluation protocol ---
    def eval_protocol(self, world: str) -> EvalProtocol:
        """How this policy is evaluated in ``world`` (:func:`~eventsae.policies.lerobot.protocol.lerobot_protocol`)."""
        if world not in self._protocols:
            self._protocols[world] = lerobot_protocol(
                world, policy_type=self.config_type, action_dim=self.action_dim, n_action_steps=self.execute,
                visual_keys=self.visual_keys, state_dim=self.state_width, name=self.name,
                action_map=self.action_map_override if world == "libero" else self.action_map)
        return self._protocols[world]

    def protocol_of(self, obs) -> EvalProtocol:
        """The protocol of the world ``obs``'s task belongs to."""
        from eventsae.envs.libero_suites import LIBERO_TASK_SUITE

        return self.eval_protocol("libero" if obs.task in LIBERO_TASK_SUITE else "metaworld")

    # --- acting ---
    def reset(self, n: int, seeds: Sequence[int] | None = None) -> None:
        """A new batch of ``n`` episodes: LeRobot's own reset (its queues and any state it keeps across an episode)
        once here, at the episode boundary, never between chunks; empty action queues and the noise generators."""
        self.policy.reset()
        self._queues = {i: [] for i in range(n)}
        seeds = list(range(n)) if seeds is None else list(seeds)
        self._gens = {i: torch.Generator().manual_seed(int(s) + 7919) for i, s in enumerate(seeds)}

    def batch(self, obs) -> dict:
        """The raw LeRobot batch of an Observation (before the pre-processor), by the protocol of its world."""
        try:
            images, state = lerobot_inputs(obs, self.protocol_of(obs), self.visual_keys, self.state_width)
        except ValueError as exc:
            raise PolicyError(str(exc)) from exc
        out: dict[str, Any] = {k: torch.from_numpy(v) for k, v in images.items()}
        if state is not None:
            out[STATE_KEY] = torch.from_numpy(state)
        out["task"] = [str(t) for t in obs.instruction]
        return out

    @torch.inference_mode()
    def sample_chunks(self, obs, slots: np.ndarray) -> np.ndarray:
        """One un-normalised action chunk per row, float32 [B, H, action_dim]."""
        batch = self.pre(self.batch(obs))
        tokens = batch.get("observation.language.tokens")
        from eventsae.devices import module_device

        # drawn on the host from the per-episode generators (the same noise on any device), then moved to the policy's
        noise = torch.stack([torch.randn((self.chunk, int(self.cfg.max_action_dim)),
                                         generator=self._gens.setdefault(int(s), torch.Generator().manual_seed(int(s) + 7919)))
                             for s in slots]).to(module_device(self.policy))
        self._pass = {"step": int(obs.step), "row_steps": row_steps(obs), "slots": slots, "image_tokens": [],
                      "text_len": int(tokens.shape[1]) if tokens is not None else 0}
        try:  # no reset here: LeRobot's policy is reset once per episode (reset), eventsae keeps the per-slot queues
            chunk = self.policy.predict_action_chunk(batch, noise=noise)
        finally:
            self._pass, self._info = {}, {}
        return np.asarray(self.post(chunk).float().cpu().numpy(), np.float32)

    def act(self, obs, slots: np.ndarray | None = None) -> np.ndarray:
        from eventsae.rollout_loop import take_rows

        B = len(obs.instruction)
        slots = np.arange(B) if slots is None else np.asarray(slots)
        need = [i for i, s in enumerate(slots) if not self._queues.get(int(s))]
        if need:
            chunks = self.sample_chunks(take_rows(obs, need), slots[need])
            for row, s in enumerate(slots[need]):
                self._queues[int(s)] = list(chunks[row][: self.execute])
        acts = np.stack([self._queues[int(s)].pop(0) for s in slots])
        return env_actions(acts, self.protocol_of(obs))


def load_lerobot(folder: str | Path, *, env_action_dim: int = 4, device: str | None = None) -> LeRobotPolicy:
    """A LeRobot checkpoint folder (``config.json`` with ``type``, ``model.safetensors``, ``policy_preprocessor.json``,
    ``policy_postprocessor.json``) through LeRobot's ``from_pretrained`` and ``make_pre_post_processors``; a folder
    with ``eventsae_tiny_pi.json`` is built under :func:`~eventsae.policies.lerobot.tiny_pi.tiny_pi_shim`.

    ``device``: ``cpu``, ``cuda`` or ``auto``; None: :func:`eventsae.devices.requested_device` (the stage's
    ``--device``, else CUDA when there is one). The model and LeRobot's device processor step both go there."""
    import json
    from contextlib import nullcontext

    from lerobot.policies.factory import get_policy_class, make_pre_post_processors  # pyright: ignore[reportMissingImports]

    from eventsae.devices import requested_device, resolve_device
    from eventsae.policies.lerobot.tiny_pi import read_shim, tiny_pi_shim

    folder = Path(folder)
    try:
        kind = json.loads((folder / "config.json").read_text())["type"]
    except (OSError, ValueError, KeyError) as exc:
        raise PolicyError(f"lerobot:{folder}: not a LeRobot checkpoint folder (config.json with a 'type': {exc})") from exc
    if kind not in TYPES:
        raise PolicyError(f"lerobot:{folder}: policy type {kind!r}; this adapter runs {', '.join(TYPES)}")
    device = resolve_device(device) if device is not None else requested_device()
    shim = read_shim(folder)  # a tiny pi0/pi05 checkpoint: built under the sizes it was written with
    with tiny_pi_shim(shim) if shim is not None else nullcontext():
        policy = get_policy_class(kind).from_pretrained(str(folder))
    policy.to(device).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(folder),
                                         preprocessor_overrides={"device_processor": {"device": device}})
    return LeRobotPolicy(policy, pre, post, name=folder.name, env_action_dim=env_action_dim)


__all__ = ["LeRobotPolicy", "MLP_TAP", "PI_STREAMS", "TAP", "TYPES", "ResidualTap", "SMOLVLA_STREAMS",
           "attach_gated_taps", "attach_residual_taps", "load_lerobot"]
