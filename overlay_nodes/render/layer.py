"""The overlay as a layer that a display lays over the camera's own image itself.

A :class:`.overlay.Layer` travels as ``overlay_msgs/OverlayLayer``: the fill as a small
``rgba8`` image (straight alpha, as images are in a browser), stretched over its box
bilinearly, the outlines as polylines in raw pixels, and the status line. Laid over the
frame by a browser's canvas (``source-over``), it gives what :func:`.overlay.apply_layer`
draws: a premultiplied stretch of ``(tint, 255 - keep)`` over the frame is
``frame * keep / 255 + tint``. The fill is sent unencoded: compressing it would cost the
compositor a few milliseconds a frame at 1080p, more than the copy of its bytes.

Without ROS: :func:`layer_fields` gives the message's fields as plain values, and
:func:`layer_from_fields` reads them back (a display written in Python, and the tests).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import ImageError
from ..imaging import ImageFields
from .overlay import Layer

__all__ = ['layer_fields', 'layer_from_fields', 'layer_json', 'fill_rgba']


def fill_rgba(layer: Layer) -> np.ndarray:
    """The fill as (h, w, 4) uint8 straight-alpha RGBA (colour 0 where fully clear)."""
    alpha = cv2.subtract(255, layer.keep)
    rgb = cv2.divide(layer.tint, cv2.merge([alpha, alpha, alpha]), scale=255)  # 0 by 0: 0
    return cv2.merge([*cv2.split(rgb), alpha])


def layer_fields(layer: Layer | None, *, width: int, height: int, text: str, ok: bool,
                 doubtful: bool) -> dict:
    """The fields of an ``OverlayLayer`` (less the header) for ``layer`` (None: the model
    is not drawn) on a ``width`` x ``height`` frame."""
    out = {'width': width, 'height': height, 'drawn': layer is not None,
           'doubtful': bool(doubtful), 'ok': bool(ok), 'text': text,
           'box_x': 0, 'box_y': 0, 'box_width': 0, 'box_height': 0,
           'fill': ImageFields(0, 0, 'rgba8', 0, 0, b''),
           'outline_points': np.zeros(0, np.float32),
           'outline_lengths': np.zeros(0, np.uint32), 'outline_closed': [],
           'outline_colors': [], 'outline_width_px': 0.0}
    if layer is None:
        return out
    x0, y0, x1, y1 = layer.box
    rgba = fill_rgba(layer)
    h, w = rgba.shape[:2]
    lines = layer.outlines
    out.update(
        box_x=int(x0), box_y=int(y0), box_width=int(x1 - x0), box_height=int(y1 - y0),
        fill=ImageFields(h, w, 'rgba8', 0, 4 * w, rgba.tobytes()),
        outline_points=(np.concatenate([p.reshape(-1) for p, _, _ in lines]).astype(np.float32)
                        if lines else np.zeros(0, np.float32)),
        outline_lengths=np.array([len(p) for p, _, _ in lines], np.uint32),
        outline_closed=[bool(c) for _, c, _ in lines],
        outline_colors=[(*(v / 255 for v in color), layer.outline_alpha)
                        for _, _, color in lines],
        outline_width_px=float(layer.outline_px))
    return out


def layer_from_fields(msg) -> Layer | None:
    """The :class:`Layer` of an ``OverlayLayer`` (anything with its fields; colours as
    ``(r, g, b, a)`` or objects with ``r g b a``); None when the model is not drawn.

    Raises:
        ImageError: a fill that is not an unpadded ``rgba8`` image.
    """
    if not msg.drawn:
        return None
    fill = msg.fill
    data = _fill_bytes(fill)
    if not data:
        raise ImageError('the overlay layer is drawn but its fill is empty')
    rgba = np.frombuffer(data, np.uint8).reshape(fill.height, fill.width, 4)
    alpha = rgba[..., 3].astype(np.uint16)
    tint = ((rgba[..., :3].astype(np.uint16) * alpha[..., None] + 127) // 255).astype(np.uint8)
    points = np.asarray(msg.outline_points, np.float64).reshape(-1, 2)
    ends = np.cumsum(np.asarray(msg.outline_lengths, np.int64))
    colors = [c if isinstance(c, tuple) else (c.r, c.g, c.b, c.a) for c in msg.outline_colors]
    lines = tuple((p, bool(closed), tuple(int(round(255 * v)) for v in color[:3]))
                  for p, closed, color in zip(np.split(points, ends[:-1]),
                                              msg.outline_closed, colors))
    box = (msg.box_x, msg.box_y, msg.box_x + msg.box_width, msg.box_y + msg.box_height)
    return Layer(tuple(int(v) for v in box), (255 - alpha).astype(np.uint8), tint, lines,
                 int(round(msg.outline_width_px)),
                 float(colors[0][3]) if colors else 1.0)


def layer_json(msg) -> tuple[dict, bytes]:
    """An ``OverlayLayer`` for a browser: its geometry and status line as JSON-ready
    values, and its fill's ``rgba8`` bytes (rows unpadded)."""
    ends = np.cumsum(np.asarray(msg.outline_lengths, np.int64)) * 2
    points = np.asarray(msg.outline_points, np.float64)
    colors = [c if isinstance(c, tuple) else (c.r, c.g, c.b, c.a) for c in msg.outline_colors]
    outlines = [{'points': [round(float(v), 2) for v in p], 'closed': bool(closed),
                 'color': [round(float(v), 3) for v in color]}
                for p, closed, color in zip(np.split(points, ends[:-1]), msg.outline_closed,
                                            colors)]
    fill = msg.fill
    data = _fill_bytes(fill)
    return {'width': int(msg.width), 'height': int(msg.height), 'drawn': bool(msg.drawn),
            'doubtful': bool(msg.doubtful), 'ok': bool(msg.ok), 'text': str(msg.text),
            'box': [int(msg.box_x), int(msg.box_y), int(msg.box_width), int(msg.box_height)],
            'fill_width': int(fill.width), 'fill_height': int(fill.height),
            'outlines': outlines, 'outline_width': float(msg.outline_width_px)}, data


def _fill_bytes(fill) -> bytes:
    """The fill's bytes (empty for a 0 x 0 fill); ImageError unless it is unpadded
    ``rgba8``."""
    data = bytes(fill.data)
    if (fill.width or fill.height or data) and (
            fill.encoding != 'rgba8' or fill.step != 4 * fill.width
            or len(data) != fill.height * fill.step):
        raise ImageError(f'the overlay layer\'s fill is not an unpadded rgba8 image '
                         f'({fill.width}x{fill.height} {fill.encoding!r}, {len(data)} bytes)')
    return data
