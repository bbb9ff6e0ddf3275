"""Interventions switched while an arm executes a chunk (``--edit-switch``), with and without real-time chunking.

Every test drives ``flow-vla`` (chunks of 4) through the server with a decoder-steering edit that moves its actions
by far more than the governor's per-step change limit, and reads the actions the arm executes as a chunk-executing
client runs them: the whole chunk (a broker), or, with real-time chunking, the next chunk asked for two steps into
the current one with an inference delay of one step and the leftovers passed in.
"""

from __future__ import annotations

import numpy as np
import pytest
from serve_helpers import SITE, Client, aligned_sae, control_key, obs_msg, plain_chunk, served_seed

from eventsae.interventions import DecoderSteering
from eventsae.serve.control import send_control
from eventsae.sites import patch

SEED = 3
ALPHA = 50.0  # rho of about 6.5 at the site: far above the default bound, so the tests raise it
STEER = {"op": "set", "site": SITE, "features": [0], "mode": "steer", "alpha": ALPHA}


def _plain(policy, sae, t: int, edited: bool) -> np.ndarray:
    msg = obs_msg(0)
    if not edited:
        return plain_chunk(policy, msg, served_seed(SEED, t))
    with patch(policy, SITE, DecoderSteering(sae, 0, ALPHA, None)):
        return plain_chunk(policy, msg, served_seed(SEED, t))


def _bounds(policy, sae, steps: range) -> tuple[float, float]:
    """(the largest per-step change of the unedited or the edited policy's executed actions, the largest change
    an immediate switch makes), over whole chunks run one after another."""
    own = 0.0
    for edited in (False, True):
        seq = np.concatenate([_plain(policy, sae, t, edited) for t in steps])
        own = max(own, float(np.abs(np.diff(seq, axis=0)).max()))
    jump = max(float(np.abs(_plain(policy, sae, t, True) - _plain(policy, sae, t, False)).max()) for t in steps)
    return own, jump


@pytest.fixture(scope="module")
def steered(flow_vla):
    sae = aligned_sae(flow_vla, obs_msg(0), 1.0)
    own, jump = _bounds(flow_vla, sae, range(0, 48, 4))
    # the governor's change limit: twice what the policy's own chunks need (BLEND_SHARE = 0.5), below the edit's jump
    max_delta = 2.05 * own
    assert jump > 1.2 * max_delta, (own, jump)
    return sae, max_delta


def _drive(srv, switches: dict[int, dict], steps: int, *, rtc: bool) -> tuple[np.ndarray, list[dict]]:
    """Run ``steps`` steps as a chunk-executing client does, sending the control message ``switches[i]`` before
    request i; returns the executed actions and the answers."""
    client, key = Client(srv.uri), control_key(srv)
    executed: list[np.ndarray] = []
    answers: list[dict] = []
    period, delay = (2, 1) if rtc else (4, 0)
    t, i, last = 0, 0, None
    while len(executed) < steps:
        if i in switches:
            send_control(srv.uri, switches[i], api_key=key)
        extra = {}
        if rtc and last is not None:
            extra = {"inference_delay": delay, "leftover_actions": last["actions"][period:]}
        last = client.infer(obs_msg(0, step=t, episode=1, seed=SEED, **extra))
        answers.append(last)
        assert last["execute_from"] == (delay if extra else 0)
        start = len(executed) - t  # rows of this chunk the arm already ran (the leftovers, during inference)
        executed.extend(last["actions"][start:period + (delay if rtc else 0)])
        t, i = t + period, i + 1
    return np.asarray(executed[:steps]), answers


def _served(serve, policy, sae, max_delta, mode, **over):
    return serve(policy, {SITE: sae}, edit_switch=mode, edit_blend_steps=2,
                 governor={"rho_max": 100.0, "max_delta": max_delta, **over})


@pytest.mark.parametrize("rtc", [False, True], ids=["chunks", "real-time-chunking"])
def test_blend_switch_on_and_off_never_jumps_past_the_change_limit(serve, flow_vla, steered, rtc):
    sae, max_delta = steered
    srv = _served(serve, flow_vla, sae, max_delta, "blend")
    executed, answers = _drive(srv, {2: STEER, 9: {"op": "off"}}, 64, rtc=rtc)
    assert np.abs(np.diff(executed, axis=0)).max() <= max_delta + 1e-6
    assert sum(a["governor"]["actions_rate_limited"] for a in answers) == 0  # the governor had nothing to clip
    # the edit reached full strength between the switches (whole chunks under it alone), and was off at the end
    full = [a for a in answers if a["switch"] == {"mode": "blend", "source_id": 1, "target_id": 1, "weight": 1.0}]
    assert full, [a["switch"] for a in answers]
    for a, edited in ((full[-1], True), (answers[-1], False)):
        ef = a["execute_from"]
        np.testing.assert_allclose(a["actions"][ef:], _plain(flow_vla, sae, a["t"], edited)[ef:], atol=1e-5)
    assert answers[-1]["switch"] == {"mode": "blend", "source_id": 2, "target_id": 2, "weight": 1.0}


