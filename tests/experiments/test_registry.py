"""The experiment registry is the one list of experiments: the study and `eventsae evaluate` both read it."""

import json

import numpy as np
import pandas as pd
import pytest
import typer
from typer.testing import CliRunner

from eventsae.cli.evaluate import command_name, experiment_command, register
from eventsae.config import ExperimentSettings
from eventsae.experiments.registry import (
    EXPERIMENTS,
    ExperimentError,
    ExperimentSpec,
    get_experiment,
    register_experiment,
)
from eventsae.experiments.study_runner import enabled_experiments
from eventsae.experiments.toy import TOY_SITE
from eventsae.layout import RunLayout
from eventsae.ranking.codes import AggregationConfig, write_codes
from eventsae.ranking.scoring import RankConfig, rank
from eventsae.study import profile_config

app = typer.Typer(name="eventsae")
register(app)  # evaluate, as `eventsae` registers it


@pytest.fixture(scope="module")
def cli():
    return CliRunner()


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """Codes and rankings of the toy site: feature 0 pulses at the reach-right events, 9 is constant and high."""
    run = tmp_path_factory.mktemp("run")
    rng = np.random.default_rng(1)
    eps, rows = {}, []
    for e in range(6):
        z = (rng.random((30, 32)) < 0.2) * rng.gamma(1.0, 0.05, (30, 32))
        z[:, 0] += 2.0 * np.exp(-0.5 * (np.arange(30) - 12) ** 2)
        z[:, 9] += 5.0
        eps[e] = z.astype(np.float32)
        rows.append((e, "reach-right", 12, "c0", True))
    write_codes(RunLayout(run).codes(TOY_SITE, AggregationConfig().tag), eps)
    RunLayout(run).events.mkdir()
    pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"]).to_parquet(RunLayout(run).clusters)
    rank(run, RankConfig(site=TOY_SITE, k=2), progress=False)
    return run


def test_every_registered_experiment_is_a_command_with_its_config_as_options(cli):
    for name in EXPERIMENTS:
        spec = get_experiment(name)
        assert spec.name == name and spec.Config is not None and spec.title
        for spelling in (command_name(name), name):
            res = cli.invoke(app, ["evaluate", spelling, "--help"], terminal_width=200)
            assert res.exit_code == 0, (spelling, res.output)
        own = [f for f in spec.Config.model_fields if f not in ("site", "sites")]
        assert all(f"--{command_name(f).lower()}" in res.output for f in own), (name, own, res.output)
    listing = cli.invoke(app, ["evaluate", "--help"], terminal_width=200).output
    assert [n for n in map(command_name, EXPERIMENTS) if n in listing] == list(map(command_name, EXPERIMENTS))


def test_an_unknown_experiment_is_a_one_line_usage_error_naming_the_experiments(cli):
    res = cli.invoke(app, ["evaluate", "bogus", "--run", "x", "--site", TOY_SITE])
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "bogus" in lines[0]
    assert all(command_name(n) in lines[0] for n in EXPERIMENTS)
    with pytest.raises(ExperimentError, match="unknown experiment 'bogus'; experiments: fidelity, zero_out"):
        get_experiment("bogus")


def test_an_experiment_of_another_package_is_listed_after_the_built_in_ones():
    from eventsae.config import BUILTIN_EXPERIMENTS
    from eventsae.experiments.registry import unregister_experiment

    spec = get_experiment("zero_out")
    other = ExperimentSpec(name="unlisted", title="t", Config=spec.Config, study=spec.study, enabled=spec.enabled)
    try:
        assert register_experiment(other) is other
        assert list(EXPERIMENTS) == [*BUILTIN_EXPERIMENTS, "unlisted"] and get_experiment("unlisted") is other
    finally:
        unregister_experiment("unlisted")
    assert list(EXPERIMENTS) == list(BUILTIN_EXPERIMENTS)
    with pytest.raises(ExperimentError, match="without '__'"):
        register_experiment(ExperimentSpec(name="a__b", title="t", Config=spec.Config, study=spec.study,
                                           enabled=spec.enabled))
    with pytest.raises(ExperimentError, match="built-in"):
        unregister_experiment("zero_out")
    assert register_experiment(spec) is spec  # re-registering the same spec is harmless


def test_the_study_runs_registered_experiments_in_registry_order():
    for profile in ("quick", "standard", "paper"):
        cfg = profile_config(profile)
        for plan in cfg.policies:
            on = enabled_experiments(cfg, plan)
            assert on == [n for n in EXPERIMENTS if n in on], (profile, plan.name, on)
    # the paper profile switches every experiment on for one policy or the other (hook sites: token VLA; streams: flow)
    paper = profile_config("paper")
    assert set().union(*(enabled_experiments(paper, p) for p in paper.policies)) == set(EXPERIMENTS)


def test_evaluate_defaults_are_the_study_defaults():
    x = ExperimentSettings()
    params = {p.name: p for p in experiment_command("steering").params}
    assert params["batch_size"].default == x.batch_size == 10 and params["episodes"].default == x.episodes_per_task
    steering = get_experiment("steering").Config(site=TOY_SITE)
    assert steering.rho == x.steering_rho == 1.54 and steering.alpha is None
    sweep = get_experiment("alpha_sweep").Config(site=TOY_SITE)
    assert sweep.alphas == x.alphas and sweep.rankings == x.alpha_rankings
    dropout = get_experiment("joint_dropout").Config(sites=[TOY_SITE])
    assert (dropout.n_features, dropout.seeds) == (x.joint_dropout_features, x.joint_dropout_seeds)
    assert get_experiment("probes").Config().folds == x.probe_folds


def test_evaluate_keeps_earlier_option_names_and_refuses_bad_values(cli, toy_run):
    base = ["--run", str(toy_run), "--site", TOY_SITE, "--world", "toy", "--episodes", "4", "--batch-size", "4",
            "--no-progress"]
    res = cli.invoke(app, ["evaluate", "joint_dropout", *base, "--n-drop", "3", "--dropout-seeds", "0,1"])
    assert res.exit_code == 0, res.output
    plan = json.loads((RunLayout(toy_run).experiment("joint_dropout") / "plan.json").read_text())
    assert [len(i["features"]) for i in plan["layout"]] == [3, 3] and [i["seed"] for i in plan["layout"]] == [0, 1]
    assert "Joint dropout of random active features" in res.output
    res = cli.invoke(app, ["evaluate", "zero-out", *base, "--k", "0"])
    assert res.exit_code == 2 and "--k" in res.output


def test_experiment_options_show_their_defaults():
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    _register_all()
    res = CliRunner().invoke(app, ["evaluate", "steering", "--help"], env={"COLUMNS": "250", "TERM": "dumb"})
    text = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 0 and "[default: 1.54]" in text, text
