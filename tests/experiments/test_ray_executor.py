"""The Ray executor runs the same trials as the local one, on a private Ray that listens on loopback only.

Every test here starts Ray the way ``eventsae evaluate --executor ray`` does (``RayExecutor`` without an
address), in a process set up as a user's is: none of the variables that keep Ray on loopback, and Ray
imported with its default (clusters on), under which ``ray.init()`` used to listen on every interface.
Three Ray starts in all (~4 s and ~1 GB each).
"""

import ipaddress
import logging
import os
import socket

import pandas as pd
import pytest

ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")

from eventsae.experiments.engine import executors  # noqa: E402
from eventsae.experiments.engine.db import TrialDB, db_path  # noqa: E402
from eventsae.experiments.engine.executors import Listener, RayExecutor, RayExposureError  # noqa: E402
from eventsae.experiments.engine.runner import run_trials  # noqa: E402
from eventsae.experiments.engine.trials import Condition  # noqa: E402
from eventsae.experiments.toy import TOY_SITE, toy_engine, toy_factories  # noqa: E402
from eventsae.interventions import InterventionError  # noqa: E402

RAY_ENV = ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "RAY_USAGE_STATS_ENABLED", "RAY_ADDRESS")


@pytest.fixture
def user_env(monkeypatch):
    for k in RAY_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr(ray._private.ray_constants, "ENABLE_RAY_CLUSTER", True)  # Linux's default
    assert not ray.is_initialized()
    yield
    assert not ray.is_initialized(), "the executor left its Ray running"
    assert all(k not in os.environ for k in RAY_ENV), "the executor left Ray variables in the environment"


def _sockets(procs):
    """(process name, ip, port) of every listening TCP socket and unconnected UDP socket, read with psutil."""
    out = set()
    for p in procs:
        try:
            name = p.name()
            for c in p.net_connections(kind="inet"):
                if c.status == psutil.CONN_LISTEN or (c.type == socket.SOCK_DGRAM and not c.raddr):
                    out.add((name, c.laddr.ip, c.laddr.port))
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            pass
    return out


