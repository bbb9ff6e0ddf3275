"""``eventsae serve --grpc-port N``: LeRobot's async-inference gRPC service beside the websocket.

LeRobot's robot client (``lerobot.async_inference.robot_client.RobotClient``, LeRobot 0.3-0.4; LeRobot 0.5 and later
replaced it by another transport) talks to a ``transport.AsyncInference`` service: ``Ready`` (a new client),
``SendPolicyInstructions`` (a pickled ``RemotePolicyConfig``), ``SendObservations`` (a client stream of
``Observation`` parts, ``TRANSFER_BEGIN/MIDDLE/END``, that together hold one pickled ``TimedObservation``) and
``GetActions`` (a pickled list of ``TimedAction``, or an empty message when there is nothing to answer). The
messages are the ones of ``lerobot_async.proto`` beside this file, with LeRobot's service, method and field names
and numbers; they are encoded here by hand (a bytes field and an enum), so neither protobuf nor a protoc step is
needed. The pickles are read only through :mod:`eventsae.serve.pickles` (restricted) and the answer is written
without pickling.

Each client (gRPC peer) is a session of the :class:`~eventsae.serve.server.PolicyServer`, under its connection
limits: its observations go through the same request path as websocket frames (parsing, episodes, the intervention
switch, the action governor, the monitor, the per-step logs), and its API key rules are the websocket's (loopback
without a key; anywhere else every call must carry ``authorization: Api-Key <key>`` metadata). Sequencing follows
LeRobot's policy server: the chunk of an observation with ``timestep`` k has the timesteps k, k+1, ... and the
timestamps of the observation plus ``i / lerobot_fps``; an observation whose timestep already has a chunk is
skipped unless ``must_go``; GetActions answers the latest observation not yet answered. The observation with
timestep k comes after the arm executed action k, so from the second chunk of an episode on, the chunk's row 0
repeats the action the arm executed (``inference_delay`` 1: LeRobot's client drops it) and the governor limits the
rows from there. ``Ready`` ends the session's episode (written to the run) and starts another.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from eventsae.serve.pickles import (
    PickleRefused,
    RemotePolicyConfigData,
    TimedObservationData,
    dump_timed_actions,
    load_policy_setup,
    load_timed_observation,
)
from eventsae.serve.protocol import RequestError

SERVICE = "transport.AsyncInference"
TRANSPORT = "lerobot-grpc"
TRANSFER_BEGIN, TRANSFER_MIDDLE, TRANSFER_END = 1, 2, 3
# LeRobot's client sends an observation in parts of 2 MiB (lerobot.transport.utils.CHUNK_SIZE).
MAX_PART_BYTES = 4 * 1024 * 1024
STATE_KEY = "observation.state"
IMAGE_PREFIX = "observation.images."
# The widths of eventsae's state inputs (eventsae.serve.protocol.OBSERVATION_KEYS).
STATE_WIDTHS = {"proprio": 4, "obj_pos": 3, "goal_pos": 3}


# -- the wire format (proto3: a varint or length-delimited field per number) ---------------------------------------

def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def encode_message(fields: dict[int, int | bytes]) -> bytes:
    """A proto3 message of varint (int) and bytes fields, defaults (0, b"") left out as proto3 does."""
    out = bytearray()
    for number, value in sorted(fields.items()):
        if isinstance(value, int):
            if value:
                out += _varint(number << 3) + _varint(value)
        elif value:
            out += _varint(number << 3 | 2) + _varint(len(value)) + value
    return bytes(out)


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    n = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("truncated or overlong varint")
        b = buf[i]
        n |= (b & 0x7F) << shift
        i, shift = i + 1, shift + 7
        if not b & 0x80:
            return n, i


def decode_message(buf: bytes) -> dict[int, int | bytes]:
    """The varint and bytes fields of a proto3 message (the last of a repeated number wins; fixed-width fields of
    another schema are skipped); ValueError for a malformed one."""
    out: dict[int, int | bytes] = {}
    i = 0
    while i < len(buf):
        key, i = _read_varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            out[number], i = _read_varint(buf, i)
        elif wire == 2:
            n, i = _read_varint(buf, i)
            if i + n > len(buf):
                raise ValueError("truncated field")
            out[number], i = bytes(buf[i:i + n]), i + n
        elif wire in (1, 5):
            i += 8 if wire == 1 else 4
        else:
            raise ValueError(f"unsupported wire type {wire}")
        if i > len(buf):
            raise ValueError("truncated field")
    return out


def _bytes_field(fields: dict[int, int | bytes], number: int) -> bytes:
    v = fields.get(number, b"")
    if not isinstance(v, bytes):
        raise ValueError(f"field {number} is not bytes")
    return v


class EndpointError(RuntimeError):
    """The gRPC endpoint cannot start (its port is taken, ...)."""


# -- sessions -------------------------------------------------------------------------------------------------------

@dataclass
class _Session:
    cid: int
    setup: RemotePolicyConfigData | None = None
    pending: TimedObservationData | None = None
    arrived: asyncio.Event = field(default_factory=asyncio.Event)
    predicted: set[int] = field(default_factory=set)
    first: bool = True  # the next observation starts an episode
    last_chunk: tuple[int, int] | None = None  # (first timestep, rows) of the last chunk answered


def _peer_host(peer: str) -> str:
    """The host of a gRPC peer string (``ipv4:127.0.0.1:5123``, ``ipv6:[::1]:5123``, ``unix:...``)."""
    kind, _, rest = peer.partition(":")
    if kind == "ipv6" and rest.startswith("["):
        return rest[1:rest.find("]")]
    if kind == "ipv4":
        return rest.rpartition(":")[0]
    return peer


class LeRobotEndpoint:
    """The gRPC server of one :class:`~eventsae.serve.server.PolicyServer` (started by it with ``grpc_port``)."""

    def __init__(self, server: Any):
        self.server = server
        self.cfg = server.cfg
        self.sessions: dict[str, _Session] = {}
        self._grpc: Any = None
        self.port = 0

    @property
    def address(self) -> tuple[str, int]:
        return self.cfg.host, self.port

    async def start(self) -> LeRobotEndpoint:
        import grpc

        handlers = {
            "Ready": grpc.unary_unary_rpc_method_handler(self.ready),
            "SendPolicyInstructions": grpc.unary_unary_rpc_method_handler(self.send_policy_instructions),
            "SendObservations": grpc.stream_unary_rpc_method_handler(self.send_observations),
            "GetActions": grpc.unary_unary_rpc_method_handler(self.get_actions),
        }
        # one socket per port (gRPC sets SO_REUSEPORT by default, which would let a second server share it)
        self._grpc = grpc.aio.server(options=[("grpc.so_reuseport", 0),
                                              ("grpc.max_receive_message_length", MAX_PART_BYTES + 1024),
                                              ("grpc.max_send_message_length", self.cfg.max_frame_bytes)])
        self._grpc.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
        host = self.cfg.host
        target = f"[{host}]:{self.cfg.grpc_port}" if ":" in host else f"{host}:{self.cfg.grpc_port}"
        try:
            self.port = self._grpc.add_insecure_port(target)
        except RuntimeError as exc:
            raise EndpointError(f"cannot listen on {target} (gRPC): {exc}") from exc
        if not self.port:
            raise EndpointError(f"cannot listen on {target} (gRPC)")
        await self._grpc.start()
        return self

    async def stop(self) -> None:
        if self._grpc is not None:
            await self._grpc.stop(grace=1.0)
            self._grpc = None
        for peer in list(self.sessions):
            await self.server.close_session(self.sessions.pop(peer).cid, "server stopped")

    # -- the calls ----------------------------------------------------------------------------------------------

    async def _session(self, context: Any, new: bool = False) -> _Session:
        """The caller's session (aborting the call for a missing or wrong key, or at a connection limit)."""
        import grpc

        key = dict(context.invocation_metadata() or ()).get("authorization", "")
        scheme, _, presented = str(key).partition(" ")
        authed = scheme == "Api-Key" and self.server.key_matches(presented.strip())
        if (key and not authed) or (self.server.require_auth and not authed):
            self.server.rejected += 1
            error = "invalid API key" if key else "API key required"
            self.server.steplog.line(kind="connection", status="rejected", error=error, transport=TRANSPORT)
            await context.abort(grpc.StatusCode.UNAUTHENTICATED,
                                f"{error} (metadata 'authorization: Api-Key <key>')")
        peer = str(context.peer())
        sess = self.sessions.get(peer)
        if sess is not None and not self.server.session_alive(sess.cid):
            del self.sessions[peer]
            await self.server.close_session(sess.cid)
            sess = None
        if sess is not None and new:  # Ready again: the episode ends (written), the session starts over
            await self.server.end_session_episode(sess.cid)
            sess = self.sessions[peer] = _Session(sess.cid)
        if sess is None:
            cid = self.server.open_session(_peer_host(peer), authed, TRANSPORT)
            if cid is None:
                await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "too many connections")
                raise AssertionError("unreachable")  # abort raises
            sess = self.sessions[peer] = _Session(cid)
        self.server.touch_session(sess.cid)
        return sess

    async def _refuse(self, context: Any, sess: _Session, error: str) -> None:
        import grpc

        self.server.steplog.line(kind="rejected", connection=sess.cid, status="rejected", error=error,
                                 transport=TRANSPORT)
        self.server.rejected += 1
        await context.abort(grpc.StatusCode.INVALID_ARGUMENT, error)

    async def ready(self, request: bytes, context: Any) -> bytes:
        await self._session(context, new=True)
        return b""

    async def send_policy_instructions(self, request: bytes, context: Any) -> bytes:
        sess = await self._session(context)
        try:
            setup = load_policy_setup(_bytes_field(decode_message(request), 1), self.cfg.max_frame_bytes)
            _features(setup)
        except (PickleRefused, ValueError) as exc:
            await self._refuse(context, sess, f"PolicySetup: {exc}")
            raise AssertionError("unreachable") from exc
        sess.setup = setup
        self.server.steplog.line(kind="control", connection=sess.cid, status="ok", op="policy_setup",
                                 transport=TRANSPORT, policy_type=setup.policy_type,
                                 pretrained_name_or_path=setup.pretrained_name_or_path,
                                 actions_per_chunk=setup.actions_per_chunk,
                                 note="the server serves its own policy; the client's policy fields are logged only")
        return b""

    async def send_observations(self, request_iterator: Any, context: Any) -> bytes:
        sess = await self._session(context)
        buf = bytearray()
        data = None
        try:
            async for part in request_iterator:
                fields = decode_message(part)
                state, chunk = fields.get(1, 0), _bytes_field(fields, 2)
                if state == TRANSFER_BEGIN:
                    buf = bytearray(chunk)
                elif state in (TRANSFER_MIDDLE, TRANSFER_END):
                    buf += chunk
                else:
                    raise ValueError(f"unknown transfer_state {state}")
                if len(buf) > self.cfg.max_frame_bytes:
                    raise PickleRefused(f"observation over the limit of {self.cfg.max_frame_bytes} bytes")
                if state == TRANSFER_END:
                    data = bytes(buf)
                    break
            if data is None:
                raise ValueError("the stream ended without a TRANSFER_END part")
            obs = load_timed_observation(data, self.cfg.max_frame_bytes)
        except (PickleRefused, ValueError) as exc:
            await self._refuse(context, sess, f"Observation: {exc}")
            raise AssertionError("unreachable") from exc
        if obs.must_go or obs.timestep not in sess.predicted:
            sess.pending = obs  # the latest wins, as in LeRobot's one-place observation queue
            sess.arrived.set()
        return b""

    async def get_actions(self, request: bytes, context: Any) -> bytes:
        sess = await self._session(context)
        try:
            await asyncio.wait_for(sess.arrived.wait(), self.cfg.lerobot_obs_wait_s)
        except TimeoutError:
            return b""  # LeRobot's Empty: the client asks again
        obs, sess.pending = sess.pending, None
        sess.arrived.clear()
        if obs is None:
            return b""
        try:
            msg = self._message(sess, obs)
        except RequestError as exc:
            self.server.steplog.line(kind="infer", connection=sess.cid, status="rejected", error=str(exc),
                                     transport=TRANSPORT)
            self.server.rejected += 1
            return b""
        out = await self.server.session_request(sess.cid, msg)
        if isinstance(out, str) or out.response is None:
            return b""  # logged by the server; no chunk: the arm holds once its queue runs out
        actions = np.asarray(out.response["actions"], np.float32)
        assert sess.setup is not None
        rows = actions[:sess.setup.actions_per_chunk]
        out.on_sent()
        sess.first = False
        sess.predicted.add(obs.timestep)
        sess.last_chunk = (obs.timestep, len(rows))
        data = dump_timed_actions(rows, obs.timestep, float(obs.timestamp), 1.0 / self.cfg.lerobot_fps)
        return encode_message({1: data})

    def _message(self, sess: _Session, obs: TimedObservationData) -> dict:
        """The eventsae observation of a LeRobot one (its state from the setup's state names, its first camera)."""
        if sess.setup is None:
            raise RequestError("an observation before SendPolicyInstructions: the server needs the client's "
                               "lerobot_features to read it")
        names, cams = _features(sess.setup)
        raw = obs.observation
        missing = [n for n in [*names, cams[0]] if n not in raw]
        if missing:
            raise RequestError(f"TimedObservation.observation lacks {missing[:5]} (named by lerobot_features)")
        try:
            state = np.array([float(np.asarray(raw[n]).reshape(-1)[0]) for n in names], np.float64)
        except (TypeError, ValueError, IndexError) as exc:
            raise RequestError(f"TimedObservation.observation: a state entry is not a number ({exc})") from exc
        msg: dict[str, Any] = {"image": np.asarray(raw[cams[0]]), "step": int(obs.timestep)}
        msg.update(split_state(state, self.server.spec.state_inputs))
        if isinstance(raw.get("task"), str) and raw["task"]:
            msg["prompt"] = raw["task"]
        if sess.first:
            msg["reset"] = True
        elif sess.last_chunk is not None and sess.last_chunk[0] <= obs.timestep < sum(sess.last_chunk):
            msg["inference_delay"] = 1  # row 0 is the action the arm executed before it observed (LeRobot's t)
        if not math.isfinite(float(obs.timestamp)):
            raise RequestError("TimedObservation.timestamp is not finite")
        return msg


