"""Per-step logs of served episodes, in the rollout format, so that ``eventsae keyframes`` / ``events`` run on them.

Two things are written into the run directory:

* ``serve/requests.jsonl`` (:attr:`RunLayout.serve_requests`): one JSON line per request and its answer, appended
  as they happen and flushed at once (a crash loses at most the line being written): connection, request id,
  episode, ``t`` (t_chunk), status, error, the returned chunk, the observation's proprio, the intervention id, the
  governor's report, the shadow difference, and the timings (queue, forward, total, batch size). Control
  messages and rejected frames get a line too.
* ``rollouts/episodes/episode_<id>.parquet`` with ``frames.zarr`` and ``states.zarr`` (:mod:`eventsae.rollouts`),
  written when an episode ends. One row per executed env step t_env = t_chunk + r: row t_chunk carries the
  request's observation (``ee_pos`` as sent, else proprio[:3]) and the chunk's action r = 0; rows t_chunk + r for
  r >= 1 carry action r of that chunk, and the end-effector position and gripper the *next* request sends in
  ``ee_path`` / ``gripper_path`` (NaN when it sends none: ``keyframes`` then reports the episode). Their frame and
  state repeat the chunk's observation (the client sends one image per chunk); ``states.zarr`` holds the proprio
  the client sent (a robot has no simulator state). Extra columns: ``t_chunk``, ``r``, ``request``,
  ``intervention_id``.

An episode ends with an ``end_episode`` control message (which may send the last chunk's ``executed`` step count,
``ee_path``, ``gripper_path`` and ``success``), with a request of another ``episode`` key or a ``step`` that goes
back, after :data:`MAX_EPISODE_REQUESTS` requests, when its connection closes, or when the server stops; without
an ``end_episode`` the last request contributes its row t_chunk only. A request with the same ``step`` as the previous one (a retry) replaces it.
Episode ids continue after those already in the run.
"""

from __future__ import annotations

import json
import logging
import math
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eventsae.layout import RunLayout
from eventsae.serve.protocol import ParsedRequest

log = logging.getLogger(__name__)
_EPISODE_FILE = re.compile(r"^episode_(\d+)\.parquet$")
# An episode is held in memory (one image per request) until it ends; a client that never ends one gets its
# episodes cut after this many requests.
MAX_EPISODE_REQUESTS = 5000


@dataclass
class Entry:
    """One answered (or failed) request of an episode."""

    t: int
    request: int
    parsed: ParsedRequest
    chunk: np.ndarray | None  # float32 [H, A] as returned; None when the request got an error
    intervention_id: int


@dataclass
class Episode:
    id: int
    key: int | None
    entries: list[Entry] = field(default_factory=list)

    @property
    def last_t(self) -> int | None:
        return self.entries[-1].t if self.entries else None

    def last_action(self) -> np.ndarray | None:
        for e in reversed(self.entries):
            if e.chunk is not None and len(e.chunk):
                return e.chunk[-1]
        return None


