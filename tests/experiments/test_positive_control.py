"""Positive control on a built-in policy: a feature planted into the token VLA's last block, which its
action head reads for action token 0 (dx), must come out of the real pipeline (record -> SAE -> keyframes
-> events -> rank -> closed-loop zero-out -> report) in the top-K, with a ΔSR whose interval excludes 0.

The plant (:class:`PlantedDx`, permanent hooks on the built-in ``token-vla-default`` (trained on the default suite, whose reach and button tasks it solves)):

* at ``backbone.blocks.3.hook_resid_post`` the prefix forward's last row (the one that predicts dx) gets
  ``A v`` added, v a fixed unit direction and A the typical norm of that row: a sparse, strong feature on
  a quarter of the predicts-action rows;
* at the final norm's input the v-component p = h . v is read and removed again, so the planted policy
  acts like the original whenever the feature is present;
* if p falls below A / 2 (the feature was edited away), dx is forced to its lowest bin: the arm drives to
  -x and the task fails.
"""

from __future__ import annotations

import pytest
import torch

from eventsae.layout import RunLayout

SITE = "backbone.blocks.3.hook_resid_post"
TASKS = ["reach-v3", "button-press-topdown-v3"]


class PlantedDx:
    """Hooks that plant a dx-carrying direction into a TokenVLA (see the module docstring)."""

    def __init__(self, policy, amplitude: float, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        v = torch.randn(policy.config.d_model, generator=g)
        self.policy, self.v, self.A = policy, v / v.norm(), float(amplitude)
        self.deficit: torch.Tensor | None = None
        lm = policy.language_model
        lm.model.layers[3].register_forward_hook(self._plant)
        lm.model.norm.register_forward_pre_hook(self._read)
        lm.lm_head.register_forward_hook(self._head)

    def _call0(self) -> bool:
        info = self.policy._info.get("backbone")
        return info is not None and info.call == 0

    def _plant(self, _mod, _inp, out):
        if not self._call0():
            return None
        h = (out[0] if isinstance(out, tuple) else out).clone()
        h[:, -1] += self.A * self.v
        return (h, *out[1:]) if isinstance(out, tuple) else h

    def _read(self, _mod, args):
        if not self._call0():
            self.deficit = None
            return None
        h = args[0].clone()
        p = h[:, -1] @ self.v
        h[:, -1] -= p[:, None] * self.v
        self.deficit = (p < self.A / 2).float()
        return (h, *args[1:])

    def _head(self, _mod, _inp, logits):
        if self.deficit is None:
            return None
        out = logits.clone()
        out[:, -1, self.policy.n_text_vocab] += 1e4 * self.deficit  # action bin 0 of dx: -1
        return out


def planted_policy():
    from eventsae.policies.base import load_policy

    pol = _LOAD(load_policy)("token-vla-default")
    PlantedDx(pol, amplitude=planted_policy.amplitude)
    return pol


# The plant's amplitude, relative to the mean norm of the dx row (the prefix forward's last row) at SITE over whole
# recorded episodes of the unplanted policy on TASKS: strong enough for the SAE to learn it as one decoder row, and
# measured on the policy at hand, so a retrained built-in needs no new constant. (The first forward's row alone is
# smaller than the episode mean and gives too weak a plant.)
AMPLITUDE_OVER_ROW_NORM = 1.65


def dx_row_norm(run) -> float:
    """Mean norm of the recorded dx rows (call 0, predicting an action token) at SITE in ``run``."""
    import numpy as np

    from eventsae.store import ActivationStore

    store = ActivationStore.open(RunLayout(run).activations(SITE))
    idx = store.index(columns=["row", "call", "predicts_action"])
    rows = idx["row"].to_numpy()[(idx["call"].to_numpy() == 0) & (idx["predicts_action"].to_numpy() == 1)]
    assert rows.size > 0, "no dx rows recorded"
    return float(np.linalg.norm(store.read_rows(rows).astype(np.float32), axis=1).mean())


def _LOAD(default):
    """The real loader even while the test has patched ``load_policy`` to return the planted policy."""
    return getattr(planted_policy, "real_loader", default)


@pytest.mark.slow
def test_planted_feature_is_found_and_its_zero_out_drops_sr(tmp_path, monkeypatch):
    import functools

    from eventsae.envs import make_env
    from eventsae.events.keyframes import KeyframesConfig, run_keyframes
    from eventsae.events.stage import EventsConfig, run_events
    from eventsae.experiments.context import load_site_sae, sae_identity
    from eventsae.experiments.defs.zero_out import ZeroOutConfig, plan_zero_out
    from eventsae.experiments.engine.trials import EngineConfig
    from eventsae.experiments.run import run_experiment
    from eventsae.policies import base as policy_base
    from eventsae.ranking.codes import AggregationConfig, CodesConfig, CodesStore, compute_codes
    from eventsae.ranking.scoring import RankConfig, RankingResult, rank
    from eventsae.recording import RecordConfig, record
    from eventsae.report import build_report
    from eventsae.sae.config import SAETrainConfig
    from eventsae.sae.training import train_site

    run = tmp_path / "run"
    calib = tmp_path / "calibration"
    record(calib, RecordConfig(policy="token-vla-default", tasks=TASKS, episodes_per_task=2, batch_size=2, sites=[SITE],
                               token_kinds=["predicts_action"]))
    planted_policy.amplitude = AMPLITUDE_OVER_ROW_NORM * dx_row_norm(calib)
    planted_policy.real_loader = policy_base.load_policy
    monkeypatch.setattr(policy_base, "load_policy", lambda name: planted_policy())
    record(run, RecordConfig(policy="token-vla-default", tasks=TASKS, episodes_per_task=4, batch_size=4, sites=[SITE],
                             token_kinds=["predicts_action"]))
    # the plant fires on the dx rows and the planted policy still solves the tasks
    from eventsae.rollouts import Rollouts

    assert Rollouts.open(run).episode_table()["success"].mean() >= 0.75
    train_site(run, SITE, SAETrainConfig(d_sae=256, k=8, token_kind="predicts_action", steps=300), progress=False)
    sae = load_site_sae(str(run), SITE)
    v = torch.Generator().manual_seed(0)
    v = torch.randn(planted_policy().config.d_model, generator=v)
    v = v / v.norm()
    cos = (sae.W_dec @ v).abs()
    planted = int(cos.argmax())
    assert float(cos[planted]) > 0.9, "the SAE has no decoder row along the planted direction"

    run_keyframes(run, KeyframesConfig())
    run_events(run, EventsConfig(write_bundles=False))
    agg = AggregationConfig(mode="kind_mean", token_kind="predicts_action")
    compute_codes(run, sae, CodesConfig(site=SITE, aggregation=agg), progress=False)
    rank(run, RankConfig(site=SITE, k=3, aggregation=agg), codes=CodesStore(RunLayout(run).codes(SITE, agg.tag)), progress=False)
    rk = RankingResult.open(RunLayout(run).rankings(SITE))
    found = [n for n, feats in rk.rankings.items() if planted in feats and n != "random_alive"]
    assert found, f"planted feature {planted} not in any informed top-3: {rk.rankings}"

    seeds = list(range(6))
    engine = EngineConfig(env="metaworld:image_size=64", policy="planted-token-vla", saes={SITE: sae_identity(run, SITE)},
                          tasks=TASKS, seeds=seeds, variations=[1000 + s for s in seeds], batch_size=6)
    factories = {"env_factory": functools.partial(make_env, image_size=64), "policy_factory": planted_policy,
                 "sae_factory": functools.partial(load_site_sae, str(run))}
    t = run_experiment(run, plan_zero_out(ZeroOutConfig(site=SITE, k=3, token_kind="predicts_action"), engine, rk),
                       engine, progress=False, **factories)
    per = t["zero_out_per_feature"].drop_duplicates("feature").set_index("feature")
    row = per.loc[planted]
    assert row["delta_sr_hi"] < 0, f"planted feature's ΔSR interval does not exclude 0: {row.to_dict()}"
    assert row["forward_reach"] > 0.2 and row["action_change"] > 0
    assert row["p_vs_baseline"] < 0.05
    index = build_report(run)
    html = index.read_text()
    assert f">{planted}<" in html or f" {planted} " in html or str(planted) in html
