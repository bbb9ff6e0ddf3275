"""``eventsae serve``: an openpi-compatible websocket policy server with live interventions and a safety governor.

:func:`start_server` is the one way a server starts (the command calls it through :func:`serve_forever`; tests and
the benchmark through :class:`BackgroundServer`). It checks the bind address before anything listens: loopback
(127.0.0.0/8, ::1, localhost) by default, any other address only with an API key. With a key, every connection
must send ``Authorization: Api-Key <key>`` (as ``openpi_client.WebsocketClientPolicy(api_key=...)`` does),
compared in constant time; without one, the server generates a key for control messages and writes it to
``<run>/serve/api_key`` (mode 0600): inference connections on loopback need no key, control messages always do.

A connection gets the metadata frame, then each binary frame is answered in order (one request in flight per
connection): an observation (in the keys of the server's input map, :mod:`eventsae.serve.inputs`) by its chunk, a control message by its answer, anything malformed (not msgpack, not a
map, bad keys or arrays, a text frame) by a text frame naming the problem; frames over ``max_frame_bytes`` close
the connection (1009), and decoding a frame has a bounded cost (:mod:`eventsae.serve.frames`). A request not
answered within the governor's deadline gets a text frame, and its chunk, if it comes later, is dropped. No request
can stop the server or reach another connection's episode or arm.

Every chunk is composed across an intervention switch (:mod:`eventsae.serve.switch`: blend, boundary or immediate,
and the leftovers of real-time chunking) and goes through the action governor on the event loop just before it is
sent, from the position of the arm the connection drives where the chunk takes over
(:class:`~eventsae.serve.governor.Arms`), and becomes that arm's last chunk once it is sent. With ``--monitor``, each
answer carries the failure monitor's score, and a firing monitor can hold the arm or switch the edit off.

Connections: at most ``max_connections`` at once and ``max_connections_per_client`` from one address; at a limit,
the connection idle longest (``evict_idle_s`` without a frame, keyless ones first) is closed to admit the new one
(HTTP 503 when none is idle); a connection without a frame for ``idle_timeout_s`` is closed (1001). A connection
holds at most one open episode (``max_episode_mb``) and 2 queued frames beside the one being answered (the socket
is not read further until they are).

A server restarted on the same run continues its ids (:mod:`eventsae.serve.steplog`) and reuses the generated
``serve/api_key``. A write that fails at ``end_episode`` (a full disk) is answered by an error frame and the episode
kept for the next ``end_episode``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import itertools
import logging
import math
import os
import secrets
import signal
import socket
import threading
import time
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eventsae import devices
from eventsae.io import atomic_write_json, atomic_write_text
from eventsae.layout import RunLayout
from eventsae.protocols import SAELike
from eventsae.rundir import stage_lock
from eventsae.serve.config import ServeConfig
from eventsae.serve.control import ControlState, plain_value
from eventsae.serve.engine import Engine, Job, RowResult, action_horizon
from eventsae.serve.frames import FrameError, pack, unpack
from eventsae.serve.governor import DEFAULT_ARM, ActionGovernor, Arms
from eventsae.serve.inputs import input_map, translate
from eventsae.serve.monitor import MonitorError, ServedMonitor
from eventsae.serve.protocol import (
    CONTROL_KEY,
    ParsedRequest,
    RequestError,
    metadata,
    observation_spec,
    parse_observation,
)
from eventsae.serve.steplog import Entry, Episode, EpisodeEnd, StepLog, arm_jump
from eventsae.serve.switch import SwitchPlan
from eventsae.serve.switch import compose as compose_switch
from eventsae.serve.switch import plan as plan_switch

log = logging.getLogger(__name__)


class ServeError(RuntimeError):
    """The server cannot start as asked (bind address without a key, bad SAE set, busy port, ...)."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only loopback addresses (a literal address, or a name all of whose addresses are)."""
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass
    if host != "localhost":
        return False
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(str(i[4][0]).split("%")[0]).is_loopback for i in infos)


def check_bind(host: str, api_key: str | None) -> None:
    """ServeError unless ``host`` is loopback or an API key is set."""
    if not is_loopback(host) and not api_key:
        raise ServeError(f"refusing to listen on {host!r} without an API key: only loopback addresses (127.0.0.1, ::1, "
                         "localhost) may be served without one (set EVENTSAE_API_KEY or --api-key-file)")


def load_saes(paths: list[Path]) -> dict[str, SAELike]:
    """The SAEs of ``--sae`` folders, by the site each was trained at."""
    from eventsae.sae import load_sae

    out: dict[str, SAELike] = {}
    for p in paths:
        sae: Any = load_sae(p)  # a BatchTopKSAE, typed as the SAELike it is (its weights are Parameters)
        site = sae.site
        if not site:
            raise ServeError(f"{p}: the SAE does not record its site (cfg.json metadata hook_name)")
        if site in out:
            raise ServeError(f"two SAEs for site {site!r} ({p}); give one per site")
        out[site] = sae
    return out


