"""The Ray executor runs the same trials as the local one (local Ray on 127.0.0.1)."""

import os

import pandas as pd
import pytest

# Keep Ray on loopback and offline (see DESIGN.md, Ray notes); set before ray is imported.
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
ray = pytest.importorskip("ray")

from eventsae.experiments.db import TrialDB, db_path  # noqa: E402
from eventsae.experiments.executors import RayExecutor  # noqa: E402
from eventsae.experiments.runner import run_trials  # noqa: E402
from eventsae.experiments.toy import TOY_SITE, toy_engine, toy_factories  # noqa: E402
from eventsae.experiments.trials import Condition  # noqa: E402
from eventsae.interventions import InterventionError  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", configure_logging=False,
             log_to_driver=False)
    try:
        assert ray.nodes()[0]["NodeManagerAddress"] == "127.0.0.1"
        yield ray
    finally:
        ray.shutdown()


def _table(run):
    with TrialDB.open(db_path(run)) as db:
        df = db.trials(with_paths=True)
    df["ee_path"] = df["ee_path"].map(lambda a: a.tobytes())
    df["diagnostics"] = df["diagnostics"].map(lambda d: sorted(d.items()))
    return df.reset_index(drop=True)


def test_ray_matches_local_and_validates_first(tmp_path, local_ray):
    engine = toy_engine(n_seeds=8, tasks=("reach-right", "reach-up"), batch_size=4)
    conds = [Condition(kind="latent_edit", site=TOY_SITE, features=(f,), alpha=0.0, token_kind="action") for f in (0, 2)]
    conds.append(Condition(kind="steer", site=TOY_SITE, features=(0,), alpha=0.5))
    s = run_trials(db_path(tmp_path / "ray"), engine, conds, progress=False, executor=RayExecutor(2), **toy_factories())
    assert s.n_run == 4 * 2 * 8
    run_trials(db_path(tmp_path / "local"), engine, conds, progress=False, **toy_factories())
    pd.testing.assert_frame_equal(_table(tmp_path / "ray"), _table(tmp_path / "local"))
    with pytest.raises(InterventionError, match="out of range"):
        run_trials(db_path(tmp_path / "bad"), engine, [Condition(kind="latent_edit", site=TOY_SITE, features=(10_000,),
                                                                 alpha=0.0)],
                   progress=False, executor=RayExecutor(1), **toy_factories())
    with TrialDB.open(db_path(tmp_path / "bad")) as db:
        assert db.count() == 0
