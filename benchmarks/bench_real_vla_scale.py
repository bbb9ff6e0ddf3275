"""Measured per-token costs behind docs/benchmarks.md's "real VLAs at scale" arithmetic.

(a) Recording: a tiny OpenVLA checkpoint acting on Meta-World-sized observations, with and without capture of one
site (rows captured per second, bytes per row); (b) an SAE training step (BatchTopK, Adam) at d = 4096 -> 32,768
on this machine's CPU, at a small batch (the time of a step grows linearly with the batch).

    python benchmarks/bench_real_vla_scale.py
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def recording(n_calls: int = 30, batch: int = 10) -> dict:
    from eventsae.envs.base import Observation
    from eventsae.policies.openvla import load_openvla, write_tiny_openvla
    from eventsae.sites import capture

    folder = write_tiny_openvla(Path(tempfile.mkdtemp()) / "tiny-openvla")
    pol = load_openvla(folder)
    rng = np.random.default_rng(0)
    obs = Observation(image=rng.integers(0, 255, (batch, 64, 64, 3), dtype=np.uint8),
                      proprio=np.zeros((batch, 4), np.float32), ee_pos=np.zeros((batch, 3), np.float32),
                      gripper=np.ones(batch, np.float32), obj_pos=np.zeros((batch, 3), np.float32),
                      goal_pos=np.zeros((batch, 3), np.float32), success=np.zeros(batch, bool), step=0,
                      instruction=["reach the goal"] * batch, task="reach-v3")
    rows = []
    site = "backbone.blocks.1.hook_resid_post"

    def sink(_s, h, _i):
        rows.append(h.to(torch.float16).numpy().reshape(-1, h.shape[-1]))

    pol.act(obs)
    t0 = time.perf_counter()
    for _ in range(n_calls):
        pol.act(obs)
    off = (time.perf_counter() - t0) / n_calls
    with capture(pol, [site], sink):
        t0 = time.perf_counter()
        for _ in range(n_calls):
            pol.act(obs)
        on = (time.perf_counter() - t0) / n_calls
    per_act = sum(r.shape[0] for r in rows) / n_calls / batch
    return {"act_s_capture_off": off, "act_s_capture_on": on, "batch": batch, "rows_per_env_step": per_act,
            "d": pol.d_model}


def sae_step(d: int = 4096, m: int = 32768, k: int = 64, batch: int = 256, steps: int = 3) -> dict:
    torch.manual_seed(0)
    W_enc = torch.nn.Parameter(torch.randn(d, m) / d ** 0.5)
    W_dec = torch.nn.Parameter(torch.randn(m, d) / m ** 0.5)
    b_enc, b_dec = torch.nn.Parameter(torch.zeros(m)), torch.nn.Parameter(torch.zeros(d))
    opt = torch.optim.Adam([W_enc, W_dec, b_enc, b_dec], lr=1e-4)
    x = torch.randn(batch, d)
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        pre = torch.relu((x - b_dec) @ W_enc + b_enc)
        top = pre.flatten().topk(k * batch)
        z = torch.zeros_like(pre).flatten().scatter(0, top.indices, top.values).view_as(pre)
        loss = ((z @ W_dec + b_dec - x) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return {"d": d, "m": m, "k": k, "batch": batch, "step_s": float(np.median(times[1:])),
            "threads": torch.get_num_threads()}


if __name__ == "__main__":
    torch.set_num_threads(2)
    print(json.dumps({"recording": recording(), "sae_step_cpu": sae_step()}, indent=2))
