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
  ``ee_path`` / ``gripper_path``; where it sends none, the position integrated from the chunk's actions (the
  request's position plus ``path_scale`` times the sum of the actions' first three dimensions so far, column
  ``ee_from_actions`` true; NaN with ``path_scale`` 0, and ``keyframes`` then reports the episode) and a NaN
  gripper. Their frame and state repeat the chunk's observation (the client sends one image per chunk);
  ``states.zarr`` holds the proprio the client sent (a robot has no simulator state). Extra columns: ``t_chunk``,
  ``r``, ``request``, ``intervention_id``, ``ee_from_actions``.

An episode ends with an ``end_episode`` control message (which may send the last chunk's ``executed`` step count,
``ee_path``, ``gripper_path`` and ``success``), with a request of another ``episode`` key or a ``step`` that goes
back, after :data:`MAX_EPISODE_REQUESTS` requests or ``max_episode_bytes`` of kept data, when its connection closes,
or when the server stops; without an ``end_episode`` the last request contributes its row t_chunk only. A request
with the same ``step`` as the previous one (a retry) replaces it.

Bounded work per request: a request's ``step`` may come at most as far after the episode's previous request as the
arm can have moved, the end of the last chunk it was sent (at least one step; at most :data:`MAX_STEP_GAP`), so no
request makes the episode hold more than a chunk's rows; a larger jump is refused, naming the largest step allowed
(a new ``episode`` key starts another episode at any step). ``ee_path`` / ``gripper_path`` are kept as float32 and
only for the steps they cover. An episode thus holds at most about ``max_episode_bytes`` (images included), and a
connection one open episode.

A restarted server continues the run: connection, request, episode and intervention ids continue after the largest
in ``serve/requests.jsonl``, ``serve/interventions.jsonl`` and ``rollouts/episodes/``; an episode the log shows
answered requests of but that was never written (the server was killed, or its write failed) gets an ``episode``
line with status ``incomplete`` (:meth:`StepLog.incomplete`); a line cut off by the kill is ended so that the next
line starts on its own; and the last chunk each arm was sent is read back from the log's tail, so that the change
limit holds across the restart.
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

from eventsae.layout import RunLayout, episode_ids
from eventsae.serve.governor import DEFAULT_ARM
from eventsae.serve.protocol import ParsedRequest, RequestError

log = logging.getLogger(__name__)
# An episode is held in memory (one image per request) until it ends; a client that never ends one gets its
# episodes cut after this many requests (or the server's max_episode_bytes of kept data).
MAX_EPISODE_REQUESTS = 5000
# The largest step jump between two requests of an episode, whatever the chunk length (see the module docstring).
MAX_STEP_GAP = 1024
# How much of requests.jsonl's end a restarted server reads for the arms' last chunks.
ARM_TAIL_BYTES = 1 << 20
_ID_FIELD = re.compile(rb'"(connection|request|episode)":(\d+)')


class StepGapError(RequestError):
    """A request's ``step`` jumps further than the arm can have moved since the episode's previous request."""


@dataclass
class Entry:
    """One answered (or failed) request of an episode."""

    t: int
    request: int
    parsed: ParsedRequest
    chunk: np.ndarray | None  # float32 [H, A] as returned; None when the request got an error
    intervention_id: int
    monitor_score: float = math.nan  # the failure monitor's score of the request (NaN: no monitor)

    @property
    def nbytes(self) -> int:
        """What this entry keeps in memory (its arrays, and a fixed allowance for the rest)."""
        p = self.parsed
        arrays = [p.obs.image, p.proprio, p.obj_pos, p.goal_pos, p.ee_pos, p.ee_path, p.gripper_path, self.chunk]
        return 2048 + sum(a.nbytes for a in arrays if a is not None)


@dataclass
class Episode:
    id: int
    key: int | None
    entries: list[Entry] = field(default_factory=list)
    nbytes: int = 0
    pending_end: EpisodeEnd | None = None  # set when its write failed: the next request or end_episode retries it

    def max_next_step(self) -> int:
        """The largest step the next request may have (see the module docstring)."""
        last = self.entries[-1]
        reach = last.t + 1
        for e in reversed(self.entries):
            if e.chunk is not None and len(e.chunk):
                reach = max(reach, e.t + len(e.chunk))
                break
        return min(reach, last.t + MAX_STEP_GAP)

    @property
    def last_t(self) -> int | None:
        return self.entries[-1].t if self.entries else None

    def last_action(self) -> np.ndarray | None:
        for e in reversed(self.entries):
            if e.chunk is not None and len(e.chunk):
                return e.chunk[-1]
        return None


