"""``--world libero`` through the command line: record with a built-in policy, then SAE and evaluate (slow).

Needs the ``libero`` extra.
"""

import json

import numpy as np
import pytest

from eventsae.envs.libero_suites import LIBERO_SUITES

pytest.importorskip("libero.libero", reason="the libero extra is not installed")

SITE = "backbone.blocks.1.hook_resid_post"
TASK = LIBERO_SUITES["libero_10"][0]  # the scene test_env_libero compiled last


def _record(run, policy: str, *extra: str) -> int:
    from eventsae.cli import run as cli

    return cli(["record", "--run", str(run), "--policy", policy, "--world", "libero", "--suite", "libero_10",
                "--tasks", TASK, "-n", "2", "--batch-size", "2", "--max-steps", "4", "--site", SITE, *extra])


def test_record_world_libero_with_a_builtin_policy(tmp_path, capsys):
    from eventsae.cli import run as cli
    from eventsae.envs.libero import LiberoBatchEnv
    from eventsae.layout import RunLayout
    from eventsae.rollouts import Rollouts
    from eventsae.store import ActivationStore

    run = tmp_path / "run"
    assert _record(run, "token-vla") == 0
    assert "recorded 2 episodes" in capsys.readouterr().out
    cfg = json.loads(RunLayout(run).rollouts_config.read_text())["config"]
    assert cfg["world"] == "libero" and cfg["suite"] == "libero_10" and cfg["tasks"] == [TASK]
    ro = Rollouts.open(run)
    steps = ro.steps()
    assert sorted(steps.episode.unique()) == [0, 1]
    ep = steps[steps.episode == 0]
    assert list(ep.t) == [0, 1, 2, 3] and set(ep.task) == {TASK}
    assert set(ep.instruction) == {"put both the alphabet soup and the tomato sauce in the basket"}
    assert np.stack(ep.action.to_numpy()).shape == (4, 4)  # the policy's 4-d actions, as it sent them
    assert np.isfinite(ep[["ee_x", "ee_y", "ee_z", "obj_x", "goal_x"]].to_numpy()).all()
    assert ep.ee_z.nunique() > 1  # the arm moved
    frames = ro.frames(0)
    assert frames.shape == (4, 64, 64, 3) and frames.dtype == np.uint8 and frames.std() > 10
    states = ro.states(0)
    with LiberoBatchEnv(TASK, 1, render=False) as env:
        assert states.shape == (4, env.state_dim)
        env.reset([int(ep.variation.iloc[0])], [int(ep.seed.iloc[0])])
        np.testing.assert_array_equal(env.get_states()[0], states[0])  # the recorded start is the env's reset
    ix = ActivationStore.open(run / "activations" / SITE).index()
    assert sorted(ix[ix.episode == 0].step.unique()) == [0, 1, 2, 3]
    table = next((run / "rollouts" / "episodes").glob("*.parquet"))
    before = table.stat().st_mtime_ns
    assert _record(run, "token-vla") == 0  # complete: skipped, nothing written again
    capsys.readouterr()
    assert table.stat().st_mtime_ns == before
    # evaluate of a LIBERO run in the default (Meta-World) world: one line naming --world, before any trial
    assert cli(["evaluate", "fidelity", "--run", str(run), "--site", SITE]) == 2
    err = capsys.readouterr().err
    assert "--world" in err and "recorded in the libero world" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_record_sae_and_evaluate_on_libero_with_the_flow_policy(tmp_path):
    from eventsae.cli import run as cli
    from eventsae.experiments.engine.db import TrialDB
    from eventsae.layout import RunLayout

    run = tmp_path / "run"
    assert _record(run, "flow-vla") == 0
    assert cli(["sae", "train", "--run", str(run), "--site", SITE, "--steps", "30", "--batch-size", "64",
                "--d-sae", "64", "--k", "4", "--no-progress"]) == 0
    assert cli(["evaluate", "fidelity", "--run", str(run), "--site", SITE, "--world", "libero", "--tasks", TASK,
                "--episodes", "2", "--batch-size", "2", "--max-steps", "3", "--no-progress"]) == 0
    db_path = RunLayout(run).trials_db
    with TrialDB.open(db_path) as db:
        trials = db.trials()
        engine_env = db.engine.env
    assert engine_env == "libero:image_size=64"
    assert len(trials) >= 4 and set(trials.task) == {TASK}  # baseline and reconstruction, 2 seeds each
    assert (trials.steps == 3).all()


@pytest.mark.slow
def test_a_7d_openvla_records_trains_an_sae_and_zeroes_out_on_libero(tmp_path, caplog):
    """A tiny 7-d OpenVLA LIBERO fine-tune (the released layout) by upstream's protocol, end to end on CPU:
    record (7-d actions, gripper ±1) -> SAE -> codes -> rank -> one zero-out trial on LIBERO."""
    import pandas as pd

    from eventsae.cli import run as cli
    from eventsae.layout import RunLayout
    from eventsae.policies.openvla import write_tiny_openvla
    from eventsae.rollouts import Rollouts

    ckpt = write_tiny_openvla(tmp_path / "tiny-openvla-7d", action_dim=7, seed=3, norm_key="libero_10_no_noops",
                              q01=[-0.9, -0.8, -0.9, -0.1, -0.1, -0.2, 0.0], q99=[0.9, 0.8, 0.9, 0.1, 0.1, 0.2, 1.0],
                              mask=[True] * 6 + [False])
    run, spec = tmp_path / "run", f"openvla:{ckpt}"
    with caplog.at_level("INFO", logger="eventsae.envs.worlds"):
        assert _record(run, spec, "--device", "cpu") == 0
    assert "protocol openvla-libero" in caplog.text and "centre crop 0.9" in caplog.text
    steps = Rollouts.open(run).steps()
    act = np.stack(steps.action.to_numpy())
    assert act.shape == (8, 7) and set(np.unique(act[:, 6])) <= {-1.0, 1.0}  # all 7 dims, the gripper binarised
    assert cli(["sae", "train", "--run", str(run), "--site", SITE, "--steps", "30", "--batch-size", "64",
                "--d-sae", "64", "--k", "4", "--no-progress"]) == 0
    rows = [(int(e), TASK, t, name, True) for e in sorted(steps.episode.unique()) for t, name in ((1, "early"),
                                                                                                 (3, "late"))]
    RunLayout(run).clusters.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"]).to_parquet(RunLayout(run).clusters,
                                                                                            index=False)
    assert cli(["codes", "--run", str(run), "--site", SITE, "--aggregation", "kind_mean:action", "--no-progress"]) == 0
    assert cli(["rank", "--run", str(run), "--site", SITE, "--k", "2", "--aggregation", "kind_mean:action",
                "--no-progress"]) == 0
    assert cli(["evaluate", "zero-out", "--run", str(run), "--site", SITE, "--world", "libero", "--tasks", TASK,
                "--episodes", "1", "--batch-size", "1", "--max-steps", "3", "--rankings", "event_aligned", "--k", "2",
                "--device", "cpu", "--no-progress"]) == 0
