"""Learning-rate sweep of the BatchTopK SAE trainer on planted dictionaries (docs/sae.md, "Defaults for small data").

Each shape plants ``atoms`` random unit directions in d dimensions; every row is
``codes @ D + offset + noise`` with exactly ``active`` non-negative codes (magnitudes
uniform in [0.5, 1.5]), written as episodes into an activation store with the
product's own writer (``eventsae.store.ActivationWriter``), then trained with the
product's own stage (``eventsae.sae.train_site``: normalisation, b_dec init, AuxK,
warm-up / decay, threshold calibration, diagnostics) at each lr of a grid, at the lr
that ``resolve_config`` resolves now (user gives d_sae, k, batch, steps; the rest
default) and at the lr of the old rule (paper lr * sqrt(paper rows / rows seen),
at most 5e-3). Reported per (shape, lr):

  recovery  fraction of the planted directions matched by some decoder row at cosine > 0.9
  FVE       the stage's diagnostics["fve"] (saved SAE, threshold inference, held-out rows)
  alive     the stage's diagnostics["alive_fraction"]

Shapes marked ``held out`` were not looked at while choosing the rule; they are
reported in their own summary. The stores get policy "token-vla" and a backbone
site, so the old rule uses the openvla row of tab:hparams-sae (lr 5e-5, 4k steps),
as the demo's token-VLA SAEs do.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sweep_sae_lr.py                  # every shape, full grid (24 min wall, 18 min CPU on a shared 2-core machine)
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sweep_sae_lr.py --rules-only     # only the old and new rule rows
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sweep_sae_lr.py --shapes d96_ref --lrs 1e-3,4e-3
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sweep_sae_lr.py --scale 0.5     # half the rows and steps of every shape
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sweep_sae_lr.py --json out.json  # also write every row as JSON
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from eventsae.layout import RunLayout

SITE = "backbone.blocks.3.hook_resid_post"
POLICY = "token-vla"


@dataclass(frozen=True)
class Shape:
    d: int
    atoms: int
    active: int
    d_sae: int
    k: int
    batch: int
    steps: int
    rows: int
    noise: float = 0.01
    offset: float = 0.0
    held_out: bool = False


SHAPES: dict[str, Shape] = {
    # the measured defect's shape (d = 96, 192 atoms, 5 active, d_sae 384, k 5, 1500 x 2048), on 300k rows instead of 3M
    "d96_ref": Shape(96, 192, 5, 384, 5, 2048, 1500, 300_000),
    "d32_small": Shape(32, 64, 3, 128, 3, 1024, 800, 200_000, noise=0.02, offset=0.5),
    "d64_noisy": Shape(64, 256, 8, 512, 8, 1024, 1000, 250_000, noise=0.05, offset=1.0),
    "d128_big": Shape(128, 512, 8, 1024, 8, 1024, 1000, 250_000, noise=0.05),
    "d256_wide": Shape(256, 512, 16, 2048, 16, 1024, 600, 200_000, noise=0.02, offset=0.5),
    "d128_short": Shape(128, 256, 4, 512, 4, 4096, 400, 300_000, noise=0.02),
    # held out: fixed before any of them was run, not looked at while choosing the rule
    "d64_smallbatch": Shape(64, 128, 6, 256, 6, 512, 1500, 200_000, noise=0.03, offset=-0.3, held_out=True),
    "d256_tight": Shape(256, 768, 12, 1024, 12, 1024, 800, 250_000, noise=0.03, held_out=True),
    "d96_offset": Shape(96, 384, 6, 768, 6, 1024, 2000, 300_000, noise=0.02, offset=2.0, held_out=True),
    "d128_kmismatch": Shape(128, 384, 4, 1024, 8, 2048, 600, 250_000, noise=0.02, held_out=True),
}
DEFAULT_LRS = (1e-3, 2e-3, 4e-3, 8e-3)


def old_rule_lr(batch: int, steps: int, paper_lr: float = 5e-5, paper_steps: int = 4000) -> float:
    """The lr rule before this sweep: paper lr * sqrt(40000 * paper steps / (batch * steps)), in [paper lr, 5e-3]."""
    return max(paper_lr, min(5e-3, paper_lr * math.sqrt(40_000 * paper_steps / (batch * steps))))


def write_planted_store(run: Path, s: Shape, *, seed: int, episode_len: int = 5000) -> np.ndarray:
    """Write the rows of shape ``s`` into <run>/activations/<SITE>; returns the planted directions D [atoms, d]."""
    from eventsae.store import INDEX_COLUMNS, ActivationWriter

    rng = np.random.default_rng(seed)
    D = rng.standard_normal((s.atoms, s.d))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    D32 = D.astype(np.float32)
    w = ActivationWriter(RunLayout(run).activations(SITE), site=SITE, dim=s.d, dtype="float32", extra_meta={"policy": POLICY})
    for e, start in enumerate(range(0, s.rows, episode_len)):
        n = min(episode_len, s.rows - start)
        idx = np.argpartition(rng.random((n, s.atoms)), s.active, axis=1)[:, :s.active]  # `active` distinct atoms per row
        vals = rng.uniform(0.5, 1.5, (n, s.active)).astype(np.float32)
        x = np.einsum("nk,nkd->nd", vals, D32[idx]) + s.offset + s.noise * rng.standard_normal((n, s.d)).astype(np.float32)
        index = {"step": np.arange(n), "call": np.zeros(n), "denoise_step": -np.ones(n), "token_pos": np.zeros(n),
                 "token_kind": np.array(["action"] * n), "action_offset": -np.ones(n), "aligned_step": np.arange(n)}
        for col in INDEX_COLUMNS[2:]:  # columns this store version has beyond those above (e.g. predicts_action)
            index.setdefault(col, np.zeros(n))
        w.write_episode(e, x.astype(np.float32), index)
    return D32


def new_rule_lr(s: Shape, n_train: int) -> float:
    from eventsae.sae.config import SAETrainConfig, resolve_config

    cfg = SAETrainConfig(d_sae=s.d_sae, k=s.k, batch_size=s.batch, steps=s.steps)
    return resolve_config(cfg, site=SITE, d_in=s.d, n_train=n_train, policy=POLICY).lr


def train_one(run: Path, s: Shape, D: np.ndarray, lr: float | None, *, seed: int, extra: dict | None = None) -> dict:
    """Train the stage once (lr None: resolve_config's default) and score it against the planted D."""
    import torch

    from eventsae.sae import SAETrainConfig, load_sae, train_site

    out = RunLayout(run).sae(SITE)
    shutil.rmtree(out, ignore_errors=True)
    cfg = SAETrainConfig(d_sae=s.d_sae, k=s.k, batch_size=s.batch, steps=s.steps, lr=lr, threads=1, seed=seed,
                         **(extra or {}))
    t0 = time.perf_counter()
    diag = train_site(run, SITE, cfg)
    seconds = time.perf_counter() - t0
    sae = load_sae(out)
    with torch.no_grad():
        cos = (torch.from_numpy(D) @ sae.W_dec.T).max(1).values
    resolved = json.loads((out / "config.json").read_text())["config"]
    shutil.rmtree(out, ignore_errors=True)
    return {"lr": resolved["lr"], "recovery": float((cos > 0.9).float().mean()), "fve": float(diag["fve"]),
            "alive": float(diag["alive_fraction"]), "dead": float(diag["dead_fraction"]),
            "l0": float(diag["l0_inference"]), "warmup": resolved["warmup_steps"], "seconds": seconds,
            "n_train": int(diag["n_train_rows"])}


def fmt_row(name: str, tag: str, r: dict) -> str:
    return (f"{name:<15} {tag:<9} {r['lr']:>8.2e} {r['recovery']:>8.3f} {r['fve']:>6.3f} {r['alive']:>6.3f} "
            f"{r['l0']:>5.1f} {r['seconds']:>6.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shapes", default=",".join(SHAPES), help=f"comma-separated subset of: {', '.join(SHAPES)}")
    ap.add_argument("--lrs", default=",".join(f"{v:g}" for v in DEFAULT_LRS), help="lr grid (comma-separated)")
    ap.add_argument("--rules-only", action="store_true", help="skip the grid: only the old and new rule rows")
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every shape's rows and steps (0.25: a quick look)")
    ap.add_argument("--rows", type=int, default=None, help="rows of every shape's store (overrides the shape and --scale)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="another SAETrainConfig field for every run, e.g. --set warmup_steps=0 (repeatable)")
    ap.add_argument("--seed", type=int, default=0, help="planting and training seed")
    ap.add_argument("--workdir", type=Path, default=None, help="where the stores go (default: a temporary folder)")
    ap.add_argument("--json", type=Path, default=None, help="write every row as JSON here")
    args = ap.parse_args(argv)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from eventsae.sae.config import SAETrainConfig
    from eventsae.sae.training import open_site, site_rows

    torch.set_num_threads(1)
    names = [n.strip() for n in args.shapes.split(",") if n.strip()]
    unknown = [n for n in names if n not in SHAPES]
    if unknown:
        ap.error(f"unknown shapes {unknown}; known: {', '.join(SHAPES)}")
    extra = {}
    for item in args.set:
        key, _, value = item.partition("=")
        extra[key.strip()] = json.loads(value) if value.strip() not in ("", "None") else None
    grid = [] if args.rules_only else [float(v) for v in args.lrs.split(",") if v.strip()]
    root = Path(args.workdir or tempfile.mkdtemp(prefix="sweep_sae_lr_"))
    results: list[dict] = []
    print(f"{'shape':<15} {'row':<9} {'lr':>8} {'recovery':>8} {'FVE':>6} {'alive':>6} {'L0':>5} {'sec':>6}", flush=True)
    try:
        for name in names:
            s = SHAPES[name]
            if args.scale != 1.0:
                s = replace(s, rows=max(20_000, int(s.rows * args.scale)), steps=max(50, int(s.steps * args.scale)))
            if args.rows:
                s = replace(s, rows=args.rows)
            run = root / name
            shutil.rmtree(run, ignore_errors=True)
            D = write_planted_store(run, s, seed=args.seed)
            rows = site_rows(open_site(run, SITE), SAETrainConfig())
            n_train = rows.n_train
            rows.close()
            lr_new = new_rule_lr(s, n_train)
            lr_old = old_rule_lr(s.batch, s.steps)
            done: dict[float, dict] = {}
            todo = [("grid", lr) for lr in grid] + [("old rule", lr_old), ("new rule", None)]
            for tag, lr in todo:
                key = round(lr_new if lr is None else lr, 12)
                r = done.get(key)
                if r is None:
                    r = train_one(run, s, D, lr, seed=args.seed, extra=extra)
                    done[key] = r
                row = {"shape": name, "row": tag, "held_out": s.held_out, **asdict(s), **r}
                results.append(row)
                print(fmt_row(name, tag, r), flush=True)
            shutil.rmtree(run, ignore_errors=True)
    finally:
        if args.workdir is None:
            shutil.rmtree(root, ignore_errors=True)

    print()
    for held in (False, True):
        group = [n for n in names if SHAPES[n].held_out == held]
        if not group:
            continue
        print("held-out shapes (not used to choose the rule)" if held else "tuning shapes")
        print(f"{'shape':<15} {'d':>4} {'atoms':>5} {'act':>3} {'d_sae':>5} {'k':>3} {'batch':>5} {'steps':>5} | "
              f"{'old lr':>8} {'rec':>5} {'FVE':>5} {'alive':>5} | {'new lr':>8} {'rec':>5} {'FVE':>5} {'alive':>5} | "
              f"{'best grid lr':>12} {'rec':>5} {'FVE':>5}")
        for n in group:
            s = next(r for r in results if r["shape"] == n)
            old = next(r for r in results if r["shape"] == n and r["row"] == "old rule")
            new = next(r for r in results if r["shape"] == n and r["row"] == "new rule")
            gr = [r for r in results if r["shape"] == n and r["row"] == "grid"]
            best = max(gr, key=lambda r: (r["recovery"], r["fve"])) if gr else None
            tail = f"{best['lr']:>12.2e} {best['recovery']:>5.2f} {best['fve']:>5.3f}" if best else f"{'-':>12} {'-':>5} {'-':>5}"
            print(f"{n:<15} {s['d']:>4} {s['atoms']:>5} {s['active']:>3} {s['d_sae']:>5} {s['k']:>3} {s['batch']:>5} "
                  f"{s['steps']:>5} | {old['lr']:>8.2e} {old['recovery']:>5.2f} {old['fve']:>5.3f} {old['alive']:>5.2f} | "
                  f"{new['lr']:>8.2e} {new['recovery']:>5.2f} {new['fve']:>5.3f} {new['alive']:>5.2f} | {tail}")
        print()
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
