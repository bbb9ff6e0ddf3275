"""Executors: where batches of trials run.

Executors take groups of batches (:func:`~eventsae.experiments.engine.trials.plan_groups`;
a group's batches share one vectorised env) and call ``on_done(group, results per batch)``
as each group finishes.

``LocalExecutor`` runs groups in this process on one worker (the default).
``RayExecutor`` runs the same groups on a Ray cluster (``pip install eventsae[ray]``):
one :class:`~eventsae.experiments.engine.worker.TrialWorker` actor per worker, each with its
own policy instance, kept busy with up to ``inflight`` groups; results come back to
the driver, which alone writes the database, group by group as they finish.

Both validate every condition on a worker (building each intervention against the
real policy and SAEs) before the first rollout, so bad input fails fast.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import socket
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

from eventsae.experiments.engine.protocol import EnvFactory, PolicyFactory, SAEFactory
from eventsae.experiments.engine.trials import Batch, Condition, EngineConfig, TrialResult
from eventsae.experiments.engine.worker import TrialWorker

log = logging.getLogger(__name__)

OnDone = Callable[[list[Batch], list[list[TrialResult]]], None]


class Executor(Protocol):
    def run(self, groups: Sequence[list[Batch]], conditions: Sequence[Condition], on_done: OnDone, *,
            env_factory: EnvFactory, policy_factory: PolicyFactory, sae_factory: SAEFactory | None,
            engine: EngineConfig) -> None: ...

    def close(self) -> None:
        """Free the workers (their policies and envs)."""
        ...


class LocalExecutor:
    """In-process, one group at a time (``pipeline``: see :class:`~eventsae.experiments.engine.worker.TrialWorker`).

    The worker (its policy, SAEs and vectorised envs) is kept between sweeps run with the same
    factories and engine config, so a study of several experiments builds each env batch and
    loads the policy once, not once per experiment. :meth:`close` frees it.
    """

    def __init__(self, torch_threads: int | None = None, pipeline: bool | None = None):
        self.torch_threads, self.pipeline = torch_threads, pipeline
        self._worker: TrialWorker | None = None
        self._key: tuple | None = None

    def worker_for(self, env_factory, policy_factory, sae_factory, engine) -> TrialWorker:
        """The kept worker of these factories and engine config (a new one, the old closed, when they changed)."""
        key = (id(env_factory), id(policy_factory), id(sae_factory), engine.model_dump_json())
        if self._worker is None or self._key != key:
            self.close()
            self._worker = TrialWorker(env_factory, policy_factory, sae_factory, engine, self.torch_threads,
                                       pipeline=self.pipeline)
            self._key = key
            # keep the factories alive so that their ids cannot be reused by other objects
            self._factories = (env_factory, policy_factory, sae_factory)
        return self._worker

    def run(self, groups, conditions, on_done, *, env_factory, policy_factory, sae_factory, engine) -> None:
        worker = self.worker_for(env_factory, policy_factory, sae_factory, engine)
        worker.validate(list(conditions))
        for g in groups:
            on_done(g, worker.run_group(g))

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
        self._worker, self._key = None, None


class RayExposureError(RuntimeError):
    """A Ray service that eventsae started is reachable beyond loopback; eventsae stopped Ray."""


LOOPBACK = "127.0.0.1"
STOP_WAIT_S = 15.0  # how long a private Ray's processes get to exit after shutdown before they are killed
# Ray reads these from the environment (its children inherit them): RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 makes
# `_node_ip_address="127.0.0.1"` stick (otherwise Ray rewrites a loopback node IP into the machine's routable
# address, and gcs_server, raylet and every core worker then listen on all interfaces); RAY_USAGE_STATS_ENABLED=0
# stops usage reports.
_PRIVATE_RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
# init_kwargs the private local Ray sets itself; a caller may not override them.
_PRIVATE_RAY_KWARGS = ("address", "_node_ip_address", "include_dashboard", "dashboard_host")


@dataclass(frozen=True)
class Listener:
    """A socket that a process listens on (TCP) or receives on from anyone (UDP, no peer)."""

    pid: int
    process: str
    ip: str
    port: int
    proto: str = "tcp"

    @property
    def loopback(self) -> bool:
        try:
            ip = ipaddress.ip_address(self.ip.split("%")[0])
        except ValueError:
            return False
        if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped
        return ip.is_loopback

    def __str__(self) -> str:
        host = f"[{self.ip}]" if ":" in self.ip else self.ip
        return f"{self.process} (pid {self.pid}) on {host}:{self.port}/{self.proto}"


def _psutil():
    try:
        import psutil
    except ImportError as exc:  # pragma: no cover - psutil comes with eventsae[ray]
        raise RuntimeError("the ray executor checks Ray's sockets with psutil: pip install 'eventsae[ray]'") from exc
    return psutil


def listeners(procs) -> list[Listener]:
    """Listening TCP sockets and unconnected UDP sockets of ``procs`` (``psutil.Process``); raises
    ``PermissionError`` where a live process's sockets cannot be read."""
    psutil = _psutil()
    out = []
    for p in procs:
        try:
            conns = p.net_connections(kind="inet") if hasattr(p, "net_connections") else p.connections(kind="inet")
            name = p.name()
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            continue
        except psutil.AccessDenied as exc:
            raise PermissionError(f"cannot read the sockets of process {p.pid}") from exc
        for c in conns:
            tcp = c.type == socket.SOCK_STREAM
            if (tcp and c.status == psutil.CONN_LISTEN) or (c.type == socket.SOCK_DGRAM and not c.raddr):
                out.append(Listener(p.pid, name, c.laddr.ip, c.laddr.port, "tcp" if tcp else "udp"))
    return out


