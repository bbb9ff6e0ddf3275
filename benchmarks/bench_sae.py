"""BatchTopK SAE training throughput and peak memory: eventsae against dictionary_learning and SAELens.

Each implementation trains in its own subprocess on the same rows (a .npy file of
sparse codes over a random dictionary plus noise), with the same batch size, k and
dictionary size, AuxK on with its default window, float32. The driver tells the
workers to take one step each in turn (rotating the order), so that a shared
machine's changing load hits each implementation alike:

  eventsae            eventsae.sae.training.BatchTopKTrainer.step (sparse decoder and backward)
  dictionary_learning dictionary_learning.trainers.batch_top_k.BatchTopKTrainer.update
                      (run with the python of a separate venv: --dl-python; skipped if absent)
  sae_lens            sae_lens SAETrainer.step (the step SAETrainer.fit runs) on a BatchTopKTrainingSAE
                      (skipped if sae_lens is not installed)

Rows/s is the batch size over the median timed step (``best``: over the fastest
step), after warm-up steps. Peak memory is the
worker's peak RSS (ru_maxrss) and its growth over the RSS before the first step.
For eventsae, a breakdown of one step shows where the time goes, and the step is set against one dense
encoder matmul of the same batch (``torch.addmm`` of B x d by d x m plus the bias, what the step's encoder
runs), timed in the same worker right after each step, twice: as a plain call (a new [B, m] output each time)
and into an output buffer kept from call to call (as the step's encoder writes its pre-activations). The
ratios of the medians are the step's cost in encoder matmuls. ``--timed N`` times N steps instead of the
size's default (the batches repeat).

    .venv/bin/python benchmarks/bench_sae.py                      # all three sizes
    .venv/bin/python benchmarks/bench_sae.py --sizes 256x2048     # one size
    .venv/bin/python benchmarks/bench_sae.py --sizes 256x2048,1024x8192 --impls eventsae --threads 1
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# (d, m, batch, warm-up steps, timed steps)
SIZES = {
    "256x2048": (256, 2048, 4096, 2, 8),
    "1024x8192": (1024, 8192, 2048, 1, 4),
    "4096x32768": (4096, 32768, 1024, 1, 2),
}
K = 64


def make_rows(path: Path, n: int, d: int, seed: int = 0) -> None:
    """n rows of 32-sparse non-negative codes over 4d random unit directions, plus noise and an offset."""
    import numpy as np

    rng = np.random.default_rng(seed)
    n_dir = 4 * d
    D = rng.standard_normal((n_dir, d)).astype(np.float32)
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    out = np.empty((n, d), np.float32)
    for s in range(0, n, 1024):
        b = min(1024, n - s)
        idx = rng.integers(0, n_dir, (b, 32))
        vals = rng.exponential(1.0, (b, 32)).astype(np.float32)
        out[s:s + b] = np.einsum("bk,bkd->bd", vals, D[idx]) + 0.1 * rng.standard_normal((b, d)).astype(np.float32) + 0.5
    np.save(path, out)


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ---- workers (each runs in its own process and steps when told to) ---------------------------


class EventsaeWorker:
    def __init__(self, x, d, m, B):
        import torch

        from eventsae.sae.config import SAETrainConfig, resolve_config
        from eventsae.sae.training import BatchTopKTrainer

        cfg = resolve_config(SAETrainConfig(d_sae=m, k=K, batch_size=B, steps=10_000, lr=1e-4, dead_window_tokens=10_000_000),
                             site="backbone.blocks.0.hook_resid_post", d_in=d, n_train=len(x))
        self.tr = BatchTopKTrainer(cfg, scale=1.0)
        self.batches = [torch.from_numpy(x[i:i + B]) for i in range(0, len(x), B)]

    def step(self, i: int) -> None:
        self.tr.step(self.batches[i % len(self.batches)])

    def matmul(self, i: int, reuse: bool) -> None:
        """One dense encoder matmul of a batch: [B, d] @ [d, m] plus the bias (into a kept buffer: ``reuse``)."""
        import torch

        p, x = self.tr.params, self.batches[i % len(self.batches)]
        if not reuse:
            torch.addmm(p["b_enc"], x, p["W_enc"].t())
            return
        if getattr(self, "_out", None) is None or self._out.shape[0] != x.shape[0]:
            self._out = torch.empty(x.shape[0], p["W_enc"].shape[0])
        torch.addmm(p["b_enc"], x, p["W_enc"].t(), out=self._out)

    def extra(self) -> dict:
        return {"breakdown": breakdown_eventsae(self.tr, self.batches[-1])}


def breakdown_eventsae(tr, x) -> dict:
    """Seconds of each part of one eventsae step (the code path of BatchTopKTrainer.step)."""
    import torch

    from eventsae.sae.sparse import SparseCode, batch_topk_select

    p = tr.params
    B, m = x.shape[0], p["W_enc"].shape[0]
    parts: dict[str, float] = {}

    def timed(name, fn):
        t = time.perf_counter()
        r = fn()
        parts[name] = parts.get(name, 0.0) + time.perf_counter() - t
        return r

    xc = timed("other", lambda: x - p["b_dec"])
    bufs = tr.buffers  # the step's own output buffers, as BatchTopKTrainer.step passes them
    pre = timed("encoder matmul", lambda: torch.addmm(p["b_enc"], xc, p["W_enc"].t(), out=bufs.get("pre", (B, m))))
    rows, cols, vals = timed("batch top-k selection", lambda: batch_topk_select(pre, K * B))
    code = timed("sparse layout (CSR, transpose)", lambda: SparseCode.build(rows, cols, vals, (B, m), row_sorted=True))
    x_hat = timed("decoder (sparse)", lambda: code.matmul(p["W_dec"]) + p["b_dec"])
    G = timed("other", lambda: (x_hat - x) * (2.0 / B))
    g_vals = timed("backward dL/dz (sampled)", lambda: code.sampled_dot(G, p["W_dec"]))
    timed("backward W_dec, W_enc (sparse)", lambda: (code.t_matmul(vals, G, bufs.get("W_dec", tuple(p["W_dec"].shape))),
                                                     code.t_matmul(g_vals, xc, bufs.get("W_enc", tuple(p["W_enc"].shape)))))
    t = time.perf_counter()
    tr.step(x)
    total = time.perf_counter() - t
    parts["Adam, clipping, bookkeeping"] = max(0.0, total - sum(parts.values()))
    return {"total": total, **parts}


class DictionaryLearningWorker:
    def __init__(self, x, d, m, B):
        import torch
        from dictionary_learning.trainers.batch_top_k import BatchTopKTrainer  # pyright: ignore[reportMissingImports]

        self.tr = BatchTopKTrainer(steps=10_000, activation_dim=d, dict_size=m, k=K, layer=0, lm_name="bench", lr=1e-4,
                                   warmup_steps=1000, device="cpu", seed=0)
        self.batches = [torch.from_numpy(x[i:i + B]) for i in range(0, len(x), B)]

    def step(self, i: int) -> None:
        self.tr.update(i, self.batches[i % len(self.batches)])  # step 0 also fits b_dec (geometric median)

    def extra(self) -> dict:
        return {}


class SaeLensWorker:
    def __init__(self, x, d, m, B):
        import torch
        from sae_lens import BatchTopKTrainingSAE, BatchTopKTrainingSAEConfig
        from sae_lens.config import SAETrainerConfig
        from sae_lens.training.sae_trainer import SAETrainer

        sae = BatchTopKTrainingSAE(BatchTopKTrainingSAEConfig(d_in=d, d_sae=m, k=K, dtype="float32", device="cpu"))
        cfg = SAETrainerConfig(total_training_samples=10_000 * B, train_batch_size_samples=B, lr=1e-4, lr_end=1e-4,
                               device="cpu")
        self.trainer = SAETrainer(cfg=cfg, sae=sae, data_provider=iter(()))
        self.batches = [torch.from_numpy(x[i:i + B]) for i in range(0, len(x), B)]

    def step(self, i: int) -> None:
        self.trainer.step(self.batches[i % len(self.batches)])  # the step SAETrainer.fit runs per batch
        self.trainer.n_training_steps += 1

    def extra(self) -> dict:
        return {}


WORKERS = {"eventsae": EventsaeWorker, "dictionary_learning": DictionaryLearningWorker, "sae_lens": SaeLensWorker}


def run_worker(args) -> None:
    """Line protocol on stdin/stdout: READY after setup; "step" -> "T seconds"; "end" -> RESULT json."""
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    x = np.load(args.data, mmap_mode="r")
    d, m, B, warm, steps = SIZES[args.size]
    x = np.ascontiguousarray(x[: B * (warm + steps)])
    w = WORKERS[args.worker](x, d, m, B)
    base = _rss_mb()
    print("READY", flush=True)
    i = 0
    for line in sys.stdin:
        what = line.strip()
        if what in ("step", "matmul", "matmul_out"):
            t = time.perf_counter()
            w.step(i) if what == "step" else w.matmul(i, what == "matmul_out")
            print(f"T {time.perf_counter() - t}", flush=True)
            i += what == "step"
        elif line.strip() == "end":
            print("RESULT " + json.dumps({"base_mb": base, "peak_mb": _peak_mb(), **w.extra()}), flush=True)
            return


# ---- driver --------------------------------------------------------------------------------


class Worker:
    """A worker subprocess driven step by step, so that implementations take turns on the CPU."""

    def __init__(self, python: str, name: str, size: str, data: Path, threads: int):
        env = {**os.environ, "TQDM_DISABLE": "1", "OMP_NUM_THREADS": str(threads),
               "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
        cmd = [python, __file__, "--worker", name, "--size", size, "--data", str(data), "--threads", str(threads)]
        self.name = name
        self.stderr = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe: a chatty worker cannot block
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.stderr, text=True,
                                     env=env, bufsize=1)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.stdin, self.stdout = self.proc.stdin, self.proc.stdout
        self.error: str | None = None
        self._expect("READY")

    def _expect(self, prefix: str) -> str | None:
        line = self.stdout.readline() if self.error is None else ""
        if not line.startswith(prefix):
            if self.error is None:
                self.proc.kill()
                self.proc.wait()
                self.stderr.seek(0)
                err = (self.stderr.read().strip().splitlines() or ["no output"])[-1]
                self.error = f"failed: {err}"
            return None
        return line[len(prefix):].strip()

    def step(self, what: str = "step") -> float | None:
        """Seconds of one training step (``what="matmul"`` / ``"matmul_out"``: of one dense encoder matmul, a plain
        call / into a kept buffer; eventsae only)."""
        if self.error:
            return None
        self.stdin.write(what + "\n")
        self.stdin.flush()
        got = self._expect("T ")
        return None if got is None else float(got)

    def end(self) -> dict | None:
        if self.error:
            return None
        self.stdin.write("end\n")
        self.stdin.flush()
        got = self._expect("RESULT ")
        self.proc.wait()
        return None if got is None else json.loads(got)


def peer_available(python: str, module: str) -> str | None:
    """None when ``python`` can import ``module``, else the reason it cannot."""
    if not Path(python).exists():
        return f"{python} does not exist"
    res = subprocess.run([python, "-c", f"import {module}"], capture_output=True, text=True, env={**os.environ, "TQDM_DISABLE": "1"})
    return None if res.returncode == 0 else (res.stderr.strip().splitlines() or ["import failed"])[-1]


def time_size(size: str, tmp: Path, peers: dict[str, str], skip: dict[str, str], threads: int,
              timed: int | None) -> tuple[dict, dict]:
    """Each implementation's results at one size (a dict, or why there is none) and eventsae's matmul times."""
    d, m, B, warm, steps = SIZES[size]
    n_steps = warm + (timed or steps)
    data = tmp / f"rows_{size}.npy"
    make_rows(data, B * (warm + steps), d)
    results: dict[str, dict | str] = {}
    workers = {}
    for name in peers:
        if name in skip:
            results[name] = f"skipped ({skip[name]})"
        else:
            workers[name] = Worker(peers[name], name, size, data, threads)
    times: dict[str, list[float]] = {n: [] for n in workers}
    matmul: dict[str, list[float]] = {"matmul": [], "matmul_out": []}
    order = list(workers)
    for step in range(n_steps):  # one step each in turn; the order rotates
        for name in order[step % len(order):] + order[:step % len(order)]:
            t = workers[name].step()
            if t is not None and step >= warm:
                times[name].append(t)
            for what in matmul if name == "eventsae" else ():  # the same batch's encoder matmul, after the step
                t = workers[name].step(what)
                if t is not None and step >= warm:
                    matmul[what].append(t)
    for name, w in workers.items():
        res = w.end()
        results[name] = {**res, "times": times[name]} if res and times[name] else (w.error or "no result")
    return results, matmul


def print_size(size: str, results: dict, matmul: dict[str, list[float]]) -> list[dict]:
    d, m, B, warm, _ = SIZES[size]
    steps = max((len(r["times"]) for r in results.values() if isinstance(r, dict)), default=0)
    rps = {n: B / statistics.median(r["times"]) for n, r in results.items() if isinstance(r, dict)}
    best = {n: B / min(r["times"]) for n, r in results.items() if isinstance(r, dict)}
    peer_best = max((v for n, v in rps.items() if n != "eventsae"), default=None)
    print(f"\n== d={d}, m={m}, batch {B}, k {K}: {steps} timed steps after {warm} warm-up; "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'implementation':<22}{'rows/s':>10}{'best':>8}{'s/step':>9}{'vs faster peer':>16}{'peak RSS MB':>13}"
          f"{'growth MB':>11}")
    rows = []
    for name, r in results.items():
        if not isinstance(r, dict):
            print(f"{name:<22}{r}")
            continue
        ratio = f"{rps[name] / peer_best:.2f}x" if peer_best else "-"
        print(f"{name:<22}{rps[name]:>10.0f}{best[name]:>8.0f}{1 / rps[name] * B:>9.2f}{ratio:>16}{r['peak_mb']:>13.0f}"
              f"{r['peak_mb'] - r['base_mb']:>11.0f}")
        rows.append({"size": size, "impl": name, "rows_per_s": rps[name], "best_rows_per_s": best[name], "peak_mb": r["peak_mb"],
                     "growth_mb": r["peak_mb"] - r["base_mb"], "vs_faster_peer": rps[name] / peer_best if peer_best else None})
    ev = results.get("eventsae")
    if isinstance(ev, dict):
        bd = ev["breakdown"]
        print("eventsae step breakdown: " + ", ".join(f"{k} {v / bd['total']:.0%}" for k, v in bd.items() if k != "total")
              + f" (of {bd['total']:.3f} s)")
        step_s, row = statistics.median(ev["times"]), next(r for r in rows if r["impl"] == "eventsae")
        for what, label in (("matmul", "a plain call"), ("matmul_out", "into a kept buffer")):
            if matmul[what]:
                mm_s = statistics.median(matmul[what])
                print(f"eventsae step / dense encoder matmul ({B} x {d} x {m}, {label}): {step_s * 1000:.1f} ms / "
                      f"{mm_s * 1000:.1f} ms = {step_s / mm_s:.2f}x (medians of {len(matmul[what])}; "
                      f"best {min(ev['times']) / min(matmul[what]):.2f}x)")
                row.update({f"{what}_s": mm_s, f"step_over_{what}": step_s / mm_s})
        row["step_s"] = step_s
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=",".join(SIZES), help="comma-separated, from " + ", ".join(SIZES))
    ap.add_argument("--impls", default=",".join(WORKERS), help="comma-separated, from " + ", ".join(WORKERS))
    ap.add_argument("--dl-python", default="/tmp/dlvenv/bin/python", help="python of a venv with dictionary-learning")
    ap.add_argument("--threads", type=int, default=2, help="torch threads per worker")
    ap.add_argument("--timed", type=int, help="timed steps per size (default: the size's own, 8 / 4 / 2)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--size", help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        run_worker(args)
        return

    impls = args.impls.split(",")
    if not set(impls) <= set(WORKERS):
        raise SystemExit(f"--impls: from {', '.join(WORKERS)}")
    peers = {n: p for n, p in (("eventsae", sys.executable), ("dictionary_learning", args.dl_python),
                                ("sae_lens", sys.executable)) if n in impls}
    skip = {}
    for name, module in (("dictionary_learning", "dictionary_learning.trainers.batch_top_k"), ("sae_lens", "sae_lens")):
        why = peer_available(peers[name], module) if name in peers else None
        if why:
            skip[name] = why
            print(f"skipping {name}: {why}")
    print(f"machine: {os.cpu_count()} CPUs, torch threads {args.threads}; k = {K}; {time.strftime('%Y-%m-%d %H:%M')}; "
          f"load average {os.getloadavg()[0]:.1f}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            rows += print_size(size, *time_size(size, Path(tmp), peers, skip, args.threads, args.timed))
    print("\nJSON " + json.dumps(rows))


if __name__ == "__main__":
    main()
