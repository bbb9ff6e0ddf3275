"""`eventsae sae train` / `eventsae sae eval`: flags and config files map onto the typed config."""

import json

import numpy as np
import typer
from typer.testing import CliRunner

from eventsae.cli import sae as sae_cli
from eventsae.sae import load_sae


def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        pass

    sae_cli.register(app)
    return app


def test_train_then_eval_from_the_command_line(tmp_path, run_dir, make_planted, make_store, site):
    x, _, _ = make_planted(3000, 16, 24, 2, seed=5)
    kinds = np.where(np.arange(3000) % 2 == 0, "action", "state")
    make_store(run_dir, x, episode_len=300, kinds=kinds)
    conf = tmp_path / "sae.yaml"
    conf.write_text("lr: 0.005\nthreads: 1\nbatch_size: 128\n")
    runner = CliRunner()
    res = runner.invoke(_app(), ["sae", "train", "--run", str(run_dir), "--site", site, "--config", str(conf), "--steps", "25",
                                 "--d-sae", "40", "--k", "3", "--token-kind", "action", "--no-progress"])
    assert res.exit_code == 0, res.output
    line = json.loads(res.output.strip().splitlines()[-1])
    assert line["site"] == site and line["d_sae"] == 40 and line["k"] == 3
    stage = json.loads((run_dir / "sae" / site / "config.json").read_text())["config"]
    assert (stage["steps"], stage["batch_size"], stage["lr"], stage["token_kind"]) == (25, 128, 0.005, "action")
    diag = json.loads((run_dir / "sae" / site / "diagnostics.json").read_text())
    assert diag["n_train_rows"] + diag["n_eval_rows"] == 1500 and diag["n_calib_rows"] == diag["n_train_rows"]  # action rows only
    assert load_sae(run_dir / "sae" / site).metadata["token_kind"] == "action"
    res = runner.invoke(_app(), ["sae", "eval", "--run", str(run_dir), "--site", site])
    assert res.exit_code == 0, res.output
    again = json.loads(res.output.strip().splitlines()[-1])
    assert again["fve"] == diag["fve"] and again["alive_fraction"] == diag["alive_fraction"]
    # an unknown config field is refused by the typed config: a usage error naming the file and the field
    conf.write_text("learning_rate: 0.1\n")
    res = runner.invoke(_app(), ["sae", "train", "--run", str(run_dir), "--site", site, "--config", str(conf)])
    assert res.exit_code == 2 and "learning_rate" in res.output and "sae.yaml" in res.output
