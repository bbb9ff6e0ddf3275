"""The VLM labelling client against a local chat-completions server on 127.0.0.1.

The server answers each POST from a script: good replies, malformed ones, slow ones,
429 and 500 errors; a closed port stands for an endpoint that is down.
"""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pandas as pd
import pytest

from eventsae.events.keyframes import run_keyframes
from eventsae.events.labels import AnnotateConfig, run_annotate
from eventsae.events.stage import EventsConfig, run_events
from eventsae.events.vlm import (
    PHASES,
    ChatClient,
    ReplyError,
    build_messages,
    build_prompt,
    parse_reply,
    request_label,
)
from eventsae.layout import RunLayout

GOOD = json.dumps({"phrase": "closing the gripper on the block", "phase": "immobilization"})


class ScriptedServer:
    """Chat-completions server whose replies follow a script (the last entry repeats)."""

    def __init__(self, script):
        self.script = list(script)
        self.requests = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append({"path": self.path, "body": body, "headers": dict(self.headers)})
                kind, arg = server.script.pop(0) if len(server.script) > 1 else server.script[0]
                if kind == "slow":
                    time.sleep(arg)
                    kind, arg = "ok", GOOD
                if kind == "ok":
                    self._send(200, json.dumps({"id": "x", "object": "chat.completion",
                                                "choices": [{"index": 0, "message": {"role": "assistant", "content": arg}}]}))
                elif kind == "status":
                    code, headers = arg
                    self._send(code, json.dumps({"error": {"message": f"status {code}"}}), headers)
                elif kind == "garbage":
                    self._send(200, "<html>not json</html>")

            def _send(self, code, text, headers=None):
                try:
                    self.send_response(code)
                    for k, v in (headers or {}).items():
                        self.send_header(k, v)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(text)))
                    self.end_headers()
                    self.wfile.write(text.encode())
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout test)

            def log_message(self, *a):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    made = []

    def make(script):
        s = ScriptedServer(script)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def _down_url():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there any more
    return f"http://127.0.0.1:{port}/v1"


def test_scripted_server_listens_on_loopback_only(server):
    psutil = pytest.importorskip("psutil")
    s = server([("ok", GOOD)])
    port = s.httpd.server_address[1]
    mine = [c for c in psutil.Process().net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN and c.laddr.port == port]
    assert [c.laddr.ip for c in mine] == ["127.0.0.1"], mine
    assert s.base_url.startswith("http://127.0.0.1:")


FRAME = np.zeros((8, 8, 3), dtype=np.uint8)
MESSAGES = build_messages("label this", [[FRAME] * 5, [FRAME + 50] * 5])


# --------------------------------------------------------------------------- reply validation and prompt


@pytest.mark.parametrize("text", [
    "```json\n" + GOOD + "\n```",  # fences are refused, as the prompt says
    json.dumps({"phrase": "x", "phase": "contact", "confidence": 0.9}),
    json.dumps({"phrase": "x"}),
    json.dumps({"phrase": "x", "phase": "grasping"}),
    json.dumps([{"phrase": "x", "phase": "contact"}]),
    json.dumps({"phrase": "  ", "phase": "contact"}),
    json.dumps({"phrase": 3, "phase": "contact"}),
    GOOD + GOOD,
    "I think it is grasping.",
])
def test_invalid_replies_are_refused(text):
    with pytest.raises(ReplyError):
        parse_reply(text)


def test_valid_reply_and_prompt():
    assert parse_reply("  " + GOOD + "\n") == {"phrase": "closing the gripper on the block", "phase": "immobilization"}
    assert set(PHASES) == {"pre_grasp", "immobilization", "contact", "detach", "post_grasp", "transition"}
    p = build_prompt("put the block in the bin", "bin/c03", 0.8333, 4, 5)
    assert "You will be shown 4 image sequences" in p and "Each sequence contains 5 images" in p
    assert 'Task instruction: "put the block in the bin"' in p and "Cluster id: bin/c03" in p and "Episode coverage: 0.83" in p
    assert "pre_grasp, immobilization, contact, detach, post_grasp,\n  transition." in p
    assert "do not include\nmarkdown fences." in p
    msg = build_messages(p, [[FRAME] * 5] * 2)[0]["content"]
    assert msg[0] == {"type": "text", "text": p}
    images = [c for c in msg if c["type"] == "image_url"]
    assert len(images) == 10 and [c["text"] for c in msg if c["type"] == "text"][1:] == ["Sequence 1:", "Sequence 2:"]
    png = base64.b64decode(images[0]["image_url"]["url"].split(",", 1)[1])
    assert images[0]["image_url"]["url"].startswith("data:image/png;base64,") and png[:4] == b"\x89PNG"


