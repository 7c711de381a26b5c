"""Pairs each image with the registration result of the same stamp, in stamp order.

An image whose result never comes (the stage skipped it, or failed to answer in time) is
released without one after a timeout, so every frame still reaches the display, marked.
A stamp more than ``jump_back_s`` older than the newest released one is a jump back in time
(a looped replay, a restarted source): the matcher starts afresh, as tf does.

``DisplayQueue`` holds what the matcher released and decides what a display that may fall
behind draws: nothing older than a bound, latest frame wins.
"""
from __future__ import annotations

from collections import OrderedDict, deque
from typing import Any, Callable

import numpy as np

__all__ = ['DisplayQueue', 'StampMatcher', 'AUTO_MAX_AGE_S']

# The automatic bound waits for a slow result only as long as the frame, once drawn, is at
# most this old: the longest a surgeon should look at a frame behind the scope's motion
# before it is dropped instead. (Its drawing counts: a composited frame's decoding, drawing
# and encoding are part of what the surgeon waits for.)
AUTO_MAX_AGE_S = 0.1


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
        self._arrivals: OrderedDict[int, float] = OrderedDict()   # recent images' times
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
        self._arrivals[stamp] = now
        while len(self._arrivals) > 4 * self.max_pending:
            self._arrivals.popitem(last=False)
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

    def expire(self, now: float,
               timeout_s: float | None = None) -> list[tuple[int, Any, Any]]:
        """Release images that waited longer than ``timeout_s`` (the matcher's own when
        None) without a result."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        out = []
        while self._images:
            s, (img, t) = next(iter(self._images.items()))
            if now - t < timeout_s:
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

    def arrival(self, stamp: int) -> float | None:
        """When a recent image of ``stamp`` was added (pending or released), else None."""
        return self._arrivals.get(stamp)

    @property
    def pending(self) -> int:
        return len(self._images)


class DisplayQueue:
    """Frames ready to draw, for a display that may be slower than its stream: what it
    draws is never older than :attr:`max_age_s` from the frame's arrival, latest frame wins.

    ``take`` gives the frame to draw now and drops what the display must not show, always
    for a newer frame:
    - late: a frame older than the bound, or an older frame that cannot be drawn before
      the newest one without making that one late;
    - superseded: a frame without a pose while a newer posed one is ready, or a frame
      that got no result at all while poses are flowing (drawn, it would flash "not
      registered" between posed frames; after ``no_result_hold_s`` without a posed frame
      drawn, such frames are shown, marked).
    A display that keeps up never drops: each frame is taken before the next is ready.

    The bound is ``max_age_s``, or, when that is 0, the drawing's own time plus a wait for
    the result: two input frame periods, or, where results come later than that, their
    median delay plus one period, as long as a frame drawn at the bound is done within
    :data:`AUTO_MAX_AGE_S` of its arrival (never less than the two periods: at 20 fps and
    below, or with a long drawing, a frame may be older when done); all measured
    (:meth:`saw_image`, :meth:`drawn`, :meth:`saw_result`). At 60 fps a frame may wait for
    one newer than it, and a pipeline whose results take longer than two periods still
    gets them shown, yet a stage that falls far behind cannot drag the display with it.
    :meth:`result_wait_s` is how long a frame can wait for its result and still be drawn
    in time.

    Times are monotonic seconds, passed in.
    """

    def __init__(self, max_age_s: float, no_result_hold_s: float,
                 has_pose: Callable[[Any], bool], has_result: Callable[[Any], bool]):
        self.max_age_s = max_age_s
        self.no_result_hold_s = no_result_hold_s
        self.has_pose = has_pose
        self.has_result = has_result
        self._items: deque[tuple[float, Any]] = deque()   # (arrival, item), oldest first
        self._period_s: float | None = None     # smoothed interval between input frames
        self._draw_s: float | None = None       # smoothed drawing time
        self._last_image: float | None = None
        self._result_delays: deque[float] = deque(maxlen=30)   # arrival to result, s
        self._last_posed: float = -np.inf       # when a posed frame was last drawn
        self._newest_arrival: float = -np.inf   # when the newest frame arrived

    def __len__(self) -> int:
        return len(self._items)

    @property
    def bound_s(self) -> float:
        """The oldest a frame may be when its drawing starts."""
        if self.max_age_s > 0:
            return self.max_age_s
        period = self._period_s if self._period_s is not None else 1 / 30
        draw = max(0.0, self._draw_s) if self._draw_s is not None else period
        wait = 2 * period
        if self._result_delays:
            wait = max(wait, min(AUTO_MAX_AGE_S - 2 * draw,
                                 float(np.median(self._result_delays)) + period))
        return wait + draw

    def result_wait_s(self) -> float:
        """How long a frame may wait for its result and still be drawn within the bound."""
        return max(0.005, self.bound_s - (self._draw_s or 0.0))

    def saw_image(self, stamp_s: float, arrived: float) -> None:
        """An input frame of this stamp arrived at ``arrived`` (for the automatic bound's
        frame period: from the stamps, which a burst of late deliveries does not shorten;
        and to tell the newest frame, which is never dropped)."""
        self._newest_arrival = max(self._newest_arrival, arrived)
        if self._last_image is not None and 0 < stamp_s - self._last_image < 1.0:
            self._period_s = _smoothed(self._period_s, stamp_s - self._last_image)
        self._last_image = stamp_s

    def saw_result(self, delay_s: float) -> None:
        """A frame's result came ``delay_s`` after the frame arrived (whether or not the
        frame was still waiting for it)."""
        self._result_delays.append(delay_s)

    def drawn(self, seconds: float, posed: bool, now: float) -> None:
        """A frame was drawn in ``seconds`` (for the automatic bound), with a pose or not."""
        self._draw_s = _smoothed(self._draw_s, seconds)
        if posed:
            self._last_posed = now

    def put(self, item: Any, arrived: float) -> None:
        """A frame released for drawing, with the time its image arrived."""
        self._items.append((arrived, item))

    def take(self, now: float) -> tuple[Any, int, int]:
        """``(item or None, dropped late, dropped superseded)``. A frame is dropped only
        for a newer one: the newest frame that arrived is drawn however old it is (a
        stalled or ended stream shows its last frame), and, without a result while poses
        flow, it is held until a newer frame comes or ``no_result_hold_s`` passes."""
        late = superseded = 0
        bound = self.bound_s
        newest = self._newest_arrival
        while self._items and now - self._items[0][0] > bound and self._items[0][0] < newest:
            self._items.popleft()
            late += 1
        posed = [k for k, (_, item) in enumerate(self._items) if self.has_pose(item)]
        flowing = now - self._last_posed < self.no_result_hold_s
        if posed:           # unposed frames before the newest posed one
            kept = deque()
            for k, (t, item) in enumerate(self._items):
                if k >= posed[-1] or self.has_pose(item):
                    kept.append((t, item))
        else:               # no pose anywhere: frames without a result, while poses flow
            kept = deque((t, item) for t, item in self._items
                         if self.has_result(item) or not flowing or t >= newest)
        superseded = len(self._items) - len(kept)
        # Latest frame wins: an older frame is drawn only if the newest still makes its
        # bound after it.
        draw = self._draw_s or 0.0
        while len(kept) > 1 and now + draw * len(kept) - kept[-1][0] > bound:
            kept.popleft()
            late += 1
        self._items = kept
        if not kept:
            return None, late, superseded
        t, item = kept[0]
        if not self.has_result(item) and flowing and now - t < self.no_result_hold_s:
            return None, late, superseded       # the newest, held for a newer one
        self._items.popleft()
        return item, late, superseded


def _smoothed(previous: float | None, value: float, weight: float = 0.1) -> float:
    return value if previous is None else (1 - weight) * previous + weight * value