@dataclass
class _Resumed:
    connection: int = 0
    request: int = 0
    episode: int = 0
    intervention: int = 0
    incomplete: list[int] = field(default_factory=list)
    arms: dict[str, np.ndarray] = field(default_factory=dict)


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


def _plain(v: Any) -> Any:
    """An array or numpy scalar as the plain value json writes (the encoder's ``default``)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_plain)


def _dumps(row: dict) -> str:
    """``row`` as one JSON line, NaN and Inf written as null: encoded in one pass, and through :func:`_jsonable`
    only when a value is not finite (or a key is not a string), which the one-pass encoder refuses."""
    if all(type(k) is str for k in row):
        try:
            return _ENCODER.encode(row)
        except (ValueError, TypeError):
            pass
    return json.dumps(_jsonable(row), allow_nan=False, separators=(",", ":"))


class StepLog:
    """The request log and the episodes of one server (see the module docstring)."""

    def __init__(self, run_dir: Path, *, image_size: int, action_dim: int, max_episode_bytes: int = 64 << 20,
                 path_scale: float = 0.0):
        self.layout = RunLayout(run_dir)
        self.layout.serve.mkdir(parents=True, exist_ok=True)
        self.image_size = int(image_size)
        self.action_dim = int(action_dim)
        self.max_episode_bytes = int(max_episode_bytes)
        self.path_scale = float(path_scale)
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self.resumed = self._resume()
        self._requests = open(self.layout.serve_requests, "a", encoding="utf-8")
        self._interventions = open(self.layout.serve_interventions, "a", encoding="utf-8")
        self._next_episode = self.resumed.episode
        self.open: dict[int, Episode] = {}  # connection id -> its open episode
        self.written: list[int] = []
        for ep_id in self.resumed.incomplete:
            self.line(kind="episode", episode=ep_id, status="incomplete", error=(
                "the server stopped before this episode was written (killed, or its write failed); its requests "
                "are in this log, its rows are not in rollouts/"))
        if self.resumed.incomplete:
            ids = self.resumed.incomplete
            log.warning("serve: %d episode(s) of the previous server were never written (%s%s); marked incomplete in "
                        "%s", len(ids), ", ".join(map(str, ids[:10])), ", ..." if len(ids) > 10 else "",
                        self.layout.serve_requests)

    # -- restart ------------------------------------------------------------------------------------

    def _resume(self) -> _Resumed:
        """The counters and state a server restarted on this run continues from (see the module docstring)."""
        out = _Resumed()
        eps = self.layout.episodes
        have = set(episode_ids(eps)) if eps.exists() else set()
        top = {"connection": -1, "request": -1, "episode": max(have, default=-1)}
        answered: set[int] = set()
        marked: set[int] = set()
        req = self.layout.serve_requests
        if req.exists():
            _end_cut_line(req)
            with open(req, "rb") as fh:
                for raw in fh:
                    found = {}
                    for m in _ID_FIELD.finditer(raw):
                        found.setdefault(m.group(1).decode(), int(m.group(2)))
                    for k, v in found.items():
                        top[k] = max(top[k], v)
                    if b'"kind":"infer"' in raw and b'"status":"' in raw and "episode" in found:
                        answered.add(found["episode"])
                    elif b'"kind":"episode"' in raw and b'"status":"incomplete"' in raw and "episode" in found:
                        marked.add(found["episode"])
            out.arms = _arms_from_tail(req)
        iv = self.layout.serve_interventions
        if iv.exists():
            _end_cut_line(iv)
            ids = [-1]
            for raw in iv.read_bytes().splitlines():
                try:
                    row = json.loads(raw)
                except ValueError:
                    continue
                if isinstance(row, dict) and isinstance(row.get("id"), int):
                    ids.append(row["id"])
            out.intervention = max(ids) + 1
        out.connection, out.request, out.episode = top["connection"] + 1, top["request"] + 1, top["episode"] + 1
        out.incomplete = sorted(answered - have - marked)
        return out

    # -- the JSON lines -----------------------------------------------------------------------------

    def line(self, **row: Any) -> None:
        """Append one line to requests.jsonl (and flush it)."""
        text = _dumps({"time": time.time(), **row})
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

        Sets ``parsed.step`` when the client did not send one; StepGapError (nothing changed) for a step further
        than the arm can have moved since the episode's previous request."""
        ep = self.open.get(conn)
        ended = None
        step = parsed.step
        if ep is not None and ep.entries:
            last = ep.entries[-1]
            if step is None:
                step = last.t + (len(last.chunk) if last.chunk is not None and len(last.chunk) else 1)
            new_key = parsed.episode_key is not None and parsed.episode_key != ep.key
            full = len(ep.entries) >= MAX_EPISODE_REQUESTS or ep.nbytes >= self.max_episode_bytes
            if (new_key or (full and step != last.t) or step < last.t or (step == 0 and last.t > 0)
                    or ep.pending_end is not None):
                ended, ep = ep, None
            elif step > ep.max_next_step():
                raise StepGapError(
                    f"observation key 'step': {step} is {step - last.t} steps after the episode's previous request "
                    f"(t={last.t}); the arm can be at step {ep.max_next_step()} at most (the end of the last chunk "
                    "it was sent): send the step it is at, or a new 'episode' key to start another episode")
        elif ep is not None and ep.pending_end is not None:
            ended, ep = ep, None
        if ep is None:
            ep = Episode(self._next_episode, parsed.episode_key)
            self._next_episode += 1
            self.open[conn] = ep
        parsed.step = 0 if step is None else step
        parsed.obs.step = parsed.step
        # keep the paths only for the steps they cover (t_prev + 1 .. t - 1): a request's rows are bounded by its gap
        prev_t = next((e.t for e in reversed(ep.entries) if e.t < parsed.step), None)
        keep = 0 if prev_t is None else parsed.step - prev_t - 1
        if parsed.ee_path is not None:
            parsed.ee_path = parsed.ee_path[:keep].copy() if keep > 0 else None
        if parsed.gripper_path is not None:
            parsed.gripper_path = parsed.gripper_path[:keep].copy() if keep > 0 else None
        return ended, ep

    def add(self, ep: Episode, entry: Entry) -> None:
        if ep.entries and ep.entries[-1].t == entry.t:
            ep.nbytes -= ep.entries[-1].nbytes
            ep.entries[-1] = entry  # a retry of the same step
        else:
            ep.entries.append(entry)
        ep.nbytes += entry.nbytes

    def reopen(self, conn: int, ep: Episode, end: EpisodeEnd | None) -> None:
        """Keep an episode whose write failed on its connection: the next request or end_episode writes it."""
        ep.pending_end = end or EpisodeEnd()
        if conn not in self.open:
            self.open[conn] = ep

    def close(self, conn: int) -> Episode | None:
        """Detach the open episode of a connection (to be written with :meth:`write`)."""
        return self.open.pop(conn, None)

    def write(self, ep: Episode, end: EpisodeEnd | None = None) -> int | None:
        """Write a finished episode into rollouts/; returns its id (None when it has no answered request)."""
        from eventsae.rollouts import RolloutWriter

        if not ep.entries:
            return None
        steps, frames, states, extra = episode_rows(ep, end or ep.pending_end or EpisodeEnd(), self.action_dim,
                                                    self.path_scale)
        with self._write_lock:  # connections closing at once write on executor threads: one rollouts writer at a time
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


