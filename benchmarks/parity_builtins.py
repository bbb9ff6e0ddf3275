"""The parity check's numbers on the built-in policies: the largest |output difference| between the unhooked policy and
the policy hooked with the identity edit (Dec(Enc(x)) + (x - Dec(Enc(x))), eventsae.experiments.parity), beside the
same hook without its error term and with small perturbations, at every ``hook_resid_post`` site.

Observations: ``--steps`` env steps of the unhooked policy on ``--task`` from seeds 0..``--seeds``-1, replayed with the
sampler's noise seeded identically (the check's own procedure). SAEs: a random one of width 4 d at every site (its
reconstruction is poor, so its error term is large: the harder case for rounding), and a trained one where ``--sae-run``
holds ``sae/<site>/`` recorded with that policy. Prints one line per (policy, site, SAE, edit).

    .venv/bin/python benchmarks/parity_builtins.py --policy token-vla --policy flow-vla
    .venv/bin/python benchmarks/parity_builtins.py --policy token-vla --sae-run RUN/token-vla
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from eventsae.envs.worlds import world_env_factory
from eventsae.experiments.context import recorded_config
from eventsae.experiments.parity import max_difference, measure_parity, output_differences, record_observations
from eventsae.interventions import IdentityEdit, Reconstruction, random_unit
from eventsae.layout import RunLayout
from eventsae.policies.resolve import open_policy
from eventsae.sae.files import load_sae
from eventsae.sae.model import BatchTopKSAE


class Nudged(IdentityEdit):
    """The identity edit plus ``rel`` ||x|| along a fixed random unit direction: a slightly lossy hook."""

    def __init__(self, sae, rel: float):
        super().__init__(sae)
        self.rel, self.r = rel, random_unit(int(sae.d_in), 0)

    def _edit(self, x: torch.Tensor) -> torch.Tensor:
        return super()._edit(x) + self.rel * x.norm(dim=-1, keepdim=True) * self.r


def random_sae(d: int, site: str, seed: int = 0) -> BatchTopKSAE:
    """A random SAE [d -> 4 d] with every pre-activation above zero firing (threshold 0)."""
    g = torch.Generator().manual_seed(seed)
    sae = BatchTopKSAE(d, 4 * d, 32, metadata={"site": site})
    with torch.no_grad():
        sae.W_enc.copy_(torch.randn(d, 4 * d, generator=g) / d ** 0.5)
        sae.W_dec.copy_(3 * torch.randn(4 * d, d, generator=g) / d ** 0.5)
    return sae


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", action="append", default=None)
    ap.add_argument("--task", default="pick-place-v3")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--sae-run", type=Path, default=None, help="a run whose sae/<site>/ were trained for the policy")
    a = ap.parse_args()
    torch.set_num_threads(1)
    seeds = list(range(a.seeds))
    for name in a.policy or ["token-vla", "flow-vla"]:
        pol = open_policy(name)
        env = world_env_factory("metaworld", image_size=64)(a.task, len(seeds))
        t0 = time.perf_counter()
        obs = record_observations(pol, env, seeds, [0] * len(seeds), a.steps)
        env.close()
        for site in [s for s in pol.sites() if s.endswith("hook_resid_post")]:
            saes = {"random": random_sae(pol.site_dim(site), site)}
            if (a.sae_run is not None and recorded_config(a.sae_run).get("policy") == name
                    and (RunLayout(a.sae_run).sae(site) / "cfg.json").exists()):
                saes["trained"] = load_sae(RunLayout(a.sae_run).sae(site), site=site)
            for kind, sae in saes.items():
                edits = {"identity": None, "no error term": Reconstruction(sae),
                         **{f"identity + {r:g}||x||": Nudged(sae, r) for r in (1e-5, 1e-4, 1e-3)}}
                for label, edit in edits.items():
                    diffs = output_differences(*measure_parity(pol, sae, site, obs, seeds, edit=edit))
                    per = ", ".join(f"{k}{list(d.shape)} {d.max():.3g}" for k, d in diffs.items())
                    print(f"{name} {a.task} {site} sae={kind} {label}: max|d| = {max_difference(diffs):.3g} ({per})",
                          flush=True)
        print(f"{name}: {time.perf_counter() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