class Spy:
    """Wraps ``on_done``: at the first finished group (Ray is up, the actors are running) it records, from
    outside the executor, the sockets of this process (those added since the spy was made) and of every process
    started under it, the environment the run sees and Ray's node IP; afterwards, whether those processes are gone."""

    def __init__(self):
        self.me = psutil.Process()
        self.before = _sockets([self.me])
        self.children_before = {p.pid for p in self.me.children(recursive=True)}
        self.seen = None

    def wrap(self, executor):
        run = executor.run

        def spied(groups, conditions, on_done, **kw):
            def done(g, results):
                if self.seen is None:
                    self.procs = [p for p in self.me.children(recursive=True) if p.pid not in self.children_before]
                    self.seen = (_sockets([self.me]) - self.before) | _sockets(self.procs)
                    self.env = {k: os.environ.get(k) for k in RAY_ENV}
                    self.node_ips = {n["NodeManagerAddress"] for n in ray.nodes()}
                on_done(g, results)
            return run(groups, conditions, done, **kw)

        executor.run = spied
        return executor

    def ray_processes_gone(self):
        return not [p for p in self.procs if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


def _unmapped(ip):
    a = ipaddress.ip_address(ip)
    return str(a.ipv4_mapped) if isinstance(a, ipaddress.IPv6Address) and a.ipv4_mapped else str(a)


def _table(run):
    with TrialDB.open(db_path(run)) as db:
        df = db.trials(with_paths=True)
    df["ee_path"] = df["ee_path"].map(lambda a: a.tobytes())
    df["diagnostics"] = df["diagnostics"].map(lambda d: sorted(d.items()))
    return df.reset_index(drop=True)


def test_private_ray_listens_on_loopback_only_and_matches_local(tmp_path, user_env):
    engine = toy_engine(n_seeds=8, tasks=("reach-right", "reach-up"), batch_size=4)
    conds = [Condition(kind="latent_edit", site=TOY_SITE, features=(f,), alpha=0.0, token_kind="action") for f in (0, 2)]
    conds.append(Condition(kind="steer", site=TOY_SITE, features=(0,), alpha=0.5))
    spy = Spy()
    s = run_trials(db_path(tmp_path / "ray"), engine, conds, progress=False, executor=spy.wrap(RayExecutor(2)),
                   **toy_factories())
    assert s.n_run == 4 * 2 * 8
    names = {name for name, _, _ in spy.seen}
    assert {"gcs_server", "raylet"} <= names and sum(n.startswith("ray::TrialWorker") for n in names) >= 1, spy.seen
    exposed = sorted(x for x in spy.seen if _unmapped(x[1]) != "127.0.0.1")
    assert not exposed, f"Ray listens beyond 127.0.0.1: {exposed}"
    assert 8265 not in {port for _, _, port in spy.seen}  # no dashboard unless asked for
    assert spy.node_ips == {"127.0.0.1"}
    assert spy.env == {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0", "RAY_ADDRESS": None}
    assert ray._private.ray_constants.ENABLE_RAY_CLUSTER is True  # put back
    assert spy.ray_processes_gone()
    run_trials(db_path(tmp_path / "local"), engine, conds, progress=False, **toy_factories())
    pd.testing.assert_frame_equal(_table(tmp_path / "ray"), _table(tmp_path / "local"))


def _fake_exposure(monkeypatch):
    """Make the executor's own socket check also see a gcs_server on all interfaces (the real ones are on
    loopback: the test above), as Ray versions that cannot bind a service to loopback would show it."""
    real = executors.listeners
    fake = Listener(0, "gcs_server", "0.0.0.0", 6379)
    monkeypatch.setattr(executors, "listeners", lambda procs: real(procs) + [fake])


def test_nonloopback_service_stops_ray_and_refuses(tmp_path, user_env, monkeypatch):
    _fake_exposure(monkeypatch)
    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    engine = toy_engine(n_seeds=2, tasks=("reach-right",), batch_size=2)
    with pytest.raises(RayExposureError) as err:
        run_trials(db_path(tmp_path / "x"), engine, [Condition(kind="steer", site=TOY_SITE, features=(0,), alpha=0.5)],
                   progress=False, executor=RayExecutor(1), **toy_factories())
    msg = str(err.value)
    assert "gcs_server (pid 0) on 0.0.0.0:6379/tcp" in msg and "--ray-allow-nonloopback" in msg
    assert "--ray-address" in msg and "run code as you" in msg
    with TrialDB.open(db_path(tmp_path / "x")) as db:
        assert db.count() == 0
    left = [p for p in me.children(recursive=True) if p.pid not in before and p.status() != psutil.STATUS_ZOMBIE]
    assert not [p for p in left if p.name() in ("gcs_server", "raylet")], left


def test_allow_nonloopback_warns_then_validates_first(tmp_path, user_env, monkeypatch, caplog):
    # with the explicit flag the run goes on past the socket check (with a warning naming the service)
    # to validation, which still fails fast on bad input
    _fake_exposure(monkeypatch)
    engine = toy_engine(n_seeds=2, tasks=("reach-right",), batch_size=2)
    with caplog.at_level(logging.WARNING, logger=executors.__name__):
        with pytest.raises(InterventionError, match="out of range"):
            run_trials(db_path(tmp_path / "bad"), engine, [Condition(kind="latent_edit", site=TOY_SITE,
                                                                     features=(10_000,), alpha=0.0)],
                       progress=False, executor=RayExecutor(1, allow_nonloopback=True), **toy_factories())
    warned = [r.getMessage() for r in caplog.records if "beyond loopback" in r.getMessage()]
    assert len(warned) == 1 and "gcs_server (pid 0) on 0.0.0.0:6379/tcp" in warned[0], warned
    with TrialDB.open(db_path(tmp_path / "bad")) as db:
        assert db.count() == 0


@pytest.mark.parametrize("ip, loopback", [("127.0.0.1", True), ("::ffff:127.0.0.1", True), ("::1", True),
                                          ("127.0.0.2", True), ("0.0.0.0", False), ("::", False),
                                          ("192.0.2.2", False), ("::ffff:192.0.2.2", False), ("fe80::1%eth0", False)])
def test_listener_loopback(ip, loopback):
    assert Listener(1, "p", ip, 1).loopback is loopback


def test_listeners_reads_this_process():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        mine = [x for x in executors.listeners([psutil.Process()]) if x.port == port]
    assert [(x.ip, x.proto, x.loopback, x.pid) for x in mine] == [("127.0.0.1", "tcp", True, os.getpid())]


def test_private_ray_settings_cannot_be_overridden():
    with pytest.raises(ValueError, match="_node_ip_address"):
        RayExecutor(1, init_kwargs={"_node_ip_address": "0.0.0.0"})
    with pytest.raises(ValueError, match="dashboard_host"):
        RayExecutor(1, init_kwargs={"dashboard_host": "0.0.0.0"})
    with pytest.raises(ValueError, match="private local Ray only"):
        RayExecutor(1, address="auto", dashboard=True)
    assert RayExecutor(1, address="local").address is None  # "local" is the private Ray, not a bare ray.init


def test_cli_documents_and_passes_the_ray_flags(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    _register_all()
    runner = CliRunner()
    res = runner.invoke(app, ["evaluate", "zero-out", "--help"], env={"COLUMNS": "250", "TERM": "dumb"})
    assert res.exit_code == 0, res.output
    for flag in ("--ray-address", "--ray-dashboard", "--ray-allow-nonloopback"):
        assert flag in res.output
    text = " ".join(res.output.replace("│", " ").split())  # help wraps with the width of the option column
    assert "127.0.0.1" in text and "run code as you" in text

    made = []

    class Built(Exception):
        pass

    class FakeRay:
        def __init__(self, workers, **kw):
            made.append((workers, kw))
            raise Built

    monkeypatch.setattr(executors, "RayExecutor", FakeRay)
    base = ["evaluate", "zero-out", "--run", str(tmp_path), "--site", TOY_SITE, "--world", "toy", "--executor", "ray"]
    res = runner.invoke(app, base + ["--workers", "3"])
    assert isinstance(res.exception, Built)
    res = runner.invoke(app, base + ["--ray-dashboard", "--ray-allow-nonloopback"])
    assert isinstance(res.exception, Built)
    res = runner.invoke(app, base + ["--ray-address", "ray://head:10001"])
    assert isinstance(res.exception, Built)
    assert made == [(3, {"address": None, "dashboard": False, "allow_nonloopback": False}),
                    (2, {"address": None, "dashboard": True, "allow_nonloopback": True}),
                    (2, {"address": "ray://head:10001", "dashboard": False, "allow_nonloopback": False})]
    res = runner.invoke(app, base + ["--ray-address", "auto", "--ray-dashboard"])
    assert res.exit_code != 0 and "private local Ray" in res.output and len(made) == 3
