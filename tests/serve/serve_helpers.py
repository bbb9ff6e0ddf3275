"""Helpers of the `eventsae serve` tests: the client, observations as a client sends it, plain policy calls, SAEs.

``Client`` is openpi-client's ``WebsocketClientPolicy`` where openpi-client is installed, and the project's own
:class:`eventsae.serve.client.ServeClient` (the same calls) where it is not, so that the server's security and
governor tests run on a plain install; ``OPENPI`` says which.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from eventsae.sae import BatchTopKSAE, save_saelens
from eventsae.serve import BackgroundServer, ServeConfig
from eventsae.serve.client import ServeClient
from eventsae.sites import capture

try:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    Client = WebsocketClientPolicy
    OPENPI = True
except ImportError:  # a plain install: the project's own client
    Client = ServeClient
    OPENPI = False

SITE = "backbone.blocks.1.hook_resid_post"
PROMPT = "reach the red goal"


def obs_msg(k: int = 0, **extra) -> dict:
    """Observation number ``k`` as a client sends it (every state input of both built-ins), with ``extra`` keys."""
    rng = np.random.default_rng(k)
    msg = {"image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "prompt": PROMPT,
           "proprio": np.array([rng.uniform(-0.1, 0.1), rng.uniform(0.5, 0.7), 0.15, 1.0], np.float32),
           "obj_pos": np.array([0.0, 0.65, 0.02], np.float32),
           "goal_pos": np.array([rng.uniform(-0.1, 0.1), 0.85, 0.2], np.float32)}
    msg.update(extra)
    return msg


def as_observation(msg: dict):
    """The one-row Observation the server makes of ``msg`` (for calling the policy directly)."""
    from eventsae.serve.protocol import ObservationSpec, parse_observation

    return parse_observation(msg, ObservationSpec(64, ("proprio", "obj_pos", "goal_pos"), 4)).obs


def plain_chunk(policy, msg: dict, seed: int) -> np.ndarray:
    """The chunk a plain policy call gives for ``msg`` (the server's seed for it)."""
    from eventsae.serve.engine import action_horizon, policy_chunks

    return policy_chunks(policy, as_observation(msg), [seed], action_horizon(policy))[0]


def served_seed(episode_seed: int, t: int) -> int:
    return (episode_seed * 1_000_003 + t) % (2**62)


def hidden_at(policy, msg: dict, site: str = SITE) -> torch.Tensor:
    """The site's hidden state [S, d] at the first forward call for ``msg``."""
    seen = []
    with capture(policy, [site], lambda _s, h, _i: seen.append(h[0].clone())):
        plain_chunk(policy, msg, 0)
    return seen[0]


def aligned_sae(policy, msg: dict, gain: float, site: str = SITE, m: int = 64, seed: int = 0) -> BatchTopKSAE:
    """An SAE whose feature 0 reads and writes the direction of the last token's hidden state at ``site``: zeroing
    it moves a token x by gain * cos(x, d_0) ||x|| (so rho = gain on that token); the other features are random."""
    h = hidden_at(policy, msg, site)
    d = h.shape[-1]
    g = torch.Generator().manual_seed(seed)
    sae = BatchTopKSAE(d, m, 4, metadata={"site": site, "policy": "token-vla"})
    d0 = h[-1] / h[-1].norm()
    with torch.no_grad():
        W = torch.nn.functional.normalize(torch.randn(m, d, generator=g), dim=1)
        W[0] = d0
        sae.W_dec.copy_(W)
        sae.W_enc.copy_(W.T * 0.01)
        sae.W_enc[:, 0] = gain * d0
        sae.threshold.fill_(0.0)
    return sae


def saved_sae(sae: BatchTopKSAE, run: Path, site: str = SITE) -> Path:
    from eventsae.layout import RunLayout

    return save_saelens(sae, RunLayout(run).sae(site))


def config(tmp_path: Path, **over) -> ServeConfig:
    governor = over.pop("governor", {})
    return ServeConfig(run=tmp_path / "run", port=0, **over, governor=governor)


class Slow:
    """A policy that sleeps ``delay`` seconds in every act (and otherwise is ``inner``)."""

    def __init__(self, inner, delay: float):
        self.inner, self.delay = inner, delay

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def act(self, obs, slots=None):
        time.sleep(self.delay)
        return self.inner.act(obs, slots=slots)


def control_key(srv: BackgroundServer) -> str:
    assert srv.server is not None and srv.server.key_file is not None
    return srv.server.key_file.read_text().strip()


class Scripted:
    """A policy whose chunks the client writes into its observation, for tests of the governor: every action of
    row b is ``proprio[b, 0] + r * goal_pos[b, 0]`` (r the chunk step), the forward sleeps ``proprio[b, 1]`` seconds
    (a late answer) and raises when ``proprio[b, 2] > 0.5`` (a failing forward). ``config``, ``name`` and
    ``action_dim`` are ``inner``'s."""

    def __init__(self, inner, horizon: int = 1):
        self.config = inner.config
        self.name, self.action_dim = inner.name, inner.action_dim
        self.action_horizon = horizon
        self.forwards = 0

    def reset(self, B, seeds=None):
        pass

    def sample_chunks(self, obs, slots):
        self.forwards += 1
        p = np.asarray(obs.proprio, np.float64)
        if p[:, 1].max() > 0:
            time.sleep(float(p[:, 1].max()))
        if (p[:, 2] > 0.5).any():
            raise RuntimeError("scripted forward failure")
        r = np.arange(self.action_horizon, dtype=np.float64)
        vals = p[:, 0, None] + r[None] * np.asarray(obs.goal_pos, np.float64)[:, 0, None]  # [B, H]
        return np.repeat(vals[:, :, None], self.config.action_dim, axis=2).astype(np.float32)


def scripted_msg(value: float, *, delay: float = 0.0, fail: bool = False, ramp: float = 0.0, **extra) -> dict:
    """An observation asking :class:`Scripted` for actions ``value`` (+ r * ``ramp``), late or failing."""
    return obs_msg(0, proprio=np.array([value, delay, 1.0 if fail else 0.0, 1.0], np.float32),
                   goal_pos=np.array([ramp, 0.85, 0.2], np.float32), **extra)


class ChunkBroker:
    """Hands out one action per call from the chunk of its inner client's last answer, and asks the inner client
    for a new chunk once ``horizon`` actions are used (the way openpi's ``ActionChunkBroker`` consumes chunks): array
    fields are sliced at the current row, other fields (``t``, ``episode``, ...) passed as they are. ``reset()``
    resets the inner client and drops the chunk."""

    def __init__(self, inner, horizon: int):
        self.inner, self.horizon = inner, horizon
        self.chunk: dict | None = None
        self.row = 0

    def infer(self, obs: dict) -> dict:
        if self.chunk is None:
            self.chunk = self.inner.infer(obs)
            self.row = 0
        out = {k: v[self.row] if isinstance(v, np.ndarray) else v for k, v in self.chunk.items()}
        self.row += 1
        if self.row >= self.horizon:
            self.chunk = None
        return out

    def reset(self) -> None:
        self.inner.reset()
        self.chunk = None
        self.row = 0


try:
    from openpi_client.action_chunk_broker import ActionChunkBroker

    Broker = ActionChunkBroker
except ImportError:  # a plain install: the same consumption of chunks
    Broker = ChunkBroker