# --------------------------------------------------------------------------- the client


def test_good_reply_is_cached_and_reused(server, tmp_path):
    s = server([("ok", GOOD)])
    client = ChatClient(s.base_url, "tiny-vlm", api_key="sekret", timeout_s=5)
    res = request_label(client, MESSAGES, cache_dir=tmp_path)
    assert res.label == parse_reply(GOOD) and res.attempts == 1 and not res.cached
    req = s.requests[0]
    assert req["path"] == "/v1/chat/completions" and req["body"]["model"] == "tiny-vlm"
    assert req["headers"]["Authorization"] == "Bearer sekret" and req["body"]["messages"] == MESSAGES
    again = request_label(client, MESSAGES, cache_dir=tmp_path)
    assert again.cached and again.label == res.label and len(s.requests) == 1
    # another model or other images: a new request
    request_label(ChatClient(s.base_url, "other-vlm"), MESSAGES, cache_dir=tmp_path)
    assert len(s.requests) == 2


def test_malformed_replies_are_retried_then_reported(server, tmp_path):
    s = server([("ok", "```json\n" + GOOD + "\n```"), ("ok", '{"phrase": "x", "phase": "wiggle"}'), ("garbage", None)])
    res = request_label(ChatClient(s.base_url, "m"), MESSAGES, max_attempts=3, backoff_s=0, cache_dir=tmp_path)
    assert res.label is None and res.attempts == 3 and len(s.requests) == 3
    assert all("invalid reply" in e for e in res.errors[:2]) and "wiggle" in res.errors[1]
    assert "not a chat completion" in res.errors[2]
    assert not list(tmp_path.iterdir())  # nothing cached
    s2 = server([("ok", "not json"), ("ok", GOOD)])
    res2 = request_label(ChatClient(s2.base_url, "m"), MESSAGES, max_attempts=3, backoff_s=0)
    assert res2.label is not None and res2.attempts == 2


def test_rate_limits_and_server_errors_back_off(server):
    s = server([("status", (429, {"Retry-After": "0.05"})), ("status", (503, {})), ("ok", GOOD)])
    slept = []
    res = request_label(ChatClient(s.base_url, "m"), MESSAGES, max_attempts=4, backoff_s=0.01, sleep=slept.append)
    assert res.label is not None and res.attempts == 3
    assert slept == [0.05, 0.02]  # Retry-After honoured, then exponential backoff
    s2 = server([("status", (500, {}))])
    res2 = request_label(ChatClient(s2.base_url, "m"), MESSAGES, max_attempts=3, backoff_s=0, sleep=lambda _: None)
    assert res2.label is None and len(s2.requests) == 3 and all("HTTP 500" in e for e in res2.errors)
    assert not res2.connection_only
    s3 = server([("status", (401, {}))])
    res3 = request_label(ChatClient(s3.base_url, "m"), MESSAGES, max_attempts=3, backoff_s=0)
    assert res3.label is None and res3.attempts == 1 and "HTTP 401" in res3.errors[0]


def test_slow_replies_time_out_and_are_retried(server):
    s = server([("slow", 1.0), ("ok", GOOD)])
    res = request_label(ChatClient(s.base_url, "m", timeout_s=0.2), MESSAGES, max_attempts=2, backoff_s=0)
    assert res.label is not None and res.attempts == 2 and "timed out" in res.errors[0]


def test_down_endpoint_is_reported_as_unreachable():
    res = request_label(ChatClient(_down_url(), "m", timeout_s=2), MESSAGES, max_attempts=2, backoff_s=0)
    assert res.label is None and res.connection_only and "cannot reach" in res.errors[0]


# --------------------------------------------------------------------------- the stage


