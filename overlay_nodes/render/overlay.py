"""Overlay compositing: the patient model drawn translucently over an endoscope frame.

Each structure is filled over its whole silhouette (so a structure inside another, a
tumour in the prostate, still shows) and a z-buffer per structure decides which one is in
front at each pixel: surfaces seen directly are filled more strongly than surfaces hidden
behind another structure. Outlines are the silhouettes of each structure. The silhouettes
and depths come from one rasterization at reduced resolution (:mod:`.raster`), the fill
shares from a compiled loop over its pixels. A distorted camera's image is drawn
through its lens (:mod:`.lens`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from ..geometry import CameraModel, make_pose, transform_points
from .lens import ideal_canvas, lens_map, to_canvas
from .raster import flatten_meshes, project_pinhole, rasterize

__all__ = ['Layer', 'OverlayModel', 'OverlayStyle', 'render_overlay', 'model_layer',
           'apply_layer', 'draw_status_bar', 'load_kernels', 'warm_up_overlay']

_NEAR = 1e-3   # metres: vertices nearer the camera than this are not drawn
_SUBPIXEL_BITS = 4   # outlines are drawn at sub-pixel positions (OpenCV's ``shift``)
_SUBPIXEL = 1 << _SUBPIXEL_BITS
# Canvas pixels between the points of an outline carried through the lens: short enough
# that the lens's bending between two of them is far below a pixel.
_BEND_STEP_PX = 4.0


@dataclass(frozen=True)
class OverlayStyle:
    """How the model is drawn."""

    render_scale: float = 0.35       # rasterize at this fraction of the image size
    fill_alpha_visible: float = 0.40  # surfaces in front
    fill_alpha_hidden: float = 0.22   # surfaces behind another structure
    outline_px: int = 2
    dim_alpha: float = 1.0            # multiplies every alpha (fading a doubtful pose)

    def faded(self, alpha: float) -> 'OverlayStyle':
        """The same style with every alpha multiplied by ``alpha`` (a doubtful pose)."""
        return dataclasses.replace(self, dim_alpha=alpha)


@dataclass(frozen=True)
class OverlayModel:
    """The structures to draw, flattened into one vertex/face list with a layer per face.

    Structure ``i`` owns vertices ``[vertex_start[i], vertex_start[i + 1])`` and the faces
    whose ``layers`` entry is ``i``.
    """

    names: tuple[str, ...]
    colors: np.ndarray     # (S, 3) RGB 0..1
    vertices: np.ndarray   # (V, 3) model frame, metres
    faces: np.ndarray      # (F, 3)
    layers: np.ndarray     # (F,) structure index
    vertex_start: np.ndarray  # (S + 1,) structure i owns vertices [start[i], start[i + 1])

    @staticmethod
    def from_structures(structures, *, max_faces: int = 1000) -> 'OverlayModel':
        """Flatten the structures; meshes above ``max_faces`` are decimated for display by
        quadric simplification (registration and evaluation keep the full meshes)."""
        meshes = [s.mesh for s in structures]
        verts, faces, layers = flatten_meshes([_decimated(m, max_faces) for m in meshes])
        return OverlayModel(tuple(s.name for s in structures),
                            np.array([s.color for s in structures], dtype=np.float64),
                            np.concatenate(verts), faces, layers,
                            np.cumsum([0] + [len(v) for v in verts]))


def _decimated(mesh, max_faces: int):
    if max_faces and len(mesh.faces) > max_faces:
        return mesh.simplify_quadric_decimation(face_count=max_faces)
    return mesh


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


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _fill_shares(depth, order, colors, visible, hidden, keep, tint):
    """Fill near to far: structure i covers a fraction a_i of what lies behind it, a_i
    being ``visible`` where it is the nearest structure and ``hidden`` where another is in
    front of it.

    ``depth`` (S, h, w) holds each structure's z-buffer (inf where it does not cover);
    ``keep`` (h, w) receives the fraction of the frame that shows through and ``tint``
    (h, w, 3) the premultiplied colour laid over it, both uint8 (255 = 1).
    """
    S, h, w = depth.shape
    for y in range(h):
        for x in range(w):
            nearest, z = -1, np.inf
            for i in range(S):
                if depth[i, y, x] < z:
                    nearest, z = i, depth[i, y, x]
            through, r, g, b = 1.0, 0.0, 0.0, 0.0
            for i in order:
                if depth[i, y, x] < np.inf:
                    share = (visible if i == nearest else hidden) * through
                    through -= share
                    r += share * colors[i, 0]
                    g += share * colors[i, 1]
                    b += share * colors[i, 2]
            keep[y, x] = int(through * 255 + 0.5)
            tint[y, x, 0] = int(r * 255 + 0.5)
            tint[y, x, 1] = int(g * 255 + 0.5)
            tint[y, x, 2] = int(b * 255 + 0.5)


def _blend(region: np.ndarray, keep: np.ndarray, tint: np.ndarray) -> None:
    """``region = region * keep / 255 + tint`` in place, the two maps enlarged to the
    region by bilinear interpolation; all in 8 bits (OpenCV's vectorised paths)."""
    size = (region.shape[1], region.shape[0])
    keep = cv2.resize(keep, size, interpolation=cv2.INTER_LINEAR)
    cv2.multiply(region, cv2.cvtColor(keep, cv2.COLOR_GRAY2RGB), dst=region, scale=1 / 255)
    cv2.add(region, cv2.resize(tint, size, interpolation=cv2.INTER_LINEAR), dst=region)


def load_kernels() -> None:
    """Compile the rendering's kernels now, or load them from numba's cache: the first
    call in a process takes about 0.4 s (seconds on a machine without the cache), which
    should not fall on a frame."""
    camera = CameraModel(np.array([[8.0, 0, 4], [0, 8, 4], [0, 0, 1]]), np.zeros(5), 8, 8)
    depth = rasterize(camera, np.array([[-0.1, -0.1, 1], [0.1, -0.1, 1], [0, 0.1, 1]]),
                      np.array([[0, 2, 1]]), conservative=True).depth
    _fill_shares(depth, np.zeros(1, np.int64), np.ones((1, 3)), 0.4, 0.2,
                 np.empty((8, 8), np.uint8), np.empty((8, 8, 3), np.uint8))


@dataclass(frozen=True)
class Layer:
    """The model drawn for one frame, apart from the frame: what :func:`apply_layer`
    lays over it, or a display composites itself (:mod:`.layer`).

    Over the raw box ``[x0, x1) x [y0, y1)`` each pixel becomes ``pixel * keep / 255 +
    tint``, the two maps (at ``render_scale``) enlarged to the box by bilinear
    interpolation; then the outlines, ``outline_px`` wide, with opacity ``outline_alpha``.
    """

    box: tuple[int, int, int, int]   # x0, y0, x1, y1 in raw pixels
    keep: np.ndarray                 # (h, w) uint8: 255 where the frame shows through
    tint: np.ndarray                 # (h, w, 3) uint8 RGB laid over it, premultiplied
    # (points (N, 2) in raw pixels, closed, RGB 0..255), back to front
    outlines: tuple[tuple[np.ndarray, bool, tuple[int, int, int]], ...]
    outline_px: int
    outline_alpha: float


def render_overlay(rgb: np.ndarray, camera: CameraModel, model: OverlayModel,
                   T_cam_model: np.ndarray, style: OverlayStyle = OverlayStyle(), *,
                   in_place: bool = False) -> np.ndarray:
    """Composite the model at ``T_cam_model`` over an RGB frame: :func:`model_layer` laid
    over it by :func:`apply_layer`.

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
    layer = model_layer(camera, model, T_cam_model, style)
    if layer is not None:
        apply_layer(out, layer)
    return out


def model_layer(camera: CameraModel, model: OverlayModel, T_cam_model: np.ndarray,
                style: OverlayStyle = OverlayStyle()) -> Layer | None:
    """The model at ``T_cam_model`` as a :class:`Layer`; None where none of it is seen.

    Each structure's silhouette and z-buffer are rasterized at ``render_scale`` within the
    model's bounding box; the fill is enlarged from there when applied. Outlines are in
    full-resolution pixels. On a distorted camera the model is rasterized in ideal pixels
    and resampled at the raw pixels (:mod:`.lens`), and the outlines bend with the lens.
    """
    verts_cam = transform_points(T_cam_model, model.vertices)
    z = verts_cam[:, 2]
    layout = (_distorted_layout if camera.distorted else _pinhole_layout)(
        camera, model, verts_cam, style)
    if layout is None:
        return None
    box, depth, outlines = layout
    s0 = model.vertex_start
    order = np.argsort([float(np.mean(z[s0[i]:s0[i + 1]])) for i in range(len(model.names))])
    h, w = depth.shape[1:]
    keep = np.empty((h, w), np.uint8)
    tint = np.empty((h, w, 3), np.uint8)
    _fill_shares(depth, order, model.colors, style.fill_alpha_visible * style.dim_alpha,
                 style.fill_alpha_hidden * style.dim_alpha, keep, tint)
    lines = tuple((p, closed, tuple(int(255 * c) for c in model.colors[i]))
                  for i in order for closed, group in zip((True, False), outlines(i))
                  for p in group)
    return Layer(box, keep, tint, lines, style.outline_px,
                 float(np.clip(style.dim_alpha, 0.0, 1.0)))


def apply_layer(rgb: np.ndarray, layer: Layer) -> None:
    """Lay ``layer`` over ``rgb`` (writeable, C-contiguous, the layer's camera's size) in
    place."""
    x0, y0, x1, y1 = layer.box
    region = rgb[y0:y1, x0:x1]
    _blend(region, layer.keep, layer.tint)
    # A faded model gets translucent outlines: drawn opaque, then mixed back.
    under = region.copy() if layer.outline_alpha < 1 else None
    for points, closed, color in layer.outlines:
        cv2.polylines(rgb, [np.round(points * _SUBPIXEL).astype(np.int32)], closed, color,
                      layer.outline_px, cv2.LINE_AA, shift=_SUBPIXEL_BITS)
    if under is not None:
        d = layer.outline_alpha
        region[:] = cv2.addWeighted(region, d, under, 1 - d, 0)


def _rasterize_layers(camera: CameraModel, model: OverlayModel, verts_cam: np.ndarray):
    return rasterize(camera, verts_cam, model.faces, layers=model.layers,
                     num_layers=len(model.names), near=_NEAR, conservative=True,
                     need_faces=False).depth


def _contours(mask: np.ndarray, mode=cv2.CHAIN_APPROX_SIMPLE) -> list[np.ndarray]:
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, mode)
    return [c.reshape(-1, 2).astype(np.float64) for c in contours]


def _pinhole_layout(camera, model, verts_cam, style):
    """The raw ROI, each structure's z-buffer over it at ``render_scale``, and a function
    giving a structure's outlines in full-resolution pixels (closed ones, open ones)."""
    roi = _roi(camera, project_pinhole(camera, verts_cam), verts_cam[:, 2])
    if roi is None:
        return None
    x0, y0, x1, y1 = roi
    sub = ideal_canvas(camera, roi, style.render_scale)
    depth = _rasterize_layers(sub, model, verts_cam)
    scale = np.array([(x1 - x0) / sub.width, (y1 - y0) / sub.height])

    def outlines(i):
        mask = np.isfinite(depth[i]).view(np.uint8)
        return [(cv2.approxPolyDP(c.astype(np.int32), 0.6, True).reshape(-1, 2) + 0.5)
                * scale - 0.5 + (x0, y0) for c in _contours(mask)] if mask.any() else [], []
    return roi, depth, outlines


def _distorted_layout(camera, model, verts_cam, style):
    """As :func:`_pinhole_layout` on a distorted camera: the z-buffers are rasterized on
    an ideal-pixel canvas around the model, then sampled at the raw ROI's grid; the
    outlines are the canvas's contours carried through the lens."""
    lens = lens_map(camera)
    z = verts_cam[:, 2]
    ideal = project_pinhole(camera, verts_cam[z > _NEAR])
    if not len(ideal):
        return None
    roi = lens.raw_bounds(ideal)
    if roi is None:
        return None
    x0, y0, x1, y1 = roi
    sub = ideal_canvas(camera, roi, style.render_scale)
    gx, gy = lens.grid(roi, (sub.width, sub.height))
    if not np.isfinite(gx).any():        # the ROI is all beyond the lens model's fold
        return None
    seen_lo = np.array([np.nanmin(gx), np.nanmin(gy)])
    seen_hi = np.array([np.nanmax(gx), np.nanmax(gy)])
    lo = np.maximum(np.floor(seen_lo), ideal.min(0) - 2)
    hi = np.minimum(np.ceil(seen_hi), ideal.max(0) + 2) + 1
    if np.any(hi <= lo):
        return None
    box = tuple(int(v) for v in (*lo, *hi))
    # The canvas takes the grid's resolution, bounded where the lens magnifies the ideal
    # region (the corners of a barrel-distorted image) so that it costs what the pinhole
    # path does within a small factor.
    area = (box[2] - box[0]) * (box[3] - box[1]) * style.render_scale ** 2
    scale = style.render_scale * min(1.0, np.sqrt(2.0 * sub.width * sub.height / area))
    canvas = ideal_canvas(camera, box, scale)
    ideal_depth = _rasterize_layers(canvas, model, verts_cam)
    mx, my = to_canvas(gx, gy, box, scale)
    depth = np.stack([cv2.remap(layer, mx, my, cv2.INTER_NEAREST,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=np.inf)
                      for layer in ideal_depth])

    # Every structure's contours through the lens at once (one projection, not one each).
    chains = [(i, (_densified(cv2.approxPolyDP(c.astype(np.int32), 0.6, True)) + 0.5)
               / scale - 0.5 + box[:2])
              for i in range(len(ideal_depth))
              for c in _contours(np.isfinite(ideal_depth[i]).view(np.uint8))]
    lines: dict[int, tuple[list, list]] = {i: ([], []) for i in range(len(ideal_depth))}
    if chains:
        raw, ok = lens.distort(np.vstack([c for _, c in chains]))
        ends = np.cumsum([len(c) for _, c in chains])
        for (i, _), r, k in zip(chains, np.split(raw, ends[:-1]), np.split(ok, ends[:-1])):
            if k.all():
                lines[i][0].append(r)
            else:
                lines[i][1].extend(_runs(r, k))

    def outlines(i):
        return lines[i]
    return roi, depth, outlines


def _densified(polygon: np.ndarray, step: float = _BEND_STEP_PX) -> np.ndarray:
    """The closed polygon (N, 1, 2) with points inserted so that no side is longer than
    ``step``: a straight side in ideal pixels is a curve in raw ones."""
    pts = polygon.reshape(-1, 2).astype(np.float64)
    ends = np.roll(pts, -1, axis=0)
    counts = np.maximum(1, np.ceil(np.linalg.norm(ends - pts, axis=1) / step)).astype(int)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    t = (np.arange(counts.sum()) - first) / np.repeat(counts, counts)
    start = np.repeat(pts, counts, axis=0)
    return start + (np.repeat(ends, counts, axis=0) - start) * t[:, None]


def _runs(points: np.ndarray, ok: np.ndarray) -> list[np.ndarray]:
    """The closed polyline ``points`` (some not ``ok``) as the open runs of consecutive
    points that are."""
    pts = points
    cut = np.flatnonzero(~ok)
    rolled = np.roll(np.arange(len(pts)), -int(cut[0]) - 1)   # start just after a gap
    runs, run = [], []
    for j in rolled:
        if ok[j]:
            run.append(j)
        elif run:
            runs.append(pts[run])
            run = []
    if run:
        runs.append(pts[run])
    return [r for r in runs if len(r) > 1]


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


def warm_up_overlay(model: OverlayModel, width: int = 1280, height: int = 720) -> np.ndarray:
    """Render and annotate one HD frame, so that the first real frames are not slowed by
    lazy set-up (first-touch buffers); returns it, for the caller's encoder to warm up on."""
    f = 0.8 * width
    camera = CameraModel(np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]),
                         np.zeros(5), width, height)
    T = make_pose(np.eye(3), [0, 0, 3 * float(np.ptp(model.vertices))])
    rgb = render_overlay(np.zeros((height, width, 3), np.uint8), camera, model, T)
    draw_status_bar(rgb, 'warm-up', ok=False)
    return rgb
