"""Key-point tracking of the registration cue through the endoscope video.

Two stages per frame. (1) Pyramidal Lucas-Kanade from the previous frame, with a
forward-backward check, gives estimates; a RANSAC homography from the key frame through
the good estimates predicts every point and rejects those dragged off by an instrument.
(2) The key frame is warped by that homography into the current view and each point is
refined by Lucas-Kanade from the warped key frame: positions stay anchored to the key
frame's texture, so frame-to-frame drift does not accumulate, and a lost point is found
again once its texture reappears near its prediction (checked by forward-backward error and
normalised cross-correlation with the warped key-frame patch).

Convention: points are (N, 2) float pixels ``(u, v)``; images are (H, W) uint8 grey.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import TrackingError

__all__ = ['PointStatus', 'TrackerSettings', 'TrackResult', 'KeypointTracker', 'draw_cue_mask']


class PointStatus(enum.IntEnum):
    """Per-point state, the values of ``overlay_msgs/Keypoint2D.status``."""

    TRACKED = 0
    RECOVERED = 1
    LOST = 2


@dataclass(frozen=True)
class TrackerSettings:
    """Tracking options (defaults tuned on the synthetic surgeries)."""

    win_size: int = 21              # LK window, pixels
    max_level: int = 3              # pyramid levels above the base
    fb_threshold_px: float = 0.8    # forward-backward error above which a point is lost
    max_residual_px: float = 8.0    # distance from the homography prediction
    min_ncc: float = 0.75           # correlation with the warped key-frame patch
    recover_radius_px: float = 10.0  # how far from its prediction a lost point may be found
    patch_px: int = 21              # side of the correlation patch
    roi_margin_px: int = 96         # image margin kept around the points for LK
    highpass_sigma_px: float = 3.0  # remove shading finer than this before LK (0: off)

    def __post_init__(self):
        if self.win_size < 5 or self.win_size % 2 == 0:
            raise TrackingError(f'win_size must be odd and >= 5, got {self.win_size}')
        if not 0 <= self.max_level <= 8:
            raise TrackingError(f'max_level must be in 0..8, got {self.max_level}')
        for name in ('fb_threshold_px', 'max_residual_px', 'recover_radius_px'):
            if not getattr(self, name) > 0:
                raise TrackingError(f'{name} must be positive')
        if not -1 <= self.min_ncc <= 1:
            raise TrackingError('min_ncc must be in -1..1')


@dataclass(frozen=True)
class TrackResult:
    """Where the points are in one frame."""

    points: np.ndarray       # (N, 2); for lost points, the homography prediction
    status: np.ndarray       # (N,) PointStatus values
    confidence: np.ndarray   # (N,) 0..1, 0 for lost points

    @property
    def visible(self) -> np.ndarray:
        return self.status != PointStatus.LOST


def _roi(points: np.ndarray, margin: int, shape) -> tuple[int, int, int, int]:
    h, w = shape
    x0, y0 = np.maximum(np.floor(points.min(0)).astype(int) - margin, 0)
    x1, y1 = np.minimum(np.ceil(points.max(0)).astype(int) + margin + 1, [w, h])
    return int(x0), int(y0), int(max(x1, x0 + 1)), int(max(y1, y0 + 1))


class KeypointTracker:
    """Tracks a fixed set of key points initialised on a key frame."""

    def __init__(self, settings: TrackerSettings = TrackerSettings()):
        self.settings = settings
        s = settings
        self._lk = dict(winSize=(s.win_size, s.win_size), maxLevel=s.max_level,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        self.reset()

    def warm_up(self) -> None:
        """Run every OpenCV path once on a dummy image, so that the first real frames are
        not slowed by lazy initialisation; leaves the tracker reset."""
        rng = np.random.default_rng(0)
        img = cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 2)
        pts = np.array([[100, 100], [200, 100], [200, 160], [100, 160], [150, 130]], float)
        self.initialise(img, pts)
        self.track(np.roll(img, 1, axis=1))
        self.reset()

    def reset(self) -> None:
        """Forget the key frame."""
        self._key_gray = self._key_points = None
        self._prev_gray = self._prev_points = self._prev_visible = None

    @property
    def initialised(self) -> bool:
        return self._key_gray is not None

    def initialise(self, gray: np.ndarray, points: np.ndarray) -> TrackResult:
        """Start tracking ``points`` (N, 2) drawn on the key frame ``gray``."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        _check_gray(gray)
        if len(points) == 0 or not np.all(np.isfinite(points)):
            raise TrackingError('key points must be a non-empty list of finite (u, v)')
        h, w = gray.shape
        if np.any((points < 0) | (points > [w - 1, h - 1])):
            raise TrackingError(f'key points lie outside the {w}x{h} key frame')
        gray = self._prepare(gray)
        self._key_gray, self._key_points = gray, points.copy()
        self._prev_gray, self._prev_points = gray, points.copy()
        self._prev_visible = np.ones(len(points), bool)
        return TrackResult(points.copy(), np.full(len(points), PointStatus.TRACKED, np.uint8),
                           np.ones(len(points)))

    def track(self, gray: np.ndarray) -> TrackResult:
        """Follow the points into the next frame ``gray``."""
        if not self.initialised:
            raise TrackingError('tracker is not initialised (no key frame yet)')
        _check_gray(gray)
        if gray.shape != self._key_gray.shape:
            raise TrackingError(f'frame size {gray.shape[::-1]} differs from the key frame '
                                f'{self._key_gray.shape[::-1]}')
        s = self.settings
        gray = self._prepare(gray)
        n = len(self._key_points)
        estimate = self._prev_points.copy()
        good = np.zeros(n, bool)
        idx = np.flatnonzero(self._prev_visible)
        if idx.size:
            roi = _roi(self._prev_points[idx], s.roi_margin_px, gray.shape)
            new, err = self._flow(self._prev_gray, gray, self._prev_points[idx], None, roi)
            ok = err < s.fb_threshold_px
            estimate[idx[ok]] = new[ok]
            good[idx[ok]] = True

        H = self._homography(estimate, good)
        status = np.full(n, PointStatus.LOST, np.uint8)
        confidence = np.zeros(n)
        if H is None:
            points = estimate
        else:
            pred = cv2.perspectiveTransform(self._key_points.reshape(-1, 1, 2), H).reshape(-1, 2)
            good &= np.linalg.norm(estimate - pred, axis=1) <= s.max_residual_px
            guess = np.where(good[:, None], estimate, pred)
            points, fb, ncc = self._anchor(gray, H, pred, guess)
            accept = (fb < s.fb_threshold_px) & (ncc >= s.min_ncc)
            accept &= good | (np.linalg.norm(points - pred, axis=1) <= s.recover_radius_px)
            points = np.where(accept[:, None], points, pred)
            status[accept] = np.where(self._prev_visible[accept], PointStatus.TRACKED,
                                      PointStatus.RECOVERED)
            confidence[accept] = np.clip((ncc[accept] - s.min_ncc) / (1 - s.min_ncc), 0, 1) * \
                np.clip(1 - fb[accept] / s.fb_threshold_px, 0, 1) * 0.5 + 0.5
        self._prev_gray, self._prev_points = gray, points.copy()
        self._prev_visible = status != PointStatus.LOST
        return TrackResult(points, status, confidence)

    def _prepare(self, gray: np.ndarray) -> np.ndarray:
        """High-pass the frame: the headlight's shading moves with the camera, not with the
        tissue, and biases Lucas-Kanade; the texture that remains moves with the tissue."""
        sigma = self.settings.highpass_sigma_px
        if sigma <= 0:
            return gray.copy()
        blur = cv2.GaussianBlur(gray, (0, 0), sigma)
        return cv2.addWeighted(gray, 2.0, blur, -2.0, 128.0)

    def _flow(self, prev, cur, pts, guess, roi):
        """LK ``prev`` -> ``cur`` inside ``roi`` with a backward check; (new, fb_error)."""
        x0, y0, x1, y1 = roi
        off = np.array([x0, y0], np.float32)
        a, b = prev[y0:y1, x0:x1], cur[y0:y1, x0:x1]
        p0 = (pts - off).astype(np.float32).reshape(-1, 1, 2)
        lk = dict(self._lk)
        if guess is not None:
            p1 = (guess - off).astype(np.float32).reshape(-1, 1, 2)
            lk['flags'] = cv2.OPTFLOW_USE_INITIAL_FLOW
        else:
            p1 = None
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, p1, **lk)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, p0.copy(),
                                               **dict(lk, flags=cv2.OPTFLOW_USE_INITIAL_FLOW))
        err = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
        err[(st1.ravel() == 0) | (st2.ravel() == 0)] = np.inf
        new = p1.reshape(-1, 2).astype(np.float64) + off
        inside = np.all((new >= [x0, y0]) & (new <= [x1 - 1, y1 - 1]), axis=1)
        err[~inside] = np.inf
        return new, err

    def _homography(self, estimate, good):
        """Key frame -> this frame from the good estimates (a shift when fewer than 4)."""
        if good.sum() >= 4:
            H, _ = cv2.findHomography(self._key_points[good], estimate[good], cv2.RANSAC,
                                      self.settings.max_residual_px)
            if H is not None and np.all(np.isfinite(H)):
                return H
        if good.sum() == 0:
            return None
        shift = np.median(estimate[good] - self._key_points[good], axis=0)
        return np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1]], np.float64)

    def _anchor(self, gray, H, pred, guess):
        """Refine from the key frame warped into this view; (points, fb error, ncc)."""
        s = self.settings
        n = len(pred)
        fb, ncc = np.full(n, np.inf), np.full(n, -1.0)
        h, w = gray.shape
        inside = np.all((pred >= 0) & (pred <= [w - 1, h - 1]), axis=1)
        points = guess.copy()
        if not inside.any():
            return points, fb, ncc
        x0, y0, x1, y1 = _roi(np.vstack([pred[inside], guess[inside]]), s.roi_margin_px,
                              gray.shape)
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
        warped = cv2.warpPerspective(self._key_gray, shift @ H, (x1 - x0, y1 - y0),
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        canvas = gray.copy()
        canvas[y0:y1, x0:x1] = warped
        idx = np.flatnonzero(inside)
        new, err = self._flow(canvas, gray, pred[idx], guess[idx], (x0, y0, x1, y1))
        points[idx], fb[idx] = new, err
        half = s.patch_px // 2
        for j, i in enumerate(idx):
            a = _patch(canvas, pred[i], half)
            b = _patch(gray, new[j], half)
            if a is not None and b is not None:
                ncc[i] = float(cv2.matchTemplate(b, a, cv2.TM_CCOEFF_NORMED)[0, 0])
        return points, fb, ncc


def _patch(gray, center, half):
    """Sub-pixel patch of side ``2 * half + 1`` around ``center``, or None at the border."""
    h, w = gray.shape
    if not (half <= center[0] < w - half - 1 and half <= center[1] < h - half - 1):
        return None
    return cv2.getRectSubPix(gray, (2 * half + 1, 2 * half + 1),
                             (float(center[0]), float(center[1])))


def _check_gray(gray) -> None:
    if not isinstance(gray, np.ndarray) or gray.ndim != 2 or gray.dtype != np.uint8:
        raise TrackingError('frames must be (H, W) uint8 grey images')


def draw_cue_mask(shape: tuple[int, int], cues, points: np.ndarray) -> np.ndarray:
    """The cue mask: for each cue, the polyline through its points drawn ``width_px`` wide.

    Args:
        shape: (H, W) of the mask.
        cues: sequence of objects with ``points_px`` (for the count), ``closed``, ``width_px``.
        points: (N, 2) current positions of all cues' points, in cue order.

    Returns:
        (H, W) uint8 mask, 255 on the cue.
    """
    mask = np.zeros(shape, np.uint8)
    start = 0
    for cue in cues:
        n = len(cue.points_px)
        pts = np.asarray(points[start:start + n])
        start += n
        if not np.all(np.isfinite(pts)):
            continue
        shift = 4   # sub-pixel drawing with 4 fractional bits
        poly = np.round(pts * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(mask, [poly], bool(cue.closed), 255,
                      max(1, int(round(cue.width_px))), cv2.LINE_AA, shift)
    return mask
