"""Fixtures of the events tests (helpers live in events_synth.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from eventsae import rundir
from eventsae.rollouts import RolloutWriter

# the tests run with --import-mode=importlib: make the helper module importable
sys.path.insert(0, str(Path(__file__).resolve().parent))
from events_synth import TASKS, H, W, pick_place_episode, write_episode


@pytest.fixture
def pick_place_run(tmp_path: Path):
    """Factory: a run dir with ``n_episodes`` planted pick-and-place episodes per task."""

    def make(n_episodes: int = 4, tasks: dict = TASKS, seed: int = 0, policy: str | None = "token-vla") -> tuple[Path, dict]:
        rng = np.random.default_rng(seed)
        run = tmp_path / f"run_{seed}_{n_episodes}"
        writer = RolloutWriter(run / "rollouts", frame_shape=(H, W, 3), state_dim=2)
        truth = {}
        e = 0
        for task, (instr, colour) in tasks.items():
            for _ in range(n_episodes):
                ee, opening, g_action, obj, goal, bounds, close_t, open_t = pick_place_episode(rng)
                write_episode(writer, e, task, instr, ee, opening, g_action, obj, goal, colour=colour)
                truth[e] = {"bounds": bounds, "close": close_t, "open": open_t, "T": len(ee), "task": task}
                e += 1
        if policy is not None:
            (run / "rollouts" / "config.json").write_text(json.dumps({"config": {"policy": policy, "suite": "synthetic"}}))
            rundir.mark_complete(run / "rollouts", {"episodes": e})  # a finished recording, as `record` leaves it
        return run, truth

    return make
