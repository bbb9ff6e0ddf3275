"""Bad option values: each is refused with one line naming the option, exit code 2, before anything is written.

Run in-process through the product's own entry point (``eventsae.cli.run``), on a run directory that does not
exist: a refused value must not create it.
"""

from __future__ import annotations

import pytest

from eventsae.cli import run

SITE = "backbone.blocks.0.hook_resid_post"

# (command line after `--run RUN`, the option the message must name)
CASES = [
    (["record", "--episodes", "0"], "--episodes"),
    (["record", "--episodes", "-3"], "--episodes"),
    (["record", "--episodes", "abc"], "--episodes"),
    (["record", "--batch-size", "0"], "--batch-size"),
    (["record", "--seed", "-1"], "--seed"),
    (["record", "--dtype", "float8"], "--dtype"),
    (["record", "--token-kind", "bogus"], "--token-kind"),
    (["record", "--tasks", "no-such-task"], "--tasks"),
    (["record", "--suite", "no-such-suite"], "--suite"),
    (["sae", "train", "--site", SITE, "--lr", "inf"], "--lr"),
    (["sae", "train", "--site", SITE, "--lr", "nan"], "--lr"),
    (["sae", "train", "--site", SITE, "--lr", "-0.1"], "--lr"),
    (["sae", "train", "--site", SITE, "--k", "0"], "--k"),
    (["sae", "train", "--site", SITE, "--d-sae", "-5"], "--d-sae"),
    (["sae", "train", "--site", SITE, "--steps", "0"], "--steps"),
    (["sae", "train", "--site", SITE, "--batch-size", "0"], "--batch-size"),
    (["sae", "train", "--site", SITE, "--aux-coef", "nan"], "--aux-coef"),
    (["sae", "train", "--site", SITE, "--threads", "0"], "--threads"),
    (["keyframes", "--eta", "-1"], "--eta"),
    (["keyframes", "--eta", "nan"], "--eta"),
    (["keyframes", "--eta", "inf"], "--eta"),
    (["keyframes", "--metric", "taxicab"], "--metric"),
    (["events", "--threshold", "nan"], "--threshold"),
    (["events", "--coverage", "1.5"], "--coverage"),
    (["events", "--batch-size", "0"], "--batch-size"),
    (["events", "--episodes", "some"], "--episodes"),
    (["annotate", "--backend", "oracle"], "--backend"),
    (["codes", "--site", SITE, "--dtype", "int8"], "--dtype"),
    (["codes", "--site", SITE, "--aggregation", "median"], "--aggregation"),
    (["rank", "--site", SITE, "--k", "0"], "--k"),
    (["rank", "--site", SITE, "--w", "0"], "--w"),
    (["rank", "--site", SITE, "--edge", "sideways"], "--edge"),
    (["rank", "--site", SITE, "--heatmap-features", "-1"], "--heatmap-features"),
    (["evaluate", "zero-out", "--site", SITE, "--k", "0"], "--k"),
    (["evaluate", "zero-out", "--site", SITE, "--episodes", "0"], "--episodes"),
    (["evaluate", "zero-out", "--site", SITE, "--batch-size", "0"], "--batch-size"),
    (["evaluate", "zero-out", "--site", SITE, "--executor", "cloud"], "--executor"),
    (["evaluate", "alpha-sweep", "--site", SITE, "--alphas", "0,nan"], "--alphas"),
    (["evaluate", "steering", "--site", SITE, "--rho", "inf"], "--rho"),
    (["evaluate", "joint-dropout", "--site", SITE, "--n-drop", "0"], "--n-drop"),
    (["evaluate", "fidelity", "--site", SITE, "--world", "mars"], "--world"),
    (["demo", "--profile", "huge"], "--profile"),
    (["demo", "--stage", "recrod"], "--stage"),
    # more numeric, NaN/inf and unknown values
    (["sae", "eval", "--site", "no.such.site"], "--site"),
    (["sae", "train", "--site", SITE, "--seed", "-1"], "--seed"),
    (["sae", "train", "--site", SITE, "--token-kind", "pixels"], "--token-kind"),
    (["sae", "train", "--site", SITE, "--preset", "gpt"], "--preset"),
    (["events", "--threshold", "inf"], "--threshold"),
    (["events", "--coverage", "-0.1"], "--coverage"),
    (["events", "--encoder", "no-such-encoder"], "--encoder"),
    (["events", "--encoder-option", "image_size"], "--encoder-option"),
    (["event-stats", "--out", "{tmp}/table.txt"], "--out"),
    (["event-stats"], "--run"),
    (["report"], "--run"),
    (["codes", "--site", SITE, "--aggregation", "kind_mean:pixels"], "--aggregation"),
    (["codes", "--site", SITE, "--aggregation", "mean,align=sideways"], "--aggregation"),
    (["rank", "--site", SITE, "--seed", "-1"], "--seed"),
    (["rank", "--site", SITE, "--w", "-2"], "--w"),
    (["evaluate", "zero-out", "--site", SITE, "--seed-base", "-1"], "--seed-base"),
    (["evaluate", "zero-out", "--site", SITE, "--batch-size", "4", "--group-rows", "2"], "--group-rows"),
    (["evaluate", "zero-out", "--site", SITE, "--max-steps", "0"], "--max-steps"),
    (["evaluate", "zero-out", "--site", SITE, "--workers", "0"], "--workers"),
    (["evaluate", "zero-out", "--site", SITE, "--image-size", "0"], "--image-size"),
    (["evaluate", "zero-out", "--site", SITE, "--tasks", "no-such-task"], "--tasks"),
    (["evaluate", "zero-out", "--site", SITE, "--world", "toy", "--tasks", "reach-v3"], "--tasks"),
    (["evaluate", "zero-out", "--site", SITE, "--rankings", "event_aligned,bogus"], "--rankings"),
    (["evaluate", "zero-out", "--site", SITE, "--token-kind", "pixels"], "--token-kind"),
    (["evaluate", "zero-out", "--site", SITE, "--seed", "-1"], "--seed"),
    (["evaluate", "zero-out", "--site", SITE, "--executor", "ray", "--ray-address", "auto", "--ray-dashboard"],
     "--ray-dashboard"),
    (["evaluate", "zero-out-streams", "--site", SITE, "--k", "-1"], "--k"),
    (["evaluate", "alpha-sweep", "--site", SITE, "--alphas", "0,inf"], "--alphas"),
    (["evaluate", "alpha-sweep", "--site", SITE, "--rankings", "best"], "--rankings"),
    (["evaluate", "steering", "--site", SITE, "--feature", "-1"], "--feature"),
    (["evaluate", "steering", "--site", SITE, "--alpha", "nan"], "--alpha"),
    (["evaluate", "steering", "--site", SITE, "--rho", "0"], "--rho"),
    (["evaluate", "steering", "--site", SITE, "--random-seeds", "0,-2"], "--random-seeds"),
    (["evaluate", "joint-dropout", "--site", SITE, "--dropout-seeds", "-1"], "--dropout-seeds"),
    (["evaluate", "joint-dropout", "--site", SITE, "--dose", "0.25,0"], "--dose"),
    (["evaluate", "joint-dropout", "--site", SITE, "--dose", "1.5"], "--dose"),
    (["evaluate", "joint-dropout", "--site", SITE, "--dose-site", "backbone.blocks.9.hook_resid_post"], "--dose-site"),
    (["evaluate", "target-offtarget", "--site", SITE, "--clusters-per-task", "0"], "--clusters-per-task"),
    (["evaluate", "fidelity", "--site", SITE, "--offline-rows", "0"], "--offline-rows"),
    (["evaluate", "hook-sites", "--site", SITE, "--k", "0"], "--k"),
    (["evaluate", "gallery", "--site", SITE, "--n-frames", "1"], "--n-frames"),
    (["evaluate", "probes", "--site", SITE, "--folds", "1"], "--folds"),
    (["evaluate", "probes", "--site", SITE, "--c", "inf"], "--c"),
    (["evaluate", "probes", "--site", SITE, "--aggregation", "median"], "--aggregation"),
    (["demo", "--policy", "nobody"], "--policy"),
    # --device on the stages that run a policy or an SAE (a name that is not a device)
    (["serve", "--device", "gpu"], "--device"),
    (["serve", "--episode-jump", "-0.1"], "--episode-jump"),
    (["rank", "--site", SITE, "--attribution-rows", "4", "--device", "gpu"], "--device"),
    (["monitor", "train", "--site", SITE, "--device", "gpu"], "--device"),
]

