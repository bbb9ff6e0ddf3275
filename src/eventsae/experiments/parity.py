"""Open-loop parity of the SAE hook: before a sweep edits a site, the policy hooked there with the identity edit
(:class:`~eventsae.interventions.IdentityEdit`, x' = Dec(Enc(x)) + (x - Dec(Enc(x)))) must reproduce the unhooked
policy within a stated tolerance, or the sweep is refused.

The check (:func:`measure_parity`, :func:`run_parity`): the unhooked policy rolls ``steps`` env steps from a fresh
reset of the engine's first task on its first ``seeds`` episode seeds, and the observations are kept; the policy is
then reset with the same seeds (so a flow policy's sampler draws the same noise) and replays them twice, unhooked and
hooked, and their outputs are compared (:func:`policy_outputs`): the denoised chunk where the policy exposes
``sample_chunks(obs, slots)`` (the flow VLAs: float [B, H, A]); the decoded actions and the action-bin probabilities
that chose each token where it exposes ``act_and_probabilities(obs, slots)`` (the token VLA: [B, A] and [B, A, bins],
so a flipped token shows as a whole bin and a lossy hook below the quantisation still shows in the probabilities);
else its actions ``act(obs)`` (float [B, A]). The largest absolute difference over every value is compared with the tolerance (:class:`~eventsae.config.ParitySettings`, default
:data:`~eventsae.config.PARITY_TOLERANCE`); above it the sweep is refused with :class:`ParityError`, naming the site,
the policy, the difference, the tolerance and how to override.

:func:`check_parity` runs it once per site that a sweep's conditions edit (every condition but the baseline), cached
as a verified stage output in ``experiments/parity/<site>/`` (``parity.json``): measured again when that file is
deleted or changed, or when the policy, the SAE, the env, the episodes or the settings change. A failed check is
written but not marked complete, so the next sweep measures again. Skipping (``skip``) is explicit and recorded the
same way, as skipped.
"""

from __future__ import annotations

import inspect
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from eventsae import __version__, rundir
from eventsae.config import ParitySettings
from eventsae.experiments.context import sae_files
from eventsae.experiments.engine.trials import Condition, EngineConfig, Request
from eventsae.experiments.registry import ExperimentError
from eventsae.interventions import IdentityEdit, validate_for_policy
from eventsae.io import atomic_write_json
from eventsae.layout import RunLayout
from eventsae.protocols import ActionProbabilities, ChunkSampler, supports
from eventsae.sites import patch

if TYPE_CHECKING:
    from eventsae.experiments.engine.executors import Executor

log = logging.getLogger(__name__)

PARITY_FILE = "parity.json"
OVERRIDE = ("to go on anyway, raise the tolerance (experiments.parity.tolerance in the study's config, "
            "--parity-tolerance for `eventsae evaluate`) or skip the check (experiments.parity.skip: true, "
            "--skip-parity); either is recorded in the report")


class ParityError(ExperimentError):
    """The hook with the identity edit does not reproduce the unhooked policy within the tolerance."""


@dataclass
class ParityResult:
    """One site's parity check. ``max_abs_diff``: the largest |unhooked - hooked| over every output value (None when
    skipped), ``max_by_output`` the same per output; ``n_over``: values that differ by more than ``tolerance``;
    ``output``: the outputs compared (:func:`policy_outputs`, joined by ``+``)."""

    site: str
    policy: str
    tolerance: float
    passed: bool
    max_abs_diff: float | None = None
    skipped: bool = False
    output: str = ""
    task: str = ""
    seeds: list[int] = field(default_factory=list)
    steps: int = 0
    n_values: int = 0
    n_over: int = 0
    max_by_output: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def status(self) -> str:
        return "skipped" if self.skipped else "pass" if self.passed else "refused"

    def message(self) -> str:
        """The refusal: site, policy, the largest difference, the tolerance and how to override."""
        return (f"parity check failed at site {self.site!r} of policy {self.policy!r}: the identity edit "
                f"(reconstruction plus the SAE error term) changes the {self.output} by up to {self.max_abs_diff:.3g} "
                f"({self.n_over} of {self.n_values} values beyond the tolerance {self.tolerance:g}) on task "
                f"{self.task!r}, seeds {self.seeds}, {self.steps} steps: the hook does not reproduce the unhooked "
                f"policy, so its edits would not measure what they claim; {OVERRIDE}")

    def row(self) -> dict[str, Any]:
        return {**asdict(self), "status": self.status}


def edited_sites(requests: Sequence[Condition | Request]) -> list[str]:
    """The sites a sweep's conditions edit (every condition but the baseline), in order of first use."""
    out: list[str] = []
    for req in requests:
        cond = req if isinstance(req, Condition) else req[0]
        if cond.site and cond.site not in out:
            out.append(cond.site)
    return out


