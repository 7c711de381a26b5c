"""A differentiable soft silhouette renderer in torch (SoftRas-style), CPU-first.

PyTorch3D has no wheel here, so this is a compact re-implementation of the silhouette part
of Soft Rasterizer (Liu et al., ICCV 2019): triangles are projected, each pixel's signed
squared distance to each triangle gives a sigmoid coverage, and the coverages are
aggregated probabilistically, ``S = 1 - prod_j (1 - D_j)``.

That aggregation makes the edge profile depend on the tessellation: a pixel just outside
the outline collects a term from every outline edge within reach, so a finely meshed cue
renders wider than a coarse one of the same shape, and a pose fitted to a mask is biased
by it. The seamless renderer of this project therefore draws the silhouette's own signed
distance profile instead, ``S = sigmoid(+-d^2 / sigma)`` with ``d`` the distance to the
nearest outline edge and the sign from the hard union of the triangles: the same shape
gives the same render however it is meshed.

Convention:
    Poses are ``T_cam_model`` (``p_cam = R @ p_model + t``, metres, OpenCV optical frame).
    The renderer draws into a *grid*: a crop of the image resampled by ``scale``; grid
    pixel ``(i, j)`` has its centre at image pixel ``origin + ((i, j) + 0.5) / scale - 0.5``,
    so :func:`grid_intrinsics` is the one place where the OpenCV camera becomes the
    renderer's. Rotations in 6D are the first two *rows* of ``R`` (Zhou et al., CVPR 2019,
    as in PyTorch3D). Lens distortion is not modelled: render undistorted images.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch
from torch import nn

_NEAR_M = 1e-3        # faces with a vertex closer than this are dropped
_FAR = 1e6           # squared distance standing for "no outline edge near"
_REACH_SIGMAS = 3.0   # beyond this many sqrt(sigma) from a face, coverage < exp(-9): dropped

__all__ = ['Grid', 'grid_intrinsics', 'rotation_6d_to_matrix', 'matrix_to_rotation_6d',
           'axis_angle_to_matrix', 'project', 'coverage', 'outline_coverage',
           'edge_neighbours', 'SoftSilhouetteRenderer']


@dataclass(frozen=True)
class Grid:
    """A crop of the image, resampled: ``width x height`` grid pixels at ``scale``."""

    u0: float       # image pixel coordinate of the crop's left edge (pixel-edge convention)
    v0: float       # ... of its top edge
    scale: float    # grid pixels per image pixel
    width: int
    height: int

    @staticmethod
    def around(box: tuple[float, float, float, float], long_side: int, *,
               margin: float = 0.3) -> 'Grid':
        """A grid of ``long_side`` pixels on the box ``(u_min, v_min, u_max, v_max)``
        grown by ``margin`` of its size on each side (square-ish, at least 8 px)."""
        u_min, v_min, u_max, v_max = box
        w = max(u_max - u_min, 4.0)
        h = max(v_max - v_min, 4.0)
        pad = margin * max(w, h)
        w, h = w + 2 * pad, h + 2 * pad
        scale = long_side / max(w, h)
        gw, gh = max(8, round(w * scale)), max(8, round(h * scale))
        return Grid(u_min - pad + 0.5, v_min - pad + 0.5, scale, gw, gh)

    def to_image(self, ij: np.ndarray) -> np.ndarray:
        """Image pixels (N, 2) of grid pixel coordinates (N, 2)."""
        return np.asarray(ij) / self.scale + np.array([self.u0, self.v0]) - 0.5 + 0.5 / self.scale

    def from_image(self, uv: np.ndarray) -> np.ndarray:
        """Grid pixel coordinates (N, 2) of image pixels (N, 2): the inverse of to_image."""
        return (np.asarray(uv) + 0.5 - np.array([self.u0, self.v0])) * self.scale - 0.5


def grid_intrinsics(K: np.ndarray, grid: Grid) -> np.ndarray:
    """The 3x3 intrinsics of the grid camera: the image's ``K`` cropped and scaled."""
    G = np.asarray(K, dtype=np.float64).copy()
    G[:2, :2] *= grid.scale
    G[0, 2] = (K[0, 2] + 0.5 - grid.u0) * grid.scale - 0.5
    G[1, 2] = (K[1, 2] + 0.5 - grid.v0) * grid.scale - 0.5
    return G


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on two vectors, their cross product third."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2)], dim=-2)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two rows."""
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def axis_angle_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """(3,) rotation vector -> (3, 3), the exponential of its skew matrix."""
    zero = torch.zeros((), dtype=w.dtype, device=w.device)
    W = torch.stack([torch.stack([zero, -w[2], w[1]]),
                     torch.stack([w[2], zero, -w[0]]),
                     torch.stack([-w[1], w[0], zero])])
    return torch.linalg.matrix_exp(W)