# commands without a run directory: {tmp} is the test's folder, where nothing may be created
NO_RUN_CASES = [
    (["policy", "train", "--config", "token-vla", "--out", "{tmp}/ckpt", "--steps", "0"], "--steps"),
    (["policy", "train", "--config", "token-vla", "--out", "{tmp}/ckpt", "--demos-per-task", "-1"], "--demos-per-task"),
    (["policy", "train", "--config", "token-vla", "--out", "{tmp}/ckpt", "--eval-episodes", "-1"], "--eval-episodes"),
    (["policy", "train", "--config", "no-such-config", "--out", "{tmp}/ckpt"], "--config"),
    (["policy", "eval", "--policy", "token-vla", "--episodes", "0"], "--episodes"),
    (["policy", "eval", "--policy", "token-vla", "--batch-size", "-1"], "--batch-size"),
    (["policy", "eval", "--policy", "token-vla", "--suite", "no-such-suite"], "--suite"),
    (["policy", "eval", "--policy", "token-vla", "--band", "0.9,0.5"], "--band"),
    (["policy", "eval", "--policy", "token-vla", "--band", "half"], "--band"),
    (["policy", "eval", "--policy", "token-vla", "--episodes-from", "mine"], "--episodes-from"),
    (["demos", "collect", "{tmp}/demos.npz", "--episodes", "0"], "--episodes"),
    (["demos", "collect", "{tmp}/demos.npz", "--noise-std", "nan"], "--noise-std"),
    (["demos", "collect", "{tmp}/demos.npz", "--clean-fraction", "1.5"], "--clean-fraction"),
    (["demos", "collect", "{tmp}/demos.npz", "--image-size", "0"], "--image-size"),
    (["demos", "collect", "{tmp}/demos.npz", "--seed", "-1"], "--seed"),
    (["demos", "collect", "{tmp}/demos.npz", "--suite", "no-such-suite"], "--suite"),
    (["demos", "expert-stats", "--episodes", "0"], "--episodes"),
    (["demos", "expert-stats", "--suite", "no-such-suite"], "--suite"),
]


