"""LeRobot's pi0, pi0.5 and SmolVLA on LIBERO through the command line, as a user runs them (slow; issue 28).

For each tiny type with the features of a LeRobot LIBERO fine-tune (``lerobot:pi0|pi05|smolvla``: 7-d actions, the
8-d state, the agent and wrist cameras; ``eventsae.policies.lerobot.tiny.LIBERO_LAYOUT``): ``eventsae record --world
libero`` by LeRobot's LIBERO protocol (stated in the log), ``sae train``, synthetic events, ``codes``, ``rank`` and one
``evaluate zero-out`` on LIBERO, on the CPU. Runs in the LeRobot environment with the libero extra
(scripts/lerobot_env.sh); skipped where LeRobot or LIBERO is absent.
"""

import numpy as np
import pytest

pytest.importorskip("lerobot.policies.smolvla.modeling_smolvla", reason="LeRobot is not installed (scripts/lerobot_env.sh)")
pytest.importorskip("libero.libero", reason="the libero extra is not installed (scripts/lerobot_env.sh installs it)")

from eventsae.envs.libero_suites import LIBERO_SUITES  # noqa: E402

SUITE = "libero_goal"
TASK = LIBERO_SUITES[SUITE][0]
SITE = "expert.blocks.1.hook_resid_post"  # the action expert's residual stream: action tokens, every denoising step
STEPS = 3


def _cli(*args: str) -> None:
    from eventsae.cli import run as cli

    assert cli([str(a) for a in args]) == 0, args


def _synthetic_events(run, steps) -> None:
    """Two recurring events per episode (t = 0 and the last step), the columns ``rank`` reads."""
    import pandas as pd

    from eventsae.layout import RunLayout

    rows = [(int(e), TASK, t, name, True) for e in sorted(steps.episode.unique())
            for t, name in ((0, "early"), (STEPS - 1, "late"))]
    RunLayout(run).clusters.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"]).to_parquet(RunLayout(run).clusters,
                                                                                            index=False)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["pi0", "pi05", "smolvla"])
def test_a_lerobot_policy_records_trains_an_sae_and_zeroes_out_on_libero(kind, tmp_path, caplog):
    from eventsae.experiments.engine.db import TrialDB
    from eventsae.layout import RunLayout
    from eventsae.rollouts import Rollouts

    run, spec = tmp_path / "run", f"lerobot:{kind}"
    with caplog.at_level("INFO", logger="eventsae.envs.worlds"):
        _cli("record", "--run", run, "--world", "libero", "--suite", SUITE, "--tasks", TASK, "--policy", spec,
             "-n", 2, "--batch-size", 2, "--max-steps", STEPS, "--site", SITE, "--device", "cpu")
    assert f"protocol lerobot-{kind}-libero" in caplog.text  # the protocol is stated before the episodes
    steps = Rollouts.open(run).steps()
    act = np.stack(steps.action.to_numpy())
    assert act.shape == (2 * STEPS, 7) and np.isfinite(act).all()  # LeRobot's LIBERO env steps with all 7 dims
    _cli("sae", "train", "--run", run, "--site", SITE, "--steps", 30, "--batch-size", 64, "--d-sae", 64, "--k", 4,
         "--threads", 2, "--no-progress")
    _synthetic_events(run, steps)
    agg = "kind_mean:action"
    _cli("codes", "--run", run, "--site", SITE, "--aggregation", agg, "--no-progress")
    _cli("rank", "--run", run, "--site", SITE, "--k", 2, "--aggregation", agg, "--no-progress")
    _cli("evaluate", "zero-out", "--run", run, "--site", SITE, "--world", "libero", "--tasks", TASK,
         "--episodes", 1, "--batch-size", 1, "--max-steps", STEPS, "--rankings", "event_aligned", "--k", 2,
         "--device", "cpu", "--no-progress")
    with TrialDB.open(RunLayout(run).trials_db) as db:
        trials = db.trials(with_paths=True)
    assert "baseline" in set(trials.condition) and set(trials.condition) - {"baseline"}
    base = trials[trials.condition == "baseline"].actions.iloc[0]
    assert base.shape == (STEPS, 7)
    edited = [a for c, a in zip(trials.condition, trials.actions) if c != "baseline"]
    assert any(a.shape == base.shape and np.abs(a - base).max() > 1e-6 for a in edited), \
        "no zero-out changed the actions the policy sent"
