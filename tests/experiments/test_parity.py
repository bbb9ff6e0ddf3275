"""The parity check on the toy world: the identity hook reproduces the unhooked policy and the sweep goes on; a lossy
hook (its error term dropped, or a tiny perturbation added) makes the sweep refuse before any trial runs."""

from __future__ import annotations

import json

import pytest
import torch

from eventsae import rundir
from eventsae.config import PARITY_TOLERANCE, ExperimentSettings, ParitySettings
from eventsae.experiments.defs.fidelity import FidelityConfig, plan_fidelity
from eventsae.experiments.parity import (
    ParityError,
    max_difference,
    measure_parity,
    output_differences,
    record_observations,
)
from eventsae.experiments.run import run_experiment
from eventsae.experiments.toy import TOY_SITE, ToyEnv, ToyPolicy, toy_engine, toy_factories, toy_sae
from eventsae.interventions import IdentityEdit, Reconstruction
from eventsae.layout import RunLayout
from eventsae.report.collect import RunData
from eventsae.report.tables import parity_table

SEEDS = [100, 101, 102]


def _drop_error_term(self, x: torch.Tensor) -> torch.Tensor:
    return self.sae_here.decode(self.sae_here.encode(x)).float()  # Dec(Enc(x)): the error term is lost


def _nudge(self, x: torch.Tensor) -> torch.Tensor:
    x_hat = self.sae_here.decode(self.sae_here.encode(x)).float()
    return x_hat + (x - x_hat) + 1e-3  # the identity edit plus a tiny offset on every dimension


LOSSY = {"error term dropped": _drop_error_term, "tiny perturbation": _nudge}


def _sweep(run, parity: ParitySettings | None = None):
    engine = toy_engine(n_seeds=4, batch_size=4)
    plan = plan_fidelity(FidelityConfig(sites=[TOY_SITE]), engine)
    return run_experiment(run, plan, engine, progress=False, parity=parity, **toy_factories())


def test_identity_edit_reproduces_the_toy_policy_and_a_lossy_edit_does_not():
    pol, sae = ToyPolicy(), toy_sae(TOY_SITE)
    obs = record_observations(pol, ToyEnv("reach-right", 3), SEEDS, [0, 0, 0], 5)
    base, hooked = measure_parity(pol, sae, TOY_SITE, obs, SEEDS)
    assert list(base) == ["action"] and base["action"].shape == (5, 3, 4)
    assert max_difference(output_differences(base, hooked)) <= PARITY_TOLERANCE
    base, lossy = measure_parity(pol, sae, TOY_SITE, obs, SEEDS, edit=Reconstruction(sae))
    assert max_difference(output_differences(base, lossy)) > PARITY_TOLERANCE


def test_the_sweep_checks_parity_first_and_records_it(tmp_path):
    _sweep(tmp_path)
    stage = RunLayout(tmp_path).parity(TOY_SITE)
    got = rundir.read_json(stage / "parity.json")
    assert got["status"] == "pass" and got["passed"] and got["max_abs_diff"] <= got["tolerance"] == PARITY_TOLERANCE
    assert got["policy"] == "toy" and got["seeds"] == SEEDS and got["steps"] == 5 and got["n_over"] == 0
    assert got["output"] == "action" and got["n_values"] == 3 * 5 * 4
    assert rundir.is_complete(stage)
    plan = json.loads((RunLayout(tmp_path).experiment("fidelity") / "plan.json").read_text())
    assert [(r["site"], r["status"]) for r in plan["parity"]] == [(TOY_SITE, "pass")]
    assert (RunLayout(tmp_path).experiment("fidelity") / "parity.csv").exists()
    table = parity_table(RunData.open(tmp_path))
    assert table is not None and list(table.data["status"]) == ["pass"]
    assert float(table.data["tolerance"].iloc[0]) == PARITY_TOLERANCE


