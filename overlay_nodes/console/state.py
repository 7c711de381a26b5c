"""What the console shows, updated from any thread: the newest frame, state, fps, latency.

A frame is the composited overlay (a JPEG), or, when the console lays the overlay over the
camera's image itself (``overlay-console --layer``), the camera's JPEG with its layer: the
layer's geometry as JSON-ready values and its fill's ``rgba8`` bytes.

Convention: stamps are the image ``header.stamp`` in integer nanoseconds; times are the
console's wall clock in seconds. Latency is the time from the moment the frame's
``camera_info`` (published with its image, same stamp) reached the console to the moment
its overlay (or layer) did: both are seen by the same clock, so replayed stamps of any age
work.
"""
from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ['Frame', 'ConsoleState', 'LayerPairs']


@dataclass(frozen=True)
class Frame:
    """One overlay frame as received."""

    index: int          # 1, 2, ... in arrival order
    stamp_ns: int
    jpeg: bytes
    received: float
    layer: dict | None = None   # the layer's geometry and status line (--layer)
    fill: bytes = b''           # its fill, rgba8, layer['fill_width'] x ['fill_height']


class ConsoleState:
    """Thread-safe store of the newest frame (older ones are dropped, never queued).

    Args:
        window: frames over which fps and latency percentiles are computed.
    """

    def __init__(self, *, window: int = 60, keep: int = 8):
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._recent: collections.deque[Frame] = collections.deque(maxlen=keep)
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

    def on_frame(self, stamp_ns: int, jpeg: bytes, received: float, *,
                 layer: dict | None = None, fill: bytes = b'') -> None:
        """An overlay frame arrived (with ``layer``: the camera's frame and the layer to
        lay over it); it replaces the previous one."""
        with self._lock:
            index = self._frame.index + 1 if self._frame else 1
            self._frame = Frame(index, stamp_ns, bytes(jpeg), received, layer, bytes(fill))
            self._recent.append(self._frame)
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

    def frame(self, index: int | None = None) -> Frame | None:
        """The newest frame (None before the first), or, with ``index``, that one while it
        is among the last few (else None)."""
        with self._lock:
            if index is None:
                return self._frame
            return next((f for f in self._recent if f.index == index), None)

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


class LayerPairs:
    """The camera's frames and their layers, paired by stamp in whichever order they come
    (not thread-safe: one subscriber thread feeds it).

    ``add_image`` and ``add_layer`` return the pair completed, as ``(stamp, jpeg, layer,
    fill, layer_received)``, or None; each side keeps its last ``keep`` unpaired items.
    """

    def __init__(self, keep: int = 30):
        self.keep = keep
        self._images: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self._layers: collections.OrderedDict[int, tuple] = collections.OrderedDict()

    @staticmethod
    def _bounded(items: collections.OrderedDict, keep: int) -> None:
        while len(items) > keep:
            items.popitem(last=False)

    def add_image(self, stamp_ns: int, jpeg: bytes):
        if stamp_ns in self._layers:
            layer, fill, received = self._layers.pop(stamp_ns)
            return stamp_ns, jpeg, layer, fill, received
        self._images[stamp_ns] = jpeg
        self._bounded(self._images, self.keep)
        return None

    def add_layer(self, stamp_ns: int, layer: dict, fill: bytes, received: float):
        if stamp_ns in self._images:
            jpeg = self._images.pop(stamp_ns)
            for older in [s for s in self._images if s < stamp_ns]:
                del self._images[older]         # never shown now: a newer frame is
            return stamp_ns, jpeg, layer, fill, received
        self._layers[stamp_ns] = (layer, fill, received)
        self._bounded(self._layers, self.keep)
        return None