def _end_cut_line(path: Path) -> None:
    """End a last line cut off by a kill, so that the next line written starts on its own."""
    with open(path, "rb+") as fh:
        fh.seek(0, 2)
        if fh.tell() == 0:
            return
        fh.seek(-1, 2)
        if fh.read(1) != b"\n":
            fh.write(b"\n")


def _arms_from_tail(path: Path) -> dict[str, np.ndarray]:
    """The last chunk sent to each arm among the infer lines of the last :data:`ARM_TAIL_BYTES` of the log."""
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - ARM_TAIL_BYTES))
        tail = fh.read().splitlines()
    if size > ARM_TAIL_BYTES:
        tail = tail[1:]  # the first line may start mid-line
    arms: dict[str, np.ndarray] = {}
    for raw in tail:
        if b'"kind":"infer"' not in raw or b'"actions":' not in raw:
            continue
        try:
            row = json.loads(raw)
            chunk = np.asarray(row["actions"], np.float32)
        except (ValueError, KeyError, TypeError):
            continue
        robot = row.get("robot") or DEFAULT_ARM  # lines without one: written before arms were named
        if chunk.ndim == 2 and len(chunk) and np.isfinite(chunk).all() and isinstance(robot, str):
            arms[robot] = chunk
    return arms


def _path_value(path: np.ndarray | None, r: int, width: int) -> np.ndarray:
    """Row r - 1 of a client's path (steps t_chunk + 1 ...), NaN when it is not there."""
    if path is None or r - 1 >= len(path):
        return np.full(width, math.nan)
    return np.asarray(path[r - 1], np.float64).reshape(width)


