"""The organ's surroundings: texture beside the model, triangulated between two views.

The model covers the organ only, and an instrument over the cue often covers half of
what the camera sees of it: the features left on the organ are then too few to hold the
pose. The tissue around the organ moves with it as the camera moves, and it is textured.
Two reference views (poses known) see it from viewpoints apart, so key points there,
matched by their descriptors, are triangulated into the model frame; a view carries them
as its *surroundings*, followed and anchored like the model's own corners. Their points
take the two views' poses' error, as the model's corners take their view's; and the
tissue around the organ breathes and is pushed apart from it, so a pose they carry is
checked against the bank (``surface.SurfaceTracker``).

Convention: pixels ``(u, v)``; ``T_cam_model`` and points in metres, model frame; images
grey ``(H, W)`` uint8, prepared (high-passed) as the features are tracked on them.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from ..geometry import CameraModel, invert_pose, project_points
from .views import Describer, ReferenceView

__all__ = ['described', 'surroundings_view']

# A triangulated point must fit both views this closely (pixels at full resolution; the
# key points are found on frames scaled down) ...
MAX_REPROJECTION_PX = 1.5
# ... and be seen from the two camera centres this many degrees apart: nearer rays
# place its depth too loosely.
MIN_PARALLAX_DEG = 2.0
# Key points keep this many pixels from the model's silhouette (its occluding edge shows
# the organ in one view and the tissue behind it in the other) and from the border.
SILHOUETTE_MARGIN_PX = 12
BORDER_PX = 16


def _mask(depth: np.ndarray) -> np.ndarray:
    """Pixels beside the model, away from its silhouette and the border (uint8)."""
    k = 2 * SILHOUETTE_MARGIN_PX + 1
    model = cv2.dilate(np.isfinite(depth).astype(np.uint8),
                       cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    mask = (model == 0).astype(np.uint8) * 255
    mask[:BORDER_PX], mask[-BORDER_PX:] = 0, 0
    mask[:, :BORDER_PX], mask[:, -BORDER_PX:] = 0, 0
    return mask


def described(view: ReferenceView, raw: np.ndarray, depth: np.ndarray,
              describer: Describer) -> ReferenceView:
    """``view`` with the key points of its surroundings described (``raw``: its frame as
    it came; ``depth``: the model's there), for a later view to triangulate against."""
    pixels, descriptors = describer.describe(raw, _mask(depth))
    return dataclasses.replace(view, around_pixels=pixels, around_descriptors=descriptors)


def _triangulate(camera: CameraModel, T_a: np.ndarray, T_b: np.ndarray,
                 uv_a: np.ndarray, uv_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Model points (N, 3) seen at ``uv_a`` from ``T_a`` and at ``uv_b`` from ``T_b``,
    and which of them both views place within :data:`MAX_REPROJECTION_PX`, in front,
    at :data:`MIN_PARALLAX_DEG` or more."""
    rays_a, rays_b = camera.pixel_rays(uv_a), camera.pixel_rays(uv_b)
    xa = (rays_a[:, :2] / rays_a[:, 2:]).T
    xb = (rays_b[:, :2] / rays_b[:, 2:]).T
    X = cv2.triangulatePoints(T_a[:3], T_b[:3], xa, xb)
    w = X[3]
    good = np.abs(w) > 1e-12
    points = (X[:3] / np.where(good, w, 1.0)).T
    for T, uv in ((T_a, uv_a), (T_b, uv_b)):
        proj, z = project_points(camera, T, points)
        good &= (z > 0) & (np.linalg.norm(proj - uv, axis=1) <= MAX_REPROJECTION_PX)
    centre_a, centre_b = invert_pose(T_a)[:3, 3], invert_pose(T_b)[:3, 3]
    da, db = points - centre_a, points - centre_b
    cos = np.einsum('ij,ij->i', da, db) / np.maximum(
        np.linalg.norm(da, axis=1) * np.linalg.norm(db, axis=1), 1e-12)
    good &= cos <= np.cos(np.deg2rad(MIN_PARALLAX_DEG))
    return points, good


def surroundings_view(view: ReferenceView, other: ReferenceView, camera: CameraModel,
                      settings, describer: Describer) -> ReferenceView | None:
    """The surroundings of ``view`` triangulated against ``other`` (both
    :func:`described`): their key points matched (Lowe's ratio test), kept where the two
    poses place them in 3D, the ``settings.surroundings`` best matches at most. A view of
    the same frame and pose whose corners are those (no descriptors), or None when
    fewer than ``settings.min_inliers`` are placed."""
    if settings.surroundings <= 0 or view.around_descriptors is None or \
            other.around_descriptors is None or len(view.around_descriptors) < 2 or \
            len(other.around_descriptors) < 2:
        return None
    pairs = [pair[0] for pair in describer.matcher.knnMatch(view.around_descriptors,
                                                            other.around_descriptors, k=2)
             if len(pair) == 2 and pair[0].distance < settings.match_ratio * pair[1].distance]
    if len(pairs) < settings.min_inliers:
        return None
    pairs.sort(key=lambda m: m.distance)
    uv = view.around_pixels[[m.queryIdx for m in pairs]]
    points, good = _triangulate(camera, view.T_cam_model, other.T_cam_model, uv,
                                other.around_pixels[[m.trainIdx for m in pairs]])
    if good.sum() < settings.min_inliers:
        return None
    keep = np.flatnonzero(good)[:settings.surroundings]
    return ReferenceView(view.gray, view.T_cam_model, uv[keep], points[keep],
                         np.zeros((0, 3)), None, beside_model=True)