def _one_line_naming(capsys, code: int, *names: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2, (code, err)
    assert err.startswith("error:") and "\n" not in err, err
    for name in names:
        assert name in err, err
    return err


@pytest.mark.parametrize("argv,option", CASES, ids=[" ".join(c[0]) for c in CASES])
def test_bad_value_is_one_line_naming_the_option(tmp_path, capsys, argv, option):
    run_dir = tmp_path / "run"
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    argv = argv[:1] + ["--run", str(run_dir)] + argv[1:] if argv[0] not in ("sae", "evaluate", "monitor") else \
        argv[:2] + ["--run", str(run_dir)] + argv[2:]
    _one_line_naming(capsys, run(argv), option)
    assert not run_dir.exists(), f"a refused value created {run_dir}: {sorted(p.name for p in run_dir.rglob('*'))}"
    assert not list(tmp_path.iterdir()), f"a refused value wrote {sorted(p.name for p in tmp_path.iterdir())}"


@pytest.mark.parametrize("argv,option", NO_RUN_CASES, ids=[" ".join(c[0]) for c in NO_RUN_CASES])
def test_bad_value_of_a_command_without_a_run_is_one_line_naming_the_option(tmp_path, capsys, argv, option):
    _one_line_naming(capsys, run([a.replace("{tmp}", str(tmp_path)) for a in argv]), option)
    assert not list(tmp_path.iterdir()), f"a refused value wrote {sorted(p.name for p in tmp_path.iterdir())}"


# ---------------------------------------------------------------------------------------
# Malformed --config files: one line naming the file (exit 2), nothing written

CONFIG_COMMANDS = {
    "demo": ["demo"],
    "keyframes": ["keyframes"],
    "events": ["events"],
    "annotate": ["annotate"],
    "sae train": ["sae", "train", "--site", SITE],
}
BAD_FILES = {  # kind -> (file name, text)
    "yaml that does not parse": ("bad.yaml", "eta: [1, 2\nmetric: time\n"),
    "json that does not parse": ("bad.json", '{"eta": 0.1,'),
    "unknown field": ("bad.yaml", "bogus_field: 1\n"),
    "not a mapping": ("bad.yaml", "- 1\n- 2\n"),
    "not text": ("bad.yaml", b"\xff\xfe\x00bad"),
    "missing": ("absent.yaml", None),
}
BAD_VALUE_IN_FILE = {  # command -> a bad value of its config, in a file
    "demo": "record:\n  episodes_per_task: 0\n",
    "keyframes": "eta: .nan\n",
    "events": "clustering:\n  coverage_threshold: 2\n",
    "annotate": "backend: oracle\n",
    "sae train": "k: 0\n",
}
FILE_CASES = [(cmd, kind) for cmd in CONFIG_COMMANDS for kind in [*BAD_FILES, "bad value"]]


@pytest.mark.parametrize("command,kind", FILE_CASES, ids=[f"{c}: {k}" for c, k in FILE_CASES])
def test_malformed_config_file_is_one_line_naming_the_file(tmp_path, capsys, command, kind):
    name, text = BAD_FILES[kind] if kind in BAD_FILES else ("bad.yaml", BAD_VALUE_IN_FILE[command])
    conf = tmp_path / "conf" / name
    conf.parent.mkdir()
    if isinstance(text, bytes):
        conf.write_bytes(text)
    elif text is not None:
        conf.write_text(text)
    run_dir = tmp_path / "run"
    head = CONFIG_COMMANDS[command]
    n = 2 if head[0] == "sae" else 1
    argv = head[:n] + ["--run", str(run_dir)] + head[n:] + ["--config", str(conf)]
    err = _one_line_naming(capsys, run(argv), "--config", str(conf))
    if kind == "unknown field":
        assert "bogus_field" in err
    assert not run_dir.exists(), f"a refused config created {run_dir}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["conf"]


def test_config_file_value_and_option_are_told_apart(tmp_path, capsys):
    """A bad value from the file names the file; a bad option over a good file names the option."""
    conf = tmp_path / "kf.yaml"
    conf.write_text("eta: -1\nmetric: time\n")
    err = _one_line_naming(capsys, run(["keyframes", "--run", str(tmp_path / "run"), "--config", str(conf)]),
                           str(conf), "eta")
    conf.write_text("eta: 0.1\n")
    err = _one_line_naming(capsys, run(["keyframes", "--run", str(tmp_path / "run"), "--config", str(conf),
                                        "--metric", "taxicab"]), "--metric")
    assert str(conf) not in err
    assert not (tmp_path / "run").exists()


# values past the upper bounds (eventsae.limits): refused naming the option and the largest accepted value, before
# anything runs (they ran past 2 GB until killed, or ended in tracebacks)
TOO_LARGE = [
    (["record", "--episodes", "1000000000"], "--episodes", "100000"),
    (["record", "--seed", "9223372036854775807"], "--seed", "2147483647"),
    (["record", "--batch-size", "100000"], "--batch-size", "4096"),
    (["rank", "--site", SITE, "--w", "100000"], "--w", "512"),
    (["rank", "--site", SITE, "--seed", "9223372036854775807"], "--seed", "2147483647"),
    (["sae", "train", "--site", SITE, "--d-sae", "2000000000"], "--d-sae", "1048576"),
    (["evaluate", "zero-out", "--site", SITE, "--seed-base", "9223372036854775807"], "--seed-base", "2147483647"),
    (["evaluate", "zero-out", "--site", SITE, "--episodes", "1000000000"], "--episodes", "100000"),
]


@pytest.mark.parametrize("argv,option,largest", TOO_LARGE, ids=[" ".join(c[0]) for c in TOO_LARGE])
def test_a_value_past_its_upper_bound_names_the_largest_accepted(tmp_path, capsys, argv, option, largest):
    run_dir = tmp_path / "run"
    argv = argv[:1] + ["--run", str(run_dir)] + argv[1:] if argv[0] not in ("sae", "evaluate", "monitor") else \
        argv[:2] + ["--run", str(run_dir)] + argv[2:]
    _one_line_naming(capsys, run(argv), option, largest)
    assert not run_dir.exists()
