"""Recording: tables, activation index alignment, resume after a kill, bad input."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from eventsae.recording import RecordConfig, record
from eventsae.rollouts import Rollouts
from eventsae.rundir import RunDirError
from eventsae.sites import SiteError
from eventsae.store import ActivationStore

SITES_FLOW = ["backbone.blocks.0.hook_resid_post", "expert.blocks.1.hook_resid_post"]


@pytest.fixture(scope="module")
def flow_ckpt(tmp_path_factory):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("pol_conftest", Path(__file__).parent / "policies" / "conftest.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = tmp_path_factory.mktemp("ckpt") / "tiny-flow"
    mod.tiny_policy("flow", seed=0).save(path)
    return path


def _cfg(ckpt, **over):
    base = dict(policy=str(ckpt), tasks=["reach-v3"], episodes_per_task=2, sites=SITES_FLOW, batch_size=2, max_steps=9)
    base.update(over)
    return RecordConfig(**base)


def test_record_writes_aligned_tables(tmp_path, flow_ckpt):
    summary = record(tmp_path / "run", _cfg(flow_ckpt))
    assert summary["episodes"] == 2
    ro = Rollouts.open(tmp_path / "run")
    steps = ro.steps()
    assert sorted(steps.episode.unique()) == [0, 1]
    assert list(steps[steps.episode == 0].t) == list(range(9))
    frames = ro.frames(0)
    assert frames.shape == (9, 64, 64, 3) and frames.dtype == np.uint8
    assert ro.states(0).shape[0] == 9
    # The first frame of the episode is the observation the policy saw at t=0, shared by both stores.
    bb = ActivationStore.open(tmp_path / "run" / "activations" / SITES_FLOW[0])
    ex = ActivationStore.open(tmp_path / "run" / "activations" / SITES_FLOW[1])
    ix = ex.index()
    # flow: a chunk every 4 steps (t = 0, 4, 8), 5 denoising steps, 8 action offsets each
    assert sorted(ix[ix.episode == 0].step.unique()) == [0, 4, 8]
    assert sorted(ix.denoise_step.unique()) == [0, 1, 2, 3, 4]
    assert (ix.aligned_step == ix.step + ix.action_offset).all()
    assert len(ix[ix.episode == 0]) == 3 * 5 * 8
    bix = bb.index()
    assert set(bix.token_kind) == {"image", "text", "state"} and (bix.action_offset == -1).all()
    assert bb.read(0, 4).shape == (4, 32) and np.isfinite(bb.read(0, bb.n_rows)).all()


def test_rerun_skips_and_other_config_is_refused(tmp_path, flow_ckpt):
    record(tmp_path / "run", _cfg(flow_ckpt))
    before = (tmp_path / "run" / "rollouts" / "episodes" / "episode_000000.parquet").stat().st_mtime_ns
    record(tmp_path / "run", _cfg(flow_ckpt))
    assert (tmp_path / "run" / "rollouts" / "episodes" / "episode_000000.parquet").stat().st_mtime_ns == before
    with pytest.raises(RunDirError, match="keys differ: episodes_per_task"):
        record(tmp_path / "run", _cfg(flow_ckpt, episodes_per_task=3))


def test_unknown_site_and_task_fail_before_any_rollout(tmp_path, flow_ckpt):
    with pytest.raises(SiteError, match="valid sites"):
        record(tmp_path / "run", _cfg(flow_ckpt, sites=["expert.blocks.9.hook_resid_post"]))
    with pytest.raises(ValueError, match="not tasks of the metaworld world"):  # refused by the config itself
        record(tmp_path / "run2", _cfg(flow_ckpt, tasks=["fly-v3"]))
    with pytest.raises(ValueError, match="not in suite 'default'"):  # a task of the world, not of the policy's suite
        record(tmp_path / "run2", _cfg(flow_ckpt, tasks=["basketball-v3"]))
    assert not (tmp_path / "run" / "rollouts").exists()


class _CountingEnv:
    """A Meta-World batch env that counts its steps (everything else is the wrapped env's)."""

    def __init__(self, env):
        self.env, self.steps = env, 0

    def step(self, actions, active=None):
        self.steps += 1
        return self.env.step(actions, active=active)

    def __getattr__(self, name):
        return getattr(self.env, name)


def test_record_builds_its_envs_with_the_given_factory(tmp_path, flow_ckpt):
    from eventsae.envs.base import meta_world_env_factory

    meta_world = meta_world_env_factory(image_size=64)
    built: list[tuple[str, int, _CountingEnv]] = []

    def counting(task: str, n: int):
        built.append((task, n, _CountingEnv(meta_world(task, n))))
        return built[-1][2]

    record(tmp_path / "run", _cfg(flow_ckpt, episodes_per_task=3, max_steps=5), env_factory=counting)
    # a 1-env probe for the state size, then one env per batch size: 2, then the last episode alone
    assert [(task, n) for task, n, _ in built] == [("reach-v3", 1), ("reach-v3", 2), ("reach-v3", 1)]
    steps = Rollouts.open(tmp_path / "run").steps()
    assert [env.steps for _, _, env in built] == [0, 5, 5] and len(steps) == 3 * 5

    def small_frames(task: str, n: int):
        return meta_world_env_factory(image_size=32)(task, n)

    with pytest.raises(ValueError, match="rendering 32x32 frames, but the record config asks for image_size=64"):
        record(tmp_path / "run2", _cfg(flow_ckpt), env_factory=small_frames)


def test_killed_recording_resumes_to_the_same_result(tmp_path, flow_ckpt):
    cfg = _cfg(flow_ckpt, episodes_per_task=4, max_steps=20, tasks=["reach-v3", "push-v3"])
    record(tmp_path / "ref", cfg)
    code = (
        "import sys; from eventsae.recording import RecordConfig, record; "
        f"record(sys.argv[1], RecordConfig.model_validate_json({cfg.model_dump_json()!r}))"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "killed")], env={**os.environ})
    ep_dir = tmp_path / "killed" / "rollouts" / "episodes"
    deadline = time.time() + 120
    while time.time() < deadline and not (ep_dir.exists() and len(list(ep_dir.glob("*.parquet"))) >= 2):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_done = len(list(ep_dir.glob("*.parquet")))
    assert 2 <= n_done < 8, "the kill should land mid-run"
    record(tmp_path / "killed", cfg)
    ref, got = Rollouts.open(tmp_path / "ref"), Rollouts.open(tmp_path / "killed")
    assert ref.episodes() == got.episodes()
    a, b = ref.steps(), got.steps()
    # Replayed episodes are recomputed in a new process, where BLAS may sum in another order:
    # identical up to float32 rounding, and identical in every discrete column.
    import pandas as pd
    pd.testing.assert_frame_equal(a.drop(columns=["action"]), b.drop(columns=["action"]), check_exact=False, atol=1e-4, rtol=0)
    np.testing.assert_allclose(np.stack(a.action.values), np.stack(b.action.values), atol=1e-4)
    for col in ["episode", "t", "task", "variation", "seed", "success", "instruction"]:
        assert a[col].equals(b[col])
    for site in SITES_FLOW:
        sa = ActivationStore.open(tmp_path / "ref" / "activations" / site)
        sb = ActivationStore.open(tmp_path / "killed" / "activations" / site)
        assert sa.n_rows == sb.n_rows
        for ep in sa.episodes():
            ia, ib = sa.index([ep]), sb.index([ep])
            np.testing.assert_allclose(sa.read_rows(ia.row.values), sb.read_rows(ib.row.values), atol=2e-2, rtol=1e-2)
            assert ia.drop(columns=["row"]).reset_index(drop=True).equals(ib.drop(columns=["row"]).reset_index(drop=True))


