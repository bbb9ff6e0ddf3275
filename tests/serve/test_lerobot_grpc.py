"""`eventsae serve --grpc-port`: LeRobot's async-inference service, driven by a client built from eventsae's own message
schema (tests/serve/lerobot_helpers.py); LeRobot's own RobotClient drives it in tests/policies/test_lerobot_async.py."""

from __future__ import annotations

import ipaddress
import json
import os
import pickle

import grpc
import numpy as np
import pytest
from lerobot_helpers import SchemaClient, TimedObservation, lerobot_names, raw_observation
from serve_helpers import SITE, aligned_sae, config, control_key, obs_msg

from eventsae.serve import BackgroundServer, ServeError
from eventsae.serve.control import send_control
from eventsae.serve.lerobot_grpc import decode_message, encode_message, split_state

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")


def lines(srv, kind: str | None = None) -> list[dict]:
    rows = [json.loads(line) for line in srv.server.layout.serve_requests.read_text().splitlines()]
    return [r for r in rows if kind is None or r.get("kind") == kind]


def target(srv) -> str:
    return f"127.0.0.1:{srv.server.grpc.port}"


def test_wire_codec_round_trip_and_state_layout():
    msg = encode_message({1: 3, 2: b"abc" * 100})
    assert decode_message(msg) == {1: 3, 2: b"abc" * 100} and encode_message({1: 0, 2: b""}) == b""
    with pytest.raises(ValueError):
        decode_message(b"\x12\x05ab")
    parts = split_state(np.arange(7.0), ("proprio", "goal_pos"))
    assert list(parts) == ["proprio", "goal_pos"] and parts["goal_pos"].tolist() == [4.0, 5.0, 6.0]
    with pytest.raises(ValueError, match="proprio \\(4\\) \\+ obj_pos \\(3\\) \\+ goal_pos \\(3\\)"):
        split_state(np.arange(7.0), ("proprio", "obj_pos", "goal_pos"))


def test_chunks_with_timestamps_and_timesteps_through_the_governor(serve, flow_vla):
    srv = serve(flow_vla, grpc_port=0, lerobot_fps=20.0, lerobot_obs_wait_s=0.3, governor={"max_delta": 0.05})
    c = SchemaClient(target(srv), flow_vla)
    c.ready()
    c.setup(actions_per_chunk=50)
    c.send(TimedObservation(1000.0, 0, raw_observation(0), must_go=True))
    first = c.actions()
    assert [a.timestep for a in first] == [0, 1, 2, 3]
    assert [a.timestamp for a in first] == pytest.approx([1000.0, 1000.05, 1000.1, 1000.15])
    # the arm executed actions 0..2, observes (LeRobot labels the observation with the last action executed)
    c.send(TimedObservation(1000.2, 2, raw_observation(1)))
    second = c.actions()
    assert [a.timestep for a in second] == [2, 3, 4, 5]
    np.testing.assert_array_equal(second[0].action, first[2].action)  # row 0: the action the arm executed
    executed = np.stack([a.action for a in first[:3]] + [a.action for a in second[1:]])
    assert np.abs(np.diff(executed, axis=0)).max() <= 0.05 + 1e-6
    # a timestep that has its chunk is skipped unless must_go; the latest observation waiting is answered
    c.send(TimedObservation(1000.3, 2, raw_observation(2)))
    assert c.actions() == []
    c.send(TimedObservation(1000.3, 2, raw_observation(2), must_go=True))
    assert [a.timestep for a in c.actions()] == [2, 3, 4, 5]
    c.setup(actions_per_chunk=2)
    c.send(TimedObservation(1000.4, 4, raw_observation(3)))
    assert [a.timestep for a in c.actions()] == [4, 5]
    infer = [r for r in lines(srv, "infer") if r["status"] == "ok"]
    assert [r["t"] for r in infer] == [0, 2, 2, 4] and [r["execute_from"] for r in infer] == [0, 1, 1, 1]
    c.ready()  # a new episode: the first one is written as the websocket's end_episode writes it
    ended = [r for r in lines(srv, "control") if r.get("op") == "end_episode"]
    assert ended and ended[-1]["episode"] == 0
    c.send(TimedObservation(2000.0, 0, raw_observation(9), must_go=True))
    c.setup(actions_per_chunk=50)
    c.send(TimedObservation(2000.0, 0, raw_observation(9), must_go=True))
    assert [a.timestep for a in c.actions()] == [0, 1, 2, 3]
    c.close()
    assert [r["transport"] for r in lines(srv, "connection") if r.get("status") == "open"] == ["lerobot-grpc"]


