"""Overlay compositing: the patient model drawn translucently over an endoscope frame.

Each structure is filled over its whole silhouette (so a structure inside another, a
tumour in the prostate, still shows) and a z-buffer per structure decides which one is in
front at each pixel: surfaces seen directly are filled more strongly than surfaces hidden
behind another structure. Outlines are the silhouettes of each structure.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import CameraModel, project_points, transform_points
from .raster import rasterize

__all__ = ['OverlayModel', 'OverlayStyle', 'render_overlay', 'draw_status_bar']


@dataclass(frozen=True)
class OverlayStyle:
    """How the model is drawn."""

    render_scale: float = 0.35       # rasterize at this fraction of the image size
    fill_alpha_visible: float = 0.40  # surfaces in front
    fill_alpha_hidden: float = 0.22   # surfaces behind another structure
    outline_px: int = 2
    dim_alpha: float = 1.0            # multiplies every alpha (fading a doubtful pose)


@dataclass(frozen=True)
class OverlayModel:
    """The structures to draw, flattened into one vertex/face list with a layer per face."""

    names: tuple[str, ...]
    colors: np.ndarray     # (S, 3) RGB 0..1
    vertices: np.ndarray   # (V, 3) model frame, metres
    faces: np.ndarray      # (F, 3)
    layers: np.ndarray     # (F,) structure index
    vertex_start: np.ndarray  # (S + 1,) structure i owns vertices [start[i], start[i + 1])

    def structure_faces(self, i: int) -> np.ndarray:
        return self.faces[self.layers == i]

    @staticmethod
    def from_structures(structures, *, max_faces: int = 1000) -> 'OverlayModel':
        """Flatten the structures; meshes above ``max_faces`` are decimated for display
        (quadric simplification; registration and evaluation keep the full meshes)."""
        verts, faces, layers, offset = [], [], [], 0
        for i, s in enumerate(structures):
            mesh = s.mesh
            if max_faces and len(mesh.faces) > max_faces:
                mesh = mesh.simplify_quadric_decimation(face_count=max_faces)
            verts.append(np.asarray(mesh.vertices, dtype=np.float64))
            faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
            layers.append(np.full(len(mesh.faces), i))
            offset += len(mesh.vertices)
        return OverlayModel(tuple(s.name for s in structures),
                            np.array([s.color for s in structures], dtype=np.float64),
                            np.concatenate(verts), np.concatenate(faces),
                            np.concatenate(layers),
                            np.cumsum([0] + [len(v) for v in verts]))


def _roi(camera: CameraModel, model: OverlayModel, T: np.ndarray, margin: int = 4):
    uv, depth = project_points(camera, T, model.vertices)
    ok = depth > 1e-3
    if not ok.any():
        return None
    lo = np.floor(uv[ok].min(0)).astype(int) - margin
    hi = np.ceil(uv[ok].max(0)).astype(int) + margin
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], camera.width), min(hi[1], camera.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _coverage(shape, px: np.ndarray, depth: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Silhouette mask of the camera-facing triangles, filled by OpenCV in one call.

    ``px`` (V, 2) are projected vertices, ``depth`` (V,) their camera-frame z.
    """
    mask = np.zeros(shape, np.uint8)
    tri = px[faces]                                          # (F, 3, 2)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    # Outward normals by the right-hand rule face the camera where the image-space winding
    # is clockwise with v down, i.e. a positive cross product.
    front = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0) & np.all(depth[faces] > 1e-3, 1)
    if front.any():
        shift = 4
        polys = np.round((tri[front] + 0.5) * (1 << shift)).astype(np.int32)
        cv2.fillPoly(mask, polys, 1, cv2.LINE_8, shift)          # (F, 3, 2): F polygons
    return mask