@pytest.fixture
def clustered_run(pick_place_run):
    run, _ = pick_place_run(n_episodes=3)
    run_keyframes(run)
    run_events(run, EventsConfig(encoder={"name": "pixels"}, figure=False, write_bundles=False))
    return run


def test_annotate_with_a_vlm_records_failures_and_resumes_from_cache(server, clustered_run, monkeypatch):
    run = clustered_run
    table = pd.read_parquet(run / "events" / "cluster_table.parquet")
    n = len(table)
    s = server([("ok", GOOD), ("ok", "nope"), ("ok", "nope"), ("ok", GOOD)])
    monkeypatch.setenv("TEST_VLM_KEY", "k123")
    cfg = AnnotateConfig(backend="vlm", vlm={"base_url": s.base_url, "model": "tiny-vlm", "api_key_env": "TEST_VLM_KEY",
                                              "max_attempts": 2, "backoff_s": 0, "n_clips": 2})
    summary = run_annotate(run, cfg)
    assert not (run / "events" / "labels.json").exists()  # what rank reads changes only on success
    labels = json.loads((run / "events" / "labels_vlm_tiny-vlm.json").read_text())
    fails = json.loads((run / "events" / "labels_failures.json").read_text())
    first, second = table["cluster"].iloc[0], table["cluster"].iloc[1]
    assert labels[first] == {**parse_reply(GOOD), "source": "vlm:tiny-vlm"}
    assert second in fails and fails[second]["attempts"] == 2 and second not in labels
    assert len(labels) == n - 1 and summary["failed"] == [second]
    assert not (RunLayout(run).events_stage("annotate_vlm_tiny-vlm") / "COMPLETE.json").exists()
    req = s.requests[0]
    assert req["headers"]["Authorization"] == "Bearer k123"
    content = req["body"]["messages"][0]["content"]
    assert f"Cluster id: {first}" in content[0]["text"] and len([c for c in content if c["type"] == "image_url"]) == 2 * 5
    assert "k123" not in (RunLayout(run).events_stage("annotate_vlm_tiny-vlm") / "config.json").read_text()
    # the endpoint recovers: a re-run asks only for the failed cluster (the rest comes from the cache)
    before = len(s.requests)
    s.script = [("ok", GOOD)]
    summary2 = run_annotate(run, cfg)
    assert summary2["failed"] == [] and len(s.requests) == before + 1
    assert len(json.loads((run / "events" / "labels.json").read_text())) == n
    assert (RunLayout(run).events_stage("annotate_vlm_tiny-vlm") / "COMPLETE.json").exists()


def test_annotate_with_the_endpoint_down(clustered_run):
    run = clustered_run
    cfg = AnnotateConfig(backend="vlm", vlm={"base_url": _down_url(), "model": "m", "max_attempts": 2, "backoff_s": 0,
                                              "timeout_s": 2})
    summary = run_annotate(run, cfg)
    fails = json.loads((run / "events" / "labels_failures.json").read_text())
    n = len(pd.read_parquet(run / "events" / "cluster_table.parquet"))
    assert len(fails) == n and summary["labelled"] == 0
    attempted = [c for c, f in fails.items() if f["attempts"] > 0]
    assert len(attempted) == 1 and all("not attempted: endpoint" in f["error"] for c, f in fails.items() if c not in attempted)
    with pytest.raises(ValueError, match="model"):
        run_annotate(run, AnnotateConfig(backend="vlm"))


def test_a_failed_vlm_annotate_leaves_the_labels_as_they_were(server, clustered_run):
    from eventsae.events.labels import run_annotate as annotate

    run = clustered_run
    annotate(run, AnnotateConfig())  # the offline kinematic labels
    before = (run / "events" / "labels.json").read_text()
    assert json.loads(before)
    s = server([("ok", "nope")] * 100)  # an endpoint that answers nothing usable
    cfg = AnnotateConfig(backend="vlm", vlm={"base_url": s.base_url, "model": "m", "max_attempts": 1, "backoff_s": 0,
                                              "n_clips": 1})
    summary = annotate(run, cfg)
    assert summary["labelled"] == 0 and summary["failed"]
    assert (run / "events" / "labels.json").read_text() == before