def project(vertices: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
            K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection of model points (V, 3): pixels (V, 2) and depths (V,)."""
    p = vertices @ R.T + t
    z = p[:, 2]
    uv = p[:, :2] / z[:, None] * torch.stack([K[0, 0], K[1, 1]]) + K[:2, 2]
    return uv, z


def edge_neighbours(faces: np.ndarray, vertices: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The face across edge ``k`` (vertex k to k+1) of each face (F, 3), -1 on a border, and
    whether that face runs the edge the same way (F, 3): its winding disagrees.

    With ``vertices``, vertices at the same position count as one, so a mesh stored with
    unshared vertices (as STL and many exporters write it) still has neighbours.
    """
    faces = np.asarray(faces, dtype=np.int64)
    if vertices is not None:
        _, weld = np.unique(np.asarray(vertices), axis=0, return_inverse=True)
        faces = weld.reshape(-1)[faces]
    a = faces.reshape(-1)
    b = np.roll(faces, -1, axis=1).reshape(-1)
    key = np.minimum(a, b) * (int(faces.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind='stable')
    out = np.full(len(key), -1, np.int64)
    same = key[order[1:]] == key[order[:-1]]
    first, second = order[:-1][same], order[1:][same]
    out[first], out[second] = second // 3, first // 3
    flipped = np.zeros(len(key), bool)
    flipped[first] = flipped[second] = a[first] == a[second]
    return out.reshape(-1, 3), flipped.reshape(-1, 3)


class SoftSilhouetteRenderer(nn.Module):
    """Soft silhouette of one triangle mesh on a pixel grid.

    SoftRas blurs every triangle edge, so inside a mesh each shared edge shows as a seam
    of coverage 0.75 rather than 1. With ``seamless`` (this project's default), only the
    edges on the projected outline count: a mesh border, or an edge whose two faces
    project with opposite orientation (a fold); the silhouette is then the union of the
    triangles with the signed distance profile of :func:`outline_coverage`.

    Args:
        vertices: (V, 3) model-frame vertices, metres.
        faces: (F, 3) vertex indices.
        seamless: blur only outline edges (False: plain SoftRas, the paper's renderer).
        dtype: float32 for speed, float64 for gradient checks.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, seamless: bool = True,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        self.seamless = seamless
        self.register_buffer('vertices', torch.as_tensor(np.asarray(vertices), dtype=dtype))
        self.register_buffer('faces', torch.as_tensor(np.asarray(faces), dtype=torch.long))
        neighbours, flipped = edge_neighbours(faces, vertices)
        self.register_buffer('neighbours', torch.as_tensor(neighbours))
        self.register_buffer('flipped', torch.as_tensor(flipped))

    def forward(self, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor,
                width: int, height: int, sigma: float) -> torch.Tensor:
        """Render the silhouette (height, width) in [0, 1].

        Args:
            R, t: the pose ``T_cam_model`` (3, 3) and (3,).
            K: (3, 3) intrinsics of the grid (see :func:`grid_intrinsics`).
            width, height: grid size in pixels.
            sigma: blur, in squared grid pixels (SoftRas' sigma); smaller is sharper.
        """
        dtype = self.vertices.dtype
        uv, z = project(self.vertices, R.to(dtype), t.to(dtype), K.to(dtype))
        with torch.no_grad():
            keep = (z[self.faces] > _NEAR_M).all(1)
            outline = None
            if self.seamless:
                tri = uv[self.faces]
                ab = torch.roll(tri, -1, dims=1) - tri
                orient = torch.sign(ab[:, 0, 0] * -ab[:, 2, 1] - ab[:, 0, 1] * -ab[:, 2, 0])
                nb = self.neighbours
                # A fold: the face across turns the other way on screen (the same way if
                # its winding disagrees with this face's).
                other = torch.where(self.flipped, -1.0, 1.0) * orient[nb.clamp_min(0)]
                fold = other != orient[:, None]
                outline = ((nb < 0) | fold | ~keep[nb.clamp_min(0)])[keep]
        if outline is None:
            return coverage(uv[self.faces[keep]], width, height, sigma)
        return outline_coverage(uv[self.faces[keep]], outline, width, height, sigma)


def _pairs(tri: torch.Tensor, width: int, height: int, reach: float):
    """(face, pixel) pairs within ``reach`` pixels of each triangle's bounding box."""
    lo = torch.floor(tri.amin(1) - reach).clamp_min(0).long()           # (F, 2)
    hi = torch.ceil(tri.amax(1) + reach)
    hi = torch.minimum(hi, torch.tensor([width - 1, height - 1], dtype=hi.dtype,
                                        device=hi.device)).long()
    size = (hi - lo + 1).clamp_min(0)                                   # (F, 2)
    counts = size[:, 0] * size[:, 1]
    face = torch.repeat_interleave(torch.arange(len(tri), device=tri.device), counts)
    local = torch.arange(int(counts.sum()), device=tri.device) - torch.repeat_interleave(
        torch.cumsum(counts, 0) - counts, counts)
    bw = size[face, 0]
    x = lo[face, 0] + local % bw.clamp_min(1)
    y = lo[face, 1] + local // bw.clamp_min(1)
    return face, x, y


def _edge_distances(tri: torch.Tensor, face: torch.Tensor, px: torch.Tensor,
                    py: torch.Tensor):
    """Squared distances (Q, 3) of each (face, pixel) pair to the face's three edges, and
    whether the pixel centre is strictly inside the face (Q,)."""
    with torch.no_grad():
        ab_d = torch.roll(tri.detach(), -1, dims=1) - tri.detach()
        area = ab_d[:, 0, 0] * (-ab_d[:, 2, 1]) - ab_d[:, 0, 1] * (-ab_d[:, 2, 0])
    a = tri[face]                                                       # (Q, 3, 2)
    ax, ay = a[..., 0], a[..., 1]                                       # (Q, 3) each
    abx, aby = torch.roll(ax, -1, dims=1) - ax, torch.roll(ay, -1, dims=1) - ay
    apx = px.to(tri.dtype)[:, None] - ax
    apy = py.to(tri.dtype)[:, None] - ay
    len2 = (abx * abx + aby * aby).clamp_min(1e-12)
    s = ((apx * abx + apy * aby) / len2).clamp(0.0, 1.0)
    dx, dy = apx - s * abx, apy - s * aby
    with torch.no_grad():
        cross = abx * apy - aby * apx                                   # (Q, 3)
        inside = ((cross * area[face, None]) > 0).all(-1)
    return dx * dx + dy * dy, inside


def coverage(tri: torch.Tensor, width: int, height: int, sigma: float) -> torch.Tensor:
    """SoftRas' aggregated soft coverage (height, width) of a grid by 2D triangles
    (F, 3, 2), every edge blurred.

    Only pixels near a triangle are visited: beyond ``_REACH_SIGMAS`` its coverage is below
    ``exp(-_REACH_SIGMAS**2)`` and is dropped.
    """
    with torch.no_grad():
        face, px, py = _pairs(tri.detach(), width, height,
                              _REACH_SIGMAS * float(np.sqrt(sigma)))
    d2, inside = _edge_distances(tri, face, px, py)
    d2 = d2.amin(-1)                                                    # (Q,)
    x = torch.where(inside, d2, -d2) / sigma
    # log(1 - sigmoid(x)) = -softplus(x): a product of many coverages without underflow.
    acc = torch.zeros(width * height, dtype=tri.dtype, device=tri.device).index_add(
        0, py * width + px, nn.functional.softplus(x))
    return (1.0 - torch.exp(-acc)).reshape(height, width)


def outline_coverage(tri: torch.Tensor, outline: torch.Tensor, width: int, height: int,
                     sigma: float) -> torch.Tensor:
    """Soft silhouette (height, width) of the union of 2D triangles (F, 3, 2) whose edges
    ``outline`` (F, 3) are the outline: ``sigmoid(+-d^2 / sigma)``, ``d`` the distance to
    the nearest outline edge, positive inside the union.

    Only the faces with an outline edge are paired with the pixels within reach; the union
    itself is filled hard at pixel centres, so a face inside the silhouette costs one scan.
    """
    with torch.no_grad():
        inside = torch.from_numpy(_fill_union(tri.detach().double().numpy(), width, height))
        border = outline.any(1).nonzero().reshape(-1)
        face, px, py = _pairs(tri.detach()[border], width, height,
                              _REACH_SIGMAS * float(np.sqrt(sigma)))
        face = border[face]
    d2, _ = _edge_distances(tri, face, px, py)
    d2 = torch.where(outline[face], d2, torch.full_like(d2, _FAR)).amin(-1)
    nearest = torch.full((width * height,), _FAR, dtype=tri.dtype, device=tri.device)
    nearest = nearest.scatter_reduce(0, py * width + px, d2, 'amin')
    x = torch.where(inside.reshape(-1), nearest, -nearest) / sigma
    return torch.sigmoid(x).reshape(height, width)


@numba.njit(cache=True, nogil=True)
def _fill_union(tri, width, height):
    """(height, width) bool: pixel centres strictly inside any triangle (F, 3, 2), the
    same test as :func:`_edge_distances`."""
    out = np.zeros((height, width), np.bool_)
    for f in range(tri.shape[0]):
        x0, y0 = tri[f, 0, 0], tri[f, 0, 1]
        x1, y1 = tri[f, 1, 0], tri[f, 1, 1]
        x2, y2 = tri[f, 2, 0], tri[f, 2, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        xmin = max(int(np.ceil(min(x0, x1, x2))), 0)
        xmax = min(int(np.floor(max(x0, x1, x2))), width - 1)
        ymin = max(int(np.ceil(min(y0, y1, y2))), 0)
        ymax = min(int(np.floor(max(y0, y1, y2))), height - 1)
        for py in range(ymin, ymax + 1):
            for px in range(xmin, xmax + 1):
                c0 = (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)
                c1 = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
                c2 = (x0 - x2) * (py - y2) - (y0 - y2) * (px - x2)
                if c0 * area > 0 and c1 * area > 0 and c2 * area > 0:
                    out[py, px] = True
    return out
