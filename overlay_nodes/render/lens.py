"""Lens distortion for drawing: the raw image's pixels as ideal pinhole pixels, and back.

The rasterizer draws straight edges through ``K`` alone, so everything that is drawn over
a distorted image is rendered in *ideal* pixels (the same ``K``, no distortion) and then
resampled at the raw pixels: each raw pixel looks up its ideal position in a map that is
computed once per camera. That is exact per pixel (a triangle's edge bends as the lens
bends it) and leaves the rasterizer as it is.

Convention: pixel centres at integer coordinates, in raw and in ideal pixels alike. A
``LensMap``'s ideal positions are NaN at raw pixels the lens model cannot invert (beyond
the fold of its polynomial, where the calibration is meaningless).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import CameraModel
from .raster import Fragments, rasterize

__all__ = ['LensMap', 'lens_map', 'rasterize_raw', 'ideal_canvas']

# The map is inverted exactly on a grid this many pixels apart and interpolated between:
# the distortion is smooth, so this costs almost nothing in accuracy and spares a
# per-pixel iterative inversion on the first frame.
_GRID_STEP = 8
# An inversion that does not reproduce its raw pixel this closely is beyond the fold.
_FOLD_TOL_PX = 0.05
# Points per side of a box carried through the lens to bound its raw image: the lens
# bends a side between two of them by far less than the box's margin.
_BORDER_SAMPLES = 24
_OFF_CANVAS = -1e6


@dataclass(frozen=True)
class LensMap:
    """Where each raw pixel of a distorted camera lies in ideal pixels.

    Attributes:
        camera: the raw camera.
        ideal_x, ideal_y: (H, W) float32 ideal coordinates of each raw pixel centre.
        box: ``(x0, y0, x1, y1)`` integer bounds of every finite ideal coordinate (``x1``,
            ``y1`` exclusive): the ideal region that the raw image shows.
        max_radius: the largest normalised ideal radius that a raw pixel has; beyond it a
            point is outside the image (and the polynomial may fold back into it).
    """

    camera: CameraModel
    ideal_x: np.ndarray
    ideal_y: np.ndarray
    box: tuple[int, int, int, int]
    max_radius: float

    def grid(self, roi: tuple[int, int, int, int], size: tuple[int, int]):
        """Ideal coordinates (h, w) x 2 of the raw ``roi`` resampled to ``size`` (w, h) by
        the pixel-centre convention of :meth:`CameraModel.scaled`."""
        x0, y0, x1, y1 = roi
        if size == (x1 - x0, y1 - y0):
            return self.ideal_x[y0:y1, x0:x1], self.ideal_y[y0:y1, x0:x1]
        return (cv2.resize(self.ideal_x[y0:y1, x0:x1], size, interpolation=cv2.INTER_LINEAR),
                cv2.resize(self.ideal_y[y0:y1, x0:x1], size, interpolation=cv2.INTER_LINEAR))

    def distort(self, ideal_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal pixels (N, 2) to raw pixels (N, 2), and which of them (N,) are inside the
        region the lens model describes (the others are off the image)."""
        K = self.camera.K
        pts = np.asarray(ideal_px, dtype=np.float64).reshape(-1, 2)
        xy = (pts - K[:2, 2]) / np.diag(K)[:2]
        ok = np.hypot(xy[:, 0], xy[:, 1]) <= self.max_radius
        raw, _ = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3),
                                   np.zeros(3), K, self.camera.dist)
        return raw.reshape(-1, 2), ok

    def raw_bounds(self, ideal_px: np.ndarray, margin: int = 4):
        """The raw pixel box ``(x0, y0, x1, y1)`` holding the raw images of ideal points
        (N, 2), clipped to the image, or None when none is in it.

        The lens maps a region's border to its image's border, so the raw images of the
        border of the points' ideal box bound them all: that border is carried through
        the lens, not every point. A part of it beyond the region the lens model
        describes is off the image; it is pulled in to that region's edge, which puts it
        at the image's border in its direction.
        """
        cam, K = self.camera, self.camera.K
        pts = np.asarray(ideal_px, dtype=np.float64).reshape(-1, 2)
        (ax, ay), (bx, by) = pts.min(0), pts.max(0)
        t = np.linspace(0.0, 1.0, _BORDER_SAMPLES)
        border = np.concatenate([np.column_stack([ax + (bx - ax) * t, np.full_like(t, ay)]),
                                 np.column_stack([ax + (bx - ax) * t, np.full_like(t, by)]),
                                 np.column_stack([np.full_like(t, ax), ay + (by - ay) * t]),
                                 np.column_stack([np.full_like(t, bx), ay + (by - ay) * t])])
        xy = (border - K[:2, 2]) / np.diag(K)[:2]
        r = np.hypot(xy[:, 0], xy[:, 1])
        far = r > self.max_radius
        xy[far] *= (self.max_radius / r[far])[:, None]
        raw, _ = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3),
                                   np.zeros(3), K, self.camera.dist)
        raw = raw.reshape(-1, 2)
        lo = np.floor(raw.min(0)).astype(int) - margin
        hi = np.ceil(raw.max(0)).astype(int) + margin
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0], cam.width), min(hi[1], cam.height)
        return None if x1 <= x0 or y1 <= y0 else (x0, y0, x1, y1)


def _key(camera: CameraModel) -> tuple:
    return (camera.K.tobytes(), camera.dist.tobytes(), camera.width, camera.height)


