"""Warnings for cues that register badly: the paper's flips and small or close cues.

Convention: pixels ``(u, v)``; 3D points in the model frame, metres; ``T_cam_model`` as in
:mod:`.geometry`.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .geometry import polyline_arc, transform_points

__all__ = ['symmetry_order', 'cue_warnings']

MIN_EXTENT_PX = 40.0     # a cue smaller than this in the image constrains the pose weakly
MIN_EXTENT_M = 0.004     # ... or smaller than this on the organ
MIN_DEPTH_M = 0.03       # closer than this the endoscope sees the cue too large and skewed
SYMMETRY_TOL = 0.06      # rotated copy within this fraction of the cue's radius: symmetric


def _resample(points: np.ndarray, closed: bool, n: int = 200) -> np.ndarray:
    path, arc = polyline_arc(points, closed)
    s = np.linspace(0, arc[-1], n)
    return np.column_stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])])


def symmetry_order(points_px: np.ndarray, closed: bool, *, tol: float = SYMMETRY_TOL) -> int:
    """The largest k in 2..8 such that the drawn stroke turned by 360/k degrees about its
    centroid lies on itself (within ``tol`` of its radius); 1 if none (no symmetry)."""
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return 1
    curve = _resample(pts, closed)
    centred = curve - curve.mean(0)
    radius = np.sqrt(np.mean(np.sum(centred ** 2, axis=1)))
    if radius < 1e-9:
        return 1
    tree = cKDTree(centred)
    best = 1
    for k in range(2, 9):
        a = 2 * np.pi / k
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        d, _ = tree.query(centred @ R.T)
        if np.max(d) < tol * radius * 2 and np.mean(d) < tol * radius:
            best = k
    return best


def cue_warnings(points_px: np.ndarray, closed: bool, points_3d: np.ndarray,
                 T_cam_model: np.ndarray) -> list[str]:
    """Plain-language warnings for one cue at a pose (empty when it should register well)."""
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    out = []
    extent_px = float(np.max(np.ptp(pts, axis=0))) if len(pts) else 0.0
    if extent_px < MIN_EXTENT_PX:
        out.append(f'the cue spans only {extent_px:.0f} px; draw it at least '
                   f'{MIN_EXTENT_PX:.0f} px across')
    p3 = np.asarray(points_3d, dtype=np.float64).reshape(-1, 3)
    if len(p3):
        extent_m = float(np.max(np.ptp(p3, axis=0)))
        if extent_m < MIN_EXTENT_M:
            out.append(f'the cue covers only {extent_m * 1000:.1f} mm of the organ; '
                       f'draw it at least {MIN_EXTENT_M * 1000:.0f} mm long')
        depth = float(np.min(transform_points(T_cam_model, p3)[:, 2]))
        if depth < MIN_DEPTH_M:
            out.append(f'the cue is {depth * 1000:.0f} mm from the camera; below '
                       f'{MIN_DEPTH_M * 1000:.0f} mm it renders badly')
    k = symmetry_order(pts, closed)
    if k > 1:
        out.append(f'the cue looks the same turned by {360 // k} degrees ({k}-fold '
                   'symmetric): its silhouette can flip; add an asymmetric stroke')
    return out
