"""`eventsae serve` under a bounded loopback load test, side by side with the plain policy call.

    python benchmarks/bench_serve.py [--policy token-vla] [--clients 1,4] [--requests 200] [--rounds 3] [--threads 1]
                                     [--offset K] [--instant]

Baseline: the same chunk computed in-process, one call after another (``policy_chunks``, what the server runs per
batch), ``clients x requests`` calls. Served: ``eventsae serve`` started as a user starts it (its own process, on
127.0.0.1, a port it picks), then N client threads each sending M observations one after another on its own
connection (msgpack-numpy frames, as openpi_client sends them; request i of a client is its step i, or with
``--offset K`` its step c*K + i for client c, so that no two clients are at the same step, as real robots' are not),
timing each round trip (packing the frame included); once with batching
(``--max-batch 8``) and once without (``--max-batch 1``). Every connection is to 127.0.0.1 only, every loop is
bounded by its request count and a deadline, and the server is stopped at the end. Prints p50/p99 latency and
throughput of each (the medians over rounds that interleave the three), their ratios to the plain call, the mean
batch and the served p50 less the plain call's; then where a served request's time goes, from the server's own
``server_timing`` of each answer (the wait before the forward, the forward, the rest in the server, and outside it).
Both sides warm up with the same number of calls. At N = 1 a second plain row sleeps 2 ms before each call (not
timed), as the server's worker idles between forwards while a round trip goes on: what the forward alone costs
after such a wait on the machine at hand. ``--instant`` measures the serving overhead alone: the server
in the benchmark's process (on 127.0.0.1, its own event loop and worker threads) with a forward that returns a zero
chunk of the policy's shape at once.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from eventsae.policies.base import load_policy
from eventsae.serve.engine import action_horizon, policy_chunks
from eventsae.serve.frames import pack, unpack
from eventsae.serve.protocol import ObservationSpec, parse_observation

DEADLINE_S = 300.0
WARMUP = 24  # calls before the timed ones, plain and served alike
IDLE_MS = 2.0  # at N = 1, also the plain call after this long idle (a round trip besides its forward)


def observation(k: int) -> dict:
    rng = np.random.default_rng(k)
    return {"image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), "prompt": "reach the red goal",
            "proprio": np.array([0.0, 0.6, 0.15, 1.0], np.float32), "obj_pos": np.array([0.0, 0.65, 0.02], np.float32),
            "goal_pos": np.array([rng.uniform(-0.1, 0.1), 0.85, 0.2], np.float32)}


def summary(lat_s: list[float], wall_s: float) -> tuple[float, float, float]:
    ms = 1000 * np.asarray(lat_s)
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99)), len(lat_s) / wall_s


def plain(policy_name: str, n: int, threads: int, idle_s: float = 0.0) -> tuple[float, float, float]:
    """The plain call's p50, p99 and calls per second (``idle_s``: the thread sleeps that long before each call, as
    the server's worker waits for the next request between forwards; the sleep is not timed)."""
    torch.set_num_threads(threads)
    policy = load_policy(policy_name)
    spec = ObservationSpec(64, ("proprio", "obj_pos", "goal_pos"), 4)
    h = action_horizon(policy)
    obs = [parse_observation(observation(k), spec).obs for k in range(8)]
    for k in range(WARMUP):
        policy_chunks(policy, obs[k % 8], [0], h)
    lat = []
    t0 = time.perf_counter()
    slept = 0.0
    for i in range(n):
        if idle_s:
            s = time.perf_counter()
            time.sleep(idle_s)
            slept += time.perf_counter() - s
        s = time.perf_counter()
        policy_chunks(policy, obs[i % 8], [i], h)
        lat.append(time.perf_counter() - s)
    return summary(lat, time.perf_counter() - t0 - slept)