@functools.lru_cache(maxsize=4)
def _cached(key: tuple) -> LensMap:
    K = np.frombuffer(key[0]).reshape(3, 3)
    dist = np.frombuffer(key[1])
    width, height = key[2], key[3]
    camera = CameraModel(K, dist, width, height)
    gx = np.arange(0, width + _GRID_STEP, _GRID_STEP, dtype=np.float64)
    gy = np.arange(0, height + _GRID_STEP, _GRID_STEP, dtype=np.float64)
    uu, vv = np.meshgrid(gx, gy)
    raw = np.column_stack([uu.ravel(), vv.ravel()])
    ideal = camera.ideal_pixels(raw)
    back, _ = cv2.projectPoints(
        np.column_stack([(ideal - K[:2, 2]) / np.diag(K)[:2], np.ones(len(ideal))]),
        np.zeros(3), np.zeros(3), K, dist)
    bad = np.linalg.norm(back.reshape(-1, 2) - raw, axis=1) > _FOLD_TOL_PX
    ideal[bad] = np.nan
    coarse = ideal.reshape(len(gy), len(gx), 2).astype(np.float32)
    fx = (np.arange(width, dtype=np.float32) / _GRID_STEP)
    fy = (np.arange(height, dtype=np.float32) / _GRID_STEP)
    # Bilinear between grid nodes, in floating point (remap's own interpolation is
    # quantised to 1/32 of a pixel, which would be 1/4 of an ideal pixel here); along x
    # on the grid's rows first, then along y between whole rows: the same sums as the
    # four-corner form, without gathering four full-size images.
    ix = np.floor(fx).astype(np.int32)
    iy = np.floor(fy).astype(np.int32)
    ax, ay = fx - ix, (fy - iy)[:, None]
    ix1 = np.minimum(ix + 1, len(gx) - 1)
    iy1 = np.minimum(iy + 1, len(gy) - 1)
    planes = []
    for c in range(2):
        g = coarse[..., c]
        rows = g[:, ix] * (1 - ax) + g[:, ix1] * ax
        planes.append((rows[iy] * (1 - ay) + rows[iy1] * ay).astype(np.float32))
    finite = np.isfinite(planes[0]) & np.isfinite(planes[1])
    if not finite.any():
        raise ValueError('the lens model inverts at no pixel of the image')
    xs, ys = planes[0][finite], planes[1][finite]
    box = (int(np.floor(xs.min())), int(np.floor(ys.min())),
           int(np.ceil(xs.max())) + 1, int(np.ceil(ys.max())) + 1)
    norm = np.column_stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1]])
    return LensMap(camera, planes[0], planes[1], box, float(np.hypot(*norm.T).max()))


def lens_map(camera: CameraModel) -> LensMap:
    """The camera's map, computed once (a few cameras are kept)."""
    return _cached(_key(camera))


def ideal_canvas(camera: CameraModel, box: tuple[int, int, int, int],
                 scale: float = 1.0) -> CameraModel:
    """A pinhole camera whose image is the ideal pixels ``box`` of ``camera``, resampled by
    ``scale``."""
    x0, y0, x1, y1 = box
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    canvas = CameraModel(K, np.zeros(5), x1 - x0, y1 - y0)
    return canvas if scale == 1.0 else canvas.scaled(scale)


def to_canvas(gx: np.ndarray, gy: np.ndarray, box, scale: float):
    """Ideal coordinates as pixel coordinates of :func:`ideal_canvas` (float32 maps for
    ``cv2.remap``); NaN (no ideal position) becomes a point far off the canvas, which
    remap fills with its border value."""
    return (np.nan_to_num((gx - box[0] + 0.5) * scale - 0.5, nan=_OFF_CANVAS)
            .astype(np.float32),
            np.nan_to_num((gy - box[1] + 0.5) * scale - 0.5, nan=_OFF_CANVAS)
            .astype(np.float32))


def rasterize_raw(camera: CameraModel, vertices_cam: np.ndarray, faces: np.ndarray, *,
                  exact: bool = True, **options) -> Fragments:
    """:func:`.raster.rasterize` in the camera's raw pixels.

    On a distorted camera, ``exact``: the ideal region the image shows is rasterized and
    each raw pixel takes its nearest ideal pixel's face, depth and barycentrics. Else the
    vertices go through the lens and the triangles between them stay straight: as fast as
    a pinhole camera, off by the lens's bending across one triangle (far below a pixel
    for a display mesh's triangles), and faces with a vertex beyond the region the lens
    model describes are left out (they are at the image's border or off it)."""
    if not camera.distorted:
        return rasterize(camera, vertices_cam, faces, **options)
    lens = lens_map(camera)
    if not exact:
        verts = np.asarray(vertices_cam, np.float64).reshape(-1, 3)
        z = verts[:, 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            ideal = verts[:, :2] / z[:, None] @ camera.K[:2, :2].T + camera.K[:2, 2]
        front = z > 0
        raw = np.full((len(verts), 2), np.nan)
        if front.any():
            raw[front], ok = lens.distort(ideal[front])
            front[np.flatnonzero(front)[~ok]] = False
        verts = verts.copy()
        verts[~front, 2] = -1.0     # behind the near plane: its faces are dropped
        return rasterize(camera, verts, faces, pixels=np.nan_to_num(raw), **options)
    frags = rasterize(ideal_canvas(camera, lens.box), vertices_cam, faces, **options)
    mx, my = to_canvas(lens.ideal_x, lens.ideal_y, lens.box, 1.0)

    def sample(a, fill):
        return np.stack([cv2.remap(layer, mx, my, cv2.INTER_NEAREST,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
                         for layer in a])
    face_index = sample(frags.face_index.astype(np.float32), -1).astype(np.int32)
    depth = sample(frags.depth, np.inf)
    bary = None if frags.bary is None else np.stack(
        [sample(frags.bary[..., c], 0) for c in range(3)], axis=-1)
    return Fragments(face_index, depth, bary)
