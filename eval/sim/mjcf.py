"""Small helpers for writing MJCF text: number formatting, camera orientation, rotations.

The scene is written as MJCF text (not `mujoco.MjSpec`) so that the generated model can be printed,
diffed and loaded by any MuJoCo tool; these helpers keep that text short and exact.
"""

from __future__ import annotations

from collections.abc import Iterable

import mujoco
import numpy as np


def vec(values: Iterable[float]) -> str:
    """Space-separated numbers with enough digits for sub-millimetre geometry."""
    return " ".join(f"{float(v):.6g}" for v in values)


def look_at_xyaxes(pos: Iterable[float], target: Iterable[float], up: Iterable[float] = (0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` of a camera at `pos` looking at `target`.

    A MuJoCo camera looks along its local -z axis with +x to the right and +y up in the image, so
    x = forward x up and y = x x forward (both normalized).
    """
    p, t, u = (np.asarray(a, dtype=np.float64) for a in (pos, target, up))
    forward = t - p
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise ValueError(f"camera pos {p.tolist()} and target {t.tolist()} coincide")
    forward /= norm
    right = np.cross(forward, u)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"camera up {u.tolist()} is parallel to the viewing direction {forward.tolist()}")
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    return vec(np.concatenate([right, cam_up]))


def rot_xyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (float64[3, 3])."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, MuJoCo's convention (float64[4])."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(mat, dtype=np.float64).reshape(9))
    return quat