def render_overlay(rgb: np.ndarray, camera: CameraModel, model: OverlayModel,
                   T_cam_model: np.ndarray, style: OverlayStyle = OverlayStyle()) -> np.ndarray:
    """Composite the model at ``T_cam_model`` over an RGB frame.

    Coverage (each structure's silhouette) is filled at ``render_scale``; which structure
    is in front is decided by a z-buffer per structure at a quarter of that scale (it only
    chooses between two fill strengths).

    Args:
        rgb: (H, W, 3) uint8 frame; not modified.
        camera: the frame's camera (H, W must match).
        model: the structures.
        T_cam_model: 4x4 pose.
        style: drawing options.

    Returns:
        A new (H, W, 3) uint8 RGB image.
    """
    out = rgb.copy()
    roi = _roi(camera, model, T_cam_model)
    if roi is None:
        return out
    x0, y0, x1, y1 = roi
    # A camera for the ROI at reduced resolution: shift the principal point, then scale.
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    roi_cam = CameraModel(K, camera.dist, x1 - x0, y1 - y0)
    sub = roi_cam.scaled(style.render_scale)
    coarse = roi_cam.scaled(style.render_scale / 4)
    verts_cam = transform_points(T_cam_model, model.vertices)
    n = len(model.names)
    depth = rasterize(coarse, verts_cam, model.faces, layers=model.layers, num_layers=n).depth
    front = cv2.resize(np.argmin(depth, axis=0).astype(np.uint8), (sub.width, sub.height),
                       interpolation=cv2.INTER_NEAREST)
    z = verts_cam[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        px = verts_cam[:, :2] / z[:, None] @ sub.K[:2, :2].T + sub.K[:2, 2]
    shape = (sub.height, sub.width)
    masks = np.stack([_coverage(shape, px, z, model.structure_faces(i)) for i in range(n)])
    # Composite near to far: weight_i = a_i * prod over nearer structures of (1 - a_j), so
    # each structure tints what lies behind it (order by mean depth).
    s0 = model.vertex_start
    order = np.argsort([float(np.mean(z[s0[i]:s0[i + 1]])) for i in range(n)])
    visible = np.float32(style.fill_alpha_visible * style.dim_alpha)
    hidden = np.float32(style.fill_alpha_hidden * style.dim_alpha)
    through = np.ones(shape, np.float32)
    weights = np.empty((n,) + shape, np.float32)
    for k, i in enumerate(order):
        a = np.where(front == i, visible, hidden) * masks[i]
        weights[k] = a * through
        through *= 1 - a
    alpha = 1 - through
    color = np.tensordot(weights, model.colors[order].astype(np.float32), axes=(0, 0))
    np.divide(color, alpha[..., None], out=color, where=alpha[..., None] > 0)
    size = (x1 - x0, y1 - y0)
    w = cv2.resize(alpha, size, interpolation=cv2.INTER_LINEAR)
    tint = cv2.resize(np.clip(color * 255, 0, 255).astype(np.uint8), size,
                      interpolation=cv2.INTER_LINEAR)
    out[y0:y1, x0:x1] = cv2.blendLinear(out[y0:y1, x0:x1], tint, 1 - w, w)
    # Silhouette outlines at full resolution; a dimmed model gets translucent outlines.
    scale = np.array([(x1 - x0) / sub.width, (y1 - y0) / sub.height])
    under = out[y0:y1, x0:x1].copy() if style.dim_alpha < 1 else None
    for i in order:
        if not masks[i].any():
            continue
        contours, _ = cv2.findContours(masks[i], cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        lines = [np.round((cv2.approxPolyDP(c, 0.6, True).reshape(-1, 2) + 0.5) * scale - 0.5
                          + [x0, y0]).astype(np.int32) for c in contours]
        rgb_color = tuple(int(255 * c) for c in model.colors[i])
        cv2.polylines(out, lines, True, rgb_color, style.outline_px, cv2.LINE_AA)
    if under is not None:
        d = float(np.clip(style.dim_alpha, 0.0, 1.0))
        out[y0:y1, x0:x1] = cv2.addWeighted(out[y0:y1, x0:x1], d, under, 1 - d, 0)
    return out


def draw_status_bar(rgb: np.ndarray, text: str, *, ok: bool) -> None:
    """Draw a status line on top of the frame, in place; a red frame border when not ok."""
    h, w = rgb.shape[:2]
    bar = max(22, h // 24)
    scale = bar / 36.0
    bg = (20, 20, 20) if ok else (150, 0, 0)
    cv2.rectangle(rgb, (0, 0), (w - 1, bar), bg, thickness=-1)
    cv2.putText(rgb, text, (8, int(bar * 0.72)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (255, 255, 255), max(1, int(round(scale * 2))), cv2.LINE_8)
    if not ok:
        cv2.rectangle(rgb, (0, 0), (w - 1, h - 1), (220, 0, 0), thickness=max(4, h // 120))
