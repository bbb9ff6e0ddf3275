"""``eventsae serve --monitor``: the per-request failure score, its log, and what a firing monitor does."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pandas as pd
import pytest
from serve_helpers import SITE, Client, aligned_sae, control_key, obs_msg, plain_chunk, saved_sae

from eventsae.monitor.probe import FittedMonitor, LinearProbe
from eventsae.monitor.stage import MonitorConfig, write_monitor
from eventsae.ranking.codes import sae_fingerprint
from eventsae.rollouts import Rollouts
from eventsae.serve import BackgroundServer, ServeConfig
from eventsae.serve.control import send_control
from eventsae.serve.server import ServeError
from eventsae.sites import capture


def _monitor(path, sae, threshold: float, seed: int = 0, fingerprint: str | None = None):
    """A monitor folder whose probe weighs feature 0 (the aligned SAE's) and a few random others."""
    m = int(sae.d_sae)
    coef = np.zeros(m)
    coef[0] = 3.0
    coef[1:6] = np.random.default_rng(seed).normal(size=5)
    fitted = {"sae": FittedMonitor("sae", LinearProbe(np.full(m, 0.01), np.full(m, 0.5), coef, -0.3), threshold, {},
                                   {})}
    split = {k: np.zeros(0, np.int64) for k in ("train", "calibration", "test")}
    episodes = pd.DataFrame({"episode": [], "task": [], "success": []})
    return write_monitor(path, MonitorConfig(site=SITE), fitted, split, episodes,
                         fingerprint or sae_fingerprint(sae)), LinearProbe(np.full(m, 0.01), np.full(m, 0.5), coef, -0.3)


def _offline_score(policy, sae, probe, msg) -> float:
    """The score as the codes stage aggregates (kind_mean:action): the mean SAE code of the action tokens."""
    codes = []

    def sink(_site, hidden, info):
        mask = np.asarray(info.token_kinds) == "action"
        if mask.any():
            codes.append(sae.encode(hidden[0, mask].float()).detach().numpy())

    with capture(policy, [SITE], sink):
        plain_chunk(policy, msg, 0)
    return float(probe.score(np.concatenate(codes).mean(0, keepdims=True))[0])


def test_monitor_scores_each_request_as_the_codes_stage_would_and_logs_them(tmp_path, token_vla):
    sae = aligned_sae(token_vla, obs_msg(0), 1.0)
    folder, probe = _monitor(tmp_path / "mon", sae, threshold=1e9)
    cfg = ServeConfig(run=tmp_path / "run", port=0, saes=[saved_sae(sae, tmp_path / "sae-run")],
                      policy="token-vla-default", monitor=folder)
    with BackgroundServer(cfg) as srv:
        client = Client(srv.uri)
        assert client.get_server_metadata()["monitor"]["site"] == SITE
        scores = []
        for t in range(5):
            out = client.infer(obs_msg(t, step=t, episode=1))
            expected = _offline_score(token_vla, sae, probe, obs_msg(t))
            assert out["monitor"]["score"] == pytest.approx(expected, rel=1e-4, abs=1e-4)
            assert out["monitor"]["fired"] is False
            scores.append(out["monitor"]["score"])
        assert len(set(np.round(scores, 6))) > 1  # the score moves with the observation
        client.infer({"eventsae": {"op": "end_episode"}})
    steps = Rollouts.open(tmp_path / "run").steps()
    np.testing.assert_allclose(steps["monitor_score"].to_numpy(), scores, rtol=1e-5)


def test_a_firing_monitor_holds_the_arm(serve, token_vla, tmp_path):
    sae = aligned_sae(token_vla, obs_msg(0), 1.0)
    folder, _ = _monitor(tmp_path / "mon", sae, threshold=-1e9)
    srv = serve(token_vla, {SITE: sae}, monitor=folder, monitor_action="hold")
    client = Client(srv.uri)
    with pytest.raises(RuntimeError, match="monitor: failure score .* above its threshold .*: hold"):
        client.infer(obs_msg(0, step=0))
    lines = (tmp_path / "run" / "serve" / "requests.jsonl").read_text()
    assert '"status":"monitor_hold"' in lines


def test_a_firing_monitor_switches_the_edit_off(serve, token_vla, tmp_path):
    sae = aligned_sae(token_vla, obs_msg(0), 0.4)
    folder, _ = _monitor(tmp_path / "mon", sae, threshold=-1e9)
    srv = serve(token_vla, {SITE: sae}, monitor=folder, monitor_action="edit-off")
    client = Client(srv.uri)
    first = client.infer(obs_msg(0, step=0))
    assert first["monitor"]["fired"] and "switched_off" not in first["monitor"]  # no edit on: nothing to switch off
    send_control(srv.uri, {"op": "set", "site": SITE, "features": [0], "alpha": 0.0}, api_key=control_key(srv))
    edited = client.infer(obs_msg(0, step=1))
    assert edited["intervention_id"] == 1 and edited["monitor"]["switched_off"] == 2
    assert srv.server is not None and srv.server.control.current.spec is None
    assert client.infer(obs_msg(0, step=2))["switch"]["target_id"] == 2


def test_a_monitor_needs_the_sae_it_was_trained_on(tmp_path, token_vla):
    sae = aligned_sae(token_vla, obs_msg(0), 1.0)
    other: Any = aligned_sae(token_vla, obs_msg(0), 1.0, seed=5)  # a BatchTopKSAE, the SAELike it is
    folder, _ = _monitor(tmp_path / "mon", sae, threshold=0.0)
    with pytest.raises(ServeError, match="start the server with --sae"):
        with BackgroundServer(ServeConfig(run=tmp_path / "a", port=0, monitor=folder), policy=token_vla, saes={}):
            pass
    with pytest.raises(ServeError, match="trained on another SAE"):
        with BackgroundServer(ServeConfig(run=tmp_path / "b", port=0, monitor=folder), policy=token_vla,
                              saes={SITE: other}):
            pass


def test_the_report_of_a_served_run_shows_the_score_over_steps(tmp_path, token_vla):
    from eventsae.report import build_report
    from eventsae.report.collect import RunData

    sae = aligned_sae(token_vla, obs_msg(0), 1.0)
    folder, _ = _monitor(tmp_path / "mon", sae, threshold=0.0)
    cfg = ServeConfig(run=tmp_path / "run", port=0, saes=[saved_sae(sae, tmp_path / "sae-run")],
                      policy="token-vla-default", monitor=folder)
    with BackgroundServer(cfg) as srv:
        client = Client(srv.uri)
        for episode in (1, 2):
            for t in range(4):
                client.infer(obs_msg(10 * episode + t, step=t, episode=episode))
            client.infer({"eventsae": {"op": "end_episode"}})
    served = RunData.open(tmp_path / "run").subruns[0].served_monitor
    assert served is not None and served["threshold"] == 0.0 and served["action"] == "log"
    steps = Rollouts.open(tmp_path / "run").steps()
    np.testing.assert_allclose(served["steps"]["score"], steps["monitor_score"], rtol=1e-6)
    assert served["steps"]["episode"].nunique() == 2
    index = build_report(tmp_path / "run")
    manifest = json.loads(index.with_name("manifest.json").read_text())
    section = next(s for s in manifest["sections"] if s["id"] == "monitor")
    assert section["status"] == "ok" and section["figures"] == ["monitor-scores"] and section["tables"] == []
    assert (index.parent / "figures" / "monitor-scores.png").stat().st_size > 1000
    assert "Failure monitor score over the served steps" in index.read_text()