def test_full_disk_mid_episode_is_reported_and_resumable(tmp_path, flow_ckpt, monkeypatch):
    import errno

    import eventsae.store as store_mod

    real = store_mod.atomic_write_bytes
    calls = {"n": 0}

    def failing(path, data):
        calls["n"] += 1
        if "episode_000001" in str(path):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(store_mod, "atomic_write_bytes", failing)
    with pytest.raises(RunDirError, match="episode 1 .*No space left on device.*re-run to resume"):
        record(tmp_path / "run", _cfg(flow_ckpt))
    # Episode 0 is intact everywhere; episode 1 is not visible in the failing store.
    assert ActivationStore.open(tmp_path / "run" / "activations" / SITES_FLOW[0]).episodes() == [0]
    monkeypatch.setattr(store_mod, "atomic_write_bytes", real)
    record(tmp_path / "run", _cfg(flow_ckpt))
    record(tmp_path / "ref", _cfg(flow_ckpt))
    for site in SITES_FLOW:
        a = ActivationStore.open(tmp_path / "run" / "activations" / site)
        b = ActivationStore.open(tmp_path / "ref" / "activations" / site)
        assert a.episodes() == b.episodes() == [0, 1] and a.n_rows == b.n_rows
        np.testing.assert_array_equal(a.read(0, a.n_rows), b.read(0, b.n_rows))


def test_the_device_is_not_part_of_the_recordings_identity(tmp_path, flow_ckpt):
    """A recording resumes (or is found complete) under another --device, as an SAE does; other keys still count."""
    record(tmp_path / "run", _cfg(flow_ckpt, device="cpu"))
    again = record(tmp_path / "run", _cfg(flow_ckpt, device="auto"))
    assert again["new_episodes"] == 0
    assert record(tmp_path / "run", _cfg(flow_ckpt))["new_episodes"] == 0
    with pytest.raises(RunDirError, match="keys differ: episodes_per_task"):
        record(tmp_path / "run", _cfg(flow_ckpt, episodes_per_task=3, device="cpu"))
    with pytest.raises(ValueError, match="device"):
        _cfg(flow_ckpt, device="gpu")
