"""`eventsae serve` security: loopback by default (checked on the command's own process), an API key for anything
else, constant-time key checks, unauthenticated connections and control messages refused, oversized and malformed
frames refused, and a fuzzed server that still answers a good client correctly."""

import hmac
import os
import signal
import socket
import subprocess
import sys
import time

import msgpack
import numpy as np
import psutil
import pytest
from serve_helpers import SITE, Client, aligned_sae, obs_msg, plain_chunk
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from eventsae.cli import run as cli_run
from eventsae.serve import BackgroundServer, ServeConfig, ServeError
from eventsae.serve.frames import pack, unpack
from eventsae.serve.server import check_bind, is_loopback

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")


def test_the_command_listens_on_loopback_only(tmp_path):
    """`eventsae serve` as a user starts it: every socket its process listens on is 127.0.0.1."""
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("EVENTSAE_API_KEY", None)
    proc = subprocess.Popen([sys.executable, "-m", "eventsae.cli", "serve", "--run", str(run), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert line.startswith("serving token-vla on ws://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() else "")
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        listening = [c.laddr for c in psutil.Process(proc.pid).net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN]
        assert listening and {a.ip for a in listening} == {"127.0.0.1"} and {a.port for a in listening} == {port}
        out = Client(f"ws://127.0.0.1:{port}").infer(obs_msg(0))
        assert out["actions"].shape == (1, 4)
        key_file = run / "serve" / "api_key"
        assert (key_file.stat().st_mode & 0o777) == 0o600
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
    assert (run / "serve" / "config.json").exists() and (run / "rollouts" / "episodes" / "episode_000000.parquet").exists()


def test_start_server_binds_loopback_by_default(tmp_path, token_vla):
    with BackgroundServer(ServeConfig(run=tmp_path, port=0), policy=token_vla, saes={}) as srv:
        assert srv.server is not None
        assert [s.getsockname()[0] for s in srv.server.sockets] == ["127.0.0.1"]


@pytest.mark.parametrize("host, loop", [("127.0.0.1", True), ("127.0.0.2", True), ("::1", True), ("[::1]", True),
                                        ("localhost", True), ("0.0.0.0", False), ("::", False),
                                        ("192.168.1.20", False), ("10.0.0.1", False), ("robot.lab.example", False)])
def test_anything_but_loopback_needs_an_api_key(host, loop):
    assert is_loopback(host) is loop
    if loop:
        check_bind(host, None)
    else:
        with pytest.raises(ServeError, match="without an API key"):
            check_bind(host, None)
    check_bind(host, "a-key")


def test_the_command_refuses_a_public_address_without_a_key(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("EVENTSAE_API_KEY", raising=False)
    assert cli_run(["serve", "--run", str(tmp_path / "run"), "--host", "0.0.0.0", "--port", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refusing to listen on '0.0.0.0' without an API key" in err[0]
    assert not (tmp_path / "run").exists()


def test_api_key_required_wrong_and_right(serve, token_vla, monkeypatch):
    calls = []
    real = hmac.compare_digest
    monkeypatch.setattr(hmac, "compare_digest", lambda a, b: calls.append(1) or real(a, b))
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, obs_msg(0), 0.4)}, api_key="s3cret-key")
    for key, why in ((None, "API key required"), ("wrong", "invalid API key"), ("s3cret-ke", "invalid API key")):
        with pytest.raises(InvalidStatus) as exc:
            Client(srv.uri, api_key=key)
        assert exc.value.response.status_code == 401 and why in exc.value.response.body.decode()
    with pytest.raises(InvalidStatus):  # another scheme is refused too
        connect(srv.uri, additional_headers={"Authorization": "Bearer s3cret-key"})
    client = Client(srv.uri, api_key="s3cret-key")
    np.testing.assert_array_equal(client.infer(obs_msg(0))["actions"], plain_chunk(token_vla, obs_msg(0), 0))
    assert client.infer({"eventsae": {"op": "off"}})["intervention_id"] == 1
    assert calls  # the key was compared in constant time
    assert srv.server.key_file is None and not srv.server.layout.serve_api_key.exists()
    assert "s3cret" not in srv.server.layout.serve_config.read_text()


def test_oversized_frames_close_only_their_connection(serve, token_vla):
    srv = serve(token_vla, max_frame_bytes=100_000)
    good = Client(srv.uri)
    with connect(srv.uri, max_size=None) as ws:
        ws.recv()
        ws.send(b"\0" * 200_000)
        with pytest.raises(ConnectionClosed) as exc:
            ws.recv(timeout=5)
        assert exc.value.rcvd is not None and exc.value.rcvd.code == 1009
    np.testing.assert_array_equal(good.infer(obs_msg(0))["actions"], plain_chunk(token_vla, obs_msg(0), 0))


def _hostile_frames(rng: np.random.Generator, n: int) -> list:
    valid = pack(obs_msg(0))
    out: list = []
    for i in range(n):
        kind = i % 8
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(1, 2000))))
        elif kind == 1:
            out.append(valid[: int(rng.integers(1, len(valid)))])
        elif kind == 2:  # a valid frame with bytes flipped
            b = bytearray(valid)
            for j in rng.integers(0, len(b), 5):
                b[j] = int(rng.integers(0, 256))
            out.append(bytes(b))
        elif kind == 3:
            out.append("text frame " + str(i))
        elif kind == 4:
            out.append(msgpack.packb([1, 2, {"a": None}]))
        elif kind == 5:
            out.append(msgpack.packb({b"__ndarray__": True, b"data": rng.bytes(16), b"dtype": "<f8",
                                      b"shape": [int(rng.integers(0, 2**40))] * 2}))
        elif kind == 6:
            out.append(pack({**obs_msg(0), "image": rng.integers(0, 255, (64, 64), dtype=np.uint8)}))
        else:
            out.append(pack({"eventsae": {"op": "set", "site": SITE, "features": [0]}}))
    return out


def test_fuzzed_server_still_serves_a_good_client(serve, token_vla):
    srv = serve(token_vla, saes={SITE: aligned_sae(token_vla, obs_msg(0), 0.4)})
    good = Client(srv.uri)
    expected = plain_chunk(token_vla, obs_msg(0), 0)
    rng = np.random.default_rng(0)
    answered = 0
    for _ in range(3):
        with connect(srv.uri, max_size=None) as ws:
            ws.recv()
            for i, frame in enumerate(_hostile_frames(rng, 100)):
                ws.send(frame)
                reply = ws.recv(timeout=5)
                if i % 8 == 2 and isinstance(reply, bytes):  # bytes flipped inside the image: still an observation
                    assert unpack(reply)["actions"].shape == (1, 4)
                else:
                    assert isinstance(reply, str) and reply.startswith("error: ")
                answered += 1
        np.testing.assert_array_equal(good.infer(obs_msg(0))["actions"], expected)
    for junk in (b"GET / HTTP/1.1\r\nHost: x\r\n", rng.bytes(3000), b"\x16\x03\x01\x02\x00" + rng.bytes(100), b""):
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as raw:
            raw.sendall(junk)
            raw.shutdown(socket.SHUT_WR)
            try:
                raw.recv(4096)
            except (ConnectionResetError, TimeoutError):
                pass
    time.sleep(0.1)
    assert answered == 300 and srv.server.rejected >= 250
    out = good.infer(obs_msg(0))
    np.testing.assert_array_equal(out["actions"], expected)
    assert out["intervention_id"] == 0  # no unauthenticated control message got through
