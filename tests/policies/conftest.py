import numpy as np
import pytest

from eventsae.envs.base import Observation
from eventsae.policies.base import build_policy, policy_config
from eventsae.policies.builtin.common import StateScaler, build_instruction_tokenizer

INSTR = ["reach the goal", "push the puck to the goal", "open the drawer"]


def make_obs(B: int, seed: int = 0, step: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        image=rng.integers(0, 255, (B, 64, 64, 3), dtype=np.uint8),
        proprio=rng.random((B, 4), dtype=np.float32), ee_pos=rng.random((B, 3), dtype=np.float32),
        gripper=rng.random(B, dtype=np.float32), obj_pos=rng.random((B, 3), dtype=np.float32),
        goal_pos=rng.random((B, 3), dtype=np.float32), success=np.zeros(B, bool), step=step,
        instruction=[INSTR[i % 3] for i in range(B)], task="reach-v3",
    )


def tiny_policy(kind: str, seed: int = 0, **over):
    import torch

    torch.manual_seed(seed)
    inputs = ["proprio", "goal_pos"] if kind == "token" else ["proprio", "obj_pos", "goal_pos"]
    fields = dict(kind=kind, name=f"tiny-{kind}", d_model=32, n_layers=2, n_heads=2,
                  n_kv_heads=1 if kind == "flow" else 2, head_dim=16, d_ff=64, state_inputs=inputs)
    cfg = policy_config({**fields, **over})
    if kind == "flow":
        cfg.flow.expert_d_model = 16
        cfg.flow.expert_d_ff = 32
        cfg.flow.expert_heads = 2
    dim = cfg.state_dim
    pol = build_policy(cfg, build_instruction_tokenizer(INSTR), StateScaler(np.zeros(dim), np.ones(dim)), INSTR)
    pol.eval()
    return pol


@pytest.fixture
def obs4():
    return make_obs(4)


@pytest.fixture(name="make_obs")
def _make_obs_fixture():
    return make_obs


@pytest.fixture(name="tiny_policy")
def _tiny_policy_fixture():
    return tiny_policy