@dataclass
class EpisodeEnd:
    """What the client says about the last chunk when it ends an episode."""

    executed: int | None = None
    ee_path: np.ndarray | None = None
    gripper_path: np.ndarray | None = None
    success: bool | None = None


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.generic):
        return _jsonable(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


class StepLog:
    """The request log and the episodes of one server (see the module docstring)."""

    def __init__(self, run_dir: Path, *, image_size: int, action_dim: int):
        self.layout = RunLayout(run_dir)
        self.layout.serve.mkdir(parents=True, exist_ok=True)
        self.image_size = int(image_size)
        self.action_dim = int(action_dim)
        self._lock = threading.Lock()
        self._requests = open(self.layout.serve_requests, "a", encoding="utf-8")
        self._interventions = open(self.layout.serve_interventions, "a", encoding="utf-8")
        eps = self.layout.episodes
        have = [int(m.group(1)) for f in eps.iterdir() if (m := _EPISODE_FILE.match(f.name))] if eps.exists() else []
        self._next_episode = max(have, default=-1) + 1
        self.open: dict[int, Episode] = {}  # connection id -> its open episode
        self.written: list[int] = []

    # -- the JSON lines -----------------------------------------------------------------------------

    def line(self, **row: Any) -> None:
        """Append one line to requests.jsonl (and flush it)."""
        text = json.dumps(_jsonable({"time": time.time(), **row}), allow_nan=False, separators=(",", ":"))
        with self._lock:
            self._requests.write(text + "\n")
            self._requests.flush()

    def intervention(self, described: dict) -> None:
        text = json.dumps(_jsonable({"time": time.time(), **described}), allow_nan=False)
        with self._lock:
            self._interventions.write(text + "\n")
            self._interventions.flush()

    # -- episodes -----------------------------------------------------------------------------------

    def place(self, conn: int, parsed: ParsedRequest) -> tuple[Episode | None, Episode]:
        """The episode a new request belongs to and its t; returns (an episode this closed, the open one).

        Sets ``parsed.step`` when the client did not send one."""
        ep = self.open.get(conn)
        ended = None
        if ep is not None and ep.entries:
            last = ep.entries[-1]
            if parsed.step is None:
                parsed.step = last.t + (len(last.chunk) if last.chunk is not None and len(last.chunk) else 1)
            new_key = parsed.episode_key is not None and parsed.episode_key != ep.key
            too_long = len(ep.entries) >= MAX_EPISODE_REQUESTS and parsed.step != last.t
            if new_key or too_long or parsed.step < last.t or (parsed.step == 0 and last.t > 0):
                ended, ep = ep, None
        if ep is None:
            ep = Episode(self._next_episode, parsed.episode_key)
            self._next_episode += 1
            self.open[conn] = ep
        if parsed.step is None:
            parsed.step = 0
        parsed.obs.step = parsed.step
        return ended, ep

    def add(self, ep: Episode, entry: Entry) -> None:
        if ep.entries and ep.entries[-1].t == entry.t:
            ep.entries[-1] = entry  # a retry of the same step
        else:
            ep.entries.append(entry)

    def close(self, conn: int) -> Episode | None:
        """Detach the open episode of a connection (to be written with :meth:`write`)."""
        return self.open.pop(conn, None)

    def write(self, ep: Episode, end: EpisodeEnd | None = None) -> int | None:
        """Write a finished episode into rollouts/; returns its id (None when it has no answered request)."""
        from eventsae.rollouts import RolloutWriter

        if not ep.entries:
            return None
        steps, frames, states, extra = episode_rows(ep, end or EpisodeEnd(), self.action_dim)
        writer = RolloutWriter(self.layout.rollouts, frame_shape=(self.image_size, self.image_size, 3),
                               state_dim=states.shape[1])
        writer.write_episode(ep.id, steps, frames, states, extra_columns=extra)
        self.written.append(ep.id)
        log.info("serve: episode %d written (%d steps)", ep.id, len(steps["t"]))
        return ep.id

    def close_files(self) -> None:
        with self._lock:
            self._requests.close()
            self._interventions.close()


def _path_value(path: np.ndarray | None, r: int, width: int) -> np.ndarray:
    """Row r - 1 of a client's path (steps t_chunk + 1 ...), NaN when it is not there."""
    if path is None or r - 1 >= len(path):
        return np.full(width, math.nan)
    return np.asarray(path[r - 1], np.float64).reshape(width)


def episode_rows(ep: Episode, end: EpisodeEnd, action_dim: int):
    """The step table, frames, states and alignment columns of a finished episode."""
    cols: dict[str, list] = {k: [] for k in ("t", "ee", "gripper", "action", "success", "obj", "goal")}
    extra: dict[str, list] = {"t_chunk": [], "r": [], "request": [], "intervention_id": []}
    frames, states = [], []
    success = False
    for i, e in enumerate(ep.entries):
        nxt = ep.entries[i + 1] if i + 1 < len(ep.entries) else None
        if nxt is not None:
            n_rows, ee_path, gr_path = nxt.t - e.t, nxt.parsed.ee_path, nxt.parsed.gripper_path
        else:
            n_rows = max(1, end.executed or 1)
            if e.chunk is not None:
                n_rows = min(n_rows, max(1, len(e.chunk)))
            ee_path, gr_path = end.ee_path, end.gripper_path
        success = success or bool(e.parsed.success)
        p = e.parsed
        for r in range(n_rows):
            if r == 0:
                ee, grip = p.ee_pos, p.gripper
            else:
                ee = _path_value(ee_path, r, 3)
                grip = float(_path_value(gr_path, r, 1)[0]) if gr_path is not None else math.nan
            have = e.chunk is not None and r < len(e.chunk)
            cols["t"].append(e.t + r)
            cols["ee"].append(ee)
            cols["gripper"].append(grip)
            cols["action"].append(e.chunk[r] if have and e.chunk is not None else np.full(action_dim, math.nan))
            last_row = nxt is None and r == n_rows - 1
            cols["success"].append(success or (last_row and bool(end.success)))
            cols["obj"].append(p.obj_pos)
            cols["goal"].append(p.goal_pos)
            frames.append(p.obs.image[0])
            states.append(p.proprio)
            extra["t_chunk"].append(e.t)
            extra["r"].append(r)
            extra["request"].append(e.request)
            extra["intervention_id"].append(e.intervention_id)
    T = len(cols["t"])
    first = ep.entries[0].parsed
    ee = np.asarray(cols["ee"], np.float64).reshape(T, 3)
    act = np.asarray(cols["action"], np.float32).reshape(T, action_dim)
    obj = np.asarray(cols["obj"], np.float64).reshape(T, 3)
    goal = np.asarray(cols["goal"], np.float64).reshape(T, 3)
    steps = {"episode": np.full(T, ep.id, np.int32), "task": [first.task] * T,
             "instruction": [first.obs.instruction[0]] * T,
             "variation": np.full(T, -1 if first.variation is None else first.variation, np.int64),
             "seed": np.full(T, -1 if first.seed is None else first.seed, np.int64),
             "t": np.asarray(cols["t"], np.int32), "ee_x": ee[:, 0], "ee_y": ee[:, 1], "ee_z": ee[:, 2],
             "gripper": np.asarray(cols["gripper"], np.float32), "gripper_action": act[:, -1], "action": act,
             "success": np.asarray(cols["success"], bool), "obj_x": obj[:, 0], "obj_y": obj[:, 1], "obj_z": obj[:, 2],
             "goal_x": goal[:, 0], "goal_y": goal[:, 1], "goal_z": goal[:, 2]}
    extra_cols = {"t_chunk": np.asarray(extra["t_chunk"], np.int32), "r": np.asarray(extra["r"], np.int32),
                  "request": np.asarray(extra["request"], np.int64),
                  "intervention_id": np.asarray(extra["intervention_id"], np.int64)}
    return steps, np.stack(frames).astype(np.uint8), np.stack(states).astype(np.float64), extra_cols


__all__ = ["StepLog", "Episode", "Entry", "EpisodeEnd", "episode_rows"]
