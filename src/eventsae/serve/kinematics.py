"""Forward kinematics of the arms in openpi's example clients, for the input maps of ``eventsae serve --inputs``.

The built-in policies take the end-effector position; DROID's client sends the Franka Panda's 7 joint angles and
ALOHA's the ViperX 300 6DOF's 6 joint angles per arm, so the server computes the position from them:

* :func:`panda_flange_position`: the Panda's flange (link 8) in its base frame, from Franka's published modified
  Denavit-Hartenberg (Craig) parameters; no tool offset (the gripper mounted on it is the robot's own).
  At q = 0 the flange is at (0.088, 0, 0.926) m.
* :func:`vx300s_gripper_position`: the ViperX 300s' ``ee_gripper_link`` in its base frame, from the product of
  exponentials of its joint axes (waist about z; shoulder, elbow, wrist angle about y; forearm and wrist roll about
  x) at the arm's link offsets. At q = 0 it is at (0.536494, 0, 0.42705) m.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

# (a, d, alpha) per joint, then the flange (Franka's documentation, modified DH: a and alpha of the link before).
PANDA_MDH = ((0.0, 0.333, 0.0), (0.0, 0.0, -np.pi / 2), (0.0, 0.316, np.pi / 2), (0.0825, 0.0, np.pi / 2),
             (-0.0825, 0.384, -np.pi / 2), (0.0, 0.0, np.pi / 2), (0.088, 0.0, np.pi / 2))
PANDA_FLANGE_D = 0.107

# (axis, a point on the axis) of each joint at q = 0, and the gripper link's position at q = 0.
VX300S_JOINTS = (((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)), ((0.0, 1.0, 0.0), (0.0, 0.0, 0.12705)),
                 ((0.0, 1.0, 0.0), (0.05955, 0.0, 0.42705)), ((1.0, 0.0, 0.0), (0.0, 0.0, 0.42705)),
                 ((0.0, 1.0, 0.0), (0.35955, 0.0, 0.42705)), ((1.0, 0.0, 0.0), (0.0, 0.0, 0.42705)))
VX300S_HOME = (0.536494, 0.0, 0.42705)


def _mdh(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array([[ct, -st, 0.0, a],
                     [st * ca, ct * ca, -sa, -d * sa],
                     [st * sa, ct * sa, ca, d * ca],
                     [0.0, 0.0, 0.0, 1.0]])


def panda_flange_position(q: ArrayLike) -> np.ndarray:
    """float64 [3]: the Panda's flange position (m) for joint angles ``q`` [7] (rad)."""
    T = np.eye(4)
    for (a, d, alpha), theta in zip(PANDA_MDH, np.asarray(q, np.float64).reshape(7)):
        T = T @ _mdh(a, d, alpha, float(theta))
    T = T @ _mdh(0.0, PANDA_FLANGE_D, 0.0, 0.0)
    return T[:3, 3].copy()


def _rotation(axis: np.ndarray, theta: float) -> np.ndarray:
    """Rodrigues: the rotation by ``theta`` about the unit vector ``axis``."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def vx300s_gripper_position(q: ArrayLike) -> np.ndarray:
    """float64 [3]: the ViperX 300s' gripper link position (m) for joint angles ``q`` [6] (rad)."""
    R, p = np.eye(3), np.zeros(3)  # the rigid motion of the joints so far, applied to points at q = 0
    for (axis, point), theta in zip(VX300S_JOINTS, np.asarray(q, np.float64).reshape(6)):
        Rj = _rotation(np.asarray(axis), float(theta))
        c = np.asarray(point)
        # compose: x -> R (Rj (x - c) + c) + p
        p = R @ (c - Rj @ c) + p
        R = R @ Rj
    return R @ np.asarray(VX300S_HOME) + p


__all__ = ["panda_flange_position", "vx300s_gripper_position"]
