"""The frame size the trackers work at.

Every window, radius and threshold of the trackers is in pixels, and their defaults were
chosen on frames of one height: the same organ filmed with twice the pixels moves twice
as many pixels a frame, shows its texture twice as large and costs four times the work.
A frame taller than the working height is tracked resized to that height (``INTER_AREA``,
as an image pyramid averages), with the camera resized alike, and what the trackers give
is scaled back to the frame's pixels; a frame no taller is tracked as it is.

Convention: pixels ``(u, v)`` with integer coordinates at pixel centres; a frame pixel
``u`` lies at ``(u + 0.5) * fx - 0.5`` in the working frame (``fx``: working width over
frame width), as ``cv2.resize`` maps them.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import TrackingError
from ..geometry import CameraModel
from .reacquire import roi
from .tracker import TrackerSettings, _ncc, highpass

__all__ = ['WorkScale', 'FrameRefiner']


@dataclass(frozen=True)
class WorkScale:
    """A frame size and the working size it is tracked at."""

    frame_shape: tuple[int, int]   # (height, width) of the frames
    work_shape: tuple[int, int]    # (height, width) they are tracked at

    @staticmethod
    def for_frame(shape: tuple[int, ...], work_height_px: int) -> 'WorkScale':
        """Frames of ``shape`` tracked at ``work_height_px`` rows at most (0: as they
        are)."""
        h, w = int(shape[0]), int(shape[1])
        if work_height_px <= 0 or h <= work_height_px:
            return WorkScale((h, w), (h, w))
        return WorkScale((h, w), (int(work_height_px), max(1, round(w * work_height_px / h))))

    @property
    def resizes(self) -> bool:
        return self.work_shape != self.frame_shape

    @property
    def _factors(self) -> np.ndarray:
        return np.array([self.work_shape[1] / self.frame_shape[1],
                         self.work_shape[0] / self.frame_shape[0]])

    def frame(self, gray: np.ndarray) -> np.ndarray:
        """``gray`` (a frame) at the working size.

        Raises:
            TrackingError: ``gray`` is not of the frame size.
        """
        if tuple(gray.shape[:2]) != self.frame_shape:
            h, w = self.frame_shape
            raise TrackingError(f'the frame is {gray.shape[1]}x{gray.shape[0]}, the frames '
                                f'tracked so far {w}x{h}: the video changed size')
        if not self.resizes:
            return gray
        return cv2.resize(gray, self.work_shape[::-1], interpolation=cv2.INTER_AREA)

    def to_work(self, pixels: np.ndarray) -> np.ndarray:
        """Frame pixels (N, 2) as working pixels."""
        pixels = np.asarray(pixels, np.float64)
        return pixels if not self.resizes else (pixels + 0.5) * self._factors - 0.5

    def to_frame(self, pixels: np.ndarray) -> np.ndarray:
        """Working pixels (N, 2) as frame pixels."""
        pixels = np.asarray(pixels, np.float64)
        return pixels if not self.resizes else (pixels + 0.5) / self._factors - 0.5

    def to_work_matrix(self) -> np.ndarray:
        """:meth:`to_work` as a 3x3 matrix on homogeneous pixels."""
        fx, fy = self._factors
        return np.array([[fx, 0, 0.5 * fx - 0.5], [0, fy, 0.5 * fy - 0.5], [0, 0, 1]])

    def camera(self, camera: CameraModel) -> CameraModel:
        """``camera`` (of the frames) for the working frames."""
        if not self.resizes:
            return camera
        return CameraModel(self.to_work_matrix() @ camera.K, camera.dist,
                           self.work_shape[1], self.work_shape[0])


class FrameRefiner:
    """The cue's points, tracked at the working size, refined in the frame itself.

    Tracking at the working size is what makes the trackers' pixel sizes hold at any frame
    size, but it places each point only as finely as a working pixel: on a frame twice
    the working height, half as finely as the frame allows, and the pose takes that
    error. So each point the cue tracker confirmed is refined once more in the frame, by
    Lucas-Kanade from the key frame warped by the cue tracker's homography (its windows
    and high-pass at their sizes in frame pixels: a local refinement, not a search), and
    moved only when it stays within a working pixel of where it was confirmed and
    correlates with the key frame as a relocated point must (``relocate_ncc``): the
    frame's finer texture and its JPEG noise correlate less than the working frame's. A
    point the key frame no longer matches (a view turned far, confirmed by a recent view)
    keeps its working position.

    Args:
        work: the frames' and the working size.
        key: the key frame (grey, as it came).
        points: its cue points (N, 2), frame pixels.
        settings: the cue tracker's options.
    """

    def __init__(self, work: WorkScale, key: np.ndarray, points: np.ndarray,
                 settings: TrackerSettings):
        self.work, self.settings = work, settings
        self.reach = work.frame_shape[0] / work.work_shape[0]    # a working pixel
        self.key = highpass(key, settings.highpass_px) if settings.highpass_px > 1 else key
        self.points = np.asarray(points, np.float64).reshape(-1, 2)
        self._lk = dict(winSize=(settings.win_size,) * 2, maxLevel=0,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)

    def refine(self, frame: np.ndarray, points: np.ndarray, visible: np.ndarray,
               H_work: np.ndarray) -> np.ndarray:
        """``points`` (N, 2, frame pixels; ``visible`` (N,) those confirmed) refined in
        ``frame`` (grey, as it came); ``H_work``: the key frame into this frame in working
        pixels (the cue tracker's, from the cue and the texture around it)."""
        out = np.array(points, np.float64)
        idx = np.flatnonzero(visible)
        if not self.work.resizes or len(idx) < 4:     # fewer: the homography is older
            return out
        A = self.work.to_work_matrix()
        H = np.linalg.inv(A) @ H_work @ A
        s = self.settings
        margin = s.win_size + s.patch_px + int(np.ceil(self.reach))
        x0, y0, x1, y1 = roi(out[idx], margin, frame.shape[:2])
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
        warped = cv2.warpPerspective(self.key, shift @ H, (x1 - x0, y1 - y0),
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        crop = frame[y0:y1, x0:x1]
        crop = highpass(crop, s.highpass_px) if s.highpass_px > 1 else crop
        start = cv2.perspectiveTransform(self.points[idx].reshape(-1, 1, 2), shift @ H)
        guess = (out[idx] - [x0, y0]).astype(np.float32).reshape(-1, 1, 2)
        new, st, _ = cv2.calcOpticalFlowPyrLK(warped, crop, start.astype(np.float32),
                                              guess.copy(), **self._lk)
        new = new.reshape(-1, 2).astype(np.float64)
        good = (st.ravel() == 1) & (np.linalg.norm(new - guess.reshape(-1, 2), axis=1)
                                    <= self.reach)
        good &= _ncc(warped, start.reshape(-1, 2), crop, new, s.patch_px // 2) >= \
            s.relocate_ncc
        out[idx[good]] = new[good] + [x0, y0]
        return out
