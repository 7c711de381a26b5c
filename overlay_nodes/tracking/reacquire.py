"""Finding the cue again after it was lost: a relocation of the whole cue region, and a
point-by-point search for a restart.

Convention: pixels ``(u, v)``; ``H`` maps the key frame into the current frame; images
are grey ``(H, W)`` uint8, high-passed as :class:`.tracker.KeypointTracker` prepares them.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from .tracker import TrackerSettings

__all__ = ['roi', 'best_match', 'relocate', 'search_points', 'match_point', 'CueDetector']


def roi(points: np.ndarray, margin: int, shape) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the box around ``points`` (N, 2) grown by ``margin``, clipped
    to an image of ``shape`` ``(h, w)``; never empty: points predicted off the image give
    the strip at its nearest edge, and without a finite point the box is the image."""
    h, w = shape
    points = np.asarray(points, np.float64).reshape(-1, 2)
    points = points[np.all(np.isfinite(points), axis=1)]
    if not len(points):
        return 0, 0, int(w), int(h)
    x0, y0 = np.clip(np.floor(points.min(0)) - margin, 0, [w - 1, h - 1]).astype(int)
    x1, y1 = np.clip(np.ceil(points.max(0)) + margin + 1, 0, [w, h]).astype(int)
    return int(x0), int(y0), int(max(x1, x0 + 1)), int(max(y1, y0 + 1))


class CueDetector:
    """The cue's region found anywhere in a frame, with no prior: ORB key points of the
    key frame's cue region matched against the whole frame (Lowe's ratio test), and a
    RANSAC homography over the matches. A translation search (:func:`relocate`) fails
    once the view has turned or zoomed since the cue was last seen; descriptors do not.

    Args:
        key_gray: the key frame, prepared (high-passed) as the frames will be.
        key_cue: (N, 2) the cue's points on it.
        margin_px: how far around the cue's points its region reaches.
    """

    FEATURES_KEY, FEATURES_FRAME = 500, 1500
    RATIO = 0.8             # Lowe's ratio test
    RANSAC_PX = 3.0
    MIN_INLIERS = 10

    def __init__(self, key_gray: np.ndarray, key_cue: np.ndarray, margin_px: int):
        self._orb_key = cv2.ORB_create(self.FEATURES_KEY)
        self._orb = cv2.ORB_create(self.FEATURES_FRAME)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        x0, y0, x1, y1 = roi(key_cue, margin_px, key_gray.shape)
        mask = np.zeros(key_gray.shape, np.uint8)
        mask[y0:y1, x0:x1] = 255
        keys, self._descriptors = self._orb_key.detectAndCompute(key_gray, mask)
        self._points = np.float32([k.pt for k in keys]).reshape(-1, 2)

    def find(self, frame: np.ndarray) -> np.ndarray | None:
        """The homography from the key frame into ``frame`` (prepared), or None."""
        if self._descriptors is None or len(self._points) < self.MIN_INLIERS:
            return None
        keys, descriptors = self._orb.detectAndCompute(frame, None)
        if descriptors is None or len(keys) < self.MIN_INLIERS:
            return None
        pairs = self._matcher.knnMatch(self._descriptors, descriptors, k=2)
        good = [m for m, *rest in pairs if rest and m.distance < self.RATIO * rest[0].distance]
        if len(good) < self.MIN_INLIERS:
            return None
        src = self._points[[m.queryIdx for m in good]]
        dst = np.float32([keys[m.trainIdx].pt for m in good])
        H, inliers = cv2.findHomography(src, dst, cv2.RANSAC, self.RANSAC_PX)
        if H is None or inliers is None or int(inliers.sum()) < self.MIN_INLIERS or \
                not np.all(np.isfinite(H)):
            return None
        return H


def best_match(image, key, H, q, half, radius, scales, centre=None):
    """The best correlation of the key-frame patch around the prediction ``q`` (warped by
    ``H`` into ``image``, scaled about ``q`` by each of ``scales``) within ``radius`` of
    ``centre`` (default ``q``): ((x, y) of the patch centre, scale, score), or None where
    the search window leaves the image."""
    h, w = image.shape
    c = np.round(q if centre is None else centre).astype(int)
    x0, y0 = c - radius - half
    x1, y1 = c + radius + half + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 <= 2 * half + 1 or y1 - y0 <= 2 * half + 1:
        return None
    best = None
    for k in scales:
        crop = np.array([[k, 0, half - k * q[0]], [0, k, half - k * q[1]], [0, 0, 1]])
        patch = cv2.warpPerspective(key, crop @ H, (2 * half + 1,) * 2)
        score = cv2.matchTemplate(image[y0:y1, x0:x1], patch, cv2.TM_CCOEFF_NORMED)
        _, value, _, (bx, by) = cv2.minMaxLoc(score)
        if best is None or value > best[2]:
            best = (x0 + bx + half, y0 + by + half), k, value
    return best


