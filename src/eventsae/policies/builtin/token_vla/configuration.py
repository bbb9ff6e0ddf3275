"""Configuration of the token VLA."""

from __future__ import annotations

from typing import Literal

from eventsae.policies.base import PolicyConfig


class TokenVLAConfig(PolicyConfig):
    """Architecture of the token VLA: the shared :class:`PolicyConfig` fields (a Llama decoder of
    ``n_layers`` blocks, ``action_dim`` action tokens of ``action_bins`` bins each)."""

    kind: Literal["token"] = "token"
