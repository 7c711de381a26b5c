"""A vectorised z-buffer triangle rasterizer in numpy (no OpenGL on a headless console).

Convention: vertices are in the camera optical frame (metres, z forward); pixel centres
at integer coordinates; ``face_index`` is -1 where no triangle covers the pixel.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import CameraModel

__all__ = ['Fragments', 'rasterize']

_CHUNK = 4_000_000  # candidate pixels processed at once (memory bound)


@dataclass(frozen=True)
class Fragments:
    """Per-pixel result of rasterizing one or more layers.

    Attributes:
        face_index: (L, H, W) int32 index of the front-most face per layer, -1 if none.
        depth: (L, H, W) float32 camera-frame z of that face, inf if none.
        bary: (L, H, W, 3) float32 perspective-correct barycentrics, or None.
    """

    face_index: np.ndarray
    depth: np.ndarray
    bary: np.ndarray | None


def _project(camera: CameraModel, vertices_cam: np.ndarray) -> np.ndarray:
    z = vertices_cam[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        xy = vertices_cam[:, :2] / z[:, None]
    return xy @ camera.K[:2, :2].T + camera.K[:2, 2]


def rasterize(camera: CameraModel, vertices_cam: np.ndarray, faces: np.ndarray, *,
              layers: np.ndarray | None = None, num_layers: int = 1,
              cull_backfaces: bool = True, need_bary: bool = False,
              near: float = 1e-3) -> Fragments:
    """Rasterize triangles with a z-buffer per layer.

    Args:
        camera: pinhole camera (distortion is ignored; rasterize in undistorted pixels).
        vertices_cam: (V, 3) vertices in the camera frame.
        faces: (F, 3) vertex indices; outward normals by the right-hand rule.
        layers: (F,) layer of each face in ``0..num_layers-1`` (each layer has its own
            z-buffer, e.g. one per anatomical structure); all faces in layer 0 if None.
        num_layers: number of layers.
        cull_backfaces: drop faces whose normal points away from the camera.
        need_bary: also return barycentric coordinates.
        near: faces with a vertex closer than this (metres) are dropped.

    Returns:
        The fragments, one z-buffer per layer.
    """
    H, W = camera.height, camera.width
    faces = np.asarray(faces, dtype=np.int64)
    layers = np.zeros(len(faces), np.int64) if layers is None else np.asarray(layers, np.int64)
    tri = vertices_cam[faces]                           # (F, 3, 3)
    keep = np.all(tri[:, :, 2] > near, axis=1)
    if cull_backfaces:
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        keep &= np.einsum('ij,ij->i', normal, tri[:, 0]) < 0
    uv = _project(camera, vertices_cam)[faces]          # (F, 3, 2)
    zf = tri[:, :, 2]

    # Edge functions w_i(x, y) = a_i x + b_i y + c_i, normalised so that w0 + w1 + w2 = 1.
    x0, y0 = uv[:, 0, 0], uv[:, 0, 1]
    x1, y1 = uv[:, 1, 0], uv[:, 1, 1]
    x2, y2 = uv[:, 2, 0], uv[:, 2, 1]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    keep &= np.abs(area) > 1e-9
    xmin = np.clip(np.ceil(uv[:, :, 0].min(1)), 0, W)
    xmax = np.clip(np.floor(uv[:, :, 0].max(1)), -1, W - 1)
    ymin = np.clip(np.ceil(uv[:, :, 1].min(1)), 0, H)
    ymax = np.clip(np.floor(uv[:, :, 1].max(1)), -1, H - 1)
    bw = (xmax - xmin + 1).astype(np.int64)
    bh = (ymax - ymin + 1).astype(np.int64)
    keep &= (bw > 0) & (bh > 0)
    idx = np.flatnonzero(keep)

    with np.errstate(divide='ignore', invalid='ignore'):
        inv = 1.0 / area
    # Two of the three weights as 1-D coefficient arrays (the third is 1 - w0 - w1).
    coef = ((y1 - y2) * inv, (x2 - x1) * inv, (x1 * y2 - x2 * y1) * inv,
            (y2 - y0) * inv, (x0 - x2) * inv, (x2 * y0 - x0 * y2) * inv)
    inv_z = 1.0 / np.where(zf > 0, zf, 1.0)

    size = H * W
    zbuf = np.full(num_layers * size, np.inf, np.float64)
    fbuf = np.full(num_layers * size, -1, np.int32)
    bbuf = np.zeros((num_layers * size, 3), np.float32) if need_bary else None

    counts = bw[idx] * bh[idx]
    start = 0
    while start < len(idx):
        # Take faces until the chunk of candidate pixels is full (at least one face).
        cum = np.cumsum(counts[start:])
        stop = start + max(1, int(np.searchsorted(cum, _CHUNK, side='right')))
        _raster_chunk(idx[start:stop], counts[start:stop], xmin, ymin, bw, coef, inv_z,
                      layers, W, size, zbuf, fbuf, bbuf)
        start = stop

    shape = (num_layers, H, W)
    depth = zbuf.reshape(shape).astype(np.float32)
    bary = bbuf.reshape(shape + (3,)) if need_bary else None
    return Fragments(fbuf.reshape(shape), depth, bary)


def _raster_chunk(fids, counts, xmin, ymin, bw, coef, inv_z, layers, W, size,
                  zbuf, fbuf, bbuf) -> None:
    total = int(counts.sum())
    if total == 0:
        return
    # Every per-face quantity is expanded with a 1-D np.repeat (the candidates of a face are
    # contiguous), far cheaper than fancy indexing; pixel indices stay exact in float64.
    def rep(values):
        return np.repeat(values[fids], counts)

    offset = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(total, dtype=np.float64) - offset
    width = rep(bw).astype(np.float64)
    ly = np.floor(local / width)
    px = rep(xmin) + (local - ly * width)
    py = rep(ymin) + ly
    a0, b0, c0, a1, b1, c1 = (rep(c) for c in coef)
    w0 = a0 * px + b0 * py + c0
    w1 = a1 * px + b1 * py + c1
    w2 = 1.0 - w0 - w1
    inside = np.flatnonzero((w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9))
    if inside.size == 0:
        return
    face = np.repeat(fids, counts)[inside]
    iz = inv_z[face]
    w0, w1, w2 = w0[inside], w1[inside], w2[inside]
    inv_depth = w0 * iz[:, 0] + w1 * iz[:, 1] + w2 * iz[:, 2]
    z = 1.0 / inv_depth
    key = layers[face] * size + (py[inside] * W + px[inside]).astype(np.int64)
    np.minimum.at(zbuf, key, z)
    win = z <= zbuf[key]
    fbuf[key[win]] = face[win]
    if bbuf is not None:
        wz = np.stack([w0[win] * iz[win, 0], w1[win] * iz[win, 1], w2[win] * iz[win, 2]], 1)
        bbuf[key[win]] = (wz / inv_depth[win, None]).astype(np.float32)
