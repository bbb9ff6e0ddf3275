"""What the experiments share: the run's SAEs, codes and recorded config, and the evaluation seeds.

The factories here are module-level functions so that Ray workers can rebuild them by reference.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, cast

from eventsae.layout import RunLayout
from eventsae.rundir import RunDirError

if TYPE_CHECKING:
    from eventsae.protocols import SAELike

EVALUATE_VARIATION_OFFSET = 80_000  # evaluation episodes use held-out variations apart from record (50_000) ones


def load_site_sae(run_dir: str, site: str):
    """The SAE trained for ``site`` in ``<run>/sae/<site>``."""
    from eventsae.sae.files import load_sae

    return load_sae(RunLayout(run_dir).sae(site), site=site)


def sae_files(run_dir: Path, site: str) -> list[Path]:
    """The files of ``<run>/sae/<site>`` that define the SAE (its weights and config)."""
    from eventsae.sae.files import SAELENS_CFG, SAELENS_WEIGHTS

    folder = RunLayout(run_dir).sae(site)
    return [folder / SAELENS_WEIGHTS, folder / SAELENS_CFG]


def sae_identity(run_dir: Path, site: str) -> str:
    """``<folder>:<sha256 of its SAE files>``: pins the trial database to the SAE it was run with.

    The folder is relative to ``run_dir`` so that a copied or moved run directory keeps its trial database."""

    folder = RunLayout(run_dir).sae(site)
    h = hashlib.sha256()
    files = sorted(p for p in folder.glob("*") if p.is_file() and p.suffix in (".json", ".safetensors", ".pt"))
    if not files:
        raise RunDirError(f"no SAE at {folder} (train it with `eventsae sae train --run {run_dir} --site {site}`)")
    for p in files:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    try:
        shown = folder.relative_to(run_dir)
    except ValueError:
        shown = folder
    return f"{shown}:{h.hexdigest()[:16]}"


def recorded_config(run_dir: Path) -> dict:
    """The record stage's config of a run ({} when the run has no recording)."""
    p = RunLayout(run_dir).rollouts_config
    if not p.exists():
        return {}
    return json.loads(p.read_text()).get("config", {})


def evaluation_variations(seeds) -> list[int]:
    """The held-out Meta-World variation of each evaluation episode seed."""
    from eventsae.envs.suites import EVAL_VARIATIONS

    return [int(EVAL_VARIATIONS[(EVALUATE_VARIATION_OFFSET + s) % len(EVAL_VARIATIONS)]) for s in seeds]


def recorded_trials(run: Path, policy: str, sites, seeds, *, world: str = "metaworld", image_size: int = 64,
                    device: str | None = None) -> dict:
    """What the trials of a recorded (sub-)run need besides the episode counts: ``factories`` (env, policy and SAE
    factories: the world's envs at ``image_size`` under ``policy``'s evaluation protocol, the policy opened on
    ``device``, the run's SAEs) and the engine identities ``env``, ``policy``, ``saes`` (one per site) and
    ``variations`` (the held-out variation of each seed). One recipe for ``eventsae evaluate`` and the study."""
    import functools

    from eventsae.devices import open_policy_on
    from eventsae.envs.worlds import env_identity, spec_protocol, world_env_factory

    protocol = spec_protocol(policy, world)  # a real VLA's, from its folder: stated and checked here
    return {"factories": {"env_factory": world_env_factory(world, image_size=image_size, protocol=protocol),
                          "policy_factory": functools.partial(open_policy_on, policy, device),
                          "sae_factory": functools.partial(load_site_sae, str(run))},
            "env": env_identity(world, image_size), "policy": str(policy),
            "saes": {s: sae_identity(Path(run), s) for s in sites}, "variations": evaluation_variations(seeds)}


def ensure_codes(run: Path, site: str, agg, dtype: str | None = None, progress: bool = True, device: str | None = None):
    """The per-step SAE codes of ``site`` under aggregation ``agg``, computed once (then read). ``dtype``: of codes
    computed now (default: that of the codes there, else float32); ``device``: where the SAE encodes them."""
    from eventsae import rundir
    from eventsae.ranking.codes import CodesConfig, CodesStore, compute_codes

    rundir.require_recording(run)
    out = RunLayout(run).codes(site, agg.tag)
    if dtype is None:
        stored = rundir.read_stage_config(out / rundir.STAGE_CONFIG).get("config", {}) if (out / rundir.STAGE_CONFIG).exists() else {}
        dtype = str(stored.get("dtype", "float32"))
    if rundir.is_complete(out) and not any(p.exists() for p in sae_files(run, site)):
        return CodesStore(out)  # codes of an SAE kept outside the run: nothing here to check them against
    # compute_codes skips codes that are complete and were made by this SAE from these activations;
    # a BatchTopKSAE is an SAELike: its W_dec is a Parameter, a Tensor (the protocol's attribute is mutable, so
    # the checker asks for exactly Tensor); CodesConfig validates the dtype text
    sae = cast("SAELike", load_site_sae(str(run), site))
    compute_codes(run, sae, CodesConfig(site=site, aggregation=agg, dtype=dtype, device=device),  # pyright: ignore[reportArgumentType]
                  progress=progress, inputs=sae_files(run, site))
    return CodesStore(out)


def ensure_raw_codes(run: Path, site: str, agg, progress: bool = True):
    """The raw activations aggregated like the codes (the probes' baseline input), computed once."""
    from eventsae import rundir
    from eventsae.ranking.codes import CodesConfig, CodesStore, RawActivations, compute_codes
    from eventsae.store import ActivationStore

    lay = RunLayout(run)
    raw_dir = lay.raw_codes(site, agg.tag)
    if not rundir.is_complete(raw_dir):
        dim = ActivationStore.open(lay.activations(site)).dim
        compute_codes(run, RawActivations(dim, site), CodesConfig(site=site, aggregation=agg), out=raw_dir,
                      progress=progress)
    return CodesStore(raw_dir)
