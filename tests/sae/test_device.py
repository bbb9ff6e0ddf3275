"""SAE training on ``--device``: the option is checked, and a CUDA run is simulated on the CPU (tests/conftest.py's
``simulated_device``: a tensor type that says it is on a device and refuses any op with a host tensor, as CUDA does),
so a host tensor left on the training path fails here."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from eventsae.sae import SAETrainConfig, train_site
from eventsae.sae.config import resolve_config
from eventsae.sae.training import BatchTopKTrainer

SITE = "backbone.blocks.1.hook_resid_post"


def resolved(d: int = 12, m: int = 48, k: int = 3):
    return resolve_config(SAETrainConfig(d_sae=m, k=k, steps=30, batch_size=64, lr=5e-3, aux_coef=1 / 32, seed=0),
                          site=SITE, d_in=d, n_train=4096)


def batches(make_planted, n: int = 12):
    x, _, _ = make_planted(n * 64, 12, 24, 3, seed=1)
    return [x[i * 64:(i + 1) * 64] for i in range(n)]


def test_a_simulated_device_refuses_a_host_tensor(simulated_device):
    with pytest.raises(RuntimeError, match="same device"):
        _ = torch.zeros(3).as_subclass(simulated_device.tensor) + torch.ones(3)


def test_training_on_a_device_keeps_every_tensor_there_and_matches_the_cpu(simulated_device, make_planted):
    OnDevice, DEVICE = simulated_device.tensor, simulated_device.device
    cfg = resolved()
    cpu, dev = BatchTopKTrainer(cfg, scale=1.0), BatchTopKTrainer(cfg, scale=1.0, device=DEVICE)
    assert all(isinstance(t, OnDevice) for t in dev.params.values()) and isinstance(dev.tokens_since_fired, OnDevice)
    for x in batches(make_planted):  # dead latents appear (AuxK's path runs too)
        want, got = cpu.step(x), dev.step(x)
        assert got == pytest.approx(want, rel=1e-5, abs=1e-7)
    assert all(isinstance(t, OnDevice) for t in list(dev.params.values()) + list(dev.optimizer.m.values()))
    for n, t in dev.params.items():
        torch.testing.assert_close(t.as_subclass(torch.Tensor), cpu.params[n], rtol=1e-5, atol=1e-6)
    state = dev.state_dict()  # host tensors: a checkpoint resumes on any device
    tensors = list(state["params"].values()) + list(state["optimizer"]["m"].values()) + [state["tokens_since_fired"]]
    assert not any(isinstance(t, OnDevice) for t in tensors)
    back = BatchTopKTrainer.from_state_dict(state, cfg, where=SITE, device=DEVICE)  # pyright: ignore[reportArgumentType]
    assert isinstance(back.params["W_dec"], OnDevice) and back.step_count == dev.step_count
    on_host = BatchTopKTrainer.from_state_dict(cpu.state_dict(), cfg, where=SITE)  # pyright: ignore[reportArgumentType]
    x = batches(make_planted, 13)[-1]
    assert back.step(x) == pytest.approx(on_host.step(x), rel=1e-5, abs=1e-7)
    sae = dev.export(0.1)
    assert not isinstance(sae.W_enc, OnDevice)
    torch.testing.assert_close(sae.W_dec.detach(), cpu.export(0.1).W_dec.detach(), rtol=1e-5, atol=1e-6)


def test_train_site_takes_the_device_and_refuses_an_absent_gpu(tmp_path, make_planted, make_store, monkeypatch):
    run = tmp_path / "run"
    make_store(run, make_planted(2000, 12, 24, 3)[0])
    diag = train_site(run, SITE, SAETrainConfig(d_sae=48, k=3, steps=20, batch_size=128, threads=1, device="cpu"))
    assert np.isfinite(diag["fve"])
    log = (run / "sae" / SITE / "train.log").read_text()
    assert "on cpu" in log
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="no CUDA device"):
        train_site(tmp_path / "other", SITE, SAETrainConfig(device="cuda"))
    with pytest.raises(ValueError, match="device"):
        SAETrainConfig(device="gpu")


def test_sae_train_device_option(tmp_path, make_planted, make_store, monkeypatch):
    import typer

    from eventsae.cli import sae as sae_cli

    app = typer.Typer()
    app.callback()(lambda: None)
    sae_cli.register(app)
    run = tmp_path / "run"
    make_store(run, make_planted(2000, 12, 24, 3)[0])
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    runner = CliRunner()
    res = runner.invoke(app, ["sae", "train", "--run", str(run), "--device", "cuda", "--no-progress"])
    assert res.exit_code == 2 and "--device" in res.output and "no CUDA device" in res.output
    res = runner.invoke(app, ["sae", "train", "--run", str(run), "--device", "gpu", "--no-progress"])
    assert res.exit_code == 2 and "--device" in res.output
    assert not (run / "sae").exists() or not any((run / "sae").iterdir())
    res = runner.invoke(app, ["sae", "train", "--run", str(run), "--device", "auto", "--steps", "20", "--d-sae", "48",
                              "--k", "3", "--batch-size", "128", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "on cpu" in (run / "sae" / SITE / "train.log").read_text()


def _encodes_on(monkeypatch, simulated_device) -> list[bool]:
    """``cuda`` resolves to the simulated device; returns a list that gets, per SAE encoder call, whether its input
    and the SAE's weights were on it."""
    from eventsae import devices
    from eventsae.sae.model import BatchTopKSAE

    monkeypatch.setattr(devices, "resolve_device", lambda name=None: simulated_device.device if name == "cuda" else "cpu")
    seen: list[bool] = []
    real = BatchTopKSAE.pre_activations

    def pre_activations(self, x):
        seen.append(isinstance(x, simulated_device.tensor) and isinstance(self.W_enc, simulated_device.tensor))
        return real(self, x)

    monkeypatch.setattr(BatchTopKSAE, "pre_activations", pre_activations)
    return seen


