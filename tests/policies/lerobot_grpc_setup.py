"""Run in the LeRobot 0.7 environment (scripts/lerobot_env.sh) by tests/policies/test_lerobot_async.py, whose own
environment (LeRobot 0.4.4's async client layered on it) cannot run LeRobot 0.7's policies: writes a tiny pi0 checkpoint
and, for RUN, an SAE at ``SITE`` whose feature 0 reads and writes the mean direction of the stand-in observation's
hidden states there (zeroing it moves each token x by 0.3 cos(x, d_0) ||x||); prints {"checkpoint", "sae"} as JSON.

Usage: python lerobot_grpc_setup.py OUT_DIR RUN_DIR
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lerobot_standin import SITE, ws_observation  # noqa: E402  # pyright: ignore[reportMissingImports]

from eventsae.layout import RunLayout  # noqa: E402
from eventsae.policies.lerobot.tiny_pi import write_tiny_pi  # noqa: E402
from eventsae.policies.resolve import open_policy  # noqa: E402
from eventsae.sae import BatchTopKSAE, save_saelens  # noqa: E402
from eventsae.serve.engine import action_horizon, policy_chunks  # noqa: E402
from eventsae.serve.protocol import observation_spec, parse_observation  # noqa: E402
from eventsae.sites import capture  # noqa: E402

GAIN = 0.3


def aligned_sae(hidden: torch.Tensor, m: int = 64, seed: int = 0) -> BatchTopKSAE:
    d = hidden.shape[-1]
    d0 = hidden.mean(0) / hidden.mean(0).norm()
    sae = BatchTopKSAE(d, m, 4, metadata={"site": SITE, "policy": "lerobot:pi0"})
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        W = torch.nn.functional.normalize(torch.randn(m, d, generator=g), dim=1)
        W[0] = d0
        sae.W_dec.copy_(W)
        sae.W_enc.copy_(W.T * 0.01)
        sae.W_enc[:, 0] = GAIN * d0
        sae.threshold.fill_(0.0)
    return sae


def main(out: Path, run: Path) -> dict:
    ckpt = write_tiny_pi(out / "tiny-pi0", "pi0", seed=3)
    policy = open_policy(f"lerobot:{ckpt}")
    obs = parse_observation(ws_observation(), observation_spec(policy)).obs
    seen: list[torch.Tensor] = []
    with capture(policy, [SITE], lambda _s, h, _i: seen.append(h[0].clone())):
        policy_chunks(policy, obs, [0], action_horizon(policy))
    sae = save_saelens(aligned_sae(seen[0].float()), RunLayout(run).sae(SITE))
    return {"checkpoint": str(ckpt), "sae": str(sae)}


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]), Path(sys.argv[2]))))
