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

from .geometry import CameraModel, transform_points
from .raster import rasterize

__all__ = ['OverlayModel', 'OverlayStyle', 'render_overlay', 'draw_status_bar']

_NEAR = 1e-3   # metres: vertices nearer the camera than this are not drawn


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
    """The structures to draw, flattened into one vertex/face list with a layer per face.

    Structure ``i`` owns faces ``[face_start[i], face_start[i + 1])``. A coarser copy of
    each structure (``depth_*``) serves the z-buffer that decides which structure is in
    front: that buffer is rasterized at a quarter of the fill's resolution, where the
    display mesh's faces would be mostly sub-pixel.
    """

    names: tuple[str, ...]
    colors: np.ndarray     # (S, 3) RGB 0..1
    vertices: np.ndarray   # (V, 3) model frame, metres
    faces: np.ndarray      # (F, 3)
    layers: np.ndarray     # (F,) structure index
    vertex_start: np.ndarray  # (S + 1,) structure i owns vertices [start[i], start[i + 1])
    face_start: np.ndarray    # (S + 1,) and faces [face_start[i], face_start[i + 1])
    depth_vertices: np.ndarray  # (V', 3) the coarser copy
    depth_faces: np.ndarray     # (F', 3)
    depth_layers: np.ndarray    # (F',) structure index

    @staticmethod
    def from_structures(structures, *, max_faces: int = 1000,
                        depth_faces: int = 200) -> 'OverlayModel':
        """Flatten the structures; meshes above ``max_faces`` (``depth_faces`` for the
        z-buffer's copy) are decimated for display by quadric simplification (registration
        and evaluation keep the full meshes)."""
        meshes = [s.mesh for s in structures]
        verts, faces, layers = _flatten([_decimated(m, max_faces) for m in meshes])
        d_verts, d_faces, d_layers = _flatten([_decimated(m, depth_faces) for m in meshes])
        return OverlayModel(tuple(s.name for s in structures),
                            np.array([s.color for s in structures], dtype=np.float64),
                            np.concatenate(verts), faces, layers,
                            np.cumsum([0] + [len(v) for v in verts]),
                            np.searchsorted(layers, np.arange(len(meshes) + 1)),
                            np.concatenate(d_verts), d_faces, d_layers)


def _decimated(mesh, max_faces: int):
    if max_faces and len(mesh.faces) > max_faces:
        return mesh.simplify_quadric_decimation(face_count=max_faces)
    return mesh


def _flatten(meshes):
    """Per-mesh vertex arrays, then all faces offset into their concatenation, and the
    structure index of each face."""
    verts, faces, layers, offset = [], [], [], 0
    for i, mesh in enumerate(meshes):
        verts.append(np.asarray(mesh.vertices, dtype=np.float64))
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
        layers.append(np.full(len(mesh.faces), i))
        offset += len(mesh.vertices)
    return verts, np.concatenate(faces), np.concatenate(layers)


def _pinhole(K: np.ndarray, verts_cam: np.ndarray) -> np.ndarray:
    """(V, 2) pixels of camera-frame vertices (the overlay ignores lens distortion)."""
    with np.errstate(divide='ignore', invalid='ignore'):
        return verts_cam[:, :2] / verts_cam[:, 2:] @ K[:2, :2].T + K[:2, 2]


def _roi(camera: CameraModel, uv: np.ndarray, z: np.ndarray, margin: int = 4):
    ok = z > _NEAR
    if not ok.any():
        return None
    lo = np.floor(uv[ok].min(0)).astype(int) - margin
    hi = np.ceil(uv[ok].max(0)).astype(int) + margin
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], camera.width), min(hi[1], camera.height)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _coverage(shape, px: np.ndarray, z: np.ndarray, model: OverlayModel) -> np.ndarray:
    """(S, H, W) uint8 silhouette of each structure: its camera-facing triangles, filled by
    OpenCV in one call per structure. ``px`` (V, 2) are the projected vertices, ``z`` (V,)
    their camera-frame depth."""
    masks = np.zeros((len(model.names),) + shape, np.uint8)
    tri = px[model.faces]                                    # (F, 3, 2)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    # Outward normals by the right-hand rule face the camera where the image-space winding
    # is clockwise with v down, i.e. a positive cross product.
    front = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0) & np.all(z[model.faces] > _NEAR, 1)
    shift = 4
    polys = np.round(tri * (1 << shift)).astype(np.int32)   # pixel centres at integers
    for i, (a, b) in enumerate(zip(model.face_start[:-1], model.face_start[1:])):
        chosen = polys[a:b][front[a:b]]
        if len(chosen):
            cv2.fillPoly(masks[i], chosen, 1, cv2.LINE_8, shift)   # (F, 3, 2): F polygons
    return masks


def _front_structure(coarse: CameraModel, model: OverlayModel, T_cam_model: np.ndarray,
                     shape) -> np.ndarray:
    """(H, W) uint8 index of the structure nearest the camera at each pixel, from the
    coarse copy's z-buffer per structure, enlarged to ``shape``."""
    verts = transform_points(T_cam_model, model.depth_vertices)
    depth = rasterize(coarse, verts, model.depth_faces, layers=model.depth_layers,
                      num_layers=len(model.names)).depth
    return cv2.resize(np.argmin(depth, axis=0).astype(np.uint8), shape[::-1],
                      interpolation=cv2.INTER_NEAREST)


