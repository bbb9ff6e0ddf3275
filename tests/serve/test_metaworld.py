"""`eventsae serve` on Meta-World: a recorded episode replayed through the server reproduces its actions and
keyframes from the server's log (and the events stage runs on it), and openpi-client drives a closed-loop episode with a live zero-out switched on
and off mid-episode."""

import numpy as np
import pandas as pd
import pytest
from serve_helpers import SITE, Client, aligned_sae, plain_chunk, saved_sae

from eventsae.events.keyframes import KeyframesConfig, run_keyframes
from eventsae.events.stage import run_events
from eventsae.layout import RunLayout
from eventsae.recording import RecordConfig, record
from eventsae.rollouts import Rollouts
from eventsae.serve import BackgroundServer, ServeConfig
from eventsae.serve.control import send_control

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")
TASK = "reach-v3"


def env_msg(obs, **extra) -> dict:
    """What a robot-side client sends for row 0 of a batched observation."""
    return {"image": obs.image[0], "prompt": obs.instruction[0], "proprio": obs.proprio[0], "obj_pos": obs.obj_pos[0],
            "goal_pos": obs.goal_pos[0], "step": int(obs.step), "task": obs.task, **extra}


def test_replayed_episode_reproduces_actions_and_keyframes(tmp_path, token_vla):
    src = tmp_path / "recorded"
    record(src, RecordConfig(policy="token-vla-default", tasks=[TASK], episodes_per_task=1, batch_size=1, max_steps=40))
    recorded = Rollouts.open(src)
    steps = recorded.steps()
    frames = recorded.frames(0)
    fine = KeyframesConfig(eta=0.005)  # a short reach is nearly straight: a tight budget gives several keyframes
    run_keyframes(src, fine)
    with BackgroundServer(ServeConfig(run=tmp_path / "served", port=0), policy=token_vla, saes={}) as srv:
        client = Client(srv.uri)
        for t, row in steps.iterrows():
            ee = row[["ee_x", "ee_y", "ee_z"]].to_numpy(np.float32)
            out = client.infer({
                "image": frames[t], "prompt": row["instruction"], "proprio": np.append(ee, np.float32(row["gripper"])),
                "goal_pos": row[["goal_x", "goal_y", "goal_z"]].to_numpy(np.float32),
                "obj_pos": row[["obj_x", "obj_y", "obj_z"]].to_numpy(np.float32), "step": int(row["t"]), "episode": 0,
                "seed": int(row["seed"]), "variation": int(row["variation"]), "task": row["task"],
                "success": bool(row["success"])})
            np.testing.assert_array_equal(out["actions"][0], row["action"], err_msg=f"t={t}")
            assert out["governor"]["actions_limited"] == out["governor"]["actions_rate_limited"] == 0
        assert client.infer({"eventsae": {"op": "end_episode"}})["episode"] == 0
    served = Rollouts.open(tmp_path / "served").steps()
    for col in ("t", "ee_x", "ee_y", "ee_z", "gripper", "gripper_action", "success", "instruction", "task", "seed"):
        assert served[col].tolist() == steps[col].tolist(), col
    np.testing.assert_array_equal(np.stack(served["action"].to_numpy()), np.stack(steps["action"].to_numpy()))
    run_keyframes(tmp_path / "served", fine)
    want = pd.read_parquet(RunLayout(src).keyframes)
    got = pd.read_parquet(RunLayout(tmp_path / "served").keyframes)
    assert len(want) >= 2
    cols = ["t", "rank", "T", "ee_x", "ee_y", "ee_z", "gripper", "gripper_action", "success"]
    pd.testing.assert_frame_equal(got[cols], want[cols])
    run_events(tmp_path / "served")  # the events stage reads the served frames as it reads recorded ones
    clusters = pd.read_parquet(RunLayout(tmp_path / "served").clusters)
    # every keyframe but the episode's last step (AWE's forced endpoint, never an event) is an event
    assert sorted(clusters["t"].tolist()) == sorted(want.loc[~want["endpoint"].astype(bool), "t"].tolist())


def test_openpi_client_drives_metaworld_with_a_live_zero_out(tmp_path, token_vla):
    from eventsae.envs import make_env

    env = make_env(TASK, 1, image_size=64)
    try:
        obs = env.reset([3], [5])
        # an SAE whose zero-out moves the first observation's hidden state by rho = 0.4 (within the bound)
        sae_dir = saved_sae(aligned_sae(token_vla, env_msg(obs), 0.4), tmp_path / "sae-run")
        # immediate switching: each step's chunk is the plain or the edited one (a blend is test_chunk_switch.py's)
        cfg = ServeConfig(run=tmp_path / "served", port=0, saes=[sae_dir], policy="token-vla-default",
                          edit_switch="immediate")
        with BackgroundServer(cfg) as srv:  # policy and SAE loaded by name and folder, as the command does
            assert srv.server is not None and list(srv.server.control.saes) == [SITE]
            key = srv.server.key_file.read_text().strip() if srv.server.key_file else None
            client = Client(srv.uri)
            ids, differs = [], []
            for t in range(24):
                if t == 8:
                    send_control(srv.uri, {"op": "set", "site": SITE, "features": [0], "alpha": 0.0}, api_key=key)
                if t == 16:
                    send_control(srv.uri, {"op": "off"}, api_key=key)
                msg = env_msg(obs)
                out = client.infer(msg)
                base = plain_chunk(token_vla, msg, 0)
                ids.append(out["intervention_id"])
                differs.append(not np.array_equal(out["actions"], base))
                if out["intervention_id"] == 1:
                    assert out["governor"]["status"] == "edited" and out["governor"]["max_rho"] <= 0.5
                obs = env.step(out["actions"][:1])
            client.infer({"eventsae": {"op": "end_episode", "success": bool(obs.success[0])}})
    finally:
        env.close()
    assert ids == [0] * 8 + [1] * 8 + [2] * 8
    assert not any(differs[:8]) and not any(differs[16:]) and any(differs[8:16]), differs
    logged = Rollouts.open(tmp_path / "served").steps()
    assert logged["intervention_id"].tolist() == ids and logged["t"].tolist() == list(range(24))
