"""A package of its own that extends eventsae at its registries: a ranking, a world, a policy family and an
experiment, each one registry row (tests/report/test_extension_points.py loads it, registers, and takes it off).

* ranking ``event_minus_task``: R_event - R_task, an informed ranking (a score of the Scores);
* world ``dots``: the toy point robots (:class:`eventsae.experiments.toy.ToyEnv`) under another name, with the toy
  policy and SAE as its kit, so ``eventsae evaluate --world dots`` runs without an SAE in the run;
* policy family ``toyfam``: ``--policy toyfam:<anything>`` opens the toy policy, so ``eventsae record --world dots``
  records with it;
* experiment ``toy_probe``: the baseline and the zero-out of one ranking's top feature, with its report section.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict

from eventsae.envs.worlds import World, WorldKit, register_world, unregister_world
from eventsae.experiments.engine.db import TrialDB
from eventsae.experiments.engine.trials import BASELINE, EngineConfig
from eventsae.experiments.registry import (
    ExperimentPlan,
    ExperimentSkipped,
    ExperimentSpec,
    ReportSection,
    register_experiment,
    unregister_experiment,
)
from eventsae.experiments.tables import site_rankings, zero_condition
from eventsae.experiments.toy import ToyEnv, ToyPolicy, toy_sae
from eventsae.policies.base import register_family, unregister_family
from eventsae.ranking import RankingDef, register_ranking, unregister_ranking
from eventsae.report.collect import RunData
from eventsae.report.tables import ReportTable

TOY_RANKING = "event_minus_task"
TOY_WORLD = "dots"
TOY_FAMILY = "toyfam"
TOY_EXPERIMENT = "toy_probe"


# --- the ranking: one row ---

def event_minus_task(scores) -> np.ndarray:
    return scores.R_event - scores.R_task


RANKING = RankingDef(TOY_RANKING, "Event − task", "#8e44ad", score=event_minus_task)


# --- the world: one row (and the family its recordings use) ---

def make_dots_env(task: str, n: int, *, image_size: int = 8) -> ToyEnv:
    return ToyEnv(task, n, max_steps=9, image_size=image_size)


def dots_suites() -> dict[str, list[str]]:
    return {"dots": ["reach-right", "reach-up"]}


def dots_kit() -> WorldKit:
    facts = {"env_factory": functools.partial(make_dots_env, image_size=8), "policy_factory": ToyPolicy,
             "sae_factory": toy_sae}
    return WorldKit(factories=facts, policy="toy", sae="toy-signed-basis", tasks=["reach-right", "reach-up"])


WORLD = World(TOY_WORLD, make_dots_env, dots_suites, action_dim=4, kit=dots_kit, summary="toy point robots")


def load_toy_policy(target: str) -> ToyPolicy:
    return ToyPolicy()


# --- the experiment: one row ---

class ToyProbeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    site: str
    ranking: str = TOY_RANKING
    token_kind: str | None = "action"


def plan_toy_probe(run: Path, cfg: ToyProbeConfig, engine: EngineConfig) -> ExperimentPlan:
    feature = site_rankings(run, cfg.site).rankings[cfg.ranking][0]
    zeroed = zero_condition(cfg.site, feature, cfg.token_kind)
    layout = [{"arm": "baseline", "feature": -1, "condition": BASELINE.id},
              {"arm": f"{cfg.ranking} top-1 zeroed", "feature": int(feature), "condition": zeroed.id}]
    return ExperimentPlan(TOY_EXPERIMENT, [BASELINE, zeroed], layout, meta={"site": cfg.site})


def tables_toy_probe(db: TrialDB, plan: ExperimentPlan) -> dict[str, pd.DataFrame]:
    trials = db.trials()
    rows = []
    for cell in plan.layout:
        mine = trials[trials["condition"] == cell["condition"]]
        rows.append({"intervention": cell["arm"], "feature": cell["feature"], "sr": float(mine["success"].mean()),
                     "n": len(mine)})
    return {TOY_EXPERIMENT: pd.DataFrame(rows)}


def toy_probe_table(run: RunData) -> ReportTable | None:
    frames, missing = [], []
    for sub in run.subruns:
        df = sub.table(TOY_EXPERIMENT, TOY_EXPERIMENT)
        if df is None:
            missing.append(sub.label)
        else:
            frames.append(df.assign(policy=sub.label))
    if not frames:
        return None
    return ReportTable(TOY_EXPERIMENT, "Toy probe: the toy ranking's top feature zeroed", pd.concat(frames),
                       missing=missing, caption="SR of the baseline and of the zero-out.")


def _study(ex) -> str:
    raise ExperimentSkipped("the toy probe runs from the CLI only")


SPEC = ExperimentSpec(
    name=TOY_EXPERIMENT, title="Toy probe: one ranking's top feature zeroed.", Config=ToyProbeConfig,
    plan=plan_toy_probe, tables=tables_toy_probe, study=_study, enabled=lambda x, plan: False,
    table_titles={TOY_EXPERIMENT: "Toy probe"},
    report=[ReportSection("toy-probe", "Toy probe", 125, tables=[(TOY_EXPERIMENT, toy_probe_table)],
                          not_run="no toy probe (eventsae evaluate toy-probe)")])


def register() -> None:
    register_ranking(RANKING)
    register_world(WORLD)
    register_family(TOY_FAMILY, load_toy_policy)
    register_experiment(SPEC)


def unregister() -> None:
    unregister_ranking(TOY_RANKING)
    unregister_world(TOY_WORLD)
    unregister_family(TOY_FAMILY)
    unregister_experiment(TOY_EXPERIMENT)
