"""The commands: eventsae keyframes / events / annotate / event-stats on synthetic runs."""

from __future__ import annotations

import json

import pandas as pd
import typer
from typer.testing import CliRunner

from eventsae.cli.events import register


def test_commands_end_to_end(pick_place_run, tmp_path):
    app = typer.Typer()
    register(app)  # only this package's commands: importing every stage would dominate the test
    runner = CliRunner()
    runs = []
    for seed, policy in ((0, "token-vla"), (1, "flow-vla")):
        run, _ = pick_place_run(n_episodes=2, seed=seed, policy=policy)
        runs.append(run)
        r = runner.invoke(app, ["keyframes", "--run", str(run), "--eta", "0.05", "--no-gripper-waypoints"])
        assert r.exit_code == 0, r.output
        assert "keyframes over 4 episodes" in r.output
        cfg = tmp_path / f"events_{seed}.yaml"
        cfg.write_text("figure: false\nclustering:\n  coverage_threshold: 0.5\n")
        r = runner.invoke(app, ["events", "--run", str(run), "--config", str(cfg), "--encoder", "pixels",
                                "--encoder-option", "size=4", "--no-bundles", "--threshold", "0.18"])
        assert r.exit_code == 0, r.output
        stage_cfg = json.loads((run / "events" / "stages" / "events" / "config.json").read_text())["config"]
        assert stage_cfg["encoder"] == {"name": "pixels", "options": {"size": 4}} and stage_cfg["figure"] is False
        r = runner.invoke(app, ["annotate", "--run", str(run)])
        assert r.exit_code == 0, r.output
        assert json.loads((run / "events" / "labels.json").read_text())
    out = tmp_path / "stats.csv"
    r = runner.invoke(app, ["event-stats", "--run", str(runs[0]), "--run", str(runs[1]), "--out", str(out)])
    assert r.exit_code == 0, r.output
    df = pd.read_csv(out)
    assert df["source"].tolist() == ["token-vla", "flow-vla"] and (df["episodes"] == 4).all()
    assert "| token-vla | synthetic |" in r.output
    # a down VLM endpoint: the command reports the failures and exits non-zero
    r = runner.invoke(app, ["annotate", "--run", str(runs[0]), "--backend", "vlm", "--model", "m",
                            "--base-url", "http://127.0.0.1:9/v1", "--config", str(_vlm_cfg(tmp_path))])
    assert r.exit_code == 1 and "failed" in r.output


def _vlm_cfg(tmp_path):
    p = tmp_path / "vlm.json"
    p.write_text(json.dumps({"vlm": {"max_attempts": 1, "timeout_s": 2, "backoff_s": 0}}))
    return p


def test_commands_are_registered_in_the_eventsae_app():
    from eventsae import cli

    assert "eventsae.cli.events" in cli.COMMAND_MODULES
