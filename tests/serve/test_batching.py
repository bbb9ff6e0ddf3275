"""Batching across steps: requests at different steps share one forward, and a row's chunk is the one it gets alone.

The token VLA decodes greedily, so its rows are bit for bit the same alone and batched. The flow VLA's noise is seeded
per row (the episode's seed and t), so its rows see the same noise in any batch; its batched matmuls round differently
from the one-row ones (measured: at most 3e-7 on actions in [-1, 1]), so its rows are compared to ``FLOW_ATOL``.
"""

import asyncio
import threading
import time

import numpy as np
import pytest
import torch
from serve_helpers import (
    SITE,
    Client,
    Scripted,
    Slow,
    as_observation,
    control_key,
    obs_msg,
    plain_chunk,
    served_seed,
)

from eventsae.recording import SiteBuffers
from eventsae.serve.engine import Engine, Job, action_horizon, policy_chunks, stack_observations
from eventsae.sites import ForwardInfo, capture

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")

STEPS = [0, 3, 7, 12, 20, 33, 41, 50]  # eight clients, each at its own step
FLOW_ATOL = 1e-5


def rows_at(steps: list[int]):
    rows = []
    for i, t in enumerate(steps):
        o = as_observation(obs_msg(10 + i))
        o.step = t
        rows.append(o)
    return rows


def assert_same_chunks(name: str, got: np.ndarray, want: np.ndarray) -> None:
    if name == "token_vla":
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=0, atol=FLOW_ATOL)


@pytest.mark.parametrize("name", ["token_vla", "flow_vla"])
def test_a_rows_chunk_is_the_same_alone_and_batched_with_rows_at_other_steps(request, name):
    policy = request.getfixturevalue(name)
    h = action_horizon(policy)
    rows = rows_at(STEPS)
    seeds = [served_seed(i, t) for i, t in enumerate(STEPS)]
    batched = policy_chunks(policy, stack_observations(rows), seeds, h)
    alone = np.stack([policy_chunks(policy, r, [s], h)[0] for r, s in zip(rows, seeds)])
    assert batched.shape == (len(STEPS), h, 4)
    assert_same_chunks(name, batched, alone)
    # and in another order, beside other rows: the same chunk for each row
    order = [5, 0, 7, 2]
    mixed = policy_chunks(policy, stack_observations([rows[i] for i in order]), [seeds[i] for i in order], h)
    assert_same_chunks(name, mixed, alone[order])


@pytest.mark.parametrize("name", ["token_vla", "flow_vla"])
def test_the_policies_hooks_see_each_rows_step(request, name):
    policy = request.getfixturevalue(name)
    seen: list[ForwardInfo] = []
    obs = stack_observations(rows_at([4, 9, 4]))
    assert obs.step == 4 and obs.steps is not None and obs.steps.tolist() == [4, 9, 4]
    with capture(policy, [SITE], lambda _s, _h, info: seen.append(info)):
        policy_chunks(policy, obs, [1, 2, 3], action_horizon(policy))
    assert seen and all(i.row_steps is not None and i.row_steps.tolist() == [4, 9, 4] for i in seen)
    assert [seen[0].step_of_row(r) for r in range(3)] == [4, 9, 4]
    same = stack_observations(rows_at([6, 6]))  # one step: as a batch of the closed loop, no per-row steps
    assert same.steps is None and same.step == 6


def test_recorded_rows_carry_their_own_step():
    buf = SiteBuffers([SITE], None, np.dtype(np.float32))
    info = ForwardInfo("backbone", 4, 0, np.array(["image", "action"]), np.array([-1, 0]), np.array([0, 1]),
                       row_steps=np.array([4, 9]))
    buf(SITE, torch.zeros(2, 2, 3), info)
    _, ix = buf.pop(SITE, 1)
    assert ix["step"].tolist() == [9, 9] and ix["aligned_step"].tolist() == [9, 9]
    _, ix = buf.pop(SITE, 0)
    assert ix["step"].tolist() == [4, 4]


class SlowChunks(Slow):
    """A flow policy that sleeps ``delay`` seconds in every ``sample_chunks``."""

    def sample_chunks(self, obs, slots):
        time.sleep(self.delay)
        return self.inner.sample_chunks(obs, slots)


@pytest.mark.parametrize("name", ["token_vla", "flow_vla"])
def test_requests_at_different_steps_are_batched(serve, request, name):
    policy = request.getfixturevalue(name)
    slow = (SlowChunks if name == "flow_vla" else Slow)(policy, 0.3)
    srv = serve(slow, governor={"deadline_s": 20})
    steps = STEPS[:4]
    clients = [Client(srv.uri) for _ in steps]
    outs: dict[int, dict] = {}

    def run(i):
        outs[i] = clients[i].infer(obs_msg(10 + i, step=steps[i], seed=100 + i))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(steps))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(20)
    sizes = [outs[i]["server_timing"]["batch_size"] for i in range(len(steps))]
    assert max(sizes) >= 2, sizes
    for i, t in enumerate(steps):
        assert_same_chunks(name, outs[i]["actions"], plain_chunk(policy, obs_msg(10 + i), served_seed(100 + i, t)))


def _engine(peers: int, window_s: float):
    from eventsae.serve.config import GovernorConfig
    from eventsae.serve.control import ControlState

    return Engine(object(), ControlState(object(), {}), GovernorConfig(), max_batch=8, batch_window_s=window_s,
                  threads=1, horizon=1, peers=lambda: peers)


def _job(loop) -> Job:
    return Job(None, 0, time.perf_counter(), loop.create_future())  # type: ignore[arg-type]


