"""The key frame seen from where the camera has not been yet: novel views for re-detection.

Descriptors match a frame to a reference view only while the two look alike. After a
cover during which the camera turned far about the organ and came much nearer, no view of
the bank looks like the frame, and the organ stays lost although it is in plain sight.
The model is aligned on the key frame, so the key frame's texture can be re-rendered from
any camera: every pixel of a virtual camera that sees the model takes the key frame's
pixel where its model point projects (where the key frame saw that point too). The novel
views' described key points, with their model points, are matched against a frame as the
bank's views are. Their model points all carry the key frame's pose error (as the key
frame's own do), so the views are pooled: a frame's matches with several of them count
together towards one pose. A pose beyond the reach of every novel view is refused.

The virtual cameras orbit the organ's centre (which keeps its pixel) and come nearer
along the ray through it; a zoom out needs no view of its own (a frame's key points are
then coarser than the key frame's, which the scale space of the descriptor covers).

Convention: pixels ``(u, v)``; poses ``T_cam_model`` in metres; images grey uint8.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import CameraModel, project_points, rotation_angle_deg, transform_points
from .views import Describer, ModelSurface, _model_points, _usable_mask

__all__ = ['NovelView', 'NovelViews', 'novel_poses', 'rerender', 'novel_view', 'novel_views']

# The grid of virtual cameras: tilts away from the key frame's line of sight, with so many
# directions around it, at so many times the key frame's distance. A view still matches a
# frame turned or moved by half a step of the grid and more (the design notes), so the
# grid reaches beyond its outer ring and its nearest distance.
TILTS_DEG = ((20.0, 6), (40.0, 10))
NEARER = (1.0, 0.6, 0.36)
OCCLUSION_M = 0.002        # a model point the key frame saw behind another by more: hidden
SAME_POINT_M = 0.001       # two views' key points nearer than this are one model point
NEIGHBOURS = 6             # candidates per frame key point in the pooled views
REACH_DEG = 30.0           # a view matches a frame turned at most about this far from it


@dataclass(frozen=True)
class NovelView:
    """A virtual camera's view of the key frame: described key points only (no corners:
    the features are refined against real views)."""

    T_cam_model: np.ndarray        # the virtual camera's pose
    described_points: np.ndarray   # (K, 3) model points of the key points
    descriptors: np.ndarray        # (K, D): the Describer's


class NovelViews:
    """The novel views pooled: their key points' model points and descriptors, in one
    approximate nearest-neighbour index (FLANN), built once."""

    def __init__(self, views: list[NovelView], norm: int):
        self.points = np.vstack([v.described_points for v in views])
        self.descriptors = np.vstack([v.descriptors for v in views])
        if norm == cv2.NORM_HAMMING:
            index = dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1)
        else:
            index = dict(algorithm=1, trees=4)
            self.descriptors = self.descriptors.astype(np.float32)
        self._matcher = cv2.FlannBasedMatcher(index, dict(checks=64))
        self._matcher.add([self.descriptors])
        # The index's randomised trees are drawn from this thread's OpenCV generator:
        # seeded to its initial state, the same views give the same index.
        cv2.setRNGSeed(0)
        self._matcher.train()
        self._rotations = [v.T_cam_model[:3, :3] for v in views]

    def reaches(self, T_cam_model: np.ndarray) -> bool:
        """Whether a pose found by these views lies within ``REACH_DEG`` of one of them:
        descriptors match across a limited turn only, and a pose beyond every view's reach
        is a consensus of texture that only looks alike (on smooth tissue, one turned far
        from the right one and as consistent from frame to frame)."""
        R = T_cam_model[:3, :3]
        return min(rotation_angle_deg(Q, R) for Q in self._rotations) <= REACH_DEG

    def match(self, pixels: np.ndarray, descriptors: np.ndarray | None,
              ratio: float) -> tuple[np.ndarray, np.ndarray]:
        """A frame's key points (``pixels`` (N, 2), ``descriptors``) matched to the pooled
        views: ``(model points (M, 3), pixels (M, 2))`` of those that pass Lowe's ratio
        test. The same model point is seen by several views with nearly the same
        descriptor, so a key point's second candidate is its nearest at another model
        point (one whose every candidate is the same point passes)."""
        none = np.zeros((0, 3)), np.zeros((0, 2))
        if descriptors is None or not len(pixels):
            return none
        query = descriptors if descriptors.dtype == self.descriptors.dtype else \
            descriptors.astype(self.descriptors.dtype)
        pairs = self._matcher.knnMatch(query, k=NEIGHBOURS)
        rows = np.array([i for i, c in enumerate(pairs) if len(c) == NEIGHBOURS], int)
        if not len(rows):
            return none
        index = np.array([[c.trainIdx for c in pairs[i]] for i in rows])
        distance = np.array([[c.distance for c in pairs[i]] for i in rows])
        apart = np.linalg.norm(self.points[index] - self.points[index[:, :1]], axis=2) > \
            SAME_POINT_M
        other = apart.argmax(axis=1)            # the first candidate at another point
        second = distance[np.arange(len(rows)), other]
        keep = ~apart.any(axis=1) | (distance[:, 0] < ratio * second)
        return (self.points[index[keep, 0]].reshape(-1, 3),
                np.asarray(pixels)[rows[keep]].reshape(-1, 2))


def _about(axis_cam: np.ndarray, degrees: float, point_cam: np.ndarray) -> np.ndarray:
    """A rigid motion (4x4, camera frame) rotating about ``axis_cam`` through
    ``point_cam``: the point keeps its place."""
    R = cv2.Rodrigues(np.asarray(axis_cam, np.float64) * np.radians(degrees))[0]
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, point_cam - R @ point_cam
    return M


def novel_poses(T_key: np.ndarray, centre_model: np.ndarray) -> list[np.ndarray]:
    """The virtual cameras' poses (``T_cam_model``) around the key frame's ``T_key``,
    orbiting ``centre_model`` (the organ's centre, model frame); the key frame's own pose
    at its own distance is left out (the bank has it)."""
    centre = transform_points(T_key, centre_model.reshape(1, 3))[0]
    turns = [np.eye(4)]
    for tilt, around in TILTS_DEG:
        for k in range(around):
            a = 2 * np.pi * k / around
            turns.append(_about(np.array([np.cos(a), np.sin(a), 0.0]), tilt, centre))
    poses = []
    for turn in turns:
        T = turn @ T_key
        for nearer in NEARER:
            if nearer == 1.0 and turn is turns[0]:
                continue
            moved = T.copy()
            moved[:3, 3] -= (1.0 - nearer) * centre     # along the ray through the centre
            poses.append(moved)
    return poses


def _virtual_camera(camera: CameraModel, rows: int) -> CameraModel:
    """The camera without its lens, scaled to at most ``rows`` rows: the views are
    described at ``rows``, and a finer render costs without adding key points."""
    return dataclasses.replace(camera.scaled(min(1.0, rows / camera.height)),
                               dist=np.zeros(5))


def rerender(key_raw: np.ndarray, key_depth: np.ndarray, T_key: np.ndarray,
             camera: CameraModel, virtual: CameraModel, T_virtual: np.ndarray,
             surface: ModelSurface):
    """The key frame (``key_raw`` as it came, ``key_depth`` its model depth at ``T_key``,
    seen by ``camera``) as the ``virtual`` camera at ``T_virtual`` would see it:
    ``(image, depth)`` of the virtual camera, the depth inf where the key frame does not
    show the model (outside it, or hidden there)."""
    depth = surface.depth(virtual, T_virtual)
    ys, xs = np.nonzero(np.isfinite(depth))
    if not len(xs):
        return np.zeros(depth.shape, np.uint8), depth
    points = _model_points(virtual, T_virtual, depth, np.column_stack([xs, ys]).astype(float))
    uv, z = project_points(camera, T_key, points)
    h, w = key_depth.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    ij = np.clip(np.round(uv).astype(int), 0, [w - 1, h - 1])
    seen = inside & (z > 0) & (z <= key_depth[ij[:, 1], ij[:, 0]] + OCCLUSION_M)
    # The key frame is sampled at about the virtual view's density (area-averaged where
    # the virtual camera sees it smaller), so that its texture does not alias.
    steps = np.linalg.norm(np.diff(uv[seen][:2000], axis=0), axis=1)
    density = float(np.median(steps)) if len(steps) else 1.0
    r = float(np.clip(1.0 / max(density, 1e-6), 0.05, 1.0))
    source = key_raw if r >= 0.99 else cv2.resize(key_raw, None, fx=r, fy=r,
                                                  interpolation=cv2.INTER_AREA)
    if r >= 0.99:
        r = 1.0
    map_x = np.full(depth.shape, -1.0, np.float32)
    map_y = map_x.copy()
    map_x[ys[seen], xs[seen]] = (uv[seen, 0] + 0.5) * r - 0.5
    map_y[ys[seen], xs[seen]] = (uv[seen, 1] + 0.5) * r - 0.5
    image = cv2.remap(source, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    shown = np.full(depth.shape, np.inf, np.float32)
    shown[ys[seen], xs[seen]] = depth[ys[seen], xs[seen]]
    return image, shown


def novel_view(key_raw: np.ndarray, key_depth: np.ndarray, T_key: np.ndarray,
               camera: CameraModel, virtual: CameraModel, T_virtual: np.ndarray,
               surface: ModelSurface, settings, describer: Describer) -> NovelView | None:
    """:func:`rerender`'s view of the key frame, described (inside the model, away from
    its edges, as a reference view is); None when it shows too little of the model."""
    image, depth = rerender(key_raw, key_depth, T_key, camera, virtual, T_virtual, surface)
    mask = _usable_mask(depth, settings)
    if not mask.any():
        return None
    pixels, descriptors = describer.describe(image, mask)
    if descriptors is None or len(pixels) < settings.redetect_verify_inliers:
        return None
    return NovelView(np.asarray(T_virtual, np.float64),
                     _model_points(virtual, T_virtual, depth, pixels), descriptors)


def novel_views(key_raw: np.ndarray, T_key: np.ndarray, camera: CameraModel,
                surface: ModelSurface, settings) -> NovelViews | None:
    """The novel views of the key frame (``key_raw`` as it came, at ``T_key``) on
    :func:`novel_poses`' grid that show enough of the model, pooled; None when none
    does."""
    rows = settings.view_descriptor_height_px
    virtual = _virtual_camera(camera, rows)
    describer = Describer(settings, virtual.height, rows)
    key_depth = surface.depth(camera, T_key)
    centre = surface.vertices.mean(axis=0)
    views = [novel_view(key_raw, key_depth, T_key, camera, virtual, T, surface, settings,
                        describer) for T in novel_poses(T_key, centre)]
    views = [v for v in views if v is not None]
    return NovelViews(views, describer.norm) if views else None
