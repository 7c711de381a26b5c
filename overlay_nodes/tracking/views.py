"""Reference views: frames whose pose is known, with texture features on the model.

A reference view is the key frame, or a later frame seen while the pose was confident.
Rendering the patient model's depth at that pose gives every visible model pixel its 3D
point, so the view's texture features (corners for Lucas–Kanade, described key points for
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

__all__ = ['ReferenceView', 'ModelSurface', 'Describer', 'make_view', 'match_views']

DESCRIPTORS = ('sift', 'orb')


@dataclass(frozen=True)
class ModelSurface:
    """The patient model as one mesh, for rendering its depth."""

    vertices: np.ndarray   # (V, 3) model frame, metres
    faces: np.ndarray      # (F, 3)

    @staticmethod
    def from_structures(structures) -> 'ModelSurface':
        verts, faces, _ = flatten_meshes([s.mesh for s in structures])
        return ModelSurface(np.vstack(verts), faces)

    def warm_up(self) -> None:
        """Render a tiny view once: the rasterizer's first call initialises for most of a
        second, which on the key frame would hold up the frames behind it."""
        camera = CameraModel(np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]]),
                             np.zeros(5), 32, 24)
        centre = self.vertices.mean(axis=0)
        T = np.eye(4)
        T[:3, 3] = [-centre[0], -centre[1], 1.0 - centre[2]]     # 1 m in front
        self.depth(camera, T)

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
    described_points: np.ndarray   # (K, 3) model points of the described key points
    descriptors: np.ndarray | None  # (K, D): the Describer's
    # corners beside the model, triangulated against another view (.surroundings) ...
    surroundings: 'ReferenceView | None' = None
    # ... from the described key points beside the model (K, 2) and their descriptors
    around_pixels: np.ndarray | None = None
    around_descriptors: np.ndarray | None = None
    beside_model: bool = False      # this is a view's surroundings

    def groups(self) -> list['ReferenceView']:
        """This view, and its surroundings when it has them: each is anchored by a
        homography of its own (the surroundings lie at another depth than the model)."""
        return [self] if self.surroundings is None else [self, self.surroundings]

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


class Describer:
    """Key points and descriptors for re-detection: on the frame as it came (not
    high-passed), its contrast equalised locally (CLAHE), scaled to
    ``descriptor_height_px`` rows (the organ is found again, not placed: the features'
    refinement places it).

    SIFT by default: on low-contrast tissue seen after a turn of 20-30° and a zoom, ORB's
    binary tests stop matching the key frame while SIFT's gradient histograms still do
    (the design notes give the figures); ``orb`` is kept for speed. Pixels are returned
    in the full frame's coordinates.
    """

    def __init__(self, settings, height: int, rows: int | None = None):
        rows = settings.descriptor_height_px if rows is None else rows
        self.scale = min(1.0, rows / height)
        n = settings.descriptor_features
        if settings.descriptor == 'sift':
            self.detector, norm = cv2.SIFT_create(n), cv2.NORM_L2
        else:
            self.detector, norm = cv2.ORB_create(n), cv2.NORM_HAMMING
        self.norm, self.matcher = norm, cv2.BFMatcher(norm)
        self.clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))

    def _scaled(self, image: np.ndarray, interpolation) -> np.ndarray:
        if self.scale == 1.0:
            return image
        return cv2.resize(image, None, fx=self.scale, fy=self.scale,
                          interpolation=interpolation)

    def ransac_px(self, full_px: float) -> float:
        """A RANSAC threshold of ``full_px`` at full resolution, widened for key points
        found on a frame scaled down: they are placed only to a pixel or so of that
        scale."""
        return full_px * max(1.0, 0.5 / self.scale)

    def describe(self, raw: np.ndarray, mask: np.ndarray | None = None):
        """``(pixels (K, 2), descriptors (K, D) or None)`` of the grey frame ``raw`` (as it
        came, inside ``mask``)."""
        small = self._scaled(self.clahe.apply(raw), cv2.INTER_AREA)
        small_mask = None if mask is None else self._scaled(mask, cv2.INTER_NEAREST)
        keys, descriptors = self.detector.detectAndCompute(small, small_mask)
        pixels = np.array([k.pt for k in keys], np.float64).reshape(-1, 2)
        return (pixels + 0.5) / self.scale - 0.5, descriptors


def make_view(gray: np.ndarray, raw: np.ndarray, camera: CameraModel, T_cam_model: np.ndarray,
              surface: ModelSurface, settings, describer: Describer,
              depth: np.ndarray | None = None) -> ReferenceView | None:
    """A reference view of a frame at ``T_cam_model``; None when the model is not seen.

    Args:
        gray: the frame, prepared (high-passed) as the features are tracked on it.
        raw: the frame as it came (the descriptors' :class:`Describer`).
        camera: its camera.
        T_cam_model: its pose (the key frame's, or a confident one).
        surface: the model's surface.
        settings: :class:`.surface.SurfaceSettings` (``corners``, ``descriptor`` ...).
        describer: the re-detection's key points.
        depth: the model's depth at ``T_cam_model`` when rendered already.
    """
    if depth is None:
        depth = surface.depth(camera, T_cam_model)
    mask = _usable_mask(depth, settings)
    if not mask.any():
        return None
    found = cv2.goodFeaturesToTrack(gray, settings.corners, settings.corner_quality,
                                    settings.corner_spacing_px, mask=mask, blockSize=7)
    corners = (np.zeros((0, 2)) if found is None
               else found.reshape(-1, 2).astype(np.float64))
    described, descriptors = describer.describe(raw, mask)
    return ReferenceView(gray, np.asarray(T_cam_model, np.float64), corners,
                         _model_points(camera, T_cam_model, depth, corners),
                         _model_points(camera, T_cam_model, depth, described), descriptors)


def match_views(raw: np.ndarray, views, settings, describer: Describer,
                described=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Descriptor matches of the frame ``raw`` (as it came; or its ``described``
    ``(pixels, descriptors)`` when already described) against each view that pass the
    ratio test: per view, ``(model points (N, 3), pixels (N, 2))``.

    Each view's model points come from its own pose, whose error differs from view to
    view: matches are verified per view, not pooled.
    """
    pixels, descriptors = describer.describe(raw) if described is None else described
    none = (np.zeros((0, 3)), np.zeros((0, 2)))
    if descriptors is None or not len(pixels):
        return [none for _ in views]
    matched = []
    for view in views:
        if view.descriptors is None or len(view.descriptors) < 2:
            matched.append(none)
            continue
        pairs = [pair[0] for pair in describer.matcher.knnMatch(descriptors, view.descriptors,
                                                                  k=2)
                 if len(pair) == 2 and pair[0].distance < settings.match_ratio *
                 pair[1].distance]
        matched.append((view.described_points[[m.trainIdx for m in pairs]].reshape(-1, 3),
                        pixels[[m.queryIdx for m in pairs]].reshape(-1, 2)))
    return matched
