"""Configuration of the flow VLA: the prefix backbone's shared fields plus the action expert's."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from eventsae.policies.base import PolicyConfig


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


class FlowVLAConfig(PolicyConfig):
    """Architecture of the flow VLA."""

    kind: Literal["flow"] = "flow"
    # How a discretised state token is embedded. "lookup": one learned row per bin of a shared
    # vocabulary (each bin learned on its own, so rarely visited bins stay imprecise);
    # "fourier": a learned linear map of Fourier features of the bin's centre value, so
    # neighbouring bins get neighbouring embeddings.
    state_token_embedding: Literal["lookup", "fourier"] = "lookup"
    flow: FlowConfig = Field(default_factory=FlowConfig)

    @property
    def action_chunk_len(self) -> int:
        return self.flow.chunk_len
