"""Overlay compositing: the patient model drawn translucently over an endoscope frame.

Each structure gets its own z-buffer (so a structure inside another, a tumour in the
prostate, still shows) and a shared one decides what is in front: surfaces seen directly
are filled more strongly than surfaces hidden behind another structure. Outlines are the
silhouettes of each structure.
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

    render_scale: float = 0.5        # rasterize at this fraction of the image size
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

    @staticmethod
    def from_structures(structures) -> 'OverlayModel':
        verts, faces, layers, offset = [], [], [], 0
        for i, s in enumerate(structures):
            verts.append(np.asarray(s.mesh.vertices, dtype=np.float64))
            faces.append(np.asarray(s.mesh.faces, dtype=np.int64) + offset)
            layers.append(np.full(len(s.mesh.faces), i))
            offset += len(s.mesh.vertices)
        return OverlayModel(tuple(s.name for s in structures),
                            np.array([s.color for s in structures], dtype=np.float64),
                            np.concatenate(verts), np.concatenate(faces),
                            np.concatenate(layers))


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


def render_overlay(rgb: np.ndarray, camera: CameraModel, model: OverlayModel,
                   T_cam_model: np.ndarray, style: OverlayStyle = OverlayStyle()) -> np.ndarray:
    """Composite the model at ``T_cam_model`` over an RGB frame.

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
    s = style.render_scale
    # A camera for the ROI at reduced resolution: shift the principal point, then scale.
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    sub = CameraModel(K, camera.dist, x1 - x0, y1 - y0).scaled(s)
    verts_cam = transform_points(T_cam_model, model.vertices)
    n = len(model.names)
    frags = rasterize(sub, verts_cam, model.faces, layers=model.layers, num_layers=n)
    covered = frags.face_index >= 0                           # (S, h, w)
    front = np.argmin(frags.depth, axis=0)                    # structure in front per pixel
    alpha = np.zeros(covered.shape[1:], np.float32)
    color = np.zeros(covered.shape[1:] + (3,), np.float32)
    # Blend far to near (mean depth) so nearer structures tint what lies behind them.
    order = sorted(range(n), key=lambda i: -float(np.mean(
        verts_cam[model.faces[model.layers == i]][..., 2])))
    for i in order:
        mask = covered[i]
        if not mask.any():
            continue
        a = np.where(front == i, style.fill_alpha_visible, style.fill_alpha_hidden)
        a = (a * mask * style.dim_alpha).astype(np.float32)
        color = color * (1 - a[..., None]) + a[..., None] * model.colors[i].astype(np.float32)
        alpha = alpha + a * (1 - alpha)
    size = (x1 - x0, y1 - y0)
    alpha_full = cv2.resize(alpha, size, interpolation=cv2.INTER_LINEAR)
    color_full = cv2.resize(color, size, interpolation=cv2.INTER_LINEAR) * 255.0
    patch = out[y0:y1, x0:x1].astype(np.float32)
    patch = patch * (1 - alpha_full[..., None]) + color_full
    out[y0:y1, x0:x1] = np.clip(patch, 0, 255).astype(np.uint8)
    # Silhouette outlines at full resolution.
    scale = np.array([(x1 - x0) / sub.width, (y1 - y0) / sub.height])
    for i in order:
        if not covered[i].any():
            continue
        contours, _ = cv2.findContours(covered[i].astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        lines = [np.round((c.reshape(-1, 2) + 0.5) * scale - 0.5 + [x0, y0]).astype(np.int32)
                 for c in contours]
        rgb_color = tuple(int(255 * c * min(1.0, style.dim_alpha + 0.3))
                          for c in model.colors[i])
        cv2.polylines(out, lines, True, rgb_color, style.outline_px, cv2.LINE_AA)
    return out


def draw_status_bar(rgb: np.ndarray, text: str, *, ok: bool) -> None:
    """Draw a status line on top of the frame, in place; a red frame border when not ok."""
    h, w = rgb.shape[:2]
    bar = max(22, h // 24)
    scale = bar / 36.0
    bg = (20, 20, 20) if ok else (150, 0, 0)
    cv2.rectangle(rgb, (0, 0), (w - 1, bar), bg, thickness=-1)
    cv2.putText(rgb, text, (8, int(bar * 0.72)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (255, 255, 255), max(1, int(round(scale * 2))), cv2.LINE_AA)
    if not ok:
        cv2.rectangle(rgb, (0, 0), (w - 1, h - 1), (220, 0, 0), thickness=max(4, h // 120))
