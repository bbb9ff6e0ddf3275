"""Feature rankings: per-step SAE codes (:mod:`~eventsae.ranking.codes`) and the rankings of every alive feature
against the events (:mod:`~eventsae.ranking.scoring`).

The rankings are one table of :class:`RankingDef` rows: name, title, colour and how the ranking picks its top-K,
either a ``score`` of the :class:`~eventsae.ranking.scoring.Scores` (an informed ranking: the K alive features
with the highest score) or a ``draw`` (an uninformed one, e.g. random-alive). Scoring (``make_rankings``, the
overlap and stability tables), the report's tables and figures all read this table; :func:`register_ranking` adds
a row. :data:`RANKINGS`, :data:`INFORMED_RANKINGS`, :data:`RANKING_TITLES` and :data:`RANKING_COLORS` are live
views of it, so a ranking registered after they were imported is seen by every reader.

This module holds only what is light to import (the table, the user-facing options); the submodules are imported
explicitly.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from eventsae.limits import MAX_WINDOW, Seed
from eventsae.refs import LiveNames

if TYPE_CHECKING:
    from eventsae.ranking.scoring import Scores


@dataclass(frozen=True)
class RankingDef:
    """One ranking: its ``name`` (the key in rankings.json and the tables' ``ranking`` column), ``title`` (in the
    report), ``color`` (in the figures) and how it picks its top-K.

    ``score(scores) -> [m]``: a score per feature (a function of :class:`~eventsae.ranking.scoring.Scores`: the
    cluster score matrices ``A``, ``B``, ``R_event``, ``R_window``, ``R_task``, ``rate``); the ranking's top-K
    are the K alive features with the highest score (ties: lower index first). Such a ranking is *informed*: it
    gets matched controls, an overlap column and a split-half stability row (the stability re-scores each half's
    ``Scores``; ``rate`` there is the full recording's). ``draw(scores, exclude, k, seed) -> [k]``: an uninformed
    ranking's features, drawn after every informed top-K is known (``exclude``: their union).

    ``optional``: the score needs an input a run may lack (the action-space attribution needs the policy re-run
    offline) and returns None when the scores do not have it; the ranking is then left out of ``rankings.json``, of
    the experiments that zero every ranking and of the overlaps, its stability row says why, and a rankings folder
    without it is not stale.
    """

    name: str
    title: str
    color: str
    score: Callable[[Scores], np.ndarray | None] | None = None
    draw: Callable[[Scores, set[int], int, int], list[int]] | None = None
    optional: bool = False

    @property
    def informed(self) -> bool:
        return self.score is not None


_DEFS: dict[str, RankingDef] = {}


def register_ranking(defn: RankingDef) -> RankingDef:
    """Add ``defn`` to the ranking table (after the rankings registered before it); returns it."""
    if (defn.score is None) == (defn.draw is None):
        raise ValueError(f"ranking {defn.name!r}: give exactly one of score (informed) or draw (uninformed)")
    if not defn.name or ":" in defn.name or defn.name in MATCHED_CONTROLS:
        raise ValueError(f"ranking name {defn.name!r}: a non-empty name without ':' that is not a control's")
    if defn.name in _DEFS and _DEFS[defn.name] != defn:
        raise ValueError(f"ranking {defn.name!r} is registered already")
    _DEFS[defn.name] = defn
    return defn


def unregister_ranking(name: str) -> None:
    """Take ranking ``name`` out of the table again (a plugin's or a test's own ranking)."""
    _DEFS.pop(name, None)


def ranking_def(name: str) -> RankingDef:
    """The row of ranking ``name``; a ValueError listing the rankings otherwise."""
    if name not in _DEFS:
        raise ValueError(f"{name!r} is not a ranking; rankings: {', '.join(_DEFS)}")
    return _DEFS[name]


def ranking_defs() -> list[RankingDef]:
    """Every ranking's row, in the table's order."""
    return list(_DEFS.values())


def _names(informed_only: bool) -> LiveNames:
    """A live tuple of ranking names (every ranking, or the informed ones) in the table's order."""
    return LiveNames(lambda: tuple(n for n, d in _DEFS.items() if d.informed or not informed_only))


class _LiveMap(Mapping[str, str]):
    """A live read-only dict computed from the ranking table."""

    def __init__(self, build: Callable[[], dict[str, str]]):
        self._build = build

    def __getitem__(self, key: str) -> str:
        return self._build()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._build())

    def __len__(self) -> int:
        return len(self._build())

    def __repr__(self) -> str:
        return repr(self._build())