class _PrivateRay:
    """A Ray instance on this machine only, started by :class:`RayExecutor` when no address is given.

    Node IP 127.0.0.1 (which Ray keeps only with RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0: then gcs_server,
    raylet with its object manager, the core workers of the driver and of every worker, the runtime-env agent
    and, with ``ray[default]``, the dashboard agent, the metrics exporters and the dashboard all listen on
    127.0.0.1), dashboard off unless asked for (then on 127.0.0.1), usage statistics off. :meth:`check`
    lists every socket that the processes Ray started (and the sockets Ray added to this process) listen on
    and stops Ray if one is not on loopback.
    """

    def __init__(self, ray, *, dashboard: bool, allow_nonloopback: bool, init_kwargs: dict):
        self.ray, self.allow = ray, allow_nonloopback
        self.kwargs = dict(init_kwargs, address="local", _node_ip_address=LOOPBACK, include_dashboard=dashboard,
                           dashboard_host=LOOPBACK)
        self._saved_env: dict[str, str | None] = {}
        self._saved_cluster_flag = None
        self.warned: set[Listener] = set()

    def start(self) -> None:
        psutil = _psutil()
        me = psutil.Process()
        self._me = me
        self._children_before = {p.pid for p in me.children(recursive=True)}
        self._mine_before = {(x.ip, x.port, x.proto) for x in listeners([me])}
        if os.environ.get("RAY_ADDRESS"):
            log.info("RAY_ADDRESS is set but not used: without an address eventsae starts a private local Ray "
                     "(pass --ray-address to use a cluster)")
        for k, v in _PRIVATE_RAY_ENV.items():
            self._saved_env[k] = os.environ.get(k)
            os.environ[k] = v
        # Ray read RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER when it was imported; a Ray imported before this call
        # still has the default (clusters on), under which it turns node IP 127.0.0.1 into a routable one.
        consts = getattr(getattr(self.ray, "_private", None), "ray_constants", None)
        if consts is not None and hasattr(consts, "ENABLE_RAY_CLUSTER"):
            self._saved_cluster_flag = consts.ENABLE_RAY_CLUSTER
            consts.ENABLE_RAY_CLUSTER = False
        try:
            self.ray.init(**self.kwargs)
        except BaseException:
            self._restore()
            raise
        try:
            node_ip = self.ray.util.get_node_ip_address()
            if node_ip != LOOPBACK:
                self._refuse(f"Ray chose node IP {node_ip} instead of {LOOPBACK}", [])
            self.check()
        except BaseException:
            self.stop()
            raise

    def started_processes(self):
        """The driver (this process) and the processes Ray started under it."""
        return [self._me] + [p for p in self._me.children(recursive=True) if p.pid not in self._children_before]

    def sockets(self) -> list[Listener]:
        """Every socket the Ray processes listen on (this process: only those added since Ray started)."""
        found = listeners(self.started_processes())
        return [x for x in found if x.pid != self._me.pid or (x.ip, x.port, x.proto) not in self._mine_before]

    def check(self) -> list[Listener]:
        try:
            found = self.sockets()
        except PermissionError as exc:
            self._refuse(f"eventsae cannot check where Ray listens ({exc})", [])
            return []
        exposed = [x for x in found if not x.loopback]
        if exposed:
            self._refuse("these Ray services listen beyond loopback", exposed)
        log.debug("private Ray listens on %s", ", ".join(map(str, found)))
        return found

    def _refuse(self, what: str, exposed: list[Listener]) -> None:
        names = "".join(f"\n  {x}" for x in exposed)
        risk = "Ray's services have no authentication: anyone who can reach them can run code as you."
        if self.allow:
            new = [x for x in exposed if x not in self.warned]
            self.warned.update(exposed)
            if new or not exposed:
                log.warning("%s (allowed by --ray-allow-nonloopback):%s\n%s", what, names, risk)
            return
        self.stop()
        raise RayExposureError(
            f"{what}:{names}\n{risk} eventsae stopped Ray and did not run anything. Run on a cluster that "
            "you secure (--ray-address), or accept the exposure with --ray-allow-nonloopback.")

    def stop(self, wait_s: float = STOP_WAIT_S) -> None:
        """Shut Ray down and wait up to ``wait_s`` for every process it started to exit (``ray.shutdown`` only
        signals them; on busy cores they can outlive it by seconds, still listening), then kill the rest."""
        try:
            if self.ray.is_initialized():
                started = [p for p in self.started_processes() if p.pid != self._me.pid]
                self.ray.shutdown()
                self._reap(started, wait_s)
        finally:
            self._restore()

    @staticmethod
    def _reap(procs, wait_s: float) -> None:
        psutil = _psutil()
        _, alive = psutil.wait_procs(procs, timeout=wait_s)
        for p in alive:
            with contextlib.suppress(psutil.NoSuchProcess):
                log.warning("Ray process %s (pid %d) still running %.0f s after shutdown: killed", p.name(), p.pid, wait_s)
                p.kill()
        psutil.wait_procs(alive, timeout=5.0)

    def _restore(self) -> None:
        for k, v in self._saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        self._saved_env = {}
        if self._saved_cluster_flag is not None:
            self.ray._private.ray_constants.ENABLE_RAY_CLUSTER = self._saved_cluster_flag
            self._saved_cluster_flag = None


