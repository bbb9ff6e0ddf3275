"""``--device`` on ``eventsae evaluate <experiment>`` and the study's ``device``: the trials open the policy under it,
the experiments' own SAE work (the probes' codes, fidelity's offline metrics) runs on it with the CPU's results, and
it is in no stage's identity. A CUDA device is simulated on the CPU (tests/conftest.py's ``simulated_device``: a
tensor type that refuses any op with a host tensor), so a host tensor left on these paths fails here."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from eventsae import devices
from eventsae.cli import _register_all, app
from eventsae.experiments.context import ensure_codes, load_site_sae
from eventsae.layout import RunLayout
from eventsae.recording import RecordConfig, record
from eventsae.rundir import RunDirError
from eventsae.sae import SAETrainConfig, train_site

SITE = "backbone.blocks.0.hook_resid_post"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, str]:
    """A tiny flow VLA's recording on reach-v3 with a trained SAE at SITE: (run, policy spec)."""
    spec = importlib.util.spec_from_file_location("pol_conftest", Path(__file__).parents[1] / "policies" / "conftest.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ckpt = tmp_path_factory.mktemp("ckpt") / "tiny-flow"
    mod.tiny_policy("flow", seed=0).save(ckpt)
    run = tmp_path_factory.mktemp("rec") / "run"
    record(run, RecordConfig(policy=str(ckpt), tasks=["reach-v3"], episodes_per_task=6, sites=[SITE], batch_size=6,
                             max_steps=6, activation_dtype="float32"))
    train_site(run, SITE, SAETrainConfig(d_sae=64, k=4, steps=20, batch_size=32, threads=1, device="cpu"),
               progress=False)
    return run, str(ckpt)


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _on_the_device(monkeypatch, simulated_device) -> list[bool]:
    """``cuda`` resolves to the simulated device; returns a list that gets, per SAE encode, whether its input and
    the SAE's weights were on it."""
    from eventsae.sae.model import BatchTopKSAE

    monkeypatch.setattr(devices, "resolve_device", lambda name=None: simulated_device.device if name == "cuda" else "cpu")
    seen: list[bool] = []
    real = BatchTopKSAE.encode

    def encode(self, x):
        seen.append(isinstance(x, simulated_device.tensor) and isinstance(self.W_enc, simulated_device.tensor))
        return real(self, x)

    monkeypatch.setattr(BatchTopKSAE, "encode", encode)
    return seen


def test_probes_encode_their_codes_on_the_device_with_the_cpus_codes(recorded, tmp_path, monkeypatch,
                                                                        simulated_device):
    from eventsae.experiments.defs import probes
    from eventsae.ranking.codes import AggregationConfig

    src, _ = recorded
    cpu_run, dev_run = _copy(src, tmp_path / "cpu"), _copy(src, tmp_path / "dev")
    agg = AggregationConfig.parse("mean")  # the flow VLA's backbone has no action tokens
    cpu = ensure_codes(cpu_run, SITE, agg, progress=False, device="cpu")
    seen = _on_the_device(monkeypatch, simulated_device)
    got = {}

    def run_probes(run_dir, name, sae_codes, raw_codes, episodes, cfg):
        got["codes"] = sae_codes
        return pd.DataFrame({"input": ["SAE"], "balanced_accuracy": [0.5]})

    monkeypatch.setattr(probes, "run_probes", run_probes)
    _register_all()
    res = CliRunner().invoke(app, ["evaluate", "probes", "--run", str(dev_run), "--site", SITE, "--aggregation", "mean",
                                   "--device", "cuda",
                                   "--no-progress"])
    assert res.exit_code == 0, res.output
    assert seen and all(seen)  # every batch of the probes' codes was encoded on the device, by a copy of the SAE
    codes = got["codes"]
    assert list(codes.episodes["episode"]) == list(cpu.episodes["episode"])
    for e in cpu.episodes["episode"]:
        np.testing.assert_array_equal(codes.episode_codes(int(e)), cpu.episode_codes(int(e)))


def test_fidelity_offline_metrics_and_the_trials_policy_follow_the_device(recorded, tmp_path, monkeypatch,
                                                                          simulated_device):
    from eventsae.devices import open_policy_on
    from eventsae.experiments.defs import fidelity
    from eventsae.store import ActivationStore

    src, policy = recorded
    run = _copy(src, tmp_path / "run")
    store = ActivationStore.open(RunLayout(run).activations(SITE))
    want = fidelity.sae_offline_metrics(store, load_site_sae(str(run), SITE), max_rows=1000, seed=0, device="cpu")
    seen = _on_the_device(monkeypatch, simulated_device)
    got = {}

    def run_planned(spec, setting, cfg, *, offline=None, name=None):
        got.update(setting=setting, offline=offline)
        return None, {}

    monkeypatch.setattr(fidelity, "run_planned", run_planned)
    _register_all()
    res = CliRunner().invoke(app, ["evaluate", "fidelity", "--run", str(run), "--site", SITE, "--offline-rows", "1000",
                                   "--episodes", "2", "--device", "cuda", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert seen and all(seen)
    assert got["offline"][SITE] == pytest.approx(want, rel=1e-6)
    setting = got["setting"]
    assert setting.device == "cuda"
    factory = setting.factories["policy_factory"]  # a trial worker opens the policy under the device
    assert factory.func is open_policy_on and factory.args == (policy, "cuda")
    assert "cuda" not in setting.engine.model_dump_json()  # the trials' identity has no device


@pytest.mark.parametrize("experiment", ["zero-out", "probes"])
@pytest.mark.parametrize("device", ["cuda", "gpu"])
def test_evaluate_refuses_a_device_it_cannot_use_naming_the_option(recorded, tmp_path, monkeypatch, experiment,
                                                                   device):
    run = _copy(recorded[0], tmp_path / "run")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    _register_all()
    res = CliRunner().invoke(app, ["evaluate", experiment, "--run", str(run), "--site", SITE, "--device", device,
                                   "--no-progress"])
    assert res.exit_code == 2, res.output
    assert "--device" in res.output and ("no CUDA device" in res.output if device == "cuda" else "'gpu'" in res.output)
    assert not RunLayout(run).experiments.exists()


def _study(policy: str, **over):
    from eventsae.config import PolicyPlan, StudyConfig

    plan = PolicyPlan(policy=policy, label="p", sites=[SITE], k=2)
    return StudyConfig(suite="default", tasks=["reach-v3"], policies=[plan], **over), plan


def test_the_studys_device_reaches_every_stage_and_no_identity(recorded, tmp_path):
    from eventsae.devices import open_policy_on
    from eventsae.experiments.study_runner import StudyExperiments
    from eventsae.pipeline import get_stage
    from eventsae.study import prepare_run

    src, policy = recorded
    root = tmp_path / "study"
    _copy(src, root / "p")
    cfg, plan = _study(policy, device="cpu")
    ex = StudyExperiments(root, cfg, plan)
    try:
        factory = ex.factories["policy_factory"]
        assert factory.func is open_policy_on and factory.args == (policy, "cpu") and ex.trials.device == "cpu"
    finally:
        ex.executor.close()
    plain = StudyExperiments(root, _study(policy)[0], plan)
    plain.executor.close()
    assert plain.engine == ex.engine and plain.trials.device is None
    assert get_stage("record").configure(cfg, plan).device == "cpu"
    assert get_stage("sae").configure(cfg, plan).train.device == "cpu"
    assert get_stage("rank").configure(cfg, plan).device == "cpu"
    sae_own, _ = _study(policy, device="cpu", sae={"device": "auto"})
    assert get_stage("sae").configure(sae_own, plan).train.device == "auto"  # the sae fields name their own
    prepare_run(root, cfg)  # the run holds stages' outputs: a config differing in the device alone is accepted
    prepare_run(root, _study(policy, device="auto")[0])
    with pytest.raises(RunDirError, match="keys differ: record"):  # while another key still counts
        prepare_run(root, _study(policy, device="auto", record={"seed": 5})[0])


def test_demo_device_option(tmp_path, monkeypatch):
    import json

    _register_all()
    runner = CliRunner()
    res = runner.invoke(app, ["demo", "--run", str(tmp_path / "r"), "--device", "cpu", "--print-config"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["device"] == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    res = runner.invoke(app, ["demo", "--run", str(tmp_path / "r"), "--device", "cuda"])
    assert res.exit_code == 2 and "--device" in res.output and "no CUDA device" in res.output
    res = runner.invoke(app, ["demo", "--run", str(tmp_path / "r"), "--device", "gpu"])
    assert res.exit_code == 2 and "--device" in res.output
    assert not (tmp_path / "r").exists()


def test_monitor_train_encodes_its_codes_on_the_device_with_the_cpus_codes(recorded, tmp_path, monkeypatch,
                                                                         simulated_device):
    from eventsae.monitor import stage
    from eventsae.ranking.codes import AggregationConfig

    src, _ = recorded
    cpu_run, dev_run = _copy(src, tmp_path / "cpu"), _copy(src, tmp_path / "dev")
    cpu = ensure_codes(cpu_run, SITE, AggregationConfig.parse("mean"), progress=False, device="cpu")
    seen = _on_the_device(monkeypatch, simulated_device)
    got = {}

    def fit_monitors(codes, episodes, cfg):  # the codes the monitor would be fitted on; stops there
        got["codes"] = codes["sae"]
        raise RunDirError("stopped after the codes")

    monkeypatch.setattr(stage, "fit_monitors", fit_monitors)
    _register_all()
    res = CliRunner().invoke(app, ["monitor", "train", "--run", str(dev_run), "--site", SITE, "--aggregation", "mean",
                                   "--device", "cuda"])
    assert "stopped after the codes" in str(res.exception) + res.output, res.output
    assert seen and all(seen)  # every batch of the monitor's codes was encoded on the device
    assert sorted(got["codes"]) == sorted(int(e) for e in cpu.episodes["episode"])
    for e in cpu.episodes["episode"]:
        np.testing.assert_array_equal(got["codes"][int(e)], cpu.episode_codes(int(e)))


@pytest.mark.parametrize("device", ["cuda", "gpu"])
def test_monitor_train_refuses_a_device_it_cannot_use_naming_the_option(recorded, tmp_path, monkeypatch, device):
    run = _copy(recorded[0], tmp_path / "run")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    _register_all()
    res = CliRunner().invoke(app, ["monitor", "train", "--run", str(run), "--site", SITE, "--aggregation", "mean",
                                   "--device", device])
    assert res.exit_code == 2, res.output
    assert "--device" in res.output and ("no CUDA device" in res.output if device == "cuda" else "'gpu'" in res.output)
    assert not RunLayout(run).monitor(SITE).exists() and not (run / "codes").exists()
