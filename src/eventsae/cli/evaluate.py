"""``eventsae codes``, ``eventsae rank`` and ``eventsae evaluate <experiment>``.

Heavy imports happen inside the commands.
"""

from __future__ import annotations

import functools
import json
import logging
from pathlib import Path
from typing import Optional

import typer

from eventsae.experiments.context import (
    EVALUATE_VARIATION_OFFSET,
    ensure_codes,
    load_site_sae,
    recorded_config,
    sae_identity,
)

log = logging.getLogger(__name__)

EXPERIMENTS = ("fidelity", "zero-out", "alpha-sweep", "target-offtarget", "joint-dropout", "steering", "hook-sites", "probes")


def _aggregation(text: str):
    from eventsae.ranking.codes import AggregationConfig

    try:
        return AggregationConfig.parse(text)
    except ValueError as exc:
        raise typer.BadParameter(f"--aggregation {text!r}: {exc}") from exc


def _csv_list(text: str | None, cast=str) -> list | None:
    return None if text is None else [cast(x) for x in text.split(",") if x.strip()]


def register(app: typer.Typer) -> None:
    @app.command("codes")
    def codes_cmd(
        run: Path = typer.Option(..., "--run", help="Run directory."),
        site: list[str] = typer.Option(..., "--site", help="Hook site (repeatable)."),
        aggregation: str = typer.Option("kind_mean:action", help="kind_mean:<kind> | mean | last [,align=step,denoise=last,missing=error]"),
        dtype: str = typer.Option("float32", help="float32 | float16"),
        progress: bool = typer.Option(True, "--progress/--no-progress"),
    ) -> None:
        """Per-timestep SAE codes z[episode, t, feature] from the recorded activations."""
        agg = _aggregation(aggregation)
        for s in site:
            store = ensure_codes(run, s, agg, dtype, progress)
            typer.echo(f"{s}: {store.n_steps} steps x {store.n_features} features ({int(store.alive.sum())} alive) -> {store.path}")

    @app.command("rank")
    def rank_cmd(
        run: Path = typer.Option(..., "--run", help="Run directory."),
        site: str = typer.Option(..., "--site", help="Hook site."),
        k: int = typer.Option(5, "--k", help="Top-K features per ranking."),
        w: int = typer.Option(5, "--w", help="Window radius."),
        aggregation: str = typer.Option("kind_mean:action", help="Token aggregation of the codes (see `eventsae codes`)."),
        edge: str = typer.Option("clamp", help="Events near an episode edge: clamp | drop."),
        seed: int = typer.Option(0, help="Seed of the random-alive draw."),
        heatmap_features: int = typer.Option(30, help="Columns of the heatmap."),
        progress: bool = typer.Option(True, "--progress/--no-progress"),
    ) -> None:
        """Score every alive feature against the recurring events: the four rankings, overlaps, heatmap."""
        from eventsae.ranking.scoring import RankConfig, rank

        agg = _aggregation(aggregation)
        codes = ensure_codes(run, site, agg, progress=progress)
        out = rank(run, RankConfig(site=site, k=k, w=w, aggregation=agg, edge=edge, seed=seed, heatmap_features=heatmap_features),
                   codes=codes, progress=progress)
        ranks = json.loads((out / "rankings.json").read_text())
        for name in ("event_aligned", "window_mean", "task_mean", "random_alive"):
            typer.echo(f"{name:14s} {ranks[name]}")
        typer.echo((out / "overlap.md").read_text())

    @app.command("evaluate")
    def evaluate_cmd(
        experiment: str = typer.Argument(..., help=" | ".join(EXPERIMENTS)),
        run: Path = typer.Option(..., "--run", help="Run directory."),
        site: list[str] = typer.Option(..., "--site", help="Hook site (repeatable for fidelity, joint-dropout, hook-sites)."),
        world: str = typer.Option("metaworld", help="metaworld | toy (the engine's built-in test world)."),
        policy: Optional[str] = typer.Option(None, help="Policy (default: the one the run recorded with)."),
        tasks: Optional[str] = typer.Option(None, help="Comma-separated tasks (default: the recorded ones)."),
        episodes: int = typer.Option(50, help="Episodes (seeds) per task, shared by every condition."),
        seed_base: int = typer.Option(0, help="First episode seed."),
        batch_size: int = typer.Option(16, help="Envs per batch (trials of one condition on one task)."),
        group_rows: Optional[int] = typer.Option(None, help="Env rows stepped together: batches of several conditions on "
                                                            "one task share one policy forward (default: one batch)."),
        max_steps: Optional[int] = typer.Option(None, help="Cap on episode length."),
        image_size: Optional[int] = typer.Option(None, help="Image size (default: the recorded one)."),
        token_kind: Optional[str] = typer.Option(None, help="Edit only tokens of this kind (default: all)."),
        k: Optional[int] = typer.Option(None, help="Top-K per ranking (default: the rankings' K)."),
        alphas: str = typer.Option("0,0.25,0.5,0.75,1", help="alpha-sweep values."),
        alpha: float = typer.Option(150.0, help="steering alpha."),
        feature: Optional[int] = typer.Option(None, help="steering feature (default: top event-aligned)."),
        random_seeds: str = typer.Option("0", help="steering random-control seeds."),
        n_drop: int = typer.Option(16, help="joint-dropout features."),
        dropout_seeds: str = typer.Option("0,1,2", help="joint-dropout seeds."),
        clusters_per_task: int = typer.Option(3, help="target-offtarget clusters per task."),
        aggregation: str = typer.Option("kind_mean:action", help="Codes aggregation (probes)."),
        seed: int = typer.Option(0, help="Seed of sampling and tests."),
        executor: str = typer.Option("local", help="local | ray"),
        ray_address: Optional[str] = typer.Option(
            None, help="Connect to an existing Ray cluster that you run and secure (auto, HOST:PORT or "
                       "ray://HOST:PORT; Ray's own TLS or network isolation, see the README). Default: a private "
                       "local Ray reachable on 127.0.0.1 only, stopped afterwards (RAY_ADDRESS is not used)."),
        ray_dashboard: bool = typer.Option(
            False, "--ray-dashboard/--no-ray-dashboard",
            help="Start Ray's dashboard for the private local Ray, on 127.0.0.1 (needs pip install 'ray\\[default]')."),
        ray_allow_nonloopback: bool = typer.Option(
            False, "--ray-allow-nonloopback",
            help="Run even if a service of the private local Ray listens beyond 127.0.0.1, i.e. is reachable "
                 "from the network without authentication, so anyone who reaches it can run code as you "
                 "(default: eventsae names the service, stops Ray and refuses)."),
        workers: int = typer.Option(2, help="Ray workers (one policy each)."),
        progress: bool = typer.Option(True, "--progress/--no-progress"),
    ) -> None:
        """Run one of the paper's closed-loop experiments into <run>/experiments/ and print its tables."""
        from eventsae.experiments import definitions as D
        from eventsae.experiments.executors import LocalExecutor, RayExecutor
        from eventsae.experiments.trials import EngineConfig
        from eventsae.ranking.scoring import RankingResult, markdown_table, rankings_dir

        if experiment not in EXPERIMENTS:
            raise typer.BadParameter(f"unknown experiment {experiment!r}; choose from {', '.join(EXPERIMENTS)}")
        rec = recorded_config(run)
        if experiment == "probes":
            _probes(run, site, _aggregation(aggregation), seed, progress)
            return
        if world == "toy":
            from eventsae.experiments.toy import toy_factories

            facts = toy_factories()
            env_id, policy_id = "toy", "toy"
            task_list = _csv_list(tasks) or ["reach-right"]
            saes = {s: "toy-signed-basis" for s in site}
            variations = None
        elif world == "metaworld":
            from eventsae.envs import make_env
            from eventsae.envs.suites import EVAL_VARIATIONS, get_suite
            from eventsae.policies.base import load_policy

            pol = policy or rec.get("policy") or "token-vla"
            size = image_size or int(rec.get("image_size", 64))
            facts = {"env_factory": functools.partial(make_env, image_size=size),
                     "policy_factory": functools.partial(load_policy, pol),
                     "sae_factory": functools.partial(load_site_sae, str(run))}
            env_id, policy_id = f"metaworld:image_size={size}", str(pol)
            task_list = _csv_list(tasks) or rec.get("tasks") or get_suite(rec.get("suite", "default"))
            saes = {s: sae_identity(run, s) for s in site}
            variations = [int(EVAL_VARIATIONS[(EVALUATE_VARIATION_OFFSET + s) % len(EVAL_VARIATIONS)])
                          for s in range(seed_base, seed_base + episodes)]
        else:
            raise typer.BadParameter(f"--world must be metaworld or toy, got {world!r}")
        engine = EngineConfig(env=env_id, policy=policy_id, saes=saes, tasks=list(task_list),
                              seeds=list(range(seed_base, seed_base + episodes)), variations=variations,
                              max_steps=max_steps, batch_size=batch_size, group_rows=group_rows)
        if executor not in ("local", "ray"):
            raise typer.BadParameter(f"--executor must be local or ray, got {executor!r}")
        if executor == "ray":
            if ray_address and ray_dashboard:
                raise typer.BadParameter("--ray-dashboard is for the private local Ray; a cluster has its own")
            ex = RayExecutor(workers, address=ray_address, dashboard=ray_dashboard,
                             allow_nonloopback=ray_allow_nonloopback)
        else:
            ex = LocalExecutor()

        def rk(s):
            return RankingResult.open(rankings_dir(run, s))

        s0 = site[0]
        offline = None
        if experiment == "fidelity":
            plan = D.plan_fidelity(D.FidelityConfig(sites=site, token_kind=token_kind, seed=seed), engine)
            if world != "toy":
                from eventsae.store import ActivationStore, site_dir

                offline = {s: D.sae_offline_metrics(ActivationStore.open(site_dir(run, s)), facts["sae_factory"](s), seed=seed)
                           for s in site if (site_dir(run, s) / "meta.json").exists()}
        elif experiment == "zero-out":
            plan = D.plan_zero_out(D.ZeroOutConfig(site=s0, k=k, token_kind=token_kind, seed=seed), engine, rk(s0))
        elif experiment == "alpha-sweep":
            plan = D.plan_alpha_sweep(D.AlphaSweepConfig(site=s0, k=k, token_kind=token_kind, seed=seed,
                                                         alphas=_csv_list(alphas, float)), engine, rk(s0))
        elif experiment == "target-offtarget":
            plan = D.plan_target_offtarget(D.TargetOffTargetConfig(site=s0, clusters_per_task=clusters_per_task,
                                                                   token_kind=token_kind, seed=seed), engine, rk(s0))
        elif experiment == "joint-dropout":
            plan = D.plan_joint_dropout(D.JointDropoutConfig(sites=site, n_features=n_drop, seeds=_csv_list(dropout_seeds, int),
                                                             token_kind=token_kind), engine, {s: rk(s).alive for s in site})
        elif experiment == "steering":
            plan = D.plan_steering(D.SteeringConfig(site=s0, feature=feature, alpha=alpha, random_seeds=_csv_list(random_seeds, int),
                                                    token_kind=token_kind), engine, None if feature is not None else rk(s0))
        else:  # hook-sites
            plan = D.plan_hook_sites(D.HookSitesConfig(sites=site, k=k or 5, token_kind=token_kind), engine, {s: rk(s) for s in site})
        tables = D.run_experiment(run, plan, engine, executor=ex, progress=progress, offline=offline,
                                  table_kwargs={"seed": seed} if experiment in ("zero-out", "alpha-sweep", "joint-dropout", "steering") else None,
                                  **facts)
        for name, df in tables.items():
            typer.echo(f"\n{D.TITLES.get(name, name)}\n")
            typer.echo(markdown_table(D.formatted(df), floatfmt=".3g"))
        typer.echo(f"tables in {D.experiment_dir(run, plan.name)}")

    def _probes(run: Path, sites: list[str], agg, seed: int, progress: bool) -> None:
        from eventsae import rundir
        from eventsae.ranking.codes import CodesConfig, CodesStore, RawActivations, codes_dir, compute_codes
        from eventsae.experiments import definitions as D
        from eventsae.ranking.scoring import markdown_table
        from eventsae.rollouts import Rollouts
        from eventsae.store import ActivationStore, site_dir

        episodes = Rollouts.open(run).episode_table()
        for s in sites:
            codes = ensure_codes(run, s, agg, progress=progress)
            raw_dir = codes_dir(run, s, agg).parent / f"raw-{agg.tag}"
            if not rundir.is_complete(raw_dir):
                dim = ActivationStore.open(site_dir(run, s)).dim
                compute_codes(run, RawActivations(dim, s), CodesConfig(site=s, aggregation=agg), out=raw_dir, progress=progress)
            df = D.run_probes(run, s, codes, CodesStore(raw_dir), episodes, D.ProbesConfig(seed=seed))
            typer.echo(f"\nSuccess probes at {s}\n")
            typer.echo(markdown_table(df, floatfmt=".3f"))
