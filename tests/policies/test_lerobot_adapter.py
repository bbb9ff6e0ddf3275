"""The LeRobot adapter's own bookkeeping (episode resets, SmolVLA's padded prefix, MEM refusal) on a stand-in policy
object with LeRobot's module layout, so it runs without LeRobot (tests/policies/test_lerobot.py runs the real
classes in the LeRobot environment)."""

from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest
import torch
from torch import nn

from eventsae.policies.base import PolicyError
from eventsae.policies.lerobot.adapter import LeRobotPolicy
from eventsae.sites import capture

from .conftest import make_obs

D, DE, N_IMG, CHUNK, EXECUTE, DENOISE = 8, 6, 4, 4, 2, 2


def feature(kind: str, *shape: int):
    return SimpleNamespace(type=SimpleNamespace(name=kind), shape=shape)


class Layer(nn.Module):
    """A decoder layer run by hand, as SmolVLA runs its layers: only the leaf modules are called."""

    def __init__(self, d: int):
        super().__init__()
        self.post_attention_layernorm = nn.LayerNorm(d)
        self.mlp = nn.Sequential()
        self.mlp.add_module("up_proj", nn.Linear(d, 2 * d))
        self.mlp.add_module("act", nn.GELU())
        self.mlp.add_module("down_proj", nn.Linear(2 * d, d))

    def run(self, h: torch.Tensor) -> torch.Tensor:
        mid = h + 0.5 * torch.tanh(h)  # stands in for attention
        return mid + self.mlp(self.post_attention_layernorm(mid))


class StandInSmolVLA(nn.Module):
    """LeRobot's SmolVLA module paths (``model.vlm_with_expert.vlm.model.text_model.layers``, ``...connector``,
    ``...lm_expert.layers``, ``model.action_in_proj``), its prefix padding to ``prefix_length`` and a ``reset`` that
    counts its calls and clears what the policy keeps across an episode."""

    def __init__(self, prefix_length: int = -1, **extra):
        super().__init__()
        torch.manual_seed(0)
        self.config = SimpleNamespace(
            type="smolvla", chunk_size=CHUNK, n_action_steps=EXECUTE, max_action_dim=8, add_image_special_tokens=False,
            prefix_length=prefix_length, output_features={"action": feature("ACTION", 7)},
            input_features={"observation.images.image": feature("VISUAL", 3, 64, 64),
                            "observation.state": feature("STATE", 8)}, **extra)
        self.model: Any = nn.Module()
        vlm_with_expert: Any = nn.Module()
        vlm, inner = nn.Module(), cast(Any, nn.Module())
        inner.add_module("text_model", nn.Module())
        inner.text_model.add_module("layers", nn.ModuleList(Layer(D) for _ in range(3)))
        inner.add_module("connector", nn.Linear(3, D))
        vlm.add_module("model", inner)
        vlm_with_expert.add_module("vlm", vlm)
        expert = nn.Module()
        expert.add_module("layers", nn.ModuleList(Layer(DE) for _ in range(2)))
        vlm_with_expert.add_module("lm_expert", expert)
        self.model.add_module("vlm_with_expert", vlm_with_expert)
        self.model.add_module("action_in_proj", nn.Linear(8, DE))
        self.model.add_module("context", nn.Linear(D, DE))
        self.model.add_module("action_out_proj", nn.Linear(DE, 8))
        self.embed = nn.Embedding(64, D)
        self.state_proj = nn.Linear(8, D)
        self.resets = 0
        self.chunks_since_reset = 0

    def reset(self) -> None:
        self.resets += 1
        self.chunks_since_reset = 0

    def predict_action_chunk(self, batch: dict, *, noise: torch.Tensor) -> torch.Tensor:
        self.chunks_since_reset += 1
        vwe: Any = self.model.vlm_with_expert
        img = batch["observation.images.image"]  # [B, 3, 64, 64] -> N_IMG patch means
        patches = img.reshape(img.shape[0], 3, 2, 32, 2, 32).mean(dim=(3, 5)).flatten(2).transpose(1, 2)
        parts = [vwe.vlm.model.connector(patches), self.embed(batch["observation.language.tokens"]),
                 self.state_proj(batch["observation.state"])[:, None]]
        h = torch.cat(parts, dim=1)
        if h.shape[1] < self.config.prefix_length:  # embed_prefix's padding
            h = torch.cat([h, h.new_zeros(h.shape[0], self.config.prefix_length - h.shape[1], D)], dim=1)
        for layer in vwe.vlm.model.text_model.layers:
            h = layer.run(h)
        ctx = self.model.context(h.mean(dim=1, keepdim=True))
        x = noise
        for _ in range(DENOISE):
            e = self.model.action_in_proj(x) + ctx
            for layer in vwe.lm_expert.layers:
                e = layer.run(e)
            x = x - 0.1 * self.model.action_out_proj(e)
        return x[:, :, :7]


