"""Rollout storage: per-step episode tables, camera frames and simulator states.

Layout of ``<run>/rollouts/``::

    episodes/episode_XXXXXX.parquet   one row per env step of that episode
    frames.zarr/episode_XXXXXX        uint8 [T, H, W, 3], the image the policy saw at step t
    states.zarr/episode_XXXXXX        float64 [T, S], full simulator state before step t

The parquet file of an episode is written last (atomically), so an episode is
visible exactly when its parquet file exists; frames and states of an episode
without a parquet file are leftovers of a killed run and are overwritten.

Episode table columns, one row per step t (the observation at t and the action
taken from it):
    episode, task, instruction, variation, seed, t,
    ee_x, ee_y, ee_z            end-effector position (m)
    gripper                     gripper opening in [0, 1] (1 = open)
    gripper_action              commanded gripper action in [-1, 1] (positive closes)
    action                      list<float32> of the full action taken at t
    success                     latched: the task has succeeded at some step <= t
    obj_x, obj_y, obj_z         main object position (from the simulator)
    goal_x, goal_y, goal_z      goal position
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from eventsae.io import atomic_write_bytes
from eventsae.layout import RunLayout, episode_file, episode_ids, episode_name
from eventsae.rundir import ZARR_CONFIG, RunDirError, checked_read, read_tables

STEP_COLUMNS = (
    "episode", "task", "instruction", "variation", "seed", "t",
    "ee_x", "ee_y", "ee_z", "gripper", "gripper_action", "action", "success",
    "obj_x", "obj_y", "obj_z", "goal_x", "goal_y", "goal_z",
)


def rollouts_dir(run_dir: Path) -> Path:
    return RunLayout(run_dir).rollouts


class RolloutWriter:
    """Writes complete episodes into ``<run>/rollouts``."""

    def __init__(self, root: Path, *, frame_shape: tuple[int, int, int], state_dim: int):
        self.root = Path(root)
        (self.root / "episodes").mkdir(parents=True, exist_ok=True)
        self.frames = zarr.open_group(self.root / "frames.zarr", mode="a")
        self.states = zarr.open_group(self.root / "states.zarr", mode="a")
        self.frame_shape = tuple(frame_shape)
        self.state_dim = int(state_dim)

    def has_episode(self, episode: int) -> bool:
        return (self.root / "episodes" / episode_file(episode)).exists()

    def write_episode(self, episode: int, steps: dict[str, np.ndarray | list], frames: np.ndarray, states: np.ndarray,
                      extra_columns: dict[str, np.ndarray | list] | None = None) -> None:
        """Write one finished episode: ``steps`` columns of length T, frames [T,H,W,3], states [T,S].

        ``extra_columns``: more per-step columns (length T) after the standard ones (e.g. a served episode's
        chunk alignment, see :mod:`eventsae.serve.steplog`)."""
        name = episode_name(episode)
        if self.has_episode(episode):
            raise RunDirError(f"{self.root}: {name} is already recorded")
        T = len(steps["t"])
        if frames.shape[0] != T or tuple(frames.shape[1:]) != self.frame_shape or frames.dtype != np.uint8:
            raise ValueError(f"{name}: frames {frames.shape} {frames.dtype}, expected ({T}, {self.frame_shape}) uint8")
        if states.shape != (T, self.state_dim):
            raise ValueError(f"{name}: states {states.shape}, expected ({T}, {self.state_dim})")
        H, W, C = self.frame_shape
        self.frames.create_array(name, shape=frames.shape, chunks=(min(T, 64), H, W, C), dtype="uint8", overwrite=True,
                                  config=ZARR_CONFIG)[...] = frames
        self.states.create_array(name, shape=states.shape, chunks=(T, self.state_dim), dtype="float64", overwrite=True,
                                  config=ZARR_CONFIG)[...] = states
        cols = {}
        for key in STEP_COLUMNS:
            if key not in steps:
                raise ValueError(f"{name}: step table lacks column {key!r}")
            val = steps[key]
            if key == "action":
                arr = np.asarray(val, dtype=np.float32)
                cols[key] = pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), arr.shape[1])
            else:
                cols[key] = pa.array(np.asarray(val) if not isinstance(val, list) else val)
        for key, val in (extra_columns or {}).items():
            if key in cols or len(val) != T:
                raise ValueError(f"{name}: extra column {key!r} is a standard column or not of length {T}")
            cols[key] = pa.array(np.asarray(val) if not isinstance(val, list) else val)
        sink = pa.BufferOutputStream()
        pq.write_table(pa.table(cols), sink)
        atomic_write_bytes(self.root / "episodes" / f"{name}.parquet", sink.getvalue().to_pybytes())


class Rollouts:
    """Read access to recorded rollouts."""

    def __init__(self, root: Path):
        self.root = Path(root)
        if not (self.root / "episodes").exists():
            raise RunDirError(f"{self.root} holds no recorded rollouts (no episodes/ folder)")

    @classmethod
    def open(cls, run_dir: Path) -> "Rollouts":
        return cls(rollouts_dir(run_dir))

    def episodes(self) -> list[int]:
        return episode_ids(self.root / "episodes")

    def steps(self, episodes: list[int] | None = None) -> pd.DataFrame:
        """Per-step table of the given (default: all committed) episodes, sorted by (episode, t)."""
        eps = self.episodes() if episodes is None else episodes
        if not eps:
            raise RunDirError(f"{self.root}: no complete episodes recorded")
        paths = [self.root / "episodes" / episode_file(e) for e in eps]
        table = read_tables(paths, required=("episode", "t", "task"))
        return table.to_pandas().sort_values(["episode", "t"], kind="stable").reset_index(drop=True)

    def episode_table(self) -> pd.DataFrame:
        """One row per episode: episode, task, instruction, variation, seed, length, success."""
        df = self.steps()
        g = df.groupby("episode", sort=True)
        out = g.agg(task=("task", "first"), instruction=("instruction", "first"), variation=("variation", "first"),
                    seed=("seed", "first"), length=("t", "size"), success=("success", "max"))
        return out.reset_index()

    def frames(self, episode: int) -> np.ndarray:
        """uint8 [T, H, W, 3]."""
        g = zarr.open_group(self.root / "frames.zarr", mode="r")
        name = episode_name(episode)
        arr = g[name]
        if not isinstance(arr, zarr.Array):
            raise RunDirError(f"{self.root / 'frames.zarr' / name} is not an array; the recording is damaged")
        if str(arr.dtype) != "uint8" or arr.ndim != 4 or arr.shape[-1] != 3:
            raise RunDirError(f"{self.root / 'frames.zarr' / name}/zarr.json says dtype {arr.dtype}, shape "
                              f"{tuple(arr.shape)}; frames are uint8 [T, H, W, 3]: the metadata was changed, restore it "
                              "or record again")
        return np.asarray(checked_read(arr, self.root / "frames.zarr" / name, slice(None)))

    def episode_length(self, episode: int) -> int:
        """T, the steps of one recorded episode (rows of its step table, read from the parquet footer)."""
        path = self.root / "episodes" / episode_file(episode)
        if not path.exists():
            raise RunDirError(f"{self.root}: episode {episode} is not recorded (no {path.name})")
        try:
            return int(pq.read_metadata(path).num_rows)
        except (OSError, pa.ArrowException) as exc:
            raise RunDirError(f"{path} is not a readable parquet file ({exc}); the file is damaged") from exc

    def states_array(self, episode: int, state_dim: int | None = None) -> zarr.Array:
        """The float64 [T, S] states array of one episode, checked against the recording: T the rows of the episode's
        step table, S its chunk width (the writer stores the whole state vector in one chunk) and ``state_dim`` when
        given (the env's, which differs between tasks). An edited zarr.json would reinterpret the bytes, or cut steps
        or state entries off: RunDirError naming the file and what disagrees."""
        name = episode_name(episode)
        where = self.root / "states.zarr" / name
        T = self.episode_length(episode)
        try:
            arr = zarr.open_group(self.root / "states.zarr", mode="r")[name]
        except (FileNotFoundError, KeyError, ValueError, TypeError) as exc:
            raise RunDirError(f"{where} cannot be opened ({type(exc).__name__}: {exc}); the recording is damaged: restore "
                              "it or record again") from exc
        if not isinstance(arr, zarr.Array):
            raise RunDirError(f"{where} is not an array; the recording is damaged")
        got = f"{where}/zarr.json says dtype {arr.dtype}, shape {tuple(arr.shape)}"
        if str(arr.dtype) != "float64" or arr.ndim != 2:
            raise RunDirError(f"{got}; states are float64 [T, S]: the metadata was changed, restore it or record again")
        S = int(arr.chunks[1]) if state_dim is None else int(state_dim)
        if tuple(arr.shape) != (T, S):
            src = "the env's state_dim" if state_dim is not None else f"its chunks {tuple(arr.chunks)}"
            raise RunDirError(f"{got}, but the recording says ({T}, {S}): {T} steps in {self.root}/episodes/{name}.parquet"
                              f", {S} state entries by {src}; the metadata was changed, restore it or record again")
        return arr

    def states(self, episode: int, state_dim: int | None = None) -> np.ndarray:
        """float64 [T, S] full simulator states (see eventsae.envs for restoring one), checked as :meth:`states_array`."""
        arr = self.states_array(episode, state_dim)
        return np.asarray(checked_read(arr, self.root / "states.zarr" / episode_name(episode), slice(None)))