def _composite(masks, front, order, colors, visible: float, hidden: float):
    """Fill near to far: structure i covers a fraction a_i of what lies behind it.

    Returns the fraction of the frame that shows through (H, W) and the premultiplied
    colour laid over it (H, W, 3), both float32 0..1.
    """
    shape = masks.shape[1:]
    through = np.ones(shape, np.float32)
    weights = np.empty((len(order),) + shape, np.float32)   # each structure's share
    for k, i in enumerate(order):
        a = np.where(front == i, np.float32(visible), np.float32(hidden)) * masks[i]
        np.multiply(a, through, out=weights[k])
        through -= weights[k]
    # Colour = sum of shares x colours: one (3, S) x (S, H*W) product.
    tint = colors[order].T.astype(np.float32) @ weights.reshape(len(order), -1)
    return through, cv2.merge(list(tint.reshape((3,) + shape)))


def _blend(region: np.ndarray, through: np.ndarray, tint: np.ndarray) -> None:
    """``region = region * through + tint`` in place, the two maps enlarged to the region
    by bilinear interpolation; all in 8 bits (OpenCV's vectorised paths)."""
    size = (region.shape[1], region.shape[0])
    keep = cv2.resize(_to_u8(through), size, interpolation=cv2.INTER_LINEAR)
    cv2.multiply(region, cv2.cvtColor(keep, cv2.COLOR_GRAY2RGB), dst=region, scale=1 / 255)
    cv2.add(region, cv2.resize(_to_u8(tint), size, interpolation=cv2.INTER_LINEAR),
            dst=region)


def _to_u8(values: np.ndarray) -> np.ndarray:
    return (values * 255 + 0.5).astype(np.uint8)


def _outline(out, mask, scale, offset, color, width: int) -> None:
    """Draw the outer contour of a low-resolution ``mask`` on ``out`` (anti-aliased)."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    lines = [np.round((cv2.approxPolyDP(c, 0.6, True).reshape(-1, 2) + 0.5) * scale - 0.5
                      + offset).astype(np.int32) for c in contours]
    cv2.polylines(out, lines, True, tuple(int(255 * c) for c in color), width, cv2.LINE_AA)


def render_overlay(rgb: np.ndarray, camera: CameraModel, model: OverlayModel,
                   T_cam_model: np.ndarray, style: OverlayStyle = OverlayStyle(), *,
                   in_place: bool = False) -> np.ndarray:
    """Composite the model at ``T_cam_model`` over an RGB frame.

    Coverage (each structure's silhouette) is filled at ``render_scale`` within the
    model's bounding box; which structure is in front is decided by a z-buffer per
    structure at a quarter of that scale (it only chooses between two fill strengths).
    Outlines are drawn at full resolution.

    Args:
        rgb: (H, W, 3) uint8 frame; not modified unless ``in_place``.
        camera: the frame's camera (H, W must match).
        model: the structures.
        T_cam_model: 4x4 pose.
        style: drawing options.
        in_place: draw into ``rgb`` itself (writeable and C-contiguous), sparing a copy.

    Returns:
        The (H, W, 3) uint8 RGB image drawn: a new one, or ``rgb`` when ``in_place``.
    """
    out = rgb if in_place else rgb.copy()
    verts_cam = transform_points(T_cam_model, model.vertices)
    z = verts_cam[:, 2]
    roi = _roi(camera, _pinhole(camera.K, verts_cam), z)
    if roi is None:
        return out
    x0, y0, x1, y1 = roi
    # A camera for the ROI at reduced resolution: shift the principal point, then scale.
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    roi_cam = CameraModel(K, camera.dist, x1 - x0, y1 - y0)
    sub = roi_cam.scaled(style.render_scale)
    shape = (sub.height, sub.width)
    masks = _coverage(shape, _pinhole(sub.K, verts_cam), z, model)
    front = _front_structure(roi_cam.scaled(style.render_scale / 4), model, T_cam_model,
                             shape)
    s0 = model.vertex_start
    order = np.argsort([float(np.mean(z[s0[i]:s0[i + 1]])) for i in range(len(model.names))])
    through, tint = _composite(masks, front, order, model.colors,
                               style.fill_alpha_visible * style.dim_alpha,
                               style.fill_alpha_hidden * style.dim_alpha)
    region = out[y0:y1, x0:x1]
    _blend(region, through, tint)
    # Silhouette outlines at full resolution; a dimmed model gets translucent outlines.
    scale = np.array([(x1 - x0) / sub.width, (y1 - y0) / sub.height])
    under = region.copy() if style.dim_alpha < 1 else None
    for i in order:
        if masks[i].any():
            _outline(out, masks[i], scale, (x0, y0), model.colors[i], style.outline_px)
    if under is not None:
        d = float(np.clip(style.dim_alpha, 0.0, 1.0))
        region[:] = cv2.addWeighted(region, d, under, 1 - d, 0)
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
