"""What the console shows, updated from any thread: the newest frame, state, fps, latency.

Convention: stamps are the image ``header.stamp`` in integer nanoseconds; times are the
console's wall clock in seconds. Latency is the time from the moment the frame's
``camera_info`` (published with its image, same stamp) reached the console to the moment
its overlay did: both are seen by the same clock, so replayed stamps of any age work.
"""
from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ['Frame', 'ConsoleState']


@dataclass(frozen=True)
class Frame:
    """One overlay frame as received."""

    index: int          # 1, 2, ... in arrival order
    stamp_ns: int
    jpeg: bytes
    received: float


class ConsoleState:
    """Thread-safe store of the newest frame (older ones are dropped, never queued).

    Args:
        window: frames over which fps and latency percentiles are computed.
    """

    def __init__(self, *, window: int = 60):
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._inputs: collections.OrderedDict[int, float] = collections.OrderedDict()
        self._arrivals: collections.deque[float] = collections.deque(maxlen=window)
        self._latencies: collections.deque[float] = collections.deque(maxlen=window)
        self._status: dict = {'state': 'NO DATA', 'method': '', 'message': '',
                              'registered': False, 'stamp_ns': 0}
        self._listeners: list[Callable[[], None]] = []

    def subscribe(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` (from the producer's thread) after each new frame."""
        with self._lock:
            self._listeners.append(callback)

    def on_input(self, stamp_ns: int, received: float) -> None:
        """A frame entered the graph (its camera_info arrived)."""
        with self._lock:
            self._inputs[stamp_ns] = received
            while len(self._inputs) > 600:
                self._inputs.popitem(last=False)

    def on_frame(self, stamp_ns: int, jpeg: bytes, received: float) -> None:
        """An overlay frame arrived; it replaces the previous one."""
        with self._lock:
            index = self._frame.index + 1 if self._frame else 1
            self._frame = Frame(index, stamp_ns, bytes(jpeg), received)
            self._arrivals.append(received)
            start = self._inputs.get(stamp_ns)
            if start is not None:
                self._latencies.append(received - start)
            listeners = list(self._listeners)
        for callback in listeners:
            callback()

    def on_status(self, stamp_ns: int, *, state: str, method: str, message: str,
                  registered: bool) -> None:
        """A registration status arrived (newer stamps replace older ones)."""
        with self._lock:
            if stamp_ns >= self._status['stamp_ns']:
                self._status = {'state': state, 'method': method, 'message': message,
                                'registered': bool(registered), 'stamp_ns': stamp_ns}

    def frame(self) -> Frame | None:
        """The newest frame, or None before the first."""
        with self._lock:
            return self._frame

    def snapshot(self) -> dict:
        """Everything the page shows, as JSON-ready values."""
        with self._lock:
            arrivals = list(self._arrivals)
            lat = np.asarray(self._latencies, dtype=np.float64) * 1e3
            frame = self._frame
            status = dict(self._status)
        fps = ((len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
               if len(arrivals) > 1 and arrivals[-1] > arrivals[0] else 0.0)
        return {
            'frames': frame.index if frame else 0,
            'stamp_ns': frame.stamp_ns if frame else 0,
            'fps': round(fps, 2),
            'latency_ms': round(float(lat[-1]), 1) if lat.size else None,
            'latency_p50_ms': round(float(np.median(lat)), 1) if lat.size else None,
            'latency_p95_ms': round(float(np.percentile(lat, 95)), 1) if lat.size else None,
            **status,
        }