def state_layout(state_inputs: tuple[str, ...]) -> list[tuple[str, int]]:
    """The policy's state inputs in the order LeRobot's ``observation.state`` concatenates them: proprio first."""
    return [(k, STATE_WIDTHS[k]) for k in ["proprio", *[s for s in state_inputs if s != "proprio"]]]


def split_state(state: np.ndarray, state_inputs: tuple[str, ...]) -> dict[str, np.ndarray]:
    """``observation.state`` cut into the policy's state inputs; RequestError for another width."""
    layout = state_layout(state_inputs)
    total = sum(w for _, w in layout)
    if len(state) != total:
        raise RequestError(f"{STATE_KEY} has {len(state)} entries; this policy takes {total}: "
                           + " + ".join(f"{k} ({w})" for k, w in layout) + ", in that order")
    out, i = {}, 0
    for k, w in layout:
        out[k], i = state[i:i + w].astype(np.float32), i + w
    return out


def _features(setup: RemotePolicyConfigData) -> tuple[list[str], list[str]]:
    """(the state's names, the cameras) from a setup's lerobot_features; ValueError without them."""
    feats = setup.lerobot_features
    state = feats.get(STATE_KEY)
    names = state.get("names") if isinstance(state, dict) else None
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ValueError(f"lerobot_features[{STATE_KEY!r}] must name the state's entries ('names')")
    cams = [k[len(IMAGE_PREFIX):] for k in feats if isinstance(k, str) and k.startswith(IMAGE_PREFIX)]
    if not cams:
        raise ValueError(f"lerobot_features names no camera ({IMAGE_PREFIX}<name>)")
    return names, cams


__all__ = ["EndpointError", "LeRobotEndpoint", "SERVICE", "STATE_WIDTHS", "split_state", "state_layout", "TRANSFER_BEGIN", "TRANSFER_MIDDLE", "TRANSFER_END", "decode_message",
           "encode_message"]
