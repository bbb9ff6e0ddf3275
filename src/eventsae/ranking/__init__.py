"""Feature rankings: per-step SAE codes (:mod:`~eventsae.ranking.codes`) and the four rankings of every
alive feature against the events (:mod:`~eventsae.ranking.scoring`).

This module holds only what is light to import (names, titles, the user-facing options); the
submodules are imported explicitly.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

RANKINGS = ("event_aligned", "window_mean", "task_mean", "random_alive")
RANKING_TITLES = {"event_aligned": "Event-aligned", "window_mean": "Window-mean", "task_mean": "Task-mean",
                  "random_alive": "Random-alive"}
DEFAULT_K = 5  # top-K features per ranking, where a caller does not set it (a study sets it per policy)


class RankOptions(BaseModel):
    """The ranking options a user sets (the study's ``rank`` section, ``eventsae rank``'s options)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    w: int = Field(default=5, gt=0, description="window radius")
    edge: Literal["clamp", "drop"] = Field(default="clamp", description="events near an episode edge: clamp | drop")
    heatmap_features: int = Field(default=30, ge=0, description="columns of the heatmap (top features by R_event)")
    seed: int = Field(default=0, ge=0, description="seed of the random-alive draw")


__all__ = ["DEFAULT_K", "RANKINGS", "RANKING_TITLES", "RankOptions"]
