"""Synthetic run directories for the events tests: planted pick-and-place phases, simple images.

Each synthetic episode is a piecewise-linear end-effector path through known corner
points (so AWE keyframes are known), with a gripper that closes at a known step and
opens at another, and frames that draw the gripper (a square whose colour says open or
closed) and the object, so that visual descriptors separate the phases.
"""

from __future__ import annotations

import numpy as np

from eventsae.rollouts import RolloutWriter

H = W = 32


def polyline(corners: np.ndarray, steps: list[int]) -> np.ndarray:
    """Constant-speed path through ``corners`` [n, 3] with steps[s] frames on segment s -> [sum+1, 3]."""
    out = [corners[:1]]
    for a, b, n in zip(corners[:-1], corners[1:], steps):
        s = np.arange(1, n + 1)[:, None] / n
        out.append(a + s * (b - a))
    return np.concatenate(out)


def render(ee: np.ndarray, obj: np.ndarray, gripper: np.ndarray, task_colour: tuple[int, int, int]) -> np.ndarray:
    """uint8 [T, H, W, 3]: background in the task colour, object (white), gripper (red open / blue closed)."""
    T = len(ee)
    frames = np.empty((T, H, W, 3), dtype=np.uint8)
    frames[:] = np.array(task_colour, dtype=np.uint8)
    ee, obj = np.nan_to_num(ee), np.nan_to_num(obj)
    for t in range(T):
        for pos, colour, size in ((obj[t], (255, 255, 255), 3), (ee[t], (220, 30, 30) if gripper[t] > 0.5 else (30, 30, 220), 4)):
            x = int(np.clip((pos[0] + 0.4) / 0.8 * (W - 1), 0, W - 1))
            y = int(np.clip((1.0 - pos[1]) / 0.8 * (H - 1), 0, H - 1))
            z = int(np.clip(pos[2] * 20, 0, 6))
            frames[t, max(0, y - size) : y + size, max(0, x - size) : x + size] = np.array(colour) // (1 + z // 3)
    return frames


def pick_place_episode(rng: np.random.Generator, jitter: float = 0.01):
    """One pick-and-place episode with planted phases: approach, descend, grasp, lift, carry, lower, release,
    retreat, and a last move towards a rest pose that ends the episode (so every phase has a corner before the
    episode's last step, which is never an event).

    Returns (ee [T,3], gripper opening [T], gripper_action [T], obj [T,3], goal [3],
    corner steps, close step, open step).
    """
    start = np.array([0.0, 0.6, 0.3]) + rng.normal(scale=jitter, size=3)
    above_obj = np.array([-0.2, 0.7, 0.25]) + rng.normal(scale=jitter, size=3)
    at_obj = above_obj - np.array([0.0, 0.0, 0.2])
    above_goal = np.array([0.2, 0.8, 0.25]) + rng.normal(scale=jitter, size=3)
    at_goal = above_goal - np.array([0.0, 0.0, 0.2])
    retreat = above_goal + np.array([0.0, -0.2, 0.05])
    home = retreat + np.array([-0.15, 0.0, 0.1])  # after the retreat, the arm turns towards its rest pose
    corners = np.stack([start, above_obj, at_obj, at_obj, above_obj, above_goal, at_goal, at_goal, retreat, home])
    steps = [12, 8, 4, 8, 14, 8, 4, 10, 8]
    ee = polyline(corners, steps)
    T = len(ee)
    bounds = np.cumsum([0] + steps)  # corner frame indices
    close_t = int(bounds[2]) + 1  # closes once at the object
    open_t = int(bounds[6]) + 1  # opens once at the goal
    g_action = np.where((np.arange(T) >= close_t) & (np.arange(T) < open_t), 1.0, -1.0)
    opening = np.where(g_action > 0, 0.0, 1.0)
    obj = np.repeat(at_obj[None], T, axis=0)
    carried = (np.arange(T) >= close_t) & (np.arange(T) < open_t)
    obj[carried] = ee[carried]
    obj[np.arange(T) >= open_t] = ee[open_t - 1]
    return ee, opening, g_action, obj, at_goal, bounds, close_t, open_t


def write_episode(writer: RolloutWriter, episode: int, task: str, instruction: str, ee, opening, g_action, obj, goal,
                  *, colour=(40, 120, 40), success=True, variation=0):
    T = len(ee)
    steps = {
        "episode": np.full(T, episode), "task": [task] * T, "instruction": [instruction] * T,
        "variation": np.full(T, variation), "seed": np.full(T, 1000 + episode), "t": np.arange(T),
        "ee_x": ee[:, 0], "ee_y": ee[:, 1], "ee_z": ee[:, 2], "gripper": opening, "gripper_action": g_action,
        "action": np.concatenate([np.diff(ee, axis=0, append=ee[-1:]), g_action[:, None]], axis=1).astype(np.float32),
        "success": np.full(T, bool(success)) & (np.arange(T) >= T - 5),
        "obj_x": obj[:, 0], "obj_y": obj[:, 1], "obj_z": obj[:, 2],
        "goal_x": np.full(T, goal[0]), "goal_y": np.full(T, goal[1]), "goal_z": np.full(T, goal[2]),
    }
    frames = render(ee, obj, opening, colour)
    writer.write_episode(episode, steps, frames, np.zeros((T, 2)))


TASKS = {
    "pick-place": ("pick up the block and place it at the goal", (40, 120, 40)),
    "bin-place": ("put the block in the bin", (120, 40, 120)),
}




def grasp_in_motion_episode(rng: np.random.Generator, jitter: float = 0.005, gripper: bool = True):
    """An episode whose gripper closes mid-way along a straight segment, where the path has no corner.

    Path: start -> corner (12 steps) -> turn (20 steps; the gripper closes at step 22, half way) -> end (10 steps),
    T = 43. AWE alone finds the corners (12, 32) and the last step (42); the grasp at 22 is a keyframe only when
    gripper changes are forced. ``gripper=False``: it never closes. Returns (ee, opening, gripper_action, obj,
    goal, corners (12, 32), grasp step (22 or None)).
    """
    start = np.array([0.0, 0.6, 0.3]) + rng.normal(scale=jitter, size=3)
    corner = start + np.array([-0.25, 0.1, -0.1])
    turn = corner + np.array([0.35, 0.15, 0.0])
    end = turn + np.array([0.0, -0.2, 0.2])
    ee = polyline(np.stack([start, corner, turn, end]), [12, 20, 10])
    T = len(ee)
    grasp = 22 if gripper else None
    g_action = np.where(np.arange(T) >= (grasp if grasp is not None else T), 1.0, -1.0)
    opening = np.where(g_action > 0, 0.0, 1.0)
    obj = np.repeat(ee[22][None], T, axis=0)
    obj[22:] = ee[22:] if gripper else obj[22:]
    return ee, opening, g_action, obj, end, (12, 32), grasp
