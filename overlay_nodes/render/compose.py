"""What the surgeon is shown for a frame: drawn, faded as doubtful, or marked unregistered.

The compositor's policy, without ROS: a pose the registration doubts (DEGRADED, or a
confidence below ``min_confidence``) is drawn faded and the status line says why; a frame
without a pose is shown plainly, marked NOT REGISTERED with the reason.
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .. import graph
from ..errors import OverlayError
from ..imaging import frame_to_rgb
from ..registration.frames import RegistrationState

__all__ = ['FrameStatus', 'Presentation', 'present', 'FpsMeter', 'state_name', 'check_size',
           'ArrivedFrame', 'EAGER_AFTER_S']

EAGER_AFTER_S = 1.0   # decode frames on arrival again this long after the display's last drop


class ArrivedFrame(NamedTuple):
    """A frame waiting to be drawn: its message, decoded on arrival or only when drawn."""

    msg: Any                # the (rosbags) message
    rgb: np.ndarray | None  # (H, W, 3), possibly a read-only view of the message; or None
    decode_s: float
    arrived: float          # monotonic seconds of its reception

    def decoded(self) -> 'ArrivedFrame':
        """This frame with its pixels (decoded now if they were not).

        Raises:
            ImageError: a frame that cannot be decoded."""
        if self.rgb is not None:
            return self
        started = time.perf_counter()
        rgb = frame_to_rgb(self.msg)
        return self._replace(rgb=rgb, decode_s=time.perf_counter() - started)


def state_name(state: int) -> str:
    """``REGISTERED`` ... for a ``RegistrationStatus.state`` value (the number if unknown)."""
    try:
        return RegistrationState(state).name
    except ValueError:
        return str(state)


@dataclass(frozen=True)
class FrameStatus:
    """The parts of a frame's registration status the display needs."""

    method: str
    state: int
    confidence: float
    message: str = ''
    rms_px: float = float('nan')
    num_inliers: int = 0
    num_points: int = 0

    @classmethod
    def of(cls, msg) -> 'FrameStatus | None':
        """From anything shaped like ``overlay_msgs/RegistrationStatus`` (None stays None)."""
        if msg is None:
            return None
        return cls(str(msg.method), int(msg.state), float(msg.confidence), str(msg.message),
                   float(msg.reprojection_error_px), int(msg.num_inliers),
                   int(msg.num_points))


@dataclass(frozen=True)
class Presentation:
    """How to show one frame: the model drawn (faded when doubtful) or not, the status
    line, whether it shows as fine, and the diagnostics counter it falls under."""

    draw: bool
    doubtful: bool
    text: str
    ok: bool
    counter: str


def present(status: FrameStatus | None, *, posed: bool, min_confidence: float,
            fps: float) -> Presentation:
    """The presentation of a frame; ``posed``: a usable pose and a camera are at hand."""
    doubtful = posed and (status.state == RegistrationState.DEGRADED
                          or not status.confidence >= min_confidence)
    if status is None:
        text = f'NOT REGISTERED - no registration result for this frame | {fps:.1f} fps'
    else:
        state = state_name(status.state)
        text = f'{status.method.upper()} | {state} | {fps:.1f} fps'
        if posed:
            text += (f' | {status.rms_px:.2f} px | '
                     f'{status.num_inliers}/{status.num_points} pts')
        else:
            text = f'NOT REGISTERED - {status.message or state} | {text}'
    if doubtful:
        text = (f'DOUBTFUL POSE (confidence {status.confidence:.2f}'
                f'{", " + status.message if status.message else ""}) - model faded | '
                + text)
    counter = (graph.DIAG.doubtful_out if doubtful else graph.DIAG.overlays_out if posed
               else graph.DIAG.unregistered_out)
    return Presentation(posed, doubtful, text, posed and not doubtful, counter)


class FpsMeter:
    """Frames per second over the last ``window`` frames shown."""

    def __init__(self, window: int = 30):
        self._times: collections.deque[float] = collections.deque(maxlen=window + 1)

    def tick(self, now: float) -> float:
        """Count a frame shown at ``now`` (seconds); the rate so far."""
        self._times.append(now)
        t = self._times
        return (len(t) - 1) / (now - t[0]) if len(t) > 1 and now > t[0] else 0.0


def check_size(camera, size: tuple[int, int]) -> None:
    """Refuse a frame whose ``(width, height)`` is not its camera's (None: no camera yet,
    nothing to check).

    Raises:
        OverlayError: naming both sizes.
    """
    if camera is not None and (camera.width, camera.height) != tuple(size):
        raise OverlayError(f'image is {size[0]}x{size[1]} but camera_info says '
                           f'{camera.width}x{camera.height}')