class RayExecutor:
    """Ray actors, one policy per actor.

    Where the actors run:

    * Ray already initialised in this process: that instance, as the caller set it up.
    * ``address`` (``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"``): an existing cluster that the user
      runs and secures (Ray's TLS, network isolation); eventsae only connects to it.
    * neither: a private Ray on this machine, reachable on 127.0.0.1 only (see :class:`_PrivateRay`),
      started with ``init_kwargs`` and shut down afterwards. ``RAY_ADDRESS`` is not used for it. eventsae
      checks the sockets of every Ray process it started, after start and once the actors are up, and if one
      listens beyond loopback it stops Ray and raises :class:`RayExposureError` before any trial runs,
      unless ``allow_nonloopback`` (then it logs a warning naming them). ``dashboard`` starts Ray's
      dashboard on 127.0.0.1 (needs ``ray[default]``).

    ``torch_threads`` per actor defaults to ``num_cpus_per_worker`` so actors do not oversubscribe their cores.
    """

    def __init__(self, num_workers: int = 2, *, address: str | None = None, num_cpus_per_worker: float = 1.0,
                 inflight: int = 2, torch_threads: int | None = None, init_kwargs: dict | None = None,
                 dashboard: bool = False, allow_nonloopback: bool = False):
        if num_workers < 1:
            raise ValueError("RayExecutor needs at least one worker")
        if address in ("", "local"):
            address = None  # "local" would start Ray without the private instance's settings
        self.num_workers, self.address, self.cpus = num_workers, address, num_cpus_per_worker
        self.inflight = max(1, inflight)
        self.torch_threads = torch_threads or max(1, int(num_cpus_per_worker))
        self.init_kwargs = dict(init_kwargs or {})
        fixed = sorted(set(self.init_kwargs) & set(_PRIVATE_RAY_KWARGS))
        if fixed:
            raise ValueError(f"init_kwargs may not set {', '.join(fixed)}: the private local Ray sets them itself "
                             "(use address= for a cluster, dashboard= for the dashboard)")
        if address is not None and dashboard:
            raise ValueError("dashboard applies to the private local Ray only; a cluster's dashboard is its own")
        self.dashboard, self.allow_nonloopback = dashboard, allow_nonloopback

    def close(self) -> None:
        """Nothing to free: each :meth:`run` shuts down the Ray it started (and its actors)."""

    @staticmethod
    def _ray():
        try:
            import ray.exceptions  # binds ray (which imports ray.exceptions itself); named so the checker knows it
        except ImportError as exc:  # pragma: no cover - exercised only without ray
            raise RuntimeError("the ray executor needs Ray: pip install 'eventsae[ray]'") from exc
        return ray

    def run(self, groups, conditions, on_done, *, env_factory, policy_factory, sae_factory, engine) -> None:
        ray = self._ray()
        private = connected = None
        if not ray.is_initialized():
            if self.address is None:
                private = _PrivateRay(ray, dashboard=self.dashboard, allow_nonloopback=self.allow_nonloopback,
                                      init_kwargs=self.init_kwargs)
                private.start()
            else:
                ray.init(address=self.address, **self.init_kwargs)
                connected = True
        # actor handles: Ray's ActorProxy types neither the built-in __ray_ready__ nor ray.kill's ActorHandle
        actors: list[Any] = []
        try:
            actor_cls = ray.remote(num_cpus=self.cpus)(TrialWorker)
            actors = [actor_cls.remote(env_factory, policy_factory, sae_factory, engine, self.torch_threads)
                      for _ in range(min(self.num_workers, max(1, len(groups))))]
            if private is not None:
                ray.get([a.__ray_ready__.remote() for a in actors])  # their worker processes listen now
                private.check()
            try:
                ray.get(actors[0].validate.remote(list(conditions)))
            except ray.exceptions.RayTaskError as err:
                raise err.as_instanceof_cause() from None
            queue = list(groups)
            pending: dict = {}
            free = {i: self.inflight for i in range(len(actors))}

            def submit() -> None:
                for i in free:
                    while free[i] > 0 and queue:
                        b = queue.pop(0)
                        pending[actors[i].run_group.remote(b)] = (i, b)
                        free[i] -= 1

            submit()
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                ref = ready[0]
                i, b = pending.pop(ref)
                free[i] += 1
                try:
                    results = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    raise err.as_instanceof_cause() from None
                on_done(b, results)
                submit()
        finally:
            if ray.is_initialized():
                for a in actors:
                    ray.kill(a)
            if private is not None:
                private.stop()
            elif connected:
                ray.shutdown()


__all__ = ["Executor", "Listener", "LocalExecutor", "RayExecutor", "RayExposureError", "listeners"]