def start_server(policy_name: str, run: Path, max_batch: int, threads: int) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("EVENTSAE_API_KEY", None)
    proc = subprocess.Popen([sys.executable, "-m", "eventsae.cli", "serve", "--policy", policy_name, "--run", str(run),
                             "--port", "0", "--max-batch", str(max_batch), "--threads", str(threads),
                             "--deadline-ms", "30000"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=env)
    line = proc.stdout.readline() if proc.stdout else ""
    if "ws://127.0.0.1:" not in line:
        proc.kill()
        raise SystemExit(f"the server did not start: {line!r}")
    return proc, line.split()[3]


def served(uri: str, clients: int, requests: int, offset: int = 0) -> tuple[float, ...]:
    """(p50, p99, req/s, mean batch, and the medians of the server's own timing: the wait before the forward, the
    forward, the whole time in the server; ms)."""
    from websockets.sync.client import connect

    lat: list[list[float]] = [[] for _ in range(clients)]
    batch: list[list[int]] = [[] for _ in range(clients)]
    timing: list[list[tuple[float, float, float]]] = [[] for _ in range(clients)]
    obs = [observation(k) for k in range(8)]
    stop_at = time.monotonic() + DEADLINE_S

    def client(c: int) -> None:
        with connect(uri, compression=None, max_size=None) as ws:
            ws.recv()
            for i in range(requests):
                if time.monotonic() > stop_at:
                    break
                s = time.perf_counter()
                frame = pack({**obs[(c + i) % 8], "step": c * offset + i})  # offset 0: the clients step in lockstep
                ws.send(frame)
                reply = ws.recv(timeout=60)
                lat[c].append(time.perf_counter() - s)
                if isinstance(reply, str):
                    raise RuntimeError(reply)
                st = unpack(reply)["server_timing"]
                batch[c].append(st["batch_size"])
                timing[c].append((st["queue_ms"], st["infer_ms"], st["total_ms"]))

    with connect(uri, compression=None, max_size=None) as ws:  # warm-up (as many calls as the plain call's)
        ws.recv()
        for k in range(WARMUP):
            ws.send(pack({**obs[k % 8], "step": k}))
            ws.recv(timeout=60)
    ts = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
    t0 = time.perf_counter()
    for t in ts:
        t.start()
    for t in ts:
        t.join(DEADLINE_S + 60)
    wall = time.perf_counter() - t0
    p50, p99, thr = summary([x for row in lat for x in row], wall)
    server = np.median(np.asarray([x for row in timing for x in row]), axis=0)
    return p50, p99, thr, float(np.mean([b for row in batch for b in row])), *map(float, server)


class Instant:
    """The policy's config and chunk shape, with a forward that returns a zero chunk at once (``--instant``)."""

    def __init__(self, inner) -> None:
        self.config = inner.config
        self.action_horizon = action_horizon(inner)
        self.action_dim = int(getattr(inner, "action_dim", None) or inner.config.action_dim)

    def reset(self, B: int, seeds=None) -> None:
        pass

    def sample_chunks(self, obs, slots) -> np.ndarray:
        return np.zeros((len(slots), self.action_horizon, self.action_dim), np.float32)


def instant(policy_name: str, counts: list[int], requests: int, offset: int, rounds: int) -> None:
    """The serving overhead alone: the server in this process (its own loop and worker threads, as ``eventsae
    serve`` runs them) with a forward that takes no time, so that a round trip is all frames, sockets, hand-offs,
    governor and logs."""
    from eventsae.serve import BackgroundServer, ServeConfig

    policy = Instant(load_policy(policy_name))
    print(f"{policy_name}'s chunk shape, a forward that takes no time, server in this process; M = {requests}, "
          f"median of {rounds} rounds; ms")
    print(f"{'':6s} {'p50':>8s} {'p99':>8s} {'req/s':>9s} {'mean batch':>10s} {'in server':>10s} {'before':>8s} "
          f"{'after':>8s} {'outside':>9s}")
    for n in counts:
        out = []
        for _ in range(rounds):
            with tempfile.TemporaryDirectory() as tmp:
                with BackgroundServer(ServeConfig(run=Path(tmp) / "run", port=0), policy=policy) as srv:
                    out.append(served(srv.uri, n, requests, offset))
        p50, p99, thr, mb, queue, infer, total = np.median(np.asarray(out), axis=0)
        print(f"N={n:<2d}   {p50:8.3f} {p99:8.3f} {thr:9.1f} {mb:10.2f} {total:10.3f} {queue:8.3f} "
              f"{total - queue - infer:8.3f} {p50 - total:9.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="token-vla")
    ap.add_argument("--clients", default="1,4", help="comma-separated client counts N (at most 16)")
    ap.add_argument("--requests", type=int, default=200, help="requests per client M (at most 2000)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (the medians are printed)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the plain call and the server worker")
    ap.add_argument("--offset", type=int, default=0,
                    help="client c sends its request i at step c*offset + i (0: every client at step i)")
    ap.add_argument("--instant", action="store_true",
                    help="measure the serving overhead alone: a forward that takes no time, the server in this process")
    args = ap.parse_args()
    counts = [int(c) for c in args.clients.split(",")]
    if not all(1 <= c <= 16 for c in counts) or not 1 <= args.requests <= 2000 or not 0 <= args.offset <= 10_000:
        raise SystemExit("--clients in 1..16, --requests in 1..2000 and --offset in 0..10000 (a bounded load test)")
    if args.instant:
        torch.set_num_threads(args.threads)
        instant(args.policy, counts, args.requests, args.offset, args.rounds)
        return
    steps = f"client c at step c*{args.offset} + i" if args.offset else "every client at step i"
    print(f"{args.policy}, torch threads {args.threads}, M = {args.requests} requests per client ({steps}), median "
          f"of {args.rounds} interleaved rounds; latency in ms")
    print(f"{'':30s} {'p50':>8s} {'p99':>8s} {'req/s':>8s} {'mean batch':>10s} {'p50 ratio':>9s} {'req/s ratio':>11s} "
          f"{'p50 - plain':>11s}")
    split: list[str] = []
    for n in counts:
        rows: dict[str, list[tuple[float, ...]]] = {"plain call (baseline)": [], "served, max-batch 8": [],
                                                    "served, max-batch 1": []}
        if n == 1:
            rows[f"plain call, {IDLE_MS:g} ms idle"] = []
        for _ in range(args.rounds):
            rows["plain call (baseline)"].append((*plain(args.policy, n * args.requests, args.threads), 1.0,
                                                  *[math.nan] * 3))
            if n == 1:
                rows[f"plain call, {IDLE_MS:g} ms idle"].append(
                    (*plain(args.policy, args.requests, args.threads, IDLE_MS / 1000), 1.0, *[math.nan] * 3))
            for max_batch in (8, 1):
                with tempfile.TemporaryDirectory() as tmp:
                    proc, uri = start_server(args.policy, Path(tmp) / "run", max_batch, args.threads)
                    try:
                        rows[f"served, max-batch {max_batch}"].append(served(uri, n, args.requests, args.offset))
                    finally:
                        proc.send_signal(signal.SIGINT)
                        proc.wait(60)
        med = {k: np.median(np.asarray(v), axis=0) for k, v in rows.items()}
        b50, bthr = med["plain call (baseline)"][0], med["plain call (baseline)"][2]
        for label, (p50, p99, thr, mb, queue, infer, total) in med.items():
            print(f"N={n:<2d} {label:26s} {p50:8.2f} {p99:8.2f} {thr:8.1f} {mb:10.2f} {p50 / b50:9.2f} "
                  f"{thr / bthr:11.2f} {p50 - b50:11.2f}")
            if not math.isnan(total):
                split.append(f"N={n:<2d} {label:26s} {p50:8.2f} {total:10.2f} {queue:8.2f} {infer:8.2f} "
                             f"{total - queue - infer:8.2f} {p50 - total:9.2f}")
    print("\nwhere a served request's time goes (ms; medians over requests, then over rounds): its round trip p50; the\n"
          "server's total; within it the wait before the forward (parse, batch), the forward, and the rest (the\n"
          "hand-offs to the worker thread and back, the governor, the logs, packing); outside the server (round trip\n"
          "p50 - total: the frames, the sockets, the client)")
    print(f"{'':30s} {'p50':>8s} {'in server':>10s} {'before':>8s} {'forward':>8s} {'after':>8s} {'outside':>9s}")
    for line in split:
        print(line)


if __name__ == "__main__":
    main()