def relocate(key_gray: np.ndarray, key_cue: np.ndarray, raw: np.ndarray, H: np.ndarray,
             settings: TrackerSettings, prepare) -> np.ndarray:
    """``H`` corrected by the image shift that best aligns the warped key-frame cue
    region with the (unprepared) frame ``raw``, by correlation at half resolution.

    ``key_cue`` holds the cue's points on the (prepared) key frame ``key_gray``;
    ``prepare`` high-passes a crop of ``raw`` as the key frame was."""
    s = settings
    pred = cv2.perspectiveTransform(key_cue.reshape(-1, 1, 2), H).reshape(-1, 2)
    x0, y0, x1, y1 = roi(pred, s.support_margin_px, raw.shape)
    r = s.relocate_px
    sx0, sy0, sx1, sy1 = roi(np.array([[x0, y0], [x1 - 1, y1 - 1]], float), r, raw.shape)
    if x1 - x0 < 16 or y1 - y0 < 16 or sx1 - sx0 <= x1 - x0 or sy1 - sy0 <= y1 - y0:
        return H
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    template = cv2.warpPerspective(key_gray, shift @ H, (x1 - x0, y1 - y0))
    search = prepare(raw[sy0:sy1, sx0:sx1])
    t_small, s_small = cv2.pyrDown(template), cv2.pyrDown(search)
    if t_small.shape[0] > s_small.shape[0] or t_small.shape[1] > s_small.shape[1]:
        return H
    score = cv2.matchTemplate(s_small, t_small, cv2.TM_CCOEFF_NORMED)
    _, best, _, (bx, by) = cv2.minMaxLoc(score)
    if best < s.relocate_ncc:
        return H
    dx, dy = sx0 + 2 * bx - x0, sy0 + 2 * by - y0
    return np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1]], np.float64) @ H


def search_points(key_gray: np.ndarray, key_points: np.ndarray, frame: np.ndarray,
                  H: np.ndarray, settings: TrackerSettings) -> np.ndarray:
    """``H`` re-estimated from each key point found on its own: the point's key-frame
    patch, warped by ``H`` and tried at a few scales, is searched by correlation within
    ``resume_radius_px`` of its prediction, and a RANSAC homography is fitted to the
    matches (``frame``: the prepared frame, as the key frame). Copes with the zoom of a
    long gap and with an instrument over part of the cue. The search runs at half
    resolution and is then refined at full resolution around the best match
    (:func:`match_point`), so that a restarted tracker is back quickly."""
    s = settings
    pred = cv2.perspectiveTransform(key_points.reshape(-1, 1, 2), H).reshape(-1, 2)
    # The homography between the half-resolution images, whose pixel 2i is pixel i.
    H_small = np.diag([0.5, 0.5, 1.0]) @ H @ np.diag([2.0, 2.0, 1.0])
    levels = ((frame, key_gray, H),
              (cv2.pyrDown(frame), cv2.pyrDown(key_gray), H_small))
    src, dst = [], []
    for p, q in zip(key_points, pred):
        where = match_point(levels, q, s)
        if where is not None:
            src.append(p)
            dst.append(where)
    if len(src) < 6:
        return H
    found, inliers = cv2.findHomography(np.float64(src), np.float64(dst), cv2.RANSAC,
                                        s.max_residual_px / 2)
    if found is None or inliers is None or int(inliers.sum()) < 6:
        return H
    return found


def match_point(levels, q: np.ndarray, settings: TrackerSettings):
    """Where the key-frame patch predicted at ``q`` lies in the frame, or None.

    ``levels`` holds (frame, key frame, homography between them) at full and at half
    resolution. At half resolution the patch is tried at three scales (a zoom since
    the pose was kept) within ``resume_radius_px`` of ``q``; at full resolution the
    best scale is matched within two pixels of that match, and must correlate by
    ``resume_ncc``."""
    s = settings
    (frame, key, H), (small, key_small, H_small) = levels
    half = s.patch_px // 2
    coarse = best_match(small, key_small, H_small, q / 2, max(half // 2, 2),
                         s.resume_radius_px // 2, (0.8, 1.0, 1.25))
    if coarse is None:
        return None
    (cx, cy), k, _ = coarse
    fine = best_match(frame, key, H, q, half, 2, (k,), centre=(2 * cx, 2 * cy))
    if fine is None or fine[2] < s.resume_ncc:
        return None
    return fine[0]