def test_a_batch_goes_once_every_open_connection_has_a_request_in_it():
    async def run():
        loop = asyncio.get_running_loop()
        eng = _engine(peers=3, window_s=5.0)
        for delay in (0.05, 0.1):  # the other two connections' requests come within the window
            loop.call_later(delay, eng.queue.put_nowait, _job(loop))
        t0 = time.perf_counter()
        batch = await eng._gather(_job(loop))
        took = time.perf_counter() - t0
        eng.pool.shutdown()
        return len(batch), took

    n, took = asyncio.run(run())
    assert n == 3 and took < 2.0, (n, took)  # full: it did not wait out the 5 s window


def test_a_batch_waits_at_most_the_window_and_one_connection_never_waits():
    async def run(peers: int, window_s: float):
        loop = asyncio.get_running_loop()
        eng = _engine(peers=peers, window_s=window_s)
        eng.queue.put_nowait(_job(loop))  # already queued: joins at once
        loop.call_later(3.0, eng.queue.put_nowait, _job(loop))  # too late for the window
        t0 = time.perf_counter()
        batch = await eng._gather(_job(loop))
        took = time.perf_counter() - t0
        eng.pool.shutdown()
        return len(batch), took

    n, took = asyncio.run(run(peers=4, window_s=0.2))
    assert n == 2 and 0.15 < took < 2.0, (n, took)
    n, took = asyncio.run(run(peers=1, window_s=5.0))
    assert n == 2 and took < 1.0, (n, took)  # one connection: the queued request joins, nothing is waited for


def _serve_alone(policy, run, msgs: list[list[dict]]) -> list[list[dict]]:
    """Each client's requests served one at a time (``max_batch`` 1, one request in the server at a time), each
    client on its own connection, the clients taking turns."""
    from eventsae.serve import BackgroundServer, ServeConfig
    from eventsae.serve.config import GovernorConfig

    cfg = ServeConfig(run=run, port=0, max_batch=1, governor=GovernorConfig(deadline_s=20))
    outs: list[list[dict]] = [[] for _ in msgs]
    with BackgroundServer(cfg, policy=policy) as srv:
        clients = [Client(srv.uri) for _ in msgs]
        for k in range(len(msgs[0])):
            for i, c in enumerate(clients):
                outs[i].append(c.infer(msgs[i][k]))
    return outs


@pytest.mark.parametrize("name", ["token_vla", "flow_vla"])
def test_each_clients_actions_in_mixed_step_batches_are_those_it_is_served_alone(request, tmp_path, name):
    """Four clients at different steps, three requests each, sent at once through a slow forward so that they meet
    in batches of rows at different steps: every answer's actions (after the switch and the action governor, as
    sent) are those the same request gets from a server that runs one request at a time."""
    from eventsae.serve import BackgroundServer, ServeConfig
    from eventsae.serve.config import GovernorConfig

    policy = request.getfixturevalue(name)
    steps = STEPS[:4]
    rounds = 3
    # each client drives its own named arm, so that the governor's change limit runs from its own last chunk
    msgs = [[obs_msg(10 + 4 * k + i, step=t + k, seed=100 + i, robot=f"arm{i}") for k in range(rounds)]
            for i, t in enumerate(steps)]
    slow = (SlowChunks if name == "flow_vla" else Slow)(policy, 0.2)
    cfg = ServeConfig(run=tmp_path / "batched", port=0, max_batch=8, governor=GovernorConfig(deadline_s=20))
    batched: list[list[dict]] = [[] for _ in steps]
    with BackgroundServer(cfg, policy=slow) as srv:
        clients = [Client(srv.uri) for _ in steps]

        def run(i):
            for m in msgs[i]:
                batched[i].append(clients[i].infer(m))

        threads = [threading.Thread(target=run, args=(i,)) for i in range(len(steps))]
        for th in threads:
            th.start()
        for th in threads:
            th.join(60)
    assert all(len(b) == rounds for b in batched), [len(b) for b in batched]
    # the four connections closed at once with the server: each episode written (one rollouts writer at a time)
    assert srv.server is not None
    assert sorted(srv.server.steplog.written) == sorted({b[0]["episode"] for b in batched})
    sizes = [o["server_timing"]["batch_size"] for b in batched for o in b]
    assert max(sizes) >= 2, sizes  # rows at different steps met in one forward (every client is at its own step)
    alone = _serve_alone(policy, tmp_path / "alone", msgs)
    assert {o["server_timing"]["batch_size"] for b in alone for o in b} == {1}
    for i in range(len(steps)):
        for k in range(rounds):
            got, want = batched[i][k], alone[i][k]
            assert got["t"] == want["t"] == steps[i] + k
            assert got["governor"]["status"] == want["governor"]["status"] == "ok"
            assert_same_chunks(name, np.asarray(got["actions"]), np.asarray(want["actions"]))


def test_a_connection_that_only_sends_control_messages_is_not_waited_for(serve, token_vla):
    """An operator's connection that never sends an observation never joins a batch: with it open, a robot's
    requests go at once. Were the batcher to wait for it, each request would wait the whole window (1 s) and miss
    its deadline (0.5 s; a scripted forward takes well under a millisecond)."""
    srv = serve(Scripted(token_vla), batch_window_ms=1000, governor={"deadline_s": 0.5})
    operator = Client(srv.uri, api_key=control_key(srv))
    assert operator.infer({"eventsae": {"op": "status"}})["intervention_id"] == 0
    robot = Client(srv.uri)
    value = np.array([0.1, 0.0, 0.0, 1.0], np.float32)  # actions 0.1, no delay, no failure
    for t in range(3):
        out = robot.infer(obs_msg(t, step=t, proprio=value))
        assert out["server_timing"]["batch_size"] == 1
        np.testing.assert_allclose(out["actions"], 0.1, rtol=0, atol=1e-6)
    assert operator.infer({"eventsae": {"op": "status"}})["intervention_id"] == 0