def _integrated(e: Entry, r: int, scale: float) -> np.ndarray | None:
    """The end-effector position r steps into entry ``e``'s chunk by integrating its commanded deltas from the
    observed position: ee(t_chunk) + scale * (a_0 + ... + a_{r-1})[:3]; None when it cannot be (no scale, no chunk,
    fewer than three action dimensions, or a non-finite start)."""
    c = e.chunk
    if scale <= 0 or c is None or r > len(c) or c.shape[1] < 3 or not np.isfinite(e.parsed.ee_pos).all():
        return None
    return np.asarray(e.parsed.ee_pos, np.float64) + scale * np.asarray(c[:r, :3], np.float64).sum(axis=0)


def arm_jump(ep: Episode, parsed: ParsedRequest, scale: float) -> float:
    """How far (metres) the request's end-effector position is from every position the arm could have reached since
    the episode's last answered request: executing 1 to all of its chunk's actions (:func:`_integrated`; a client
    may replan before a chunk's end), or staying where it was observed when the motion cannot be integrated. 0 when
    either position is unknown. A reset that teleports the arm back to its start shows as a jump; motion within an
    episode stays within the integration's error."""
    new = np.asarray(parsed.ee_pos, np.float64)
    last = next((e for e in reversed(ep.entries) if e.chunk is not None), None)
    if last is None or last.chunk is None or not np.isfinite(new).all() or not np.isfinite(last.parsed.ee_pos).all():
        return 0.0
    reach = [np.asarray(last.parsed.ee_pos, np.float64)]
    reach += [p for r in range(1, len(last.chunk) + 1) if (p := _integrated(last, r, scale)) is not None]
    return float(min(np.linalg.norm(new - p) for p in reach))


def episode_rows(ep: Episode, end: EpisodeEnd, action_dim: int, path_scale: float = 0.0):
    """The step table, frames, states and alignment columns of a finished episode (``path_scale``: metres per action
    unit for the positions the client did not send, see :func:`_integrated`; 0 leaves them NaN)."""
    cols: dict[str, list] = {k: [] for k in ("t", "ee", "gripper", "action", "success", "obj", "goal")}
    extra: dict[str, list] = {"t_chunk": [], "r": [], "request": [], "intervention_id": [], "ee_from_actions": [],
                              "monitor_score": []}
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
            integrated = _integrated(e, r, path_scale) if r > 0 and not np.isfinite(ee).all() else None
            if integrated is not None:
                ee = integrated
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
            extra["ee_from_actions"].append(integrated is not None)
            extra["monitor_score"].append(e.monitor_score)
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
                  "intervention_id": np.asarray(extra["intervention_id"], np.int64),
                  "ee_from_actions": np.asarray(extra["ee_from_actions"], bool),
                  "monitor_score": np.asarray(extra["monitor_score"], np.float32)}
    return steps, np.stack(frames).astype(np.uint8), np.stack(states).astype(np.float64), extra_cols


__all__ = ["StepLog", "Episode", "Entry", "EpisodeEnd", "StepGapError", "episode_rows", "arm_jump", "MAX_EPISODE_REQUESTS",
           "MAX_STEP_GAP"]
