"""Property test of the action governor through the server: seeded random sequences of good, bad, late, failing,
retrying, episode-switching and reconnecting clients, against a scripted policy whose raw chunks jump far outside
the limits. Each robot executes the chunks it is sent the way a robot does (some of a chunk, then the next request
at the step it is at; the rest of a chunk before it ends an episode or reconnects; nothing while it holds after an
error), and every action it executes, and every action any client is sent, must lie in the action limits and
within max_delta of the action before it."""

import numpy as np
import pytest
from serve_helpers import Scripted, scripted_msg

from eventsae.serve.client import ServeClient

LOW, HIGH, DELTA = np.array([-1.0, -0.5, -1.0, 0.0]), np.array([1.0, 0.5, 0.2, 1.0]), np.array([0.3, 0.1, 0.5, 0.25])
GOV = {"action_low": LOW.tolist(), "action_high": HIGH.tolist(), "max_delta": DELTA.tolist(), "deadline_s": 0.25}
EPS = 1e-5


def _inside(chunk: np.ndarray) -> None:
    """Every action of a chunk in the limits, and each within max_delta of the one before it in the chunk."""
    assert chunk.ndim == 2 and chunk.shape[1] == 4
    assert (chunk >= LOW - EPS).all() and (chunk <= HIGH + EPS).all(), chunk
    assert (np.abs(np.diff(chunk.astype(np.float64), axis=0)) <= DELTA + EPS).all(), chunk


class Robot:
    """A robot-side client and the arm it moves (see the module docstring)."""

    def __init__(self, uri: str, rng: np.random.Generator, robot: str = ""):
        self.uri, self.rng, self.robot = uri, rng, robot
        self.client = ServeClient(uri)
        self.pos: np.ndarray | None = None  # the last action executed
        self.chunk: np.ndarray | None = None
        self.chunk_t = 0
        self.done = 0  # actions of the chunk executed
        self.step = 0
        self.episode = 0
        self.executed = 0
        self.in_episode = False  # a request of the current episode reached the server

    def _execute(self, n: int) -> None:
        assert self.chunk is not None
        for a in self.chunk[self.done:self.done + n].astype(np.float64):
            assert (a >= LOW - EPS).all() and (a <= HIGH + EPS).all(), a
            if self.pos is not None:
                assert (np.abs(a - self.pos) <= DELTA + EPS).all(), (self.pos, a)
            self.pos = a
            self.done += 1
            self.step += 1
            self.executed += 1

    def run_some(self) -> None:
        if self.chunk is not None and self.done < len(self.chunk):
            self._execute(int(self.rng.integers(1, len(self.chunk) - self.done + 1)))

    def finish(self) -> None:
        if self.chunk is not None:
            self._execute(len(self.chunk) - self.done)

    def request(self, **over) -> bool:
        """One observation at the robot's step; True when it got a chunk."""
        value = float(self.rng.uniform(-4, 4))
        ramp = float(self.rng.uniform(-2, 2))
        msg = scripted_msg(value, ramp=ramp, step=self.step, episode=self.episode, **over)
        if self.robot:
            msg["robot"] = self.robot
        self.in_episode = True
        try:
            out = self.client.infer(msg)
        except RuntimeError:
            return False  # hold
        _inside(out["actions"])
        self.chunk, self.chunk_t, self.done = out["actions"], self.step, 0
        return True

    def new_episode(self) -> None:
        self.finish()
        self.episode += 1
        self.step = int(self.rng.integers(0, 3))
        self.in_episode = False

    def reconnect(self) -> None:
        self.finish()
        self.client.close()
        self.client = ServeClient(self.uri)
        self.in_episode = False
        if self.rng.random() < 0.5:
            self.new_episode()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_action_leaves_the_limits_or_the_change_bound(serve, token_vla, seed):
    rng = np.random.default_rng(seed)
    srv = serve(Scripted(token_vla, horizon=4), governor=GOV, max_connections=8)
    assert {s.getsockname()[0] for s in srv.server.sockets} == {"127.0.0.1"}
    robots = [Robot(srv.uri, rng), Robot(srv.uri, rng, robot="b")]
    for r in robots:  # the robots hold their arms (the default one, and "b") before anyone else connects
        r.request()
    intruder = ServeClient(srv.uri)
    kinds = ["good"] * 10 + ["late", "fail", "garbage", "bad step", "retry", "new episode", "end", "reconnect",
                             "intruder", "steal"]
    counts: dict[str, int] = {}
    for _ in range(120):
        kind = kinds[int(rng.integers(len(kinds)))]
        counts[kind] = counts.get(kind, 0) + 1
        r = robots[int(rng.integers(len(robots)))]
        if kind == "good":
            r.run_some()
            r.request()
        elif kind == "late":
            r.run_some()
            r.request(delay=0.4)
        elif kind == "fail":
            r.run_some()
            r.request(fail=True)
        elif kind == "garbage":
            r.client._ws.send(rng.bytes(int(rng.integers(1, 200))))
            assert isinstance(r.client._ws.recv(timeout=10), str)
        elif kind == "bad step":  # a jump past the end of the last chunk (or past the largest step)
            step, match = (r.step + 40, "at most") if r.in_episode else (2**30, "expected an integer")
            with pytest.raises(RuntimeError, match=match):
                r.client.infer(scripted_msg(3.0, step=step, episode=r.episode, robot=r.robot))
        elif kind == "retry":
            r.step = r.chunk_t if r.chunk is not None and r.done == 0 else r.step
            r.request()
        elif kind == "new episode":
            r.new_episode()
            r.request()
        elif kind == "end":
            r.finish()
            r.client.infer({"eventsae": {"op": "end_episode"}})
            r.new_episode()
        elif kind == "reconnect":
            r.reconnect()
            r.request()
        elif kind == "intruder":  # another local process, keyless: an arm of its own
            try:
                _inside(intruder.infer(scripted_msg(float(rng.uniform(-4, 4)), step=int(rng.integers(0, 2))))["actions"])
            except RuntimeError:
                pass
        else:  # another process naming robot b's arm while b is connected
            with ServeClient(srv.uri) as thief, pytest.raises(RuntimeError, match="driven by another open connection"):
                thief.infer(scripted_msg(4.0, robot="b"))
    for r in robots:
        r.finish()
    assert sum(r.executed for r in robots) > 100
    limited = [x["governor"]["actions_rate_limited"] for x in _infer_lines(srv) if x.get("status") == "ok"]
    assert sum(limited) > 0  # the raw chunks needed the governor
    assert counts.get("late", 0) and counts.get("reconnect", 0)


def _infer_lines(srv) -> list[dict]:
    import json

    rows = [json.loads(x) for x in srv.server.layout.serve_requests.read_text().splitlines()]
    return [r for r in rows if r.get("kind") == "infer"]
