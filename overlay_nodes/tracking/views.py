"""Reference views: frames whose pose is known, with texture features on the model.

A reference view is the key frame, or a later frame seen while the pose was confident.
Rendering the patient model's depth at that pose gives every visible model pixel its 3D
point, so the view's texture features (corners for Lucas–Kanade, ORB key points for
re-detection) come with their model-frame points. A bank of such views lets tracking
find the organ again anywhere, without a prior, and keeps a reference close to the
current view when the camera has turned far from the key frame.

Convention: pixels ``(u, v)``; ``T_cam_model`` and model points in metres; images grey
``(H, W)`` uint8.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import CameraModel, invert_pose, rotation_angle_deg, transform_points
from ..render.lens import rasterize_raw
from ..render.raster import flatten_meshes

__all__ = ['ReferenceView', 'ModelSurface', 'make_view', 'match_views']


@dataclass(frozen=True)
class ModelSurface:
    """The patient model as one mesh, for rendering its depth."""

    vertices: np.ndarray   # (V, 3) model frame, metres
    faces: np.ndarray      # (F, 3)

    @staticmethod
    def from_structures(structures) -> 'ModelSurface':
        verts, faces, _ = flatten_meshes([s.mesh for s in structures])
        return ModelSurface(np.vstack(verts), faces)

    def depth(self, camera: CameraModel, T_cam_model: np.ndarray) -> np.ndarray:
        """(H, W) float32 camera-frame depth of the model at each raw pixel, inf where it
        is not seen."""
        verts = transform_points(T_cam_model, self.vertices)
        return rasterize_raw(camera, verts, self.faces, exact=False).depth[0]


@dataclass(frozen=True)
class ReferenceView:
    """A frame with a known pose and its features on the model."""

    gray: np.ndarray
    T_cam_model: np.ndarray
    corners: np.ndarray     # (M, 2) pixels in this view
    corner_points: np.ndarray  # (M, 3) their model points
    orb_points: np.ndarray  # (K, 3) model points of the ORB key points
    descriptors: np.ndarray | None   # (K, 32) uint8

    def turned_from(self, T_cam_model: np.ndarray) -> float:
        """Degrees between this view's camera orientation and another's."""
        return rotation_angle_deg(self.T_cam_model[:3, :3], T_cam_model[:3, :3])


def _model_points(camera: CameraModel, T_cam_model: np.ndarray, depth: np.ndarray,
                  pixels: np.ndarray) -> np.ndarray:
    """Model points (N, 3) of pixels (N, 2) by the depth map (nearest pixel)."""
    h, w = depth.shape
    ij = np.clip(np.round(pixels).astype(int), 0, [w - 1, h - 1])
    z = depth[ij[:, 1], ij[:, 0]].astype(np.float64)
    K = camera.K
    ideal = camera.ideal_pixels(pixels)
    x = (ideal[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (ideal[:, 1] - K[1, 2]) / K[1, 1] * z
    return transform_points(invert_pose(T_cam_model), np.column_stack([x, y, z]))


def _usable_mask(depth: np.ndarray, settings) -> np.ndarray:
    """Pixels well inside the model's silhouette and away from depth edges (uint8)."""
    seen = np.isfinite(depth)
    mask = seen.astype(np.uint8) * 255
    if settings.edge_margin_px:
        k = 2 * settings.edge_margin_px + 1
        mask = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    filled = np.where(seen, depth, 0).astype(np.float32)
    kernel = np.ones((5, 5), np.uint8)
    step = cv2.dilate(filled, kernel) - cv2.erode(np.where(seen, depth, 1e3).astype(
        np.float32), kernel)
    mask[step > settings.max_depth_step_m] = 0
    return mask


def make_view(gray: np.ndarray, camera: CameraModel, T_cam_model: np.ndarray,
              surface: ModelSurface, settings) -> ReferenceView | None:
    """A reference view of ``gray`` at ``T_cam_model``; None when the model is not seen.

    Args:
        gray: the frame.
        camera: its camera.
        T_cam_model: its pose (the key frame's, or a confident one).
        surface: the model's surface.
        settings: :class:`.surface.SurfaceSettings` (``corners``, ``orb_features`` ...).
    """
    depth = surface.depth(camera, T_cam_model)
    mask = _usable_mask(depth, settings)
    if not mask.any():
        return None
    found = cv2.goodFeaturesToTrack(gray, settings.corners, settings.corner_quality,
                                    settings.corner_spacing_px, mask=mask, blockSize=7)
    corners = (np.zeros((0, 2)) if found is None
               else found.reshape(-1, 2).astype(np.float64))
    orb = cv2.ORB_create(settings.orb_features)
    keypoints, descriptors = orb.detectAndCompute(gray, mask)
    orb_px = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2)
    return ReferenceView(gray, np.asarray(T_cam_model, np.float64), corners,
                         _model_points(camera, T_cam_model, depth, corners),
                         _model_points(camera, T_cam_model, depth, orb_px), descriptors)


def match_views(gray: np.ndarray, views, settings) -> tuple[np.ndarray, np.ndarray]:
    """ORB matches of ``gray`` against every view: (model points (N, 3), pixels (N, 2)).

    Each frame key point keeps its best match over all views that passes the ratio test.
    """
    orb = cv2.ORB_create(2 * settings.orb_features)
    keypoints, descriptors = orb.detectAndCompute(gray, None)
    if descriptors is None or not keypoints:
        return np.zeros((0, 3)), np.zeros((0, 2))
    pixels = np.array([k.pt for k in keypoints], np.float64)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    best: dict[int, tuple[float, np.ndarray]] = {}
    for view in views:
        if view.descriptors is None or len(view.descriptors) < 2:
            continue
        for pair in matcher.knnMatch(descriptors, view.descriptors, k=2):
            if len(pair) < 2:
                continue
            m, n = pair
            if m.distance < settings.match_ratio * n.distance and \
                    m.distance < best.get(m.queryIdx, (np.inf,))[0]:
                best[m.queryIdx] = (m.distance, view.orb_points[m.trainIdx])
    if not best:
        return np.zeros((0, 3)), np.zeros((0, 2))
    idx = np.fromiter(best, int)
    return np.array([best[i][1] for i in idx]), pixels[idx]
