"""Pose-error metrics: target registration error, translation and rotation errors.

Convention: poses are ``T_cam_model`` 4x4 in metres; errors are reported in millimetres
and degrees.
"""
from __future__ import annotations

import numpy as np
import trimesh

from ..geometry import invert_pose, rotation_angle_deg, transform_points

__all__ = ['target_points', 'tre_mm', 'camera_errors', 'percentiles']


def target_points(mesh: trimesh.Trimesh, count: int = 1000, *, seed: int = 0) -> np.ndarray:
    """(count, 3) points uniformly inside a closed mesh (model frame), reproducibly."""
    rng = np.random.default_rng(seed)
    lo, hi = mesh.bounds
    found = []
    total = 0
    while total < count:
        cand = rng.uniform(lo, hi, size=(4 * count, 3))
        inside = cand[mesh.contains(cand)]
        found.append(inside)
        total += len(inside)
    return np.concatenate(found)[:count]


def tre_mm(T_est: np.ndarray, T_true: np.ndarray, points_model: np.ndarray) -> float:
    """Mean distance (mm) between target points mapped by the estimated and the true pose."""
    d = transform_points(T_est, points_model) - transform_points(T_true, points_model)
    return float(np.mean(np.linalg.norm(d, axis=1)) * 1000)


def camera_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Camera position error (mm) and rotation error (degrees) between two poses."""
    c_est, c_true = invert_pose(T_est)[:3, 3], invert_pose(T_true)[:3, 3]
    return (float(np.linalg.norm(c_est - c_true) * 1000),
            rotation_angle_deg(T_est[:3, :3], T_true[:3, :3]))


def percentiles(values, qs=(50, 75, 90, 95, 99)) -> dict[str, float]:
    """``{'p50': ..., ...}`` of finite values (NaN when there are none)."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    return {f'p{q}': float(np.percentile(v, q)) if v.size else float('nan') for q in qs}