@pytest.mark.parametrize("lossy", sorted(LOSSY))
def test_a_lossy_hook_refuses_the_sweep(tmp_path, monkeypatch, lossy):
    monkeypatch.setattr(IdentityEdit, "_edit", LOSSY[lossy])
    with pytest.raises(ParityError) as err:
        _sweep(tmp_path)
    msg = str(err.value)
    assert TOY_SITE in msg and "'toy'" in msg and f"tolerance {PARITY_TOLERANCE:g}" in msg and "--skip-parity" in msg
    got = rundir.read_json(RunLayout(tmp_path).parity(TOY_SITE) / "parity.json")
    assert got["status"] == "refused" and got["max_abs_diff"] > PARITY_TOLERANCE and f"{got['max_abs_diff']:.3g}" in msg
    assert not rundir.is_complete(RunLayout(tmp_path).parity(TOY_SITE))  # measured again next time
    assert not RunLayout(tmp_path).trials_db.exists()  # refused before any trial ran
    # the same lossy hook passes only under a tolerance above its difference, stated in the config
    _sweep(tmp_path, ParitySettings(tolerance=10 * got["max_abs_diff"]))
    assert rundir.read_json(RunLayout(tmp_path).parity(TOY_SITE) / "parity.json")["status"] == "pass"


def test_skipping_is_explicit_and_recorded(tmp_path, monkeypatch):
    assert not ParitySettings().skip and not ExperimentSettings().parity.skip  # the check runs unless told not to
    monkeypatch.setattr(IdentityEdit, "_edit", _drop_error_term)
    _sweep(tmp_path, ParitySettings(skip=True))
    got = rundir.read_json(RunLayout(tmp_path).parity(TOY_SITE) / "parity.json")
    assert got["status"] == "skipped" and got["max_abs_diff"] is None
    table = parity_table(RunData.open(tmp_path))
    assert table is not None and list(table.data["status"]) == ["skipped"]


def test_the_check_is_cached_and_runs_again_when_its_output_or_inputs_change(tmp_path, monkeypatch):
    from eventsae.experiments import parity

    calls = []
    real = parity.run_parity
    monkeypatch.setattr(parity, "run_parity", lambda worker, config: calls.append(config) or real(worker, config))
    _sweep(tmp_path)
    _sweep(tmp_path)
    assert len(calls) == 1  # once per policy and site
    (RunLayout(tmp_path).parity(TOY_SITE) / "parity.json").unlink()
    _sweep(tmp_path)
    assert len(calls) == 2  # its output deleted
    _sweep(tmp_path, ParitySettings(tolerance=1e-3))
    assert len(calls) == 3 and calls[-1]["tolerance"] == 1e-3  # its settings changed


def test_evaluate_prints_the_parity_and_takes_its_options(tmp_path):
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    _register_all()
    base = ["evaluate", "fidelity", "--run", str(tmp_path), "--site", TOY_SITE, "--world", "toy", "--episodes", "2",
            "--batch-size", "2", "--no-progress"]
    res = CliRunner().invoke(app, [*base, "--parity-tolerance", "0"])
    assert res.exit_code == 2 and "--parity-tolerance" in res.output  # a tolerance must be > 0
    res = CliRunner().invoke(app, [*base, "--parity-tolerance", "1e-3"])
    assert res.exit_code == 0, res.output
    assert f"parity at {TOY_SITE}: pass" in res.output and "tolerance 0.001" in res.output
    res = CliRunner().invoke(app, [*base, "--skip-parity"])
    assert res.exit_code == 0 and f"parity at {TOY_SITE}: skipped" in res.output


def test_the_check_records_no_step_past_the_envs_horizon():
    """Steps asked beyond a task's own horizon (pick-place's 58) stop at it: the env refuses a step past its end."""
    obs = record_observations(ToyPolicy(), ToyEnv("reach-right", 3, max_steps=3), SEEDS, [0, 0, 0], 10)
    assert len(obs) == 3 and [int(o.step) for o in obs] == [0, 1, 2]
