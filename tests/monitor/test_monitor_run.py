"""`eventsae monitor train` on a recorded run, end to end: the built-in token VLA's own rollouts (some succeed, some
run out of steps), an SAE trained on them, the codes computed by the command, the three probes fitted and written."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from eventsae import rundir
from eventsae.layout import RunLayout
from eventsae.recording import RecordConfig, record
from eventsae.sae import SAETrainConfig, train_site

SITE = "backbone.blocks.3.hook_resid_post"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    run = tmp_path_factory.mktemp("mon") / "run"
    # 16 reach episodes cut at 50 steps: the default-suite token VLA succeeds on some and runs out on the others
    record(run, RecordConfig(policy="token-vla-default", suite="default", tasks=["reach-v3"], episodes_per_task=16,
                             sites=[SITE], batch_size=16, max_steps=50, activation_dtype="float32"))
    train_site(run, SITE, SAETrainConfig(d_sae=128, k=8, steps=60, batch_size=256, threads=1, device="cpu"),
               progress=False)
    return run


def test_monitor_train_fits_and_writes_its_probes_on_a_recorded_run(recorded):
    from eventsae.cli import _register_all, app
    from eventsae.rollouts import Rollouts

    ok = Rollouts.open(recorded).episode_table().set_index("episode")["success"]
    assert 3 <= int(ok.sum()) <= len(ok) - 3, ok.value_counts()  # both outcomes, as a monitor needs
    _register_all()
    res = CliRunner().invoke(app, ["monitor", "train", "--run", str(recorded), "--site", SITE, "--aggregation",
                                   "kind_mean:action", "--false-alarm", "0.2"])
    assert res.exit_code == 0, res.output
    out = RunLayout(recorded).monitor(SITE)
    assert rundir.is_complete(out)
    meta = json.loads((out / "monitor.json").read_text())
    assert meta["site"] == SITE and meta["false_alarm"] == 0.2
    metrics = pd.read_csv(out / "metrics.csv")
    assert len(metrics) == 3 and metrics.notna().any(axis=1).all()
    scores = pd.read_parquet(out / "scores.parquet")
    test_eps = set(scores["episode"])
    assert test_eps and test_eps <= set(int(e) for e in ok.index)
    # a failed episode's steps are labelled failing, a successful one's not
    for e, failed in scores.groupby("episode")["failed"].first().items():
        assert bool(failed) == (not bool(ok[e]))
    assert np.isfinite(scores["score"]).all()
    for probe in ("probe.npz", "probe_raw.npz", "probe_app_l.npz"):
        assert (out / probe).exists()


def test_split_seed_metrics_are_each_seeds_fit_and_the_table_their_spread(recorded, capsys):
    """benchmarks/monitor_seeds.py: one row per seed and probe, each seed's row equal to a monitor fitted on that
    seed; the table's cells are the mean ± SD over the seeds; nothing is written."""
    import importlib.util
    from pathlib import Path

    from eventsae.monitor.stage import MonitorConfig, split_seed_metrics

    cfg = MonitorConfig(site=SITE, false_alarm=0.2)
    before = sorted(p.name for p in RunLayout(recorded).monitor(SITE).parent.rglob("*")) \
        if RunLayout(recorded).monitor(SITE).parent.exists() else []
    df = split_seed_metrics(recorded, cfg, [0, 1, 2])
    assert list(df["seed"]) == [0, 0, 0, 1, 1, 1, 2, 2, 2] and set(df["probe"]) == {"sae", "raw", "app_l"}
    assert df.groupby("probe")["auroc_step"].nunique().max() > 1  # the split moves the figures
    again = split_seed_metrics(recorded, cfg, [1])
    pd.testing.assert_frame_equal(again.reset_index(drop=True), df[df["seed"] == 1].reset_index(drop=True))
    after = sorted(p.name for p in RunLayout(recorded).monitor(SITE).parent.rglob("*")) \
        if RunLayout(recorded).monitor(SITE).parent.exists() else []
    assert after == before
    spec = importlib.util.spec_from_file_location("monitor_seeds", Path(__file__).parents[2] / "benchmarks" / "monitor_seeds.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sae = df[df["probe"] == "sae"]["auroc_step"].to_numpy()
    row = [ln for ln in mod.table(df).splitlines() if ln.startswith("| SAE codes")][0]
    assert row.split(" | ")[1] == f"{sae.mean():.3f} ± {sae.std(ddof=1):.3f}"