RANKINGS: Sequence[str] = _names(informed_only=False)
"""Every ranking's name, in the table's order (a live view)."""
INFORMED_RANKINGS: Sequence[str] = _names(informed_only=True)
"""The informed rankings' names (those with a score), in the table's order (a live view)."""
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


def _titles() -> dict[str, str]:
    """The rankings' titles, then their controls' (the report orders rows as this dict)."""
    out = {d.name: d.title for d in _DEFS.values()}
    out.update({control_name(c, r): f"{CONTROL_TITLES[c]} ({out[r].lower()})" for r in INFORMED_RANKINGS
                for c in MATCHED_CONTROLS})
    return out


RANKING_TITLES: Mapping[str, str] = _LiveMap(_titles)
"""Readable titles of the rankings and of their control rows (a live view)."""
RANKING_COLORS: Mapping[str, str] = _LiveMap(lambda: {d.name: d.color for d in _DEFS.values()})
"""Each ranking's colour in the figures (a live view)."""
DEFAULT_K = 5  # top-K features per ranking, where a caller does not set it (a study sets it per policy)


def random_alive(alive: np.ndarray, exclude, k: int, seed: int) -> list[int]:
    """k features drawn uniformly without replacement from alive features not in ``exclude``."""
    pool = np.setdiff1d(np.flatnonzero(alive), np.asarray(sorted(set(int(f) for f in exclude)), dtype=np.int64))
    if pool.size < k:
        raise ValueError(f"only {pool.size} alive features remain after excluding the informed rankings; need {k}")
    rng = np.random.default_rng(seed)
    return [int(f) for f in rng.choice(pool, size=k, replace=False)]


def _r_event(s: Scores) -> np.ndarray:
    return s.R_event


def _r_window(s: Scores) -> np.ndarray:
    return s.R_window


def _r_task(s: Scores) -> np.ndarray:
    return s.R_task


def _draw_random_alive(s: Scores, exclude: set[int], k: int, seed: int) -> list[int]:
    return random_alive(s.alive, exclude, k, seed)


def _attribution(s: Scores) -> np.ndarray | None:
    return None if s.attribution is None else s.attribution.mean()


# the paper's four rankings (Section 3.4, Appendix D; eventsae.ranking.scoring has the formulas)
register_ranking(RankingDef("event_aligned", "Event-aligned", "#c8102e", score=_r_event))
register_ranking(RankingDef("window_mean", "Window-mean", "#1f6fb4", score=_r_window))
register_ranking(RankingDef("task_mean", "Task-mean", "#2e8b57", score=_r_task))
register_ranking(RankingDef("random_alive", "Random-alive", "#7a7a7a", draw=_draw_random_alive))
# beyond the paper: the expected change of the action when the feature is zeroed, offline over recorded rows
# (eventsae.ranking.attribution; issue 30); only where the rank stage ran the policy offline
register_ranking(RankingDef("attribution", "Action attribution", "#d68910", score=_attribution, optional=True))


class RankOptions(BaseModel):
    """The ranking options a user sets (the study's ``rank`` section, ``eventsae rank``'s options)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    w: int = Field(default=5, gt=0, le=MAX_WINDOW, description="window radius")
    edge: Literal["truncate", "clamp", "drop"] = Field(default="truncate", description=(
        "events whose window runs past an episode edge: truncate (score the in-episode steps only) | clamp (repeat "
        "the edge step) | drop (leave the event out); see eventsae.ranking.scoring"))
    heatmap_features: int = Field(default=30, ge=0, description="columns of the heatmap (top features by R_event)")
    seed: Seed = Field(default=0, description="seed of the random-alive draw")
    attribution_rows: int = Field(default=256, ge=0, description=(
        "recorded steps on which the rank stage of a study re-runs the policy to score every alive feature's "
        "action-space attribution (the attribution ranking; eventsae.ranking.attribution); 0: no attribution"))
    attribution_sites: Literal["all", "first"] = Field(default="all", description=(
        "the sites of a policy the attribution scores: all of them, or the first listed only (the paper's analogue, "
        "the site the Hooked SR gate tries first); a site without it has no attribution ranking, and experiments "
        "there leave that arm out"))


__all__ = ["DEFAULT_K", "RANKINGS", "RANKING_TITLES", "RANKING_COLORS", "INFORMED_RANKINGS", "MATCHED_CONTROLS",
           "CONTROL_TITLES", "RankOptions", "RankingDef", "register_ranking", "unregister_ranking", "ranking_def", "ranking_defs",
           "random_alive", "control_name", "split_control"]