def reset_policy(policy, n: int, seeds: Sequence[int]) -> None:
    """``policy.reset(n, seeds=...)`` where it takes seeds (a flow policy seeds its sampler's noise), else reset(n)."""
    try:
        takes = "seeds" in inspect.signature(policy.reset).parameters
    except (TypeError, ValueError):
        takes = False
    policy.reset(n, seeds=list(seeds)) if takes else policy.reset(n)


def record_observations(policy, env, seeds: Sequence[int], variations: Sequence[int], steps: int,
                        call: Callable = lambda fn, *a: fn(*a)) -> list:
    """``steps`` observations (each of B = len(seeds) rows) of the unhooked policy acting from a fresh reset of
    ``env``; ``call(fn, *args)`` runs the env's methods (on a worker's env thread). At most the env's horizon: a
    task's own (pick-place's 58) can be shorter than the steps asked for, and an env refuses a step past it."""
    obs = call(env.reset, list(variations), list(seeds))
    reset_policy(policy, len(seeds), seeds)
    out = []
    for _ in range(min(int(steps), int(env.max_steps))):
        out.append(obs)
        obs = call(env.step, np.asarray(policy.act(obs)))
    return out


def policy_outputs(policy, observations: Sequence, seeds: Sequence[int]) -> dict[str, np.ndarray]:
    """The policy's action-head outputs on ``observations`` after a reset with ``seeds``, each float64 [T, B, ...]:
    ``chunk`` [T, B, H, A] where it has ``sample_chunks(obs, slots)`` (a flow policy's denoised chunk); ``action``
    [T, B, A] and ``action_probs`` [T, B, A, bins] where it has ``act_and_probabilities(obs, slots)`` (a token policy's
    decoded action tokens and the bin probabilities that chose them); else ``action`` (``act(obs)``)."""
    reset_policy(policy, len(seeds), seeds)
    slots = np.arange(len(seeds))
    steps: list[dict[str, np.ndarray]] = []
    for o in observations:
        if supports(policy, ChunkSampler):
            steps.append({"chunk": np.asarray(policy.sample_chunks(o, slots))})
        elif supports(policy, ActionProbabilities):
            a, p = policy.act_and_probabilities(o, slots)
            steps.append({"action": np.asarray(a), "action_probs": np.asarray(p)})
        else:
            steps.append({"action": np.asarray(policy.act(o))})
    return {k: np.stack([np.asarray(st[k], np.float64) for st in steps]) for k in steps[0]} if steps else {}


