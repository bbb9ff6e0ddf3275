"""Policy interface, configs and checkpoint files of the built-in VLAs.

A checkpoint is a folder::

    config.json        {"policy": PolicyConfig, "train": TrainConfig | null, "state_scaler": ..., "instructions": [...]}
    tokenizer.json     the instruction tokenizer (``tokenizers``)
    model.safetensors  weights
    metrics.json       measured success rates (written by ``eventsae policy eval``)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, Field
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer
from torch import nn

from eventsae.policies.common import StateScaler
from eventsae.rundir import atomic_write_bytes, atomic_write_json
from eventsae.sites import ForwardInfo, Site, SiteError

ASSETS = Path(__file__).resolve().parent.parent / "assets" / "policies"
STATE_INPUTS = {"proprio": 4, "obj_pos": 3, "goal_pos": 3}


class FlowConfig(BaseModel):
    expert_d_model: int = 64
    expert_d_ff: int = 128
    expert_heads: int = 4
    chunk_len: int = 8
    execute_steps: int = 4
    denoise_steps: int = 5
    # What the expert's head outputs: "velocity" (eps - a, as pi0) or "sample" (the clean chunk a;
    # the same flow, with velocity (x_t - a_hat) / t). "sample" trains to precise actions much faster.
    prediction: Literal["velocity", "sample"] = "velocity"
    # Also give the action expert the continuous state, projected and added to every action
    # token's input (as pi0 feeds its state token to the expert), besides the discretised state
    # tokens of the prefix. Without it the small expert reads goal and object positions only
    # through the prefix's KV cache, and not precisely enough for reaching and pushing.
    state_to_expert: bool = False


class PolicyConfig(BaseModel):
    """Architecture of a built-in VLA."""

    kind: Literal["token", "flow"]
    name: str = ""
    suite: str = "default"
    image_size: int = 64
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    n_kv_heads: int = 4
    head_dim: int = 32
    d_ff: int = 256
    text_len: int = 12
    action_dim: int = 4
    action_bins: int = 256
    state_bins: int = 256
    # How a discretised state token is embedded. "lookup": one learned row per bin of a shared
    # vocabulary (each bin learned on its own, so rarely visited bins stay imprecise);
    # "fourier": a learned linear map of Fourier features of the bin's centre value, so
    # neighbouring bins get neighbouring embeddings (flow VLA only).
    state_token_embedding: Literal["lookup", "fourier"] = "lookup"
    state_inputs: list[str] = Field(default_factory=lambda: ["proprio", "goal_pos"])
    flow: FlowConfig = Field(default_factory=FlowConfig)

    @property
    def state_dim(self) -> int:
        return sum(STATE_INPUTS[k] for k in self.state_inputs)


class PolicyError(RuntimeError):
    """A policy or checkpoint cannot be used as asked."""


def state_vector(obs, inputs: list[str]) -> np.ndarray:
    """Concatenate the observation fields named in ``inputs`` -> float32 [B, state_dim]."""
    parts = []
    for key in inputs:
        if key not in STATE_INPUTS:
            raise PolicyError(f"unknown state input {key!r}; valid: {sorted(STATE_INPUTS)}")
        parts.append(np.asarray(getattr(obs, key), np.float32).reshape(len(obs.instruction), -1))
    return np.concatenate(parts, axis=1)


class Policy(nn.Module):
    """Base of the built-in VLAs.

    ``act(obs, slots)`` maps an Observation batch (B rows) to actions float32 [B, action_dim];
    ``slots`` says which environment slot each row is (default 0..B-1) so per-episode
    state (action queues, noise generators) survives batches whose rows change.
    """

    kind: str = ""
    streams: tuple[str, ...] = ()

    def __init__(self, config: PolicyConfig, tokenizer: Tokenizer, scaler: StateScaler, instructions: list[str]):
        super().__init__()
        self.config = config
        self.tokenizer = tokenizer
        self.scaler = scaler
        self.instructions = list(instructions)
        self._info: dict[str, ForwardInfo] = {}

    # --- hook-site protocol (eventsae.sites.HookedPolicy) ---
    def layer_paths(self, stream: str) -> str:
        raise NotImplementedError

    def n_layers(self, stream: str) -> int:
        return self.config.n_layers

    def stream_dim(self, stream: str) -> int:
        raise NotImplementedError

    def sites(self) -> list[str]:
        return [f"{s}.blocks.{layer}.{hook}" for s in self.streams for layer in range(self.n_layers(s))
                for hook in ("hook_resid_post", "hook_mlp_out")]

    def site_module_path(self, site: str) -> str:
        parsed = Site.parse(site)
        if site not in self.sites():
            raise SiteError(f"policy {self.config.name or self.kind} has no site {site!r}; valid sites: {', '.join(self.sites())}")
        path = f"{self.layer_paths(parsed.stream)}.{parsed.layer}"
        return path + (".mlp" if parsed.hook == "hook_mlp_out" else "")

    def site_dim(self, site: str) -> int:
        return self.stream_dim(Site.parse(site).stream)

    def root_module(self) -> nn.Module:
        return self

    def forward_info(self, stream: str) -> ForwardInfo:
        if stream not in self._info:
            raise SiteError(f"no forward pass of stream {stream!r} is running")
        return self._info[stream]

    # --- acting ---
    def reset(self, n: int, seeds: list[int] | None = None) -> None:
        """Start new episodes in ``n`` slots (seeds make stochastic decoding reproducible)."""

    def act(self, obs, slots: np.ndarray | None = None) -> np.ndarray:
        raise NotImplementedError

    def state_tensor(self, obs) -> torch.Tensor:
        return torch.from_numpy(self.scaler(state_vector(obs, self.config.state_inputs)))

    # --- files ---
    def save(self, folder: Path, train_config: dict | None = None) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(folder / "config.json", {
            "policy": self.config.model_dump(), "train": train_config,
            "state_scaler": self.scaler.to_dict(), "instructions": self.instructions,
        })
        atomic_write_bytes(folder / "tokenizer.json", self.tokenizer.to_str().encode())
        tensors = {k: v.detach().contiguous().clone() for k, v in self.state_dict().items()}
        tmp = folder / ".model.safetensors.tmp"
        save_file(tensors, str(tmp))
        tmp.replace(folder / "model.safetensors")


def _policy_class(kind: str):
    if kind == "token":
        from eventsae.policies.token_vla import TokenVLA
        return TokenVLA
    if kind == "flow":
        from eventsae.policies.flow_vla import FlowVLA
        return FlowVLA
    raise PolicyError(f"unknown policy kind {kind!r}; valid: token, flow")


def build_policy(config: PolicyConfig, tokenizer: Tokenizer, scaler: StateScaler, instructions: list[str]) -> Policy:
    return _policy_class(config.kind)(config, tokenizer, scaler, instructions)


def builtin_policy_names() -> list[str]:
    if not ASSETS.exists():
        return []
    return sorted(p.name for p in ASSETS.iterdir() if (p / "model.safetensors").exists())


def resolve_policy_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if (p / "config.json").exists():
        return p
    if (ASSETS / str(name_or_path) / "config.json").exists():
        return ASSETS / str(name_or_path)
    raise PolicyError(
        f"unknown policy {str(name_or_path)!r}: not a checkpoint folder and not a built-in policy "
        f"(built-in: {', '.join(builtin_policy_names()) or 'none'})"
    )


def load_policy(name_or_path: str | Path) -> Policy:
    """Load a built-in policy by name (``token-vla``, ``flow-vla``) or a checkpoint folder."""
    folder = resolve_policy_path(name_or_path)
    try:
        meta = json.loads((folder / "config.json").read_text())
        config = PolicyConfig(**meta["policy"])
        tokenizer = Tokenizer.from_file(str(folder / "tokenizer.json"))
        scaler = StateScaler.from_dict(meta["state_scaler"])
    except (OSError, KeyError, ValueError) as exc:
        raise PolicyError(f"{folder}: unreadable policy checkpoint config ({exc})") from exc
    policy = build_policy(config, tokenizer, scaler, meta.get("instructions", []))
    try:
        state = load_file(str(folder / "model.safetensors"))
    except Exception as exc:  # safetensors raises its own error types
        raise PolicyError(f"{folder}/model.safetensors cannot be read ({exc})") from exc
    expected = policy.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if tuple(expected[k].shape) != tuple(state[k].shape))
    if missing or unexpected or wrong:
        detail = "; ".join(filter(None, [
            f"missing {missing[:5]}" if missing else "", f"unexpected {unexpected[:5]}" if unexpected else "",
            f"shape mismatch {[(k, tuple(state[k].shape), tuple(expected[k].shape)) for k in wrong[:5]]}" if wrong else "",
        ]))
        raise PolicyError(f"{folder}: weights do not match config.json ({detail})")
    policy.load_state_dict(state)
    policy.eval()
    return policy
