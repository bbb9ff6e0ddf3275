"""Feature rankings: per-step SAE codes (:mod:`~eventsae.ranking.codes`) and the four rankings of every
alive feature against the events (:mod:`~eventsae.ranking.scoring`).

This module holds only what is light to import (names, titles, the user-facing options); the
submodules are imported explicitly.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from eventsae.limits import MAX_WINDOW, Seed

RANKINGS = ("event_aligned", "window_mean", "task_mean", "random_alive")
RANKING_TITLES = {"event_aligned": "Event-aligned", "window_mean": "Window-mean", "task_mean": "Task-mean",
                  "random_alive": "Random-alive"}
INFORMED_RANKINGS = ("event_aligned", "window_mean", "task_mean")
# Controls matched to one informed ranking R, named "<control>:<R>": matched_random zeroes alive features matched
# to R's top-K in code mass and firing rate; random_direction applies each of R's top-K zero-outs at its own size
# in a random direction (the "redirect" condition).
MATCHED_CONTROLS = ("matched_random", "random_direction")
CONTROL_TITLES = {"matched_random": "Matched-random", "random_direction": "Random-direction"}


def control_name(control: str, ranking: str) -> str:
    """The row name of ``control`` matched to informed ranking ``ranking``, e.g. ``matched_random:event_aligned``."""
    if control not in MATCHED_CONTROLS:
        raise ValueError(f"{control!r} is not a matched control; controls: {', '.join(MATCHED_CONTROLS)}")
    if ranking not in INFORMED_RANKINGS:
        raise ValueError(f"{ranking!r} is not an informed ranking; informed rankings: {', '.join(INFORMED_RANKINGS)}")
    return f"{control}:{ranking}"


def split_control(name: str) -> tuple[str, str] | None:
    """(control, informed ranking) of a control row name, None for a ranking's own name."""
    control, sep, ranking = str(name).partition(":")
    return (control, ranking) if sep and control in MATCHED_CONTROLS and ranking in INFORMED_RANKINGS else None


# readable titles of the control rows, after the rankings' own (the report orders rows as this dict)
RANKING_TITLES.update({control_name(c, r): f"{CONTROL_TITLES[c]} ({RANKING_TITLES[r].lower()})"
                       for r in INFORMED_RANKINGS for c in MATCHED_CONTROLS})
DEFAULT_K = 5  # top-K features per ranking, where a caller does not set it (a study sets it per policy)


class RankOptions(BaseModel):
    """The ranking options a user sets (the study's ``rank`` section, ``eventsae rank``'s options)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    w: int = Field(default=5, gt=0, le=MAX_WINDOW, description="window radius")
    edge: Literal["truncate", "clamp", "drop"] = Field(default="truncate", description=(
        "events whose window runs past an episode edge: truncate (score the in-episode steps only) | clamp (repeat "
        "the edge step) | drop (leave the event out); see eventsae.ranking.scoring"))
    heatmap_features: int = Field(default=30, ge=0, description="columns of the heatmap (top features by R_event)")
    seed: Seed = Field(default=0, description="seed of the random-alive draw")


__all__ = ["DEFAULT_K", "RANKINGS", "RANKING_TITLES", "INFORMED_RANKINGS", "MATCHED_CONTROLS", "CONTROL_TITLES", "RankOptions",
           "control_name", "split_control"]
