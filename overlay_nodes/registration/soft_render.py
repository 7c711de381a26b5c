"""A differentiable soft silhouette renderer in torch (SoftRas-style), CPU-first.

PyTorch3D has no wheel here, so this is a compact re-implementation of the silhouette part
of Soft Rasterizer (Liu et al., ICCV 2019): triangles are projected, each pixel's signed
squared distance to each triangle gives a sigmoid coverage, and the coverages are
aggregated probabilistically, ``S = 1 - prod_j (1 - D_j)``.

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

import numpy as np
import torch
from torch import nn

_NEAR_M = 1e-3        # faces with a vertex closer than this are dropped
_FAR = 1e6           # squared distance standing for "no outline edge near"
_REACH_SIGMAS = 3.0   # beyond this many sqrt(sigma) from a face, coverage < exp(-9): dropped

__all__ = ['Grid', 'grid_intrinsics', 'rotation_6d_to_matrix', 'matrix_to_rotation_6d',
           'axis_angle_to_matrix', 'project', 'coverage', 'edge_neighbours',
           'SoftSilhouetteRenderer']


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


def edge_neighbours(faces: np.ndarray) -> np.ndarray:
    """(F, 3) the face across edge ``k`` (vertex k to k+1) of each face, -1 on a border."""
    faces = np.asarray(faces, dtype=np.int64)
    a = faces.reshape(-1)
    b = np.roll(faces, -1, axis=1).reshape(-1)
    key = np.minimum(a, b) * (int(faces.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind='stable')
    out = np.full(len(key), -1, np.int64)
    same = key[order[1:]] == key[order[:-1]]
    first, second = order[:-1][same], order[1:][same]
    out[first], out[second] = second // 3, first // 3
    return out.reshape(-1, 3)


class SoftSilhouetteRenderer(nn.Module):
    """Soft silhouette of one triangle mesh on a pixel grid.

    SoftRas blurs every triangle edge, so inside a mesh each shared edge shows as a seam
    of coverage 0.75 rather than 1. With ``seamless`` (this project's default), only the
    edges on the projected outline count: a mesh border, or an edge whose two faces
    project with opposite orientation (a fold); the silhouette is then the soft union.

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
        self.register_buffer('neighbours', torch.as_tensor(edge_neighbours(faces)))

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
                other = torch.where(nb >= 0, orient[nb.clamp_min(0)], 0.0)
                outline = ((nb < 0) | (other != orient[:, None]) | ~keep[nb.clamp_min(0)])[keep]
        return coverage(uv[self.faces[keep]], width, height, sigma, outline=outline)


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


def coverage(tri: torch.Tensor, width: int, height: int, sigma: float, *,
             outline: torch.Tensor | None = None) -> torch.Tensor:
    """Aggregated soft coverage (height, width) of a grid by 2D triangles (F, 3, 2).

    Only pixels near a triangle are visited: beyond ``_REACH_SIGMAS`` its coverage is below
    ``exp(-_REACH_SIGMAS**2)`` and is dropped. ``outline`` (F, 3) marks the edges whose
    distance counts (all if None); a face with none covers its inside fully.
    """
    with torch.no_grad():
        face, px, py = _pairs(tri.detach(), width, height,
                              _REACH_SIGMAS * float(np.sqrt(sigma)))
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
    d2 = dx * dx + dy * dy                                              # (Q, 3)
    if outline is not None:
        d2 = torch.where(outline[face], d2, torch.full_like(d2, _FAR))
    d2 = d2.amin(-1)                                                    # (Q,)
    with torch.no_grad():
        cross = abx * apy - aby * apx                                   # (Q, 3)
        inside = ((cross * area[face, None]) > 0).all(-1)
    x = torch.where(inside, d2, -d2) / sigma
    # log(1 - sigmoid(x)) = -softplus(x): a product of many coverages without underflow.
    acc = torch.zeros(width * height, dtype=tri.dtype, device=tri.device).index_add(
        0, py * width + px, nn.functional.softplus(x))
    return (1.0 - torch.exp(-acc)).reshape(height, width)
