"""Gallery: paired baseline / zero-out replays of the features whose zero-out lowered SR most (for the report).

No trials of its own: it reads the zero-out experiment's tables and trials (see :mod:`eventsae.report.gallery`).
"""

from __future__ import annotations

import pandas as pd
from pydantic import BaseModel, ConfigDict, Field

from eventsae import rundir
from eventsae.experiments.registry import ExperimentSpec, ReportSection, register_experiment
from eventsae.experiments.run import TrialSetting
from eventsae.report.gallery import GalleryConfig, build_gallery


class GallerySettings(BaseModel):
    """The study's ``experiments.gallery`` section."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    features: int = Field(default=2, ge=0, description="paired baseline / zero-out rollouts for the strongest features")
    frames: int = Field(default=6, ge=2)


def _config(ex) -> GalleryConfig:
    own = ex.x.section("gallery")
    return GalleryConfig(n_features=own.features, n_frames=own.frames)


def _study(ex) -> str:
    out = build_gallery(ex.sub, ex.engine, _config(ex), **ex.factories)
    g = rundir.read_json(out / "gallery.json")
    return f"{len(g['items'])} paired rollouts" + (f" ({g['note']})" if g.get("note") else "")


def _cli(setting: TrialSetting, cfg: GalleryConfig) -> dict[str, pd.DataFrame]:
    out = build_gallery(setting.run, setting.engine, cfg, **setting.factories)
    return {"gallery": pd.DataFrame(rundir.read_json(out / "gallery.json")["items"])}


SPEC = register_experiment(ExperimentSpec(
    name="gallery",
    title="Paired baseline / zero-out replays of the strongest features (reads the zero-out experiment).",
    Config=GalleryConfig, settings=GallerySettings, study_config=_config, study=_study, cli=_cli, table_titles={"gallery": "Paired rollouts (frames in the folder)"},
    enabled=lambda x, plan: x.section("zero_out").enabled and x.section("gallery").features > 0,
    report=[ReportSection("gallery", "Paired rollouts of the strongest features", 140,
                          figures=["eventsae.report.figures:paired_frames_figures"], explain="eventsae.report.figures:gallery_notes",
                          not_run="no paired rollouts (eventsae demo --stage experiments)")]))
