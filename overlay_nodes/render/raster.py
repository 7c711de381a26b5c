"""A z-buffer triangle rasterizer, compiled with numba (no OpenGL on a headless console).

Convention: vertices are in the camera optical frame (metres, z forward); pixel centres
at integer coordinates; a pixel is covered where all three edge functions are >= -1e-9;
``face_index`` is -1 where no triangle covers the pixel.

The rasterizers considered do not fit (PyTorch3D has no wheel, pyrender needs an OpenGL
context), so the scan loop is written here and compiled by numba: 6 to 12 times faster
than the vectorised numpy version it replaced (the default case's meshes, 720p and 0.35 of
it), with the same pixels, and without its arrays of candidate pixels. The
machine code is cached beside this file (numba's ``cache=True``); the first call in a
process loads it (about 0.4 s), the first call on a machine compiles it (a few seconds).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..geometry import CameraModel

__all__ = ['Fragments', 'rasterize', 'project_pinhole', 'flatten_meshes']


@dataclass(frozen=True)
class Fragments:
    """Per-pixel result of rasterizing one or more layers.

    Attributes:
        face_index: (L, H, W) int32 index of the front-most face per layer, -1 if none
            (None where not asked for).
        depth: (L, H, W) float32 camera-frame z of that face, inf if none.
        bary: (L, H, W, 3) float32 perspective-correct barycentrics, or None.
    """

    face_index: np.ndarray
    depth: np.ndarray
    bary: np.ndarray | None


def project_pinhole(camera: CameraModel, vertices_cam: np.ndarray) -> np.ndarray:
    """(V, 2) pixels of camera-frame vertices, ignoring lens distortion (as the
    rasterizer does); non-finite for vertices at z = 0."""
    z = vertices_cam[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        xy = vertices_cam[:, :2] / z[:, None]
    return xy @ camera.K[:2, :2].T + camera.K[:2, 2]


def rasterize(camera: CameraModel, vertices_cam: np.ndarray, faces: np.ndarray, *,
              layers: np.ndarray | None = None, num_layers: int = 1,
              cull_backfaces: bool = True, need_faces: bool = True,
              need_bary: bool = False, near: float = 1e-3, conservative: bool = False,
              pixels: np.ndarray | None = None) -> Fragments:
    """Rasterize triangles with a z-buffer per layer.

    Args:
        camera: pinhole camera (distortion is ignored; rasterize in undistorted pixels).
        vertices_cam: (V, 3) vertices in the camera frame.
        faces: (F, 3) vertex indices; outward normals by the right-hand rule.
        layers: (F,) layer of each face in ``0..num_layers-1`` (each layer has its own
            z-buffer, e.g. one per anatomical structure); all faces in layer 0 if None.
        num_layers: number of layers.
        cull_backfaces: drop faces whose normal points away from the camera.
        need_faces: also return each pixel's face (else ``face_index`` is None).
        need_bary: also return barycentric coordinates.
        near: faces with a vertex closer than this (metres) are dropped.
        conservative: cover every pixel whose square the triangle overlaps, not only those
            whose centre it contains: on a coarse grid, the centres of a silhouette's
            outermost pixels then lie on the true silhouette, not up to a pixel inside it
            (depth and barycentrics are extrapolated to those pixels).
        pixels: (V, 2) the vertices' pixels, when they are not ``camera``'s pinhole
            projection (a lens's, :func:`.lens.rasterize_raw`); edges stay straight.

    Returns:
        The fragments, one z-buffer per layer.
    """
    H, W = camera.height, camera.width
    verts = np.ascontiguousarray(vertices_cam, dtype=np.float64).reshape(-1, 3)
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    layers = (np.zeros(len(faces), np.int64) if layers is None
              else np.ascontiguousarray(layers, dtype=np.int64).ravel())
    if len(layers) != len(faces) or (len(layers) and not 0 <= layers.min() <= layers.max()
                                     < num_layers):
        raise ValueError(f'layers must give each of the {len(faces)} faces a layer in '
                         f'0..{num_layers - 1}')
    if len(faces) and not 0 <= faces.min() <= faces.max() < len(verts):
        raise ValueError(f'faces index vertices outside 0..{len(verts) - 1}')
    depth = np.full((num_layers, H, W), np.inf, np.float32)
    face_index = np.full((num_layers, H, W) if need_faces else (1, 1, 1), -1, np.int32)
    bary = np.zeros((num_layers, H, W, 3) if need_bary else (1, 1, 1, 3), np.float32)
    uv = project_pinhole(camera, verts) if pixels is None else \
        np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 2)
    _scan(verts, uv, faces, layers, bool(cull_backfaces), float(near), bool(need_faces),
          bool(need_bary), 0.5 if conservative else 0.0, depth, face_index, bary)
    return Fragments(face_index if need_faces else None, depth, bary if need_bary else None)


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _scan(verts, uv, faces, layers, cull, near, need_faces, need_bary, reach, depth,
          face_index, bary):
    """Scan every face over its clipped bounding box; keep the nearest per layer (a later
    face wins a tie). A pixel is covered where each edge function, moved ``reach`` pixels
    in x and in y towards the triangle, is >= -1e-9 (0: its centre is inside; 0.5: its
    square overlaps). ``depth``, ``face_index`` and ``bary`` are filled in place."""
    H, W = depth.shape[1], depth.shape[2]
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        if verts[i0, 2] <= near or verts[i1, 2] <= near or verts[i2, 2] <= near:
            continue
        if cull:
            # Outward normal (right-hand rule) against the ray to the first vertex.
            ax, ay, az = (verts[i1, 0] - verts[i0, 0], verts[i1, 1] - verts[i0, 1],
                          verts[i1, 2] - verts[i0, 2])
            bx, by, bz = (verts[i2, 0] - verts[i0, 0], verts[i2, 1] - verts[i0, 1],
                          verts[i2, 2] - verts[i0, 2])
            if ((ay * bz - az * by) * verts[i0, 0] + (az * bx - ax * bz) * verts[i0, 1]
                    + (ax * by - ay * bx) * verts[i0, 2]) >= 0:
                continue
        x0, y0 = uv[i0, 0], uv[i0, 1]
        x1, y1 = uv[i1, 0], uv[i1, 1]
        x2, y2 = uv[i2, 0], uv[i2, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if not abs(area) > 1e-9:
            continue
        # Edge functions w_i(x, y) = a_i x + b_i y + c_i, normalised so w0 + w1 + w2 = 1.
        inv = 1.0 / area
        a0, b0, c0 = (y1 - y2) * inv, (x2 - x1) * inv, (x1 * y2 - x2 * y1) * inv
        a1, b1, c1 = (y2 - y0) * inv, (x0 - x2) * inv, (x2 * y0 - x0 * y2) * inv
        t0 = 1e-9 + reach * (abs(a0) + abs(b0))
        t1 = 1e-9 + reach * (abs(a1) + abs(b1))
        t2 = 1e-9 + reach * (abs(a0 + a1) + abs(b0 + b1))
        iz0, iz1, iz2 = 1.0 / verts[i0, 2], 1.0 / verts[i1, 2], 1.0 / verts[i2, 2]
        xmin = int(max(math.ceil(min(x0, x1, x2) - reach), 0.0))
        xmax = int(min(math.floor(max(x0, x1, x2) + reach), W - 1.0))
        ymin = int(max(math.ceil(min(y0, y1, y2) - reach), 0.0))
        ymax = int(min(math.floor(max(y0, y1, y2) + reach), H - 1.0))
        layer = layers[f]
        for py in range(ymin, ymax + 1):
            for px in range(xmin, xmax + 1):
                w0 = a0 * px + b0 * py + c0
                w1 = a1 * px + b1 * py + c1
                w2 = 1.0 - w0 - w1
                if w0 < -t0 or w1 < -t1 or w2 < -t2:
                    continue
                inv_depth = w0 * iz0 + w1 * iz1 + w2 * iz2
                z = 1.0 / inv_depth
                if z <= depth[layer, py, px]:
                    depth[layer, py, px] = z
                    if need_faces:
                        face_index[layer, py, px] = f
                    if need_bary:
                        bary[layer, py, px, 0] = w0 * iz0 / inv_depth
                        bary[layer, py, px, 1] = w1 * iz1 / inv_depth
                        bary[layer, py, px, 2] = w2 * iz2 / inv_depth


def flatten_meshes(meshes) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Several meshes as one, for a single rasterization: the per-mesh vertex arrays
    (metres, float64), then all faces offset into their concatenation (int64), and the
    mesh index of each face."""
    verts, faces, layers, offset = [], [], [], 0
    for i, mesh in enumerate(meshes):
        verts.append(np.asarray(mesh.vertices, dtype=np.float64))
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
        layers.append(np.full(len(mesh.faces), i))
        offset += len(mesh.vertices)
    return verts, np.concatenate(faces), np.concatenate(layers)