@pytest.mark.parametrize("rtc", [False, True], ids=["chunks", "real-time-chunking"])
def test_an_immediate_switch_jumps_and_the_governor_clips_it(serve, flow_vla, steered, rtc):
    """The same run with the switch made immediate: the arm would jump past the limit, the governor clips it (so
    the test above fails for a server that switches immediately)."""
    sae, max_delta = steered
    srv = _served(serve, flow_vla, sae, max_delta, "immediate")
    _, answers = _drive(srv, {2: STEER, 9: {"op": "off"}}, 64, rtc=rtc)
    assert sum(a["governor"]["actions_rate_limited"] for a in answers) > 0


def test_boundary_switch_takes_over_where_the_executing_chunk_ends(serve, flow_vla, steered):
    """With real-time chunking, the rows of the switching answer at steps the last chunk still covers are
    unedited; the edit starts at the step that chunk ends."""
    sae, _ = steered
    srv = _served(serve, flow_vla, sae, 1.0, "boundary", action_low=-5.0, action_high=5.0)
    _, answers = _drive(srv, {2: STEER}, 16, rtc=True)
    sw = answers[2]  # asked at t=4, two rows of the chunk asked at t=2 left: rows 0 (the leftover) and 1 unedited
    assert sw["t"] == 4 and sw["switch"]["target_id"] == 1
    np.testing.assert_allclose(sw["actions"][0], answers[1]["actions"][2], atol=1e-6)
    np.testing.assert_allclose(sw["actions"][1], _plain(flow_vla, sae, 4, False)[1], atol=1e-5)
    np.testing.assert_allclose(sw["actions"][2:], _plain(flow_vla, sae, 4, True)[2:], atol=1e-5)
    np.testing.assert_allclose(answers[3]["actions"][1:], _plain(flow_vla, sae, 6, True)[1:], atol=1e-5)


def test_real_time_chunking_fields_are_checked(serve, flow_vla):
    srv = serve(flow_vla)
    client = Client(srv.uri)
    first = client.infer(obs_msg(0, step=0, episode=1, seed=SEED))
    with pytest.raises(RuntimeError, match="leftover_actions"):
        client.infer(obs_msg(0, step=2, episode=1, seed=SEED, inference_delay=1,
                             leftover_actions=first["actions"][2:] + 0.5))
    with pytest.raises(RuntimeError, match="inference_delay.*2 actions of its last chunk left"):
        client.infer(obs_msg(0, step=2, episode=1, seed=SEED, inference_delay=3))
    ok = client.infer(obs_msg(0, step=2, episode=1, seed=SEED, inference_delay=2,
                              leftover_actions=first["actions"][2:]))
    np.testing.assert_array_equal(ok["actions"][:2], first["actions"][2:])
    assert ok["execute_from"] == 2


def test_a_switch_back_during_a_blend_reverses_it_without_a_jump(serve, flow_vla, steered):
    sae, max_delta = steered
    srv = _served(serve, flow_vla, sae, max_delta, "blend")
    executed, answers = _drive(srv, {2: STEER, 3: {"op": "off"}}, 40, rtc=True)
    assert 0 < answers[2]["switch"]["weight"] < 1  # the blend had started when it was switched off
    assert answers[3]["switch"]["source_id"] == 1 and answers[3]["switch"]["target_id"] == 2
    assert np.abs(np.diff(executed, axis=0)).max() <= max_delta + 1e-6
    assert sum(a["governor"]["actions_rate_limited"] for a in answers) == 0
    assert answers[-1]["switch"] == {"mode": "blend", "source_id": 2, "target_id": 2, "weight": 1.0}


@pytest.mark.parametrize("option, value, valid", [("--edit-switch", "smooth", "blend, boundary, immediate"),
                                                  ("--monitor-action", "stop", "log, hold, edit-off")])
def test_the_command_refuses_an_unknown_switch_mode_or_monitor_action(option, value, valid):
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    _register_all()
    res = CliRunner().invoke(app, ["serve", "--run", "/nonexistent/run", option, value], terminal_width=200)
    text = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 2 and f"'{value}' is not one of {valid}" in text, res.output