DIAG_KEYS = ("fve", "fve_batch_topk", "alive_fraction", "alive_fraction_batch_topk", "l0_inference",
             "l0_eval_batch_topk", "threshold", "n_eval_rows", "n_store_rows")


def test_the_end_of_training_calibration_and_diagnostics_run_on_the_training_device(tmp_path, make_planted, make_store,
                                                                                    monkeypatch, simulated_device):
    import json

    x = make_planted(2000, 12, 24, 3)[0]
    cfg = dict(d_sae=48, k=3, steps=20, batch_size=128, threads=1)
    make_store(tmp_path / "cpu", x)
    make_store(tmp_path / "dev", x)
    want = train_site(tmp_path / "cpu", SITE, SAETrainConfig(**cfg, device="cpu"))
    seen = _encodes_on(monkeypatch, simulated_device)
    got = train_site(tmp_path / "dev", SITE, SAETrainConfig(**cfg, device="cuda"))
    assert seen and all(seen)  # the threshold's calibration and every diagnostic encode on the device
    for key in DIAG_KEYS:
        assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-6), key
    pinned = [json.loads((tmp_path / r / "sae" / SITE / "config.json").read_text())["config"] for r in ("cpu", "dev")]
    assert pinned[0] == pinned[1]  # the SAE stage's identity does not name where it trained


def test_sae_eval_device_gives_the_cpus_diagnostics_and_refuses_an_absent_gpu(tmp_path, make_planted, make_store,
                                                                            monkeypatch, simulated_device):
    import typer

    from eventsae.cli import sae as sae_cli
    from eventsae.sae.training import evaluate_site

    run = tmp_path / "run"
    make_store(run, make_planted(2000, 12, 24, 3)[0])
    train_site(run, SITE, SAETrainConfig(d_sae=48, k=3, steps=20, batch_size=128, threads=1, device="cpu"))
    want = evaluate_site(run, SITE)
    app = typer.Typer()
    app.callback()(lambda: None)
    sae_cli.register(app)
    runner = CliRunner()
    with monkeypatch.context() as m:
        m.setattr(torch.cuda, "is_available", lambda: False)
        for bad in ("cuda", "gpu"):
            res = runner.invoke(app, ["sae", "eval", "--run", str(run), "--device", bad])
            assert res.exit_code == 2 and "--device" in res.output, res.output
        res = runner.invoke(app, ["sae", "eval", "--run", str(run), "--device", "cpu"])
        assert res.exit_code == 0, res.output
    seen = _encodes_on(monkeypatch, simulated_device)
    got = evaluate_site(run, SITE, device="cuda")
    assert seen and all(seen)
    for key in DIAG_KEYS:
        assert got[key] == pytest.approx(want[key], rel=1e-6, abs=1e-9), key
    assert got["feature_stats"] == want["feature_stats"]