def _presented_key(request: Any) -> tuple[str | None, bool]:
    """(the key in the Authorization header or None, whether the header is malformed)."""
    values = request.headers.get_all("Authorization")
    if not values:
        return None, False
    if len(values) > 1:
        return None, True
    scheme, _, key = values[0].partition(" ")
    if scheme != "Api-Key" or not key.strip():
        return None, True
    return key.strip(), False


@dataclass
class _Conn:
    """One open connection: its socket, peer address, whether it presented the key, and when it last sent a frame."""

    ws: Any  # None for a session of another transport (the LeRobot gRPC endpoint)
    peer: str
    authed: bool
    last_active: float
    busy: bool = False
    closed: bool = False  # a session of another transport closed by the server (evicted)
    arm: str | None = None  # the arm it drives, from its first observation
    ended: int = 0  # end_episode messages and client resets so far (a motion ends with each)
    gap: float = 0.0  # seconds between the previous answer (or the connect) and the frame being answered


@dataclass
class _Outgoing:
    """A chunk answer; once it is sent, ``on_sent`` records it as its arm's last chunk."""

    frame: bytes
    on_sent: Any
    response: dict | None = None  # the answer before packing (for the other transports)


class PolicyServer:
    """A running server (see the module docstring); made by :func:`start_server`."""

    def __init__(self, cfg: ServeConfig, policy: Any, saes: dict[str, SAELike]):
        self.cfg = cfg
        self.policy = policy
        # the served SAEs run on the policy's device: one copy of each is made there now (devices.module_on), which
        # the edits and the monitor then share; the SAEs passed in stay where they were
        self.device = devices.policy_device(policy)
        for sae in saes.values():
            if isinstance(sae, torch.nn.Module):
                devices.module_on(sae, self.device)
        self.layout = RunLayout(cfg.run)
        given = cfg.api_key.get_secret_value() if cfg.api_key is not None else None
        self.require_auth = bool(given)
        self.key_file: Path | None = None
        self.spec = observation_spec(policy)
        self.inputs = input_map(cfg.inputs)
        self.horizon = action_horizon(policy)
        try:
            self.action_governor = ActionGovernor(cfg.governor, self.spec.action_dim)
        except ValueError as exc:
            raise ServeError(str(exc)) from exc
        if self.layout.rollouts_config.exists():
            raise ServeError(f"{cfg.run} holds rollouts recorded by `eventsae record` ({self.layout.rollouts_config}); "
                             "serve into a run directory of its own")
        self._held = contextlib.ExitStack()  # one writer of rollouts/ at a time (a second server, or a record)
        self._held.enter_context(stage_lock(self.layout.rollouts))
        self.steplog = StepLog(cfg.run, image_size=self.spec.image_size, action_dim=self.spec.action_dim,
                               max_episode_bytes=int(cfg.max_episode_mb * (1 << 20)),
                               path_scale=cfg.action_path_scale)
        resumed = self.steplog.resumed
        self._key = (given or self._kept_key() or secrets.token_urlsafe(32)).encode()
        self.control = ControlState(policy, saes, on_change=lambda a: self.steplog.intervention(a.describe()),
                                    first_id=resumed.intervention)
        self.steplog.intervention(self.control.current.describe())
        try:
            self.monitor = None if cfg.monitor is None else ServedMonitor.load(cfg.monitor, saes)
        except (MonitorError, OSError, KeyError, ValueError) as exc:
            self.steplog.close_files()
            self._held.close()
            raise ServeError(str(exc) if isinstance(exc, MonitorError) else
                             f"{cfg.monitor}: not a monitor folder ({type(exc).__name__}: {exc})") from exc
        self.arms = Arms()
        for arm, chunk in resumed.arms.items():
            if chunk.shape[1:] == (self.spec.action_dim,) and (arm == DEFAULT_ARM or arm.startswith("robot:")):
                self.arms.sent(arm, chunk, -1, None, None)
        self.engine: Engine | None = None
        self._server: Any = None
        self.grpc: Any = None  # the LeRobot async-inference endpoint (eventsae.serve.lerobot_grpc), with --grpc-port
        self._connections: dict[int, _Conn] = {}
        self._ids = itertools.count(resumed.connection)
        self._request_ids = itertools.count(resumed.request)
        self.rejected = 0
        self.evicted = 0
        self._write_errors: dict[int, str] = {}
        self._closing: set[asyncio.Task] = set()  # closes of evicted connections under way

    def _inferring(self) -> int:
        """Open connections that have sent an observation (a connection that only sends control messages, such as
        an operator's, never joins a batch: the batcher does not wait for it)."""
        return sum(c.arm is not None for c in self._connections.values())

    def _kept_key(self) -> str | None:
        """The control key a previous server generated into this run, reused so that its holders keep working."""
        path = self.layout.serve_api_key
        if self.require_auth or not path.exists():
            return None
        try:
            key = path.read_text().strip()
        except (OSError, UnicodeDecodeError):
            return None
        if len(key) < 32 or any(c.isspace() for c in key):
            return None
        if path.stat().st_mode & 0o077:
            log.warning("serve: %s was readable by others; a new key replaces it", path)
            return None
        return key

    # -- lifecycle ----------------------------------------------------------------------------------

    async def start(self) -> PolicyServer:
        from websockets.asyncio.server import serve

        cfg = self.cfg
        if not self.require_auth:
            path = self.layout.serve_api_key
            if not (path.exists() and path.read_text().strip() == self._key.decode()):
                atomic_write_text(path, self._key.decode() + "\n")
            os.chmod(path, 0o600)
            self.key_file = path
        self.engine = Engine(self.policy, self.control, cfg.governor, max_batch=cfg.max_batch,
                             batch_window_s=cfg.batch_window_ms / 1000, threads=cfg.threads, horizon=self.horizon,
                             peers=self._inferring, monitor=self.monitor)
        self.engine.start()
        try:
            self._server = await serve(self._handler, cfg.host, cfg.port, process_request=self._process_request,
                                       max_size=cfg.max_frame_bytes, compression=None, max_queue=2, open_timeout=10,
                                       ping_interval=20, ping_timeout=20, close_timeout=2)
        except OSError as exc:
            await self.engine.stop()
            self.steplog.close_files()
            self._held.close()
            raise ServeError(f"cannot listen on {cfg.host}:{cfg.port}: {exc.strerror or exc}") from exc
        if cfg.grpc_port is not None:
            from eventsae.serve.lerobot_grpc import EndpointError, LeRobotEndpoint

            try:
                self.grpc = await LeRobotEndpoint(self).start()
            except EndpointError as exc:
                await self.close()
                raise ServeError(str(exc)) from exc
        atomic_write_json(self.layout.serve_config, {
            **cfg.model_dump(mode="json"), "address": list(self.address), "policy_name": self.metadata()["policy"],
            "grpc_address": None if self.grpc is None else list(self.grpc.address),
            "auth": "api key on every connection" if self.require_auth else "api key for control messages",
            "started": time.time()})
        log.info("serve: %s on ws://%s:%d", self.metadata()["policy"], *self.address[:2])
        return self

    @property
    def address(self) -> tuple:
        """The bound socket address (host, port[, ...]) of the first listening socket."""
        return tuple(self._server.sockets[0].getsockname())

    @property
    def sockets(self) -> list[socket.socket]:
        return list(self._server.sockets)

    async def close(self) -> None:
        if self.grpc is not None:
            await self.grpc.stop()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self.engine is not None:
            await self.engine.stop()
        for cid in list(self.steplog.open):
            ep = self.steplog.close(cid)
            if ep is not None:
                self._write(ep, None)
        self.steplog.close_files()
        self._held.close()

    def metadata(self) -> dict:
        g = self.cfg.governor
        meta = metadata(self.policy, horizon=self.horizon, sites=sorted(self.control.saes),
                        intervention_id=self.control.current.id, inputs=self.cfg.inputs,
                        observation_keys=None if self.inputs is None else self.inputs.keys(),
                        governor={"rho_max": g.rho_max, "edit_bound": g.edit_bound, "deadline_s": g.deadline_s,
                                  **self.action_governor.describe(), "edit_switch": self.cfg.edit_switch,
                                  "edit_blend_steps": self.cfg.edit_blend_steps})
        meta["monitor"] = None if self.monitor is None else {**self.monitor.describe(),
                                                             "action": self.cfg.monitor_action}
        meta["device"] = str(self.device)
        return meta

    # -- connections --------------------------------------------------------------------------------

    def key_matches(self, presented: str) -> bool:
        """Whether ``presented`` is the server's API key (constant time)."""
        return bool(presented) and hmac.compare_digest(presented.encode(), self._key)

    def _authorized(self, request: Any) -> bool:
        key, _ = _presented_key(request)
        return key is not None and hmac.compare_digest(key.encode(), self._key)

    async def _process_request(self, connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        key, malformed = _presented_key(request)
        if malformed or (key is not None and not self._authorized(request)):
            self.rejected += 1
            self.steplog.line(kind="connection", status="rejected", error="invalid API key")
            return connection.respond(HTTPStatus.UNAUTHORIZED, "invalid API key\n")
        if self.require_auth and key is None:
            self.rejected += 1
            self.steplog.line(kind="connection", status="rejected", error="API key required")
            return connection.respond(HTTPStatus.UNAUTHORIZED, "API key required (Authorization: Api-Key <key>)\n")
        if not self._admit(_peer(connection)):
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "too many connections\n")
        return None

    def _admit(self, peer: str) -> bool:
        """Whether a new connection from ``peer`` fits the connection limits (evicting an idle one if need be)."""
        for limit, admits in ((self.cfg.max_connections, lambda c: True),
                              (self.cfg.max_connections_per_client, lambda c: c.peer == peer)):
            if sum(map(admits, self._connections.values())) >= limit and not self._evict_idle(admits):
                self.rejected += 1
                self.steplog.line(kind="connection", status="rejected", error="too many connections", peer=peer)
                return False
        return True

    def _evict_idle(self, among) -> bool:
        """Close the connection ``among`` admits that is idle longest (at least ``evict_idle_s``; keyless first)."""
        now = time.monotonic()
        idle = [(c.authed, c.last_active, i) for i, c in self._connections.items()
                if among(c) and not c.busy and now - c.last_active >= self.cfg.evict_idle_s]
        if not idle:
            return False
        _, since, cid = min(idle)
        conn = self._connections.pop(cid)
        self.arms.release(cid)
        self.evicted += 1
        self.steplog.line(kind="connection", connection=cid, status="closed", peer=conn.peer,
                          error=f"idle for {now - since:.1f} s, closed to admit a new connection at the limit")
        if conn.ws is None:  # a session of another transport: its next call opens a new one
            conn.closed = True
            ep = self.steplog.close(cid)
            if ep is not None:
                self._write(ep, None)
            return True
        task = asyncio.get_running_loop().create_task(
            conn.ws.close(1001, "idle connection closed to admit another at the connection limit"))
        self._closing.add(task)
        task.add_done_callback(self._closing.discard)
        return True

    async def _handler(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        cid = next(self._ids)
        conn = _Conn(ws, _peer(ws), self._authorized(ws.request), time.monotonic())
        self._connections[cid] = conn
        try:
            await ws.send(pack(self.metadata()))
            while True:
                try:
                    async with asyncio.timeout(self.cfg.idle_timeout_s):  # no task per frame, as wait_for makes
                        message = await ws.recv()
                except TimeoutError:
                    self.steplog.line(kind="connection", connection=cid, status="closed",
                                      error=f"no frame for {self.cfg.idle_timeout_s:g} s (idle timeout)")
                    await ws.close(1001, f"idle for {self.cfg.idle_timeout_s:g} s")
                    break
                now = time.monotonic()
                conn.busy, conn.gap, conn.last_active = True, now - conn.last_active, now
                reply = await self._reply(cid, conn.authed, message)
                if isinstance(reply, _Outgoing):
                    await self._send_chunk(ws, reply)
                else:
                    await ws.send(reply)
                conn.busy, conn.last_active = False, time.monotonic()
        except ConnectionClosed:
            pass
        finally:
            self._connections.pop(cid, None)
            self.arms.release(cid)
            ep = self.steplog.close(cid)
            if ep is not None:
                await self._write_async(ep, None)

    async def _send_chunk(self, ws: Any, out: _Outgoing) -> None:
        """Send a chunk and record it as its arm's last; a client that does not take it in time is disconnected."""
        try:
            async with asyncio.timeout(self.cfg.governor.deadline_s):
                await ws.send(out.frame)
        except TimeoutError:
            ws.transport.abort()  # a frame cut mid-way: the connection cannot go on
            raise
        out.on_sent()

    async def _reply(self, cid: int, authed: bool, message: Any) -> bytes | str | _Outgoing:
        try:
            if isinstance(message, str):
                return self._reject(cid, "text frames are not requests: send binary msgpack frames")
            try:
                msg = unpack(message)
            except FrameError as exc:
                return self._reject(cid, f"malformed frame: {exc}")
            if not isinstance(msg, dict):
                return self._reject(cid, f"a request is a map, got {type(msg).__name__}")
            if CONTROL_KEY in msg:
                return await self._control(cid, authed, msg)
            return await self._infer(cid, msg)
        except Exception:  # a bug must not end the server or other connections
            log.exception("serve: unexpected error on connection %d", cid)
            return self._reject(cid, "internal server error (see the server's log)")

    def _reject(self, cid: int, error: str, kind: str = "rejected") -> str:
        self.rejected += 1
        self.steplog.line(kind=kind, connection=cid, status="rejected", error=error)
        return f"error: {error}"

    async def _control(self, cid: int, authed: bool, msg: dict) -> bytes | str:
        body = msg[CONTROL_KEY]
        if len(msg) != 1:
            return self._reject(cid, f"a control message is {{'{CONTROL_KEY}': {{...}}}} alone, got also "
                                     f"{sorted(str(k) for k in msg if k != CONTROL_KEY)[:5]}", "control")
        if not isinstance(body, dict) or not isinstance(body.get("op"), str):
            return self._reject(cid, "a control message is {'eventsae': {'op': ...}}", "control")
        if body["op"] == "end_episode":
            return await self._end_episode(cid, body)
        if not authed:
            return self._reject(cid, "control messages need a connection that presented the API key "
                                     "(Authorization: Api-Key <key>)", "control")
        try:
            reply = self.control.handle(body)
        except RequestError as exc:
            return self._reject(cid, str(exc), "control")
        self.steplog.line(kind="control", connection=cid, status="ok", op=body["op"],
                          intervention_id=reply["intervention_id"])
        return pack(reply)

    async def _end_episode(self, cid: int, body: dict) -> bytes | str:
        try:
            end = _episode_end(body)
        except RequestError as exc:
            return self._reject(cid, str(exc), "control")
        ep = self.steplog.close(cid)
        if cid in self._connections:
            self._connections[cid].ended += 1
        if ep is None or not ep.entries:
            self.steplog.line(kind="control", connection=cid, status="ok", op="end_episode", episode=None)
            return pack({"ok": True, "episode": -1})
        written = await self._write_async(ep, end)
        if written is None:
            self.steplog.reopen(cid, ep, end)
            error = (f"end_episode: episode {ep.id} could not be written to {self.layout.rollouts} "
                     f"({self._write_errors.get(ep.id, 'see the server log')}); it is kept: send end_episode again "
                     "once the disk has room (its requests are in serve/requests.jsonl)")
            return self._reject(cid, error, "control")
        self.steplog.line(kind="control", connection=cid, status="ok", op="end_episode", episode=written)
        return pack({"ok": True, "episode": written})

    # -- inference ----------------------------------------------------------------------------------

    async def _infer(self, cid: int, msg: dict) -> bytes | str | _Outgoing:
        received = time.perf_counter()
        try:
            parsed = parse_observation(translate(msg, self.inputs, self.cfg.default_prompt), self.spec)
            arm = self._arm(cid, parsed.robot)
            reset = self._client_reset(cid, parsed)
            ended, ep = self.steplog.place(cid, parsed)
        except (RequestError, ValueError) as exc:
            return self._reject(cid, str(exc), "infer")
        for done in (reset, ended):
            if done is not None:
                await self._write_async(done, None)
        assert parsed.step is not None and self.engine is not None
        rid = next(self._request_ids)
        last, k0 = self.arms.executed(arm, self._motion(cid, parsed), parsed.step)
        try:
            sw = plan_switch(self.cfg.edit_switch, self.control.current, last, k0, parsed, self.horizon)
        except RequestError as exc:
            return self._failed(cid, rid, ep, parsed, received, "error", str(exc))
        base_seed = ep.id if parsed.seed is None else parsed.seed
        job = Job(parsed, (base_seed * 1_000_003 + parsed.step) % (2**62), received,
                  asyncio.get_running_loop().create_future(), target=sw.target,
                  source=sw.source if sw.switching else None)
        deadline = self.cfg.governor.deadline_s
        # the deadline ends the wait by failing the job's future (the engine skips an expired job, and a result
        # that comes later finds its future done and is dropped): no task, shield or waiter per request
        timer = asyncio.get_running_loop().call_later(max(deadline - (time.perf_counter() - received), 0.0),
                                                      _expire, job)
        self.engine.queue.put_nowait(job)
        try:
            res: RowResult = await job.future
        except TimeoutError:
            return self._failed(cid, rid, ep, parsed, received, "deadline",
                                f"deadline exceeded: no chunk within {deadline:g} s")
        finally:
            timer.cancel()
        if res.error is not None:
            return self._failed(cid, rid, ep, parsed, received, "error", res.error, res)
        if res.actions is None:
            return self._failed(cid, rid, ep, parsed, received, "stop", "; ".join(res.reasons), res, prefix="stop")
        monitor = self._monitor_check(cid, res)
        if monitor is not None and monitor["fired"] and self.cfg.monitor_action == "hold":
            return self._failed(cid, rid, ep, parsed, received, "monitor_hold",
                                f"monitor: failure score {monitor['score']:.3f} above its threshold "
                                f"{monitor['threshold']:.3f}: hold", res)
        return self._answer(cid, rid, ep, parsed, received, res, arm, sw, monitor)

    def _monitor_check(self, cid: int, res: RowResult) -> dict | None:
        """The monitor's report of a result (None without a monitor); with ``edit-off``, a firing monitor switches
        an edit that is on off (logged as a control line of the monitor)."""
        if self.monitor is None or res.monitor_score is None:
            return None
        fired = res.monitor_score > self.monitor.threshold
        report = {"score": res.monitor_score, "threshold": self.monitor.threshold, "fired": fired,
                  "action": self.cfg.monitor_action}
        if fired and self.cfg.monitor_action == "edit-off" and self.control.current.spec is not None:
            reply = self.control.handle({"op": "off"})
            self.steplog.line(kind="control", connection=cid, status="ok", op="off", by="monitor",
                              monitor_score=res.monitor_score, intervention_id=reply["intervention_id"])
            report["switched_off"] = reply["intervention_id"]
        return report

    def _motion(self, cid: int, parsed: ParsedRequest) -> tuple:
        """What identifies the motion a request belongs to (see :class:`~eventsae.serve.governor.Arms`)."""
        conn = self._connections.get(cid)
        return cid, parsed.episode_key, conn.ended if conn is not None else 0

    def _client_reset(self, cid: int, parsed: ParsedRequest) -> Episode | None:
        """Close the connection's open episode when this request starts another by the reset rules (docs/serve.md,
        "Episodes"): a ``reset`` marker; or, on a request with neither ``step`` nor ``episode``, another prompt than
        the episode's, ``episode_gap_s`` since the previous answer, or an end-effector jump of more than ``episode_jump_m``
        (:func:`~eventsae.serve.steplog.arm_jump`). Returns the closed episode (to be written)."""
        ep = self.steplog.open.get(cid)
        if ep is None or not ep.entries or ep.pending_end is not None:
            return None
        conn = self._connections.get(cid)
        if not parsed.reset:
            if parsed.step is not None or parsed.episode_key is not None:
                return None  # the client's own fields decide (StepLog.place)
            gap = self.cfg.episode_gap_s
            late = gap > 0 and conn is not None and conn.gap >= gap
            jumped = self.cfg.episode_jump_m > 0 and arm_jump(ep, parsed, self.cfg.action_path_scale) > self.cfg.episode_jump_m
            if not late and not jumped and ep.entries[-1].parsed.obs.instruction[0] == parsed.obs.instruction[0]:
                return None
        self.steplog.close(cid)
        if conn is not None:
            conn.ended += 1  # a new motion: the arm ran its last chunk to the end
        return ep

    def _arm(self, cid: int, robot: str) -> str:
        """The arm connection ``cid`` drives (claimed at its first observation); ValueError for another one."""
        conn = self._connections.get(cid)
        if conn is None:  # not through the handler (a direct call)
            return self.arms.claim(cid, robot, self._open)
        if conn.arm is None:
            conn.arm = self.arms.claim(cid, robot, self._open)
        elif robot and conn.arm != f"robot:{robot}":
            raise ValueError(f"observation key 'robot': this connection drives {conn.arm!r}; one connection drives "
                             "one arm (open another connection for another robot)")
        return conn.arm

    def _open(self, cid: int) -> bool:
        """Whether connection ``cid`` is still open (not closed, nor closing, though its handler has not ended)."""
        from websockets.protocol import State

        conn = self._connections.get(cid)
        if conn is not None and conn.ws is None:
            return not conn.closed
        return conn is not None and conn.ws.state is State.OPEN

    def _governed(self, chunk: np.ndarray, delay: int, start: np.ndarray | None):
        """``chunk`` with its rows from ``delay`` on through the action governor from ``start`` (the rows before
        are leftovers the arm executes meanwhile, sent before)."""
        governed, arep = self.action_governor.apply(chunk[delay:], start)
        return np.concatenate([np.asarray(chunk[:delay], np.float32), governed]), arep

    def _answer(self, cid: int, rid: int, ep: Episode, parsed: ParsedRequest, received: float, res: RowResult,
                robot: str, sw: SwitchPlan, monitor: dict | None = None) -> _Outgoing:
        """The chunk composed across a switch (:mod:`eventsae.serve.switch`), after the action governor from the
        arm's position where it takes over."""
        assert parsed.step is not None and res.actions is not None
        step = parsed.step
        motion = self._motion(cid, parsed)
        before = self.arms.position(robot, motion, step)
        composed, chunk_switch = compose_switch(self.cfg.edit_switch, sw, res.actions, res.source_actions,
                                                blend_steps=self.cfg.edit_blend_steps,
                                                max_delta=self.action_governor.max_delta)
        actions, arep = self._governed(composed, sw.delay, self.arms.position(robot, motion, step + sw.delay))
        self.steplog.add(ep, Entry(step, rid, parsed, actions, res.intervention_id,
                                   math.nan if monitor is None else float(monitor["score"])))
        total_ms = 1000 * (time.perf_counter() - received)
        governor = {"status": res.status, "max_rho": res.edit.max_rho if res.edit else 0.0,
                    "clipped_tokens": res.edit.clipped_tokens if res.edit else 0, "actions_limited": arep.limited,
                    "actions_rate_limited": arep.rate_limited, "reasons": res.reasons}
        timing = {"infer_ms": res.infer_ms, "queue_ms": res.queue_ms, "total_ms": total_ms, "batch_size": res.batch_size}
        switch = {"mode": self.cfg.edit_switch, **chunk_switch.describe()}
        response: dict[str, Any] = {"actions": actions, "intervention_id": res.intervention_id, "request_id": rid,
                                    "episode": ep.id, "t": step, "governor": governor, "server_timing": timing,
                                    "execute_from": sw.delay, "switch": switch}
        if monitor is not None:
            response["monitor"] = monitor
        shadow_diff = shadow_actions = None
        if res.status == "shadow":
            # exactly what live mode would have sent in place of ``actions``: its chunk, through the same governor
            live = None if res.shadow_actions is None else self._governed(
                np.concatenate([composed[:sw.delay], res.shadow_actions[sw.delay:]]), sw.delay,
                self.arms.position(robot, motion, step + sw.delay))[0]
            shadow_actions = live
            shadow_diff = float("nan") if live is None else float(np.abs(live.astype(np.float64) - actions).max())
            response["shadow"] = {"status": res.shadow_status, "reasons": res.shadow_reasons,
                                  "max_abs_diff": shadow_diff, "edited_actions": live}
        self.steplog.line(kind="infer", connection=cid, request=rid, episode=ep.id, t=step, robot=robot,
                          status=res.status, intervention_id=res.intervention_id, actions=actions,
                          proprio=parsed.proprio, governor=governor, shadow_status=res.shadow_status,
                          shadow_max_abs_diff=shadow_diff, shadow_actions=shadow_actions, execute_from=sw.delay,
                          switch=switch, monitor=monitor, **timing)
        return _Outgoing(pack(response), lambda: self.arms.sent(robot, actions, step, motion, before, chunk_switch),
                         response)

    def _failed(self, cid: int, rid: int, ep: Episode, parsed: ParsedRequest, received: float, status: str,
                error: str, res: RowResult | None = None, prefix: str = "error") -> str:
        assert parsed.step is not None
        iid = res.intervention_id if res is not None else self.control.current.id
        score = math.nan if res is None or res.monitor_score is None else res.monitor_score
        self.steplog.add(ep, Entry(parsed.step, rid, parsed, None, iid, score))
        self.steplog.line(kind="infer", connection=cid, request=rid, episode=ep.id, t=parsed.step,
                          robot=self._connections[cid].arm if cid in self._connections else None, status=status,
                          error=error, intervention_id=iid, proprio=parsed.proprio,
                          monitor_score=None if math.isnan(score) else score,
                          total_ms=1000 * (time.perf_counter() - received))
        return f"{prefix}: {error} (request {rid}, intervention {iid})"

    # -- sessions of other transports (eventsae.serve.lerobot_grpc) -----------------------------------

    def open_session(self, peer: str, authed: bool, transport: str) -> int | None:
        """A connection id for a session of another transport, under the same connection limits as a websocket
        (None at a limit with none idle to evict); its requests go through :meth:`session_request`."""
        if not self._admit(peer):
            return None
        cid = next(self._ids)
        self._connections[cid] = _Conn(None, peer, authed, time.monotonic())
        self.steplog.line(kind="connection", connection=cid, status="open", peer=peer, transport=transport)
        return cid

    def session_alive(self, cid: int) -> bool:
        conn = self._connections.get(cid)
        return conn is not None and conn.ws is None and not conn.closed

    async def session_request(self, cid: int, msg: dict) -> _Outgoing | str:
        """An observation of session ``cid`` answered as a websocket frame is (the same parsing, episodes, switch,
        governor, monitor and logs): its chunk (``response``; call ``on_sent`` once it is sent) or the error text."""
        conn = self._connections[cid]
        now = time.monotonic()
        conn.busy, conn.gap, conn.last_active = True, now - conn.last_active, now
        try:
            out = await self._infer(cid, msg)
            return out.decode() if isinstance(out, bytes) else out
        except Exception:  # a bug must not end the server or other sessions
            log.exception("serve: unexpected error on connection %d", cid)
            return self._reject(cid, "internal server error (see the server's log)")
        finally:
            conn.busy, conn.last_active = False, time.monotonic()

    def touch_session(self, cid: int) -> None:
        conn = self._connections.get(cid)
        if conn is not None:
            conn.last_active = time.monotonic()

    async def end_session_episode(self, cid: int) -> None:
        """End the session's open episode (written as ``end_episode`` writes it; the next request starts another)."""
        await self._end_episode(cid, {"op": "end_episode"})

    async def close_session(self, cid: int, reason: str = "") -> None:
        conn = self._connections.pop(cid, None)
        self.arms.release(cid)
        if conn is not None:
            self.steplog.line(kind="connection", connection=cid, status="closed", peer=conn.peer, error=reason or None)
        ep = self.steplog.close(cid)
        if ep is not None:
            await self._write_async(ep, None)

    # -- episodes -----------------------------------------------------------------------------------

    def _write(self, ep: Episode, end: EpisodeEnd | None) -> int | None:
        try:
            written = self.steplog.write(ep, end)
        except Exception as exc:  # a full disk must not end the server; the request lines are still there
            log.exception("serve: episode %d could not be written", ep.id)
            text = f"{type(exc).__name__}: {exc}"[:300]
            self._write_errors[ep.id] = text
            self.steplog.line(kind="episode", episode=ep.id, status="write_failed", error=text)
            return None
        self._write_errors.pop(ep.id, None)
        return written

    async def _write_async(self, ep: Episode, end: EpisodeEnd | None) -> int | None:
        return await asyncio.get_running_loop().run_in_executor(None, self._write, ep, end)


def _expire(job: Job) -> None:
    """A request's deadline: the engine skips the job, and its waiter gets TimeoutError."""
    job.expired = True
    if not job.future.done():
        job.future.set_exception(TimeoutError())


def _peer(connection: Any) -> str:
    """The peer's host address of a connection (``?`` when the socket does not say)."""
    addr = getattr(connection, "remote_address", None)
    return str(addr[0]) if isinstance(addr, tuple) and addr else "?"


def _episode_end(body: dict) -> EpisodeEnd:
    from eventsae.serve.protocol import MAX_PATH_STEPS

    unknown = sorted(str(k) for k in set(body) - {"op", "executed", "ee_path", "gripper_path", "success"})
    if unknown:
        raise RequestError(f"end_episode: unknown keys {unknown}")
    body = {k: v if isinstance(v, np.ndarray) else plain_value(v) for k, v in body.items()}

    def path(key: str, width: int | None) -> np.ndarray | None:
        if key not in body:
            return None
        try:
            arr = np.asarray(body[key], dtype=np.float64) if isinstance(body[key], (list, np.ndarray)) else None
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.ndim != (2 if width else 1) or (width and arr.shape[1] != width) or len(arr) > MAX_PATH_STEPS:
            raise RequestError(f"end_episode: {key!r} must be a float array [n{', ' + str(width) if width else ''}]")
        if not np.isfinite(arr).all():
            raise RequestError(f"end_episode: {key!r} holds NaN or Inf")
        return arr

    executed = body.get("executed")
    if executed is not None and (not isinstance(executed, int) or isinstance(executed, bool) or executed < 1):
        raise RequestError(f"end_episode: 'executed' must be a positive integer, got {executed!r}")
    success = body.get("success")
    if success is not None and not isinstance(success, bool):
        raise RequestError(f"end_episode: 'success' must be a bool, got {success!r}")
    return EpisodeEnd(executed=executed, ee_path=path("ee_path", 3), gripper_path=path("gripper_path", None),
                      success=success)


async def start_server(cfg: ServeConfig, policy: Any = None, saes: dict[str, SAELike] | None = None) -> PolicyServer:
    """Check the bind address, load the policy (``cfg.policy``) and SAEs (``cfg.saes``) unless given, and listen."""
    check_bind(cfg.host, cfg.api_key.get_secret_value() if cfg.api_key is not None else None)
    policy = devices.open_policy_on(cfg.policy, cfg.device) if policy is None else policy
    saes = load_saes(cfg.saes) if saes is None else saes
    server = PolicyServer(cfg, policy, saes)
    return await server.start()


def serve_forever(cfg: ServeConfig, on_ready=None) -> None:
    """Run the server until SIGINT or SIGTERM (what ``eventsae serve`` calls); ``on_ready(server)`` once listening."""

    async def main() -> None:
        server = await start_server(cfg)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if on_ready is not None:
            on_ready(server)
        try:
            await stop.wait()
        finally:
            await server.close()

    asyncio.run(main())


class BackgroundServer:
    """A server on its own event loop in a background thread (tests, the benchmark): ``with BackgroundServer(cfg,
    policy=...) as srv: srv.uri``. It starts through :func:`start_server`, as the command does."""

    def __init__(self, cfg: ServeConfig, policy: Any = None, saes: dict[str, SAELike] | None = None,
                 timeout: float = 60.0):
        self.cfg, self._policy, self._saes, self.timeout = cfg, policy, saes, timeout
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="eventsae-serve-loop", daemon=True)
        self.server: PolicyServer | None = None

    def __enter__(self) -> BackgroundServer:
        self.thread.start()
        fut = asyncio.run_coroutine_threadsafe(start_server(self.cfg, self._policy, self._saes), self.loop)
        try:
            self.server = fut.result(self.timeout)
        except BaseException:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(self.timeout)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.server is not None:
            asyncio.run_coroutine_threadsafe(self.server.close(), self.loop).result(self.timeout)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(self.timeout)
        self.loop.close()

    @property
    def port(self) -> int:
        assert self.server is not None
        return int(self.server.address[1])

    @property
    def uri(self) -> str:
        assert self.server is not None
        host = self.server.address[0]
        return f"ws://{'[' + host + ']' if ':' in host else host}:{self.port}"

    def call(self, fn, *args):
        """Run ``fn(*args)`` on the server's loop (a coroutine function or a plain one) and return its result."""

        async def run():
            out = fn(*args)
            return await out if asyncio.iscoroutine(out) else out

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(self.timeout)


__all__ = ["ServeError", "PolicyServer", "start_server", "serve_forever", "BackgroundServer", "check_bind",
           "is_loopback", "load_saes"]
