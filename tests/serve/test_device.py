"""``eventsae serve --device``: the policy opens on the device asked for, and the served SAEs, their edits (under the
edit governor) and the failure monitor run on the policy's device. A CUDA device is simulated on the CPU
(tests/conftest.py's ``simulated_device``: a tensor type that refuses any op with a host tensor, as CUDA does), so a
host tensor left on the server's paths fails here."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch
from serve_helpers import SITE, Client, aligned_sae, control_key, obs_msg, saved_sae
from typer.testing import CliRunner

from eventsae import devices, sites
from eventsae.monitor.probe import FittedMonitor, LinearProbe
from eventsae.monitor.stage import MonitorConfig, write_monitor
from eventsae.policies.base import load_policy
from eventsae.ranking.codes import sae_fingerprint
from eventsae.serve import BackgroundServer, ServeConfig
from eventsae.serve.config import GovernorConfig
from eventsae.serve.control import send_control


def _monitor(path, sae):
    """A monitor folder of ``sae`` (kind_mean:action) that never fires: its probe weighs feature 0 and a few others."""
    m = int(sae.d_sae)
    coef = np.zeros(m)
    coef[0] = 3.0
    coef[1:6] = np.random.default_rng(0).normal(size=5)
    fitted = {"sae": FittedMonitor("sae", LinearProbe(np.full(m, 0.01), np.full(m, 0.5), coef, -0.3), 1e9, {}, {})}
    split = {k: np.zeros(0, np.int64) for k in ("train", "calibration", "test")}
    return write_monitor(path, MonitorConfig(site=SITE), fitted, split,
                         pd.DataFrame({"episode": [], "task": [], "success": []}), sae_fingerprint(sae))


def _session(srv: BackgroundServer) -> list[dict]:
    """An unedited answer, then (after a zero-out of feature 0 is switched on) an edited one."""
    client = Client(srv.uri)
    out = [client.infer(obs_msg(0, step=0, episode=1))]
    reply = send_control(srv.uri, {"op": "set", "site": SITE, "features": [0], "alpha": 0.0}, api_key=control_key(srv))
    assert reply["intervention_id"] == 1, reply
    out.append(client.infer(obs_msg(0, step=1, episode=1)))
    return out


def test_serve_opens_the_policy_on_its_device_and_runs_the_saes_edits_and_monitor_there(tmp_path, monkeypatch,
                                                                                        simulated_device):
    import eventsae.policies.resolve as resolve
    from eventsae.sae.model import BatchTopKSAE

    OnDevice, DEVICE = simulated_device.tensor, simulated_device.device
    sae = aligned_sae(load_policy("token-vla-default"), obs_msg(0), 0.4)
    folder = _monitor(tmp_path / "mon", sae)
    sae_dir = saved_sae(sae, tmp_path / "sae-run")

    def cfg(run: str, device: str) -> ServeConfig:
        return ServeConfig(run=tmp_path / run, port=0, policy="token-vla-default", saes=[sae_dir], monitor=folder,
                           device=device, governor=GovernorConfig(max_delta=10.0))

    with BackgroundServer(cfg("cpu", "cpu")) as srv:  # the reference: everything on the host
        want = _session(srv)
        assert srv.server is not None and srv.server.metadata()["device"] == "cpu"

    monkeypatch.setattr(devices, "resolve_device", lambda name=None: DEVICE if name == "cuda" else "cpu")
    opened: list = []
    real_open = resolve.open_policy

    def open_policy(spec):  # a real VLA's adapter loads on requested_device(); this one says it did
        opened.append((spec, devices.requested_device()))
        pol: Any = real_open(spec)
        pol.device = devices.requested_device()
        return pol

    monkeypatch.setattr(resolve, "open_policy", open_policy)
    # the policy's forward runs on the host; its site's hidden state is presented to the hooks on the device, and what
    # an edit returns must come back from the device
    real_hidden, real_replace = sites._hidden_of, sites._replace_hidden
    monkeypatch.setattr(sites, "_hidden_of", lambda output: real_hidden(output).as_subclass(OnDevice))
    monkeypatch.setattr(sites, "_replace_hidden",
                        lambda output, new: real_replace(output, new.to("cpu")))
    encodes: list[tuple[int, bool]] = []
    real_encode = BatchTopKSAE.encode

    def encode(self, x):
        encodes.append((id(self), isinstance(x, OnDevice) and isinstance(self.W_enc, OnDevice)))
        return real_encode(self, x)

    monkeypatch.setattr(BatchTopKSAE, "encode", encode)
    with BackgroundServer(cfg("dev", "cuda")) as srv:
        assert opened == [("token-vla-default", DEVICE)]
        server = srv.server
        assert server is not None and server.device == DEVICE
        loaded: Any = server.control.saes[SITE]  # a BatchTopKSAE, the SAELike it is
        assert server.monitor is not None and server.monitor.sae is loaded
        assert not isinstance(loaded.W_dec, OnDevice)  # the SAE loaded stays on the host; its copy is on the device
        here = devices.module_on(loaded, DEVICE)  # made when the server started (the one copy there)
        assert here is not loaded and isinstance(here.W_dec, OnDevice)
        assert server.metadata()["device"] == str(DEVICE)
        got = _session(srv)
    # the monitor's codes (both requests) and the edit (the second) encode on the device, with that one copy
    assert len(encodes) >= 3 and all(on for _, on in encodes) and {i for i, _ in encodes} == {id(here)}
    for w, g in zip(want, got):
        assert g["intervention_id"] == w["intervention_id"]
        np.testing.assert_allclose(g["actions"], w["actions"], rtol=1e-5, atol=1e-6)
        assert g["monitor"]["score"] == pytest.approx(w["monitor"]["score"], rel=1e-5, abs=1e-6)
    assert not np.allclose(want[0]["actions"], want[1]["actions"])  # the edit moved the actions
    assert json.loads((tmp_path / "dev" / "serve" / "config.json").read_text())["device"] == "cuda"


@pytest.mark.parametrize("device", ["cuda", "gpu"])
def test_serve_refuses_a_device_it_cannot_use_naming_the_option(tmp_path, monkeypatch, device):
    from eventsae.cli import _register_all, app

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    _register_all()
    res = CliRunner().invoke(app, ["serve", "--run", str(tmp_path / "run"), "--port", "0", "--device", device],
                             terminal_width=200)
    assert res.exit_code == 2, res.output
    assert "--device" in res.output and ("no CUDA device" in res.output if device == "cuda" else "'gpu'" in res.output)
    assert not (tmp_path / "run").exists()