def test_a_live_zero_out_reaches_the_grpc_client(serve, token_vla):
    msg = obs_msg(0)
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, msg, 0.4)}, grpc_port=0, edit_switch="immediate")
    c = SchemaClient(target(srv), token_vla)
    c.ready()
    c.setup()
    chunks = []
    for k, op in enumerate(["status", "set", "off"]):
        body = {"op": op, "site": SITE, "features": [0], "alpha": 0.0} if op == "set" else {"op": op}
        send_control(srv.uri, body, api_key=control_key(srv))
        c.send(TimedObservation(10.0 + k, k, raw_observation(0), must_go=True))
        chunks.append(c.actions())
    infer = lines(srv, "infer")
    assert [r["intervention_id"] for r in infer] == [0, 1, 2]
    assert [r["governor"]["status"] for r in infer] == ["ok", "edited", "ok"]
    assert infer[1]["governor"]["max_rho"] > 0 and len(chunks[1]) == 1


def _loopback(ip: str) -> bool:
    addr = ipaddress.ip_address(ip)
    mapped = getattr(addr, "ipv4_mapped", None)  # gRPC's dual-stack socket bound to 127.0.0.1 reads ::ffff:127.0.0.1
    return addr.is_loopback or (mapped is not None and mapped.is_loopback)


def test_the_grpc_endpoint_binds_loopback_and_needs_a_key_elsewhere(tmp_path, token_vla):
    psutil = pytest.importorskip("psutil")
    with pytest.raises(ServeError, match="without an API key"):
        with BackgroundServer(config(tmp_path, host="0.0.0.0", grpc_port=0), policy=token_vla, saes={}):
            pass
    with BackgroundServer(config(tmp_path, grpc_port=0), policy=token_vla, saes={}) as srv:
        assert srv.server is not None and srv.server.grpc is not None
        port = srv.server.grpc.port
        listening = [c.laddr for c in psutil.Process().net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN and c.laddr.port == port]
        assert listening and all(_loopback(a.ip) for a in listening)
        served = json.loads(srv.server.layout.serve_config.read_text())
        assert served["grpc_address"] == ["127.0.0.1", port]


def test_with_a_key_every_grpc_call_needs_it(serve, token_vla):
    key = "k" * 40
    srv = serve(token_vla, grpc_port=0, api_key=key)
    for presented in (None, "wrong-key" * 5):
        c = SchemaClient(target(srv), token_vla, api_key=presented)
        with pytest.raises(grpc.RpcError) as err:
            c.ready()
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED  # type: ignore[attr-defined]
        c.close()
    c = SchemaClient(target(srv), token_vla, api_key=key)
    c.ready()
    c.setup()
    c.send(TimedObservation(1.0, 0, raw_observation(0), must_go=True))
    assert len(c.actions()) == 1
    assert [r["error"] for r in lines(srv, "connection") if r["status"] == "rejected"] == [
        "API key required", "invalid API key"]


class _Gadget:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return os.system, (f"touch {self.path}",)


def test_malicious_and_oversized_observations_are_refused_and_the_server_goes_on(serve, token_vla, tmp_path):
    lerobot_names()
    srv = serve(token_vla, grpc_port=0, max_frame_bytes=300_000)
    c = SchemaClient(target(srv), token_vla)
    c.ready()
    c.setup()
    marker = tmp_path / "pwned"
    bad = [pickle.dumps(TimedObservation(1.0, 0, {**raw_observation(0), "x": _Gadget(marker)})),
           pickle.dumps(_Gadget(marker)),
           pickle.dumps(TimedObservation(1.0, 0, {**raw_observation(0), "front": np.zeros((400, 400, 3), np.uint8)}))]
    for data in bad:
        with pytest.raises(grpc.RpcError) as err:
            c.send(data, parts=3)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT  # type: ignore[attr-defined]
    assert not marker.exists()
    errors = [r["error"] for r in lines(srv, "rejected")]
    assert "not among the admitted types" in errors[0] and "posix.system" in errors[1] + errors[0]
    assert "over the limit" in errors[2]
    with pytest.raises(grpc.RpcError):
        c.setup(features={"observation.state": {"names": ["a"]}})  # no camera
    c.send(TimedObservation(1.0, 0, raw_observation(0), must_go=True))
    assert len(c.actions()) == 1  # the session goes on