def pre(batch: dict) -> dict:
    words = [t.split() for t in batch["task"]]
    T = max(len(w) for w in words)
    ids = torch.zeros(len(words), T, dtype=torch.long)
    for i, w in enumerate(words):
        ids[i, : len(w)] = torch.tensor([sum(map(ord, x)) % 63 + 1 for x in w])
    return {**batch, "observation.language.tokens": ids}


def adapter(**config) -> tuple[LeRobotPolicy, StandInSmolVLA]:
    fake = StandInSmolVLA(**config)
    return LeRobotPolicy(fake, pre, lambda chunk: chunk, name="stand-in"), fake


def test_the_policy_is_reset_once_per_episode_not_before_every_chunk():
    pol, fake = adapter()
    pol.reset(2, seeds=[0, 1])
    assert fake.resets == 1
    chunks = []
    with capture(pol, ["expert.blocks.0.hook_resid_post"], lambda s, h, i: chunks.append((i.step, i.denoise_step))):
        for t in range(6):
            pol.act(make_obs(2, seed=t, step=t))
    assert chunks == [(t, k) for t in (0, 2, 4) for k in range(DENOISE)]  # three chunks were computed ...
    assert (fake.resets, fake.chunks_since_reset) == (1, 3)  # ... within one episode: its state kept between them
    pol.reset(2, seeds=[2, 3])  # the next episodes
    assert (fake.resets, fake.chunks_since_reset) == (2, 0)


def kinds_at(pol: LeRobotPolicy, obs) -> tuple[dict, dict]:
    got, shapes = {}, {}

    def sink(site, hidden, info):
        got.setdefault(info.stream, info)
        shapes.setdefault(info.stream, tuple(hidden.shape))

    pol.reset(len(obs.instruction))
    with capture(pol, ["backbone.blocks.0.hook_resid_post", "expert.blocks.1.hook_mlp_out"], sink):
        pol.act(obs)
    return got, shapes


@pytest.mark.parametrize("prefix_length", [-1, 0, 9, 24])
def test_smolvla_padded_prefix_is_counted_token_by_token(prefix_length):
    obs = make_obs(3)  # instructions of 3, 6 and 3 words: the text is padded to 6
    pol, _ = adapter(prefix_length=prefix_length)
    got, shapes = kinds_at(pol, obs)
    natural = N_IMG + 6 + 1
    P = max(natural, prefix_length)
    back = got["backbone"]
    assert shapes["backbone"] == (3, P, D) and len(back.token_kinds) == P
    assert list(back.token_kinds) == ["image"] * N_IMG + ["text"] * 6 + ["state"] + ["pad"] * (P - natural)
    assert list(back.action_offsets) == [-1] * P and not back.predicts_action.any()
    expert = got["expert"]
    assert shapes["expert"] == (3, CHUNK, DE) and list(expert.token_positions) == list(range(P, P + CHUNK))
    assert list(expert.token_kinds) == ["action"] * CHUNK and list(expert.action_offsets) == list(range(CHUNK))


def test_padded_prefix_is_recordable_by_token_set():
    pol, _ = adapter(prefix_length=24)
    got, _ = kinds_at(pol, make_obs(2))
    back = got["backbone"]
    assert int(back.kind_mask("pad").sum()) == 24 - (N_IMG + 6 + 1)
    assert int(back.kind_mask("text").sum()) == 6 and int(back.kind_mask("state").sum()) == 1
    from eventsae.store import TOKEN_SETS

    assert "pad" in TOKEN_SETS


@pytest.mark.parametrize("flag", ["use_visual_memory", "use_proprioceptive_memory"])
def test_mem_observation_memory_is_refused_naming_why(flag):
    with pytest.raises(PolicyError, match="MEM observation memory"):
        adapter(**{flag: True})
    pol, _ = adapter(**{flag: False})
    pol.reset(1)
    assert np.isfinite(pol.act(make_obs(1))).all()