def measure_parity(policy, sae, site: str, observations: Sequence, seeds: Sequence[int], edit=None
                   ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(unhooked, hooked): the outputs of :func:`policy_outputs` without a hook and with ``edit`` at ``site``
    (default: the identity edit on every token)."""
    validate_for_policy(sae, policy, site)
    base = policy_outputs(policy, observations, seeds)
    with patch(policy, site, edit if edit is not None else IdentityEdit(sae)):
        hooked = policy_outputs(policy, observations, seeds)
    return base, hooked


def abs_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| elementwise (float64, same shape), non-finite values as +inf; shapes that differ: one +inf."""
    if a.shape != b.shape:
        return np.array([np.inf])
    d = np.abs(a - b)
    d[~np.isfinite(d)] = np.inf
    return d


def output_differences(base: dict[str, np.ndarray], hooked: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """:func:`abs_difference` per output of :func:`measure_parity` (an output missing on one side: +inf)."""
    return {k: abs_difference(base[k], hooked[k]) if k in hooked else np.array([np.inf]) for k in base}


def max_difference(diffs: dict[str, np.ndarray]) -> float:
    """The largest value of every output's difference (0 when there is none)."""
    return max((float(d.max()) for d in diffs.values() if d.size), default=0.0)


def parity_config(engine: EngineConfig, site: str, cfg: ParitySettings) -> dict[str, Any]:
    """What one site's check depends on (its stage config): the policy, SAE and env identities, the episodes, the
    steps and the settings."""
    eps = engine.episodes()[: cfg.seeds]
    steps = min(cfg.steps, engine.max_steps) if engine.max_steps else cfg.steps
    return {"site": site, "policy": engine.policy, "sae": engine.saes.get(site), "env": engine.env,
            "task": engine.tasks[0], "seeds": [int(s) for s, _ in eps], "variations": [int(v) for _, v in eps],
            "steps": int(steps), "tolerance": float(cfg.tolerance), "skip": bool(cfg.skip)}


def run_parity(worker, config: dict[str, Any]) -> ParityResult:
    """Measure one site's parity (``config``: :func:`parity_config`) with a trial worker's policy and SAE, on an env
    built, stepped and closed on the worker's env thread."""
    t0 = time.perf_counter()
    site, seeds, env_thread = config["site"], config["seeds"], worker.env_thread
    policy, sae = worker.policy, worker.sae(site)
    env = env_thread.call(worker.env_factory, config["task"], len(seeds))
    try:
        obs = record_observations(policy, env, seeds, config["variations"], config["steps"], call=env_thread.call)
    finally:
        if hasattr(env, "close"):
            env_thread.call(env.close)
    diffs = output_differences(*measure_parity(policy, sae, site, obs, seeds))
    diff, tol = max_difference(diffs), float(config["tolerance"])
    return ParityResult(site=site, policy=config["policy"], tolerance=tol, passed=bool(diff <= tol), max_abs_diff=diff,
                        output="+".join(diffs), task=config["task"], seeds=list(seeds), steps=int(config["steps"]),
                        n_values=sum(int(d.size) for d in diffs.values()),
                        n_over=sum(int((d > tol).sum()) for d in diffs.values()),
                        max_by_output={k: float(d.max()) if d.size else 0.0 for k, d in diffs.items()},
                        seconds=round(time.perf_counter() - t0, 3))


def _stage_meta(config: dict[str, Any]) -> dict[str, Any]:
    return {"config": config, "eventsae_version": __version__, "git_sha": rundir.git_sha()}


def ensure_parity(run_dir: Path, site: str, config: dict[str, Any], worker) -> ParityResult:
    """One site's check, read from ``experiments/parity/<site>/`` when complete for ``config``, else measured (or
    recorded as skipped) and written; complete only when it passed or was skipped."""
    stage = RunLayout(run_dir).parity(site)
    out = stage / PARITY_FILE
    with rundir.stage_lock(stage):
        if rundir.is_complete(stage) and not rundir.config_differs(stage, config):
            return ParityResult(**{k: v for k, v in rundir.read_json(out).items() if k != "status"})
        for p in (rundir.marker(stage), out):
            p.unlink(missing_ok=True)
        atomic_write_json(stage / rundir.STAGE_CONFIG, _stage_meta(config))
        if config["skip"]:
            log.warning("parity check at %s skipped by the config (recorded in the report)", site)
            res = ParityResult(site=site, policy=config["policy"], tolerance=config["tolerance"], passed=False,
                               skipped=True, task=config["task"], seeds=config["seeds"], steps=config["steps"])
        else:
            res = run_parity(worker, config)
        atomic_write_json(out, res.row())
        if res.passed or res.skipped:
            rundir.mark_complete(stage, {"result": res.status}, outputs=[out, stage / rundir.STAGE_CONFIG],
                                 inputs=[p for p in sae_files(run_dir, site) if p.exists()])
    return res


def check_parity(run_dir: Path, engine: EngineConfig, requests: Sequence[Condition | Request], *, env_factory,
                 policy_factory, sae_factory, executor: Executor | None = None,
                 settings: ParitySettings | None = None) -> list[ParityResult]:
    """The parity of every site ``requests`` edit (:func:`ensure_parity`), on the local executor's kept worker (else
    a worker of its own, closed after); raises :class:`ParityError` naming the first site that fails."""
    from eventsae.experiments.engine.executors import LocalExecutor
    from eventsae.experiments.engine.worker import TrialWorker

    cfg = settings or ParitySettings()
    sites = edited_sites(requests)
    if not sites:
        return []
    local = executor if isinstance(executor, LocalExecutor) else None
    worker = (local.worker_for(env_factory, policy_factory, sae_factory, engine) if local is not None
              else TrialWorker(env_factory, policy_factory, sae_factory, engine))
    try:
        results = [ensure_parity(run_dir, s, parity_config(engine, s, cfg), worker) for s in sites]
    finally:
        if local is None:
            worker.close()
    for r in results:
        log.info("parity at %s: %s (max |Δ| %s, tolerance %g)", r.site, r.status, r.max_abs_diff, r.tolerance)
        if not (r.passed or r.skipped):
            raise ParityError(r.message())
    return results


def read_parity(run_dir: Path) -> list[dict[str, Any]]:
    """Every site's recorded parity check of a run (``experiments/parity/<site>/parity.json``), in site order."""
    lay = RunLayout(run_dir)
    if not lay.parity_root.is_dir():
        return []
    return [rundir.read_json(lay.parity(p.name) / PARITY_FILE) for p in sorted(lay.parity_root.iterdir())
            if (lay.parity(p.name) / PARITY_FILE).exists()]


__all__ = ["PARITY_FILE", "ParityError", "ParityResult", "abs_difference", "check_parity", "edited_sites",
           "ensure_parity", "max_difference", "measure_parity",
           "output_differences", "parity_config", "policy_outputs", "read_parity", "record_observations",
           "reset_policy", "run_parity"]
