"""Pairs each image with the registration result of the same stamp, in stamp order.

An image whose result never comes (the stage skipped it, or failed to answer in time) is
released without one after a timeout, so every frame still reaches the display, marked.
A stamp more than ``jump_back_s`` older than the newest released one is a jump back in time
(a looped replay, a restarted source): the matcher starts afresh, as tf does.

``DisplayQueue`` holds what the matcher released for a display that may fall behind.
"""
from __future__ import annotations

from collections import OrderedDict, deque
from typing import Any, Callable

__all__ = ['DisplayQueue', 'StampMatcher']


class StampMatcher:
    """Matches items by stamp (int nanoseconds); time is passed in (monotonic seconds)."""

    def __init__(self, *, timeout_s: float = 0.5, max_pending: int = 60,
                 jump_back_s: float = 1.0):
        self.timeout_s = timeout_s
        self.max_pending = max_pending
        self.jump_back_ns = int(jump_back_s * 1e9)
        self.jumps = 0        # how often time jumped back
        self.late_results = 0  # results that came after their image was released
        self._reset()

    def _reset(self) -> None:
        self._images: OrderedDict[int, tuple[Any, float]] = OrderedDict()
        self._results: dict[int, Any] = {}
        self._released = -1   # newest stamp released

    def _check_jump(self, stamp: int) -> None:
        if self._released >= 0 and stamp < self._released - self.jump_back_ns:
            self._reset()
            self.jumps += 1

    def add_image(self, stamp: int, image: Any, now: float) -> list[tuple[int, Any, Any]]:
        """Add an image; returns what is ready as ``(stamp, image, result or None)``."""
        self._check_jump(stamp)
        if stamp <= self._released:
            return []
        self._images[stamp] = (image, now)
        if stamp in self._results:
            return self._release_up_to(stamp)
        out = []
        while len(self._images) > self.max_pending:
            s, (img, _) = self._images.popitem(last=False)
            out.append((s, img, self._results.pop(s, None)))
            self._released = s
        return out

    def add_result(self, stamp: int, result: Any, now: float) -> list[tuple[int, Any, Any]]:
        """Add a result; returns what is ready."""
        self._check_jump(stamp)
        if stamp <= self._released:
            self.late_results += 1
            return []
        self._results[stamp] = result
        for s in [s for s in self._results if s < stamp - int(10e9)]:
            del self._results[s]   # results whose image never came
        if stamp in self._images:
            return self._release_up_to(stamp)
        return []

    def expire(self, now: float) -> list[tuple[int, Any, Any]]:
        """Release images that waited longer than the timeout, without a result."""
        out = []
        while self._images:
            s, (img, t) = next(iter(self._images.items()))
            if now - t < self.timeout_s:
                break
            self._images.popitem(last=False)
            out.append((s, img, self._results.pop(s, None)))
            self._released = s
        return out

    def _release_up_to(self, stamp: int) -> list[tuple[int, Any, Any]]:
        out = []
        while self._images:
            s = next(iter(self._images))
            if s > stamp:
                break
            img, _ = self._images.pop(s)
            out.append((s, img, self._results.pop(s, None)))
        self._released = stamp
        return out

    @property
    def pending(self) -> int:
        return len(self._images)


class DisplayQueue:
    """Frames ready to draw, oldest first, for a display slower than its stream at times.

    ``take`` gives the next frame to draw and drops what the display should skip:
    - late: the oldest frame waited more than ``max_lag_s`` and newer ones wait: every frame
      before the newest with a pose (or the newest, when none has one) is dropped, so the
      display jumps to the present instead of catching up frame by frame;
    - superseded: a frame without a pose while a newer one with a pose waits (upstream
      skipped it); drawn, it would flash "not registered" between posed frames.
    A display that keeps up never drops: each frame is taken before the next arrives.
    """

    def __init__(self, max_lag_s: float, has_pose: Callable[[Any], bool]):
        self.max_lag_s = max_lag_s
        self.has_pose = has_pose
        self._items: deque[tuple[float, Any]] = deque()

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: Any, now: float) -> None:
        self._items.append((now, item))

    def take(self, now: float) -> tuple[Any, int, int]:
        """``(item or None when empty, dropped late, dropped superseded)``."""
        late = 0
        if len(self._items) > 1 and now - self._items[0][0] > self.max_lag_s:
            posed = [k for k, (_, item) in enumerate(self._items) if self.has_pose(item)]
            late = posed[-1] if posed else len(self._items) - 1
            for _ in range(late):
                self._items.popleft()
        # Unposed frames before the oldest posed one (none when no frame has a pose).
        superseded = next((k for k, (_, item) in enumerate(self._items)
                           if self.has_pose(item)), 0)
        for _ in range(superseded):
            self._items.popleft()
        item = self._items.popleft()[1] if self._items else None
        return item, late, superseded
