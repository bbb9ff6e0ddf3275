"""Checkpoints resume: an interrupted run ends where an uninterrupted one with the same seed ends."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import eventsae
from eventsae.sae import SAETrainConfig, train_site

CFG = dict(d_sae=48, k=3, steps=60, batch_size=256, lr=5e-3, threads=1, checkpoint_every=10, log_every=3, seed=7)


def _weights(run: Path, site: str) -> dict[str, torch.Tensor]:
    return load_file(str(run / "sae" / site / "sae_weights.safetensors"))


@pytest.fixture
def two_runs(tmp_path, make_planted, make_store):
    x, _, _ = make_planted(4000, 16, 32, 3, seed=4, offset=0.2)
    runs = []
    for name in ("a", "b"):
        make_store(tmp_path / name, x, episode_len=250)
        runs.append(tmp_path / name)
    return runs


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_interrupted_run_resumes_to_the_uninterrupted_result(two_runs, site):
    full, cut = two_runs
    d_full = train_site(full, site, SAETrainConfig(**CFG))

    def stop(step, stats):
        if step == 25:  # after the step-20 checkpoint: steps 21..25 are redone
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_site(cut, site, SAETrainConfig(**CFG), callback=stop)
    assert not (cut / "sae" / site / "sae_weights.safetensors").exists()
    seen = []
    d_cut = train_site(cut, site, SAETrainConfig(**CFG), callback=lambda step, stats: seen.append(step))
    assert seen[0] == 21 and seen[-1] == 60
    _same(_weights(full, site), _weights(cut, site))
    for key in ("fve", "l0_inference", "alive_fraction", "dead_fraction", "threshold"):
        assert d_full[key] == d_cut[key], key
    assert (full / "sae" / site / "train_log.jsonl").read_text() == (cut / "sae" / site / "train_log.jsonl").read_text()


def test_killed_process_resumes_to_the_uninterrupted_result(two_runs, site):
    full, cut = two_runs
    train_site(full, site, SAETrainConfig(**CFG))
    script = textwrap.dedent(f"""
        import time
        from eventsae.sae import SAETrainConfig, train_site
        train_site({str(cut)!r}, {site!r}, SAETrainConfig(**{CFG!r}), callback=lambda step, stats: time.sleep(0.1))
    """)
    env = {**os.environ, "PYTHONPATH": str(Path(eventsae.__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env)
    ckpt = cut / "sae" / site / "checkpoint.pt"
    deadline = time.time() + 120
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert ckpt.exists(), "the child never wrote a checkpoint"
    assert not (cut / "sae" / site / "COMPLETE.json").exists()
    train_site(cut, site, SAETrainConfig(**CFG))
    _same(_weights(full, site), _weights(cut, site))
