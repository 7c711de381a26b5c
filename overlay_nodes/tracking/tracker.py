"""Key-point tracking of the registration cue through the endoscope video.

Two stages per frame. (1) Pyramidal Lucas-Kanade from the previous frame, with a
forward-backward check, gives estimates; a RANSAC homography from the key frame through
the good estimates predicts every point and rejects those dragged off by an instrument.
(2) The key frame is warped by that homography into the current view and each point is
refined by Lucas-Kanade from the warped key frame: positions stay anchored to the key
frame's texture, so frame-to-frame drift does not accumulate, and a lost point is found
again once its texture reappears near its prediction (checked by forward-backward error and
normalised cross-correlation with the warped key-frame patch).

The key frame's texture stops correlating once the view has turned far from it (the
perspective, the light and the specular highlights have changed): a few recent views of
the cue, kept while it was tracked, are the other templates. A point that the key frame
does not confirm may be confirmed by the newest view that holds it, warped into the frame
in the same way; the positions kept with a view are the tracked ones, so a point drifts
only by what each renewal adds, and not at all while the key frame confirms it.

Convention: points are (N, 2) float pixels ``(u, v)``; images are (H, W) uint8 grey.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import TrackingError
from .reacquire import CueDetector, relocate, roi, search_points

__all__ = ['PointStatus', 'TrackerSettings', 'TrackResult', 'KeypointTracker', 'draw_cue_mask',
           'homography_between']


class PointStatus(enum.IntEnum):
    """Per-point state, the values of ``overlay_msgs/Keypoint2D.status``."""

    TRACKED = 0
    RECOVERED = 1
    LOST = 2


@dataclass(frozen=True)
class TrackerSettings:
    """Tracking options (defaults tuned on the synthetic surgeries)."""

    win_size: int = 21              # LK window, pixels
    max_level: int = 2              # pyramid levels above the base
    fb_threshold_px: float = 0.8    # forward-backward error above which a point is lost
    max_residual_px: float = 8.0    # distance from the homography prediction
    min_ncc: float = 0.75           # correlation with the warped key-frame patch
    recover_radius_px: float = 16.0  # how far from its prediction a lost point may be found
    patch_px: int = 21              # side of the correlation patch
    roi_margin_px: int = 96         # margin around the points for frame-to-frame LK
    highpass_px: int = 9            # box size of the shading removed before LK (0: off)
    support_points: int = 40        # texture corners near the cue that steady the homography
    support_margin_px: int = 24     # how far outside the cue support corners may lie
    relocate_px: int = 120          # search radius when the cue is lost (frame gaps, occlusion)
    relocate_ncc: float = 0.5       # correlation needed to accept a relocation
    resume_radius_px: int = 80      # per-point search radius when resuming after a restart
    resume_ncc: float = 0.6         # correlation needed for a point found that way
    hint_px: float = 3.0            # a point this near the surface pose's prediction,
                                    # once shifted as the others, needs only relocate_ncc
    # Frames taller than this are tracked resized to this height (.work_scale), so that
    # the pixel sizes above and the tracker's time per frame stay bounded; 0: as they come.
    work_height_px: int = 720
    refine_in_frame: bool = True    # ... and the cue refined in the frame itself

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
        if self.support_points < 0 or self.support_margin_px < 0:
            raise TrackingError('support_points and support_margin_px must be >= 0')
        if self.work_height_px != 0 and self.work_height_px < 120:
            raise TrackingError(f'work_height_px must be 0 (off) or >= 120, got '
                                f'{self.work_height_px}')


@dataclass(frozen=True)
class TrackResult:
    """Where the points are in one frame."""

    points: np.ndarray       # (N, 2); for lost points, the homography prediction
    status: np.ndarray       # (N,) PointStatus values
    confidence: np.ndarray   # (N,) 0..1, 0 for lost points

    @property
    def visible(self) -> np.ndarray:
        return self.status != PointStatus.LOST


# A hinted refinement's common motion is measured from this many likely points at least.
HINT_AGREEING = 3
# Pyramid levels above the base in the anchored refinement (see KeypointTracker._anchor).
_ANCHOR_LEVELS = 2
# While a hinted cue does not lock on, its point-by-point search runs this often (frames):
# it costs several frames' tracking time.
SEARCH_EVERY = 15
# A template (the key frame, a recent view, a reference view) enlarged this many times or
# more into a frame is compared with it at the template's detail (at_detail); below, the
# frame prepared as usual correlated better on the synthetic surgeries.
DETAIL_FROM_SCALE = 1.5
# A recent view of the cue is kept at most this often (frames), from a frame where at
# least this share of the cue was confirmed, and so many are kept: each renewal can add a
# little drift, and a point lost in the newest view may still be held by an older one.
RECENT_EVERY = 10
RECENT_SHARE = 0.5
RECENT_VIEWS = 3
# While lost, the cue's region (CueDetector) and the surface features' bank
# (SurfaceTracker) are matched by descriptors on every this-many-th frame: a whole-frame
# detection costs more than a tracked frame.
REDETECT_EVERY = 3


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
        self._key_gray = self._key_points = self._last_H = None
        self._prev_gray = self._prev_points = self._prev_visible = None
        self._canvases = [np.empty((0, 0), np.uint8)] * 2   # see _prepare
        self._num_cue = 0
        self._resuming = False
        self._hinted_misses = 0    # frames the surface pose's prediction did not lock on
        self._detector: CueDetector | None = None
        self._lost_frames = 0      # frames in a row with the cue lost
        self._recent: list[_View] = []   # the cue's recent views, newest first
        self._since_recent = 0
        self._raw = None           # the frame being tracked, as it came
        # Key frame -> this frame for each cue point, where a pose predicts the frame (the
        # model's tangent plane at the point's 3D position), or None.
        self._local_H: np.ndarray | None = None

    @property
    def initialised(self) -> bool:
        return self._key_gray is not None

    @property
    def homography(self) -> np.ndarray | None:
        """Key frame -> frame: the newest homography that the texture confirmed."""
        return self._last_H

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
        self._num_cue = len(points)
        everything = np.vstack([points, self._support(gray, points)])
        self._key_gray, self._key_points = gray, everything
        self._prev_gray, self._prev_points = gray, everything.copy()
        self._prev_visible = np.ones(len(everything), bool)
        self._last_H = np.eye(3)
        self._detector = CueDetector(gray, points, 2 * self.settings.support_margin_px)
        self._lost_frames = 0
        self._recent, self._since_recent = [], 0
        return TrackResult(points.copy(), np.full(len(points), PointStatus.TRACKED, np.uint8),
                           np.ones(len(points)))

    def resume(self, key_gray: np.ndarray, points: np.ndarray, H: np.ndarray) -> None:
        """Start again from the key frame after the thread of frames was lost (a restart):
        ``H`` maps the key frame into the view expected next (e.g. from the last confident
        pose). Every point is lost until :meth:`track` finds the cue around that prediction
        by correlation with the warped key frame and refines it, as after an occlusion."""
        H = np.asarray(H, dtype=np.float64)
        if H.shape != (3, 3) or not np.all(np.isfinite(H)):
            raise TrackingError('the resume homography must be a finite 3x3 matrix')
        self.initialise(key_gray, points)
        self._last_H = H
        self._prev_points = cv2.perspectiveTransform(
            self._key_points.reshape(-1, 1, 2), H).reshape(-1, 2)
        self._prev_visible[:] = False
        self._resuming = True

    def track(self, gray: np.ndarray, hint_H: np.ndarray | None = None,
              motion_H: np.ndarray | None = None,
              local_H: np.ndarray | None = None) -> TrackResult:
        """Follow the points into the next frame ``gray``.

        ``hint_H``: where the key frame lies in this frame by other means (the pose of the
        surface features); used instead of searching when the cue itself was lost.
        ``motion_H``: the image motion predicted from the last frame to this one (the
        pose's constant velocity), where Lucas-Kanade starts from; without it, from the
        last positions. ``local_H`` (K, 3, 3): for each cue point, the key frame into this
        frame by the pose behind ``hint_H``, through the organ's tangent plane at that
        point; in every refinement against the key frame this frame, a cue point that the
        key frame so warped does not confirm is also refined against the key frame warped
        by its own, and the better correlated result kept (a curved organ seen from a
        turned view is warped unevenly: one homography of the whole cue predicts the
        texture poorly away from the cue's middle)."""
        if not self.initialised:
            raise TrackingError('tracker is not initialised (no key frame yet)')
        _check_gray(gray)
        if gray.shape != self._key_gray.shape:
            raise TrackingError(f'frame size {gray.shape[::-1]} differs from the key frame '
                                f'{self._key_gray.shape[::-1]}')
        self._local_H = _local_warps(local_H, self._num_cue)
        s = self.settings
        idx = np.flatnonzero(self._prev_visible)
        guess = _moved(self._prev_points[idx], motion_H) if idx.size else None
        # The searches start from the last positions and from where the motion takes them.
        raw, gray = gray, self._prepare(gray, around=self._prev_points if guess is None else
                                        np.vstack([self._prev_points, guess]))
        self._raw = raw
        n = len(self._key_points)
        estimate = self._prev_points.copy()
        good = np.zeros(n, bool)
        if idx.size:
            x0, y0, x1, y1 = roi(self._prev_points[idx] if guess is None else
                                 np.vstack([self._prev_points[idx], guess]),
                                 s.roi_margin_px, gray.shape)
            # Estimates only: the RANSAC homography and the anchored refinement check them,
            # so this pass skips its own backward check.
            new, err = self._flow(self._prev_gray[y0:y1, x0:x1], gray[y0:y1, x0:x1], (x0, y0),
                                  self._prev_points[idx], guess, backward=False)
            ok = err < s.fb_threshold_px
            estimate[idx[ok]] = new[ok]
            good[idx[ok]] = True

        H = self._homography(estimate, good)
        if hint_H is not None and (self._resuming or H is None or good.sum() < 4):
            H = hint_H
        elif self._resuming:
            H = self._search_points(raw, self._last_H)
        elif H is None or good.sum() < 4:
            # Lost, or a gap between frames too wide for Lucas-Kanade: find the cue again
            # around where it was last seen, by correlation with the warped key frame.
            H = self._relocate(raw, self._last_H if H is None else H)
        points, accept, fb, ncc = self._refine_all(gray, H, estimate, good,
                                                   hinted=H is hint_H)
        k = self._num_cue
        if hint_H is not None and H is not hint_H and not accept[:k].all():
            # A homography from the few points still tracked extrapolates poorly to the
            # others; the pose's prediction may place them better.
            retry = self._refine_all(gray, hint_H, estimate, good, hinted=True)
            if retry[1][:k].sum() > accept[:k].sum():
                H, (points, accept, fb, ncc) = hint_H, retry
        if accept.sum() < 4:
            # The frame-to-frame estimates misled the homography (e.g. after a jump), or
            # the pose's prediction did not lock on: the cue is searched around where it
            # was last seen. While a hint stands in for the cue (it is under an
            # instrument), that search runs on every REDETECT_EVERY-th miss only: each
            # try adds a refinement to a hidden cue's frame.
            H2 = None
            if hint_H is not None and H is not hint_H:
                H2 = hint_H
            elif hint_H is None or self._hinted_misses % REDETECT_EVERY == 0:
                H2 = self._relocate(raw, self._last_H)
            if H2 is not None:
                retry = self._refine_all(gray, H2, estimate, np.zeros(n, bool),
                                         hinted=H2 is hint_H)
                if retry[1].sum() > accept.sum():
                    H, (points, accept, fb, ncc) = H2, retry
        if hint_H is not None and accept.sum() < 4:
            # The pose's prediction is not close enough to lock on: every few frames,
            # search each point around it at a few scales, as after a restart.
            self._hinted_misses += 1
            if self._hinted_misses % SEARCH_EVERY == 0:
                H3 = self._search_points(raw, hint_H)
                retry = self._refine_all(gray, H3, estimate, np.zeros(n, bool))
                if retry[1].sum() > accept.sum():
                    H, (points, accept, fb, ncc) = H3, retry
        if hint_H is None and accept.sum() < 4:
            # Lost: every few frames, find the cue's region anywhere by its descriptors
            # (the view may have turned or zoomed since it was last seen).
            self._lost_frames += 1
            if self._lost_frames % REDETECT_EVERY == 1:
                full = self._prepare(raw)
                H4 = self._detector.find(full)
                if H4 is not None:
                    retry = self._refine_all(full, H4, estimate, np.zeros(n, bool))
                    if retry[1].sum() > accept.sum():
                        H, gray, (points, accept, fb, ncc) = H4, full, retry
        if accept.sum() >= 4:
            self._lost_frames = 0
            self._last_H = H          # only a homography that the texture confirmed
            self._resuming = False
            self._hinted_misses = 0
        self._keep_recent(gray, H, points, accept)
        status = np.full(n, PointStatus.LOST, np.uint8)
        status[accept] = np.where(self._prev_visible[accept], PointStatus.TRACKED,
                                  PointStatus.RECOVERED)
        confidence = np.zeros(n)
        confidence[accept] = np.clip((ncc[accept] - s.min_ncc) / (1 - s.min_ncc), 0, 1) * \
            np.clip(1 - fb[accept] / s.fb_threshold_px, 0, 1) * 0.5 + 0.5
        self._prev_gray, self._prev_points = gray, points.copy()
        self._prev_visible = status != PointStatus.LOST
        return TrackResult(points[:k], status[:k], confidence[:k])

    def _refine_all(self, gray, H, estimate, good, hinted: bool = False):
        """Predict every point with ``H``, refine against the warped key frame and accept
        those that pass the checks; (points, accepted, fb error, ncc).

        ``hinted``: ``H`` comes from the surface features' pose, an independent estimate.
        A point that lands within ``hint_px`` of where that pose puts it needs only
        ``relocate_ncc``: after a long occlusion the view has turned and the key frame's
        patch, warped, correlates less, while the geometry still agrees."""
        s = self.settings
        pred = cv2.perspectiveTransform(self._key_points.reshape(-1, 1, 2), H).reshape(-1, 2)
        good = good & (np.linalg.norm(estimate - pred, axis=1) <= s.max_residual_px)
        guess = np.where(good[:, None], estimate, pred)
        points, fb, ncc = self._anchor(gray, H, pred, guess)
        accept = self._passes(points, fb, ncc, pred, good, hinted)
        # A cue point the key frame does not confirm is tried against the newest recent
        # view that holds it (the support corners against the key frame only: they only
        # steady the homography, and each try costs a Lucas-Kanade pass).
        untried = np.zeros(len(pred), bool)
        untried[:self._num_cue] = ~accept[:self._num_cue]
        for view in self._recent:
            wanted = untried & view.confirmed
            if not wanted.any():
                continue
            untried &= ~view.confirmed
            other = self._anchor(gray, H, pred, guess, view, wanted=wanted)
            better = self._passes(other[0], *other[1:], pred, good, hinted) & ~accept
            for mine, theirs in zip((points, fb, ncc), other):
                mine[better] = theirs[better]
            accept |= better
        return np.where(accept[:, None], points, pred), accept, fb, ncc

    def _passes(self, points, fb, ncc, pred, good, hinted) -> np.ndarray:
        """The points that a refinement confirms (see :meth:`_refine_all`)."""
        s = self.settings
        moved = np.linalg.norm(points - pred, axis=1)
        accept = (fb < s.fb_threshold_px) & (ncc >= s.min_ncc)
        accept &= good | (moved <= s.recover_radius_px)
        if hinted:
            # The surface pose places the cue only as well as that pose is known: its
            # error shifts, turns and scales the cue region as a whole. Points that moved
            # from that prediction as the others did (one similarity within hint_px) need
            # only relocate_ncc.
            likely = (fb < s.fb_threshold_px) & (ncc >= s.relocate_ncc)
            agree = moved <= s.hint_px
            if likely.sum() >= HINT_AGREEING:
                idx = np.flatnonzero(likely)
                M, inl = cv2.estimateAffinePartial2D(
                    pred[idx].astype(np.float32), points[idx].astype(np.float32),
                    method=cv2.RANSAC, ransacReprojThreshold=s.hint_px)
                if M is not None and inl.sum() >= HINT_AGREEING:
                    agree[idx[inl.ravel() == 1]] = True
            accept |= likely & agree
        return accept

    def _keep_recent(self, gray, H, points, accept) -> None:
        """Keep this frame (prepared) as a recent view when enough of the cue was
        confirmed in it and the last one is :data:`RECENT_EVERY` frames old."""
        self._since_recent += 1
        k = self._num_cue
        if self._since_recent < RECENT_EVERY or accept[:k].sum() < max(4, RECENT_SHARE * k):
            return
        self._since_recent = 0
        view = _View(gray.copy(), points.copy(), accept.copy(), np.linalg.inv(H))
        self._recent = [view] + self._recent[:RECENT_VIEWS - 1]

    def _prepare(self, gray: np.ndarray, around: np.ndarray | None = None) -> np.ndarray:
        """High-pass the frame: the headlight's shading moves with the camera, not with the
        tissue, and biases Lucas-Kanade; the texture that remains moves with the tissue.

        With ``around``, only the region the next searches can reach is processed (twice
        the ROI margin around those points); the rest is left flat."""
        k = self.settings.highpass_px
        if k <= 1:
            return gray.copy()
        if around is None:
            return highpass(gray, k)
        x0, y0, x1, y1 = roi(around, 2 * self.settings.roi_margin_px, gray.shape)
        # Two frames are kept and filled in turn (the previous frame's stays in use until
        # the next): a fresh megabyte a frame costs its page faults.
        if self._canvases[0].shape != gray.shape:
            self._canvases = [np.empty_like(gray), np.empty_like(gray)]
        self._canvases.reverse()
        out = self._canvases[0]
        out.fill(128)
        highpass(gray[y0:y1, x0:x1], k, dst=out[y0:y1, x0:x1])
        return out

    def _relocate(self, raw: np.ndarray, H: np.ndarray) -> np.ndarray:
        """Find the cue region again around ``H`` (:func:`.reacquire.relocate`)."""
        return relocate(self._key_gray, self._key_points[:self._num_cue], raw, H,
                        self.settings, self._prepare)

    def _search_points(self, raw: np.ndarray, H: np.ndarray) -> np.ndarray:
        """Find each point again around ``H`` (:func:`.reacquire.search_points`)."""
        return search_points(self._key_gray, self._key_points, self._prepare(raw), H,
                             self.settings)

    def _support(self, gray: np.ndarray, cue: np.ndarray) -> np.ndarray:
        """Texture corners on the tissue inside and just around the cue (M, 2)."""
        s = self.settings
        if s.support_points == 0 or len(cue) < 3:
            return np.zeros((0, 2))
        x0, y0, x1, y1 = roi(cue, s.support_margin_px + 1, gray.shape)
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        hull = cv2.convexHull(np.round(cue - [x0, y0]).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 255)
        if s.support_margin_px:
            k = 2 * s.support_margin_px + 1
            mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        corners = cv2.goodFeaturesToTrack(gray[y0:y1, x0:x1], s.support_points, 0.01,
                                          s.win_size / 2, mask=mask, blockSize=7)
        if corners is None:
            return np.zeros((0, 2))
        corners = corners.reshape(-1, 2).astype(np.float64) + [x0, y0]
        far = np.min(np.linalg.norm(corners[:, None] - cue[None], axis=2), axis=1) > 4
        return corners[far]

    def _flow(self, a, b, offset, pts, guess, max_level=None, backward=True):
        """LK from the crop ``a`` to the crop ``b`` (the same region of two images, its
        corner at ``offset``) with a backward check; (new, fb_error) in image pixels.
        Without ``backward`` the error is 0 for every point LK converged on."""
        off = np.asarray(offset, np.float32)
        p0 = (pts - off).astype(np.float32).reshape(-1, 1, 2)
        lk = dict(self._lk)
        if max_level is not None:
            lk['maxLevel'] = max_level
        if guess is not None:
            p1 = (guess - off).astype(np.float32).reshape(-1, 1, 2)
            lk['flags'] = cv2.OPTFLOW_USE_INITIAL_FLOW
        else:
            p1 = None
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, p1, **lk)
        if backward:
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
                b, a, p1, p0.copy(), **dict(lk, flags=cv2.OPTFLOW_USE_INITIAL_FLOW))
            err = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
            err[(st1.ravel() == 0) | (st2.ravel() == 0)] = np.inf
        else:
            err = np.where(st1.ravel() == 0, np.inf, 0.0)
        new = p1.reshape(-1, 2).astype(np.float64)
        inside = np.all((new >= 0) & (new <= [b.shape[1] - 1, b.shape[0] - 1]), axis=1)
        err[~inside] = np.inf
        return new + off, err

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

    def _anchor(self, gray, H, pred, guess, view: _View | None = None, wanted=None):
        """Refine from the key frame (or ``view``) warped into this frame by ``H`` (from
        the key frame); (points, fb error, ncc). ``wanted``: the points to refine (all).
        A cue point that the key frame so warped does not confirm is also refined from
        the key frame warped by its own homography (``_local_H``) where there is one."""
        s = self.settings
        n = len(pred)
        fb, ncc = np.full(n, np.inf), np.full(n, -1.0)
        h, w = gray.shape
        template, start, template_points = self._key_gray, pred, self._key_points
        if view is not None:
            # The view's own positions, carried by the same motion: where its texture lies
            # once warped.
            template, H, template_points = view.gray, H @ view.to_key, view.points
            start = cv2.perspectiveTransform(view.points.reshape(-1, 1, 2), H).reshape(-1, 2)
        inside = np.all((pred >= 0) & (pred <= [w - 1, h - 1]), axis=1)
        if wanted is not None:
            inside &= wanted
        if view is not None:
            inside &= np.all((start >= 0) & (start <= [w - 1, h - 1]), axis=1)
        points = guess.copy()
        if not inside.any():
            return points, fb, ncc
        # Only the region the refinement can reach is warped: each point's window at the
        # top of the pyramid (2**levels times its size, and the pyramid filter's border),
        # around any position between its guess and its prediction.
        reach = 2 ** _ANCHOR_LEVELS * (s.win_size // 2 + 2) + int(np.ceil(s.recover_radius_px))
        x0, y0, x1, y1 = roi(np.vstack([pred[inside], guess[inside]]), reach, gray.shape)
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
        warped = cv2.warpPerspective(template, shift @ H, (x1 - x0, y1 - y0),
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        idx = np.flatnonzero(inside)
        if not idx.size:
            return points, fb, ncc
        # The guess is within a few pixels, a recovered point's within recover_radius_px:
        # two pyramid levels above the base. With one, the default bag's instrument
        # occlusion left 3 of 8 points in three frames (4 or more with two).
        crop = self._at_key_detail(gray, H, template_points, (x0, y0, x1, y1))
        new, err = self._flow(warped, crop, (x0, y0), start[idx], guess[idx],
                              max_level=_ANCHOR_LEVELS)
        points[idx], fb[idx] = new, err
        ncc[idx] = _ncc(warped, start[idx] - [x0, y0], crop, new - [x0, y0], s.patch_px // 2)
        if view is None and self._local_H is not None:
            # Each cue point's own warp where it correlates better than the cue's.
            confirmed = (fb < s.fb_threshold_px) & (ncc >= s.min_ncc)
            for i in idx[(idx < self._num_cue) & ~confirmed[idx]]:
                p, e, c = self._anchor_point(gray, i, guess[i], reach)
                if np.isfinite(e) and (c > ncc[i] or not np.isfinite(fb[i])):
                    points[i], fb[i], ncc[i] = p, e, c
        return points, fb, ncc

    def _anchor_point(self, gray, i: int, guess: np.ndarray, reach: int):
        """Cue point ``i`` refined from the key frame warped by its own homography
        (``_local_H``), from ``guess``; (point, fb error, ncc)."""
        s = self.settings
        H = self._local_H[i]
        start = cv2.perspectiveTransform(self._key_points[i].reshape(1, 1, 2), H).reshape(1, 2)
        box = x0, y0, x1, y1 = roi(np.vstack([start, guess[None]]), reach, gray.shape)
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
        warped = cv2.warpPerspective(self._key_gray, shift @ H, (x1 - x0, y1 - y0),
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        crop = at_detail(gray, self._raw, box, homography_scale(H, self._key_points[i]),
                         s.highpass_px)
        new, err = self._flow(warped, crop, (x0, y0), start, guess[None],
                              max_level=_ANCHOR_LEVELS)
        ncc = _ncc(warped, start - [x0, y0], crop, new - [x0, y0], s.patch_px // 2)
        return new[0], err[0], ncc[0]

    def _at_key_detail(self, gray, H, template_points, box):
        """The box of the frame prepared at the detail of the template that ``H`` takes
        into it (:func:`at_detail`), the cue's scale measured at its middle."""
        k = homography_scale(H, template_points[:self._num_cue].mean(axis=0))
        return at_detail(gray, self._raw, box, k, self.settings.highpass_px)


@dataclass(frozen=True)
class _View:
    """A recent frame of the cue (prepared), where its points were (all of them, the
    support corners too), which of them it confirmed, and the homography from it back
    into the key frame."""

    gray: np.ndarray
    points: np.ndarray
    confirmed: np.ndarray
    to_key: np.ndarray


def highpass(gray: np.ndarray, k: int, dst: np.ndarray | None = None) -> np.ndarray:
    """``gray`` without its shading (a ``k``-pixel box blur taken off, around 128): the
    headlight's shading moves with the camera, not with the tissue, and drags
    Lucas-Kanade along; the texture stays."""
    return cv2.addWeighted(gray, 2.0, cv2.boxFilter(gray, -1, (k, k)), -2.0, 128.0, dst=dst)


def homography_between(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The least-squares homography taking points ``src`` (N >= 4, 2) to ``dst``: for a
    cue on a near-planar patch, the motion of its whole neighbourhood."""
    src, dst = (np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in (src, dst))
    if len(src) < 4 or len(src) != len(dst) or not np.all(np.isfinite(dst)):
        raise TrackingError('a homography needs at least 4 finite point pairs')
    H, _ = cv2.findHomography(src, dst, 0)
    if H is None or not np.all(np.isfinite(H)):
        raise TrackingError('the points do not determine a homography (collinear?)')
    return H


def at_detail(prepared: np.ndarray, raw: np.ndarray | None, box, k: float,
              highpass_px: int) -> np.ndarray:
    """The box ``(x0, y0, x1, y1)`` of a frame, prepared to be compared with a template
    (prepared with ``highpass_px``) that is enlarged ``k`` times into it: ``prepared``
    (the frame high-passed as usual) below DETAIL_FROM_SCALE or without ``raw``, else
    ``raw`` (the frame as it came) blurred to the template's resolution and high-passed
    over as many pixels as the template's high-pass spans once enlarged. A nearer camera
    shows finer texture than the template holds and moves its shading's scale: the
    enlarged template no longer correlates with the frame prepared as usual."""
    x0, y0, x1, y1 = box
    if raw is None or highpass_px <= 1 or not k >= DETAIL_FROM_SCALE:
        return prepared[y0:y1, x0:x1]
    k = min(k, 8.0)      # blurred further, a crop holds too little texture to compare
    crop = cv2.GaussianBlur(raw[y0:y1, x0:x1], (0, 0), 0.5 * np.sqrt(k * k - 1))
    return highpass(crop, int(round(highpass_px * k)) | 1)


def homography_scale(H: np.ndarray, point: np.ndarray) -> float:
    """How many times ``H`` enlarges lengths around ``point`` (u, v): the square root of
    its Jacobian's determinant there."""
    x, y = point
    d = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    u = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / d
    v = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / d
    J = np.array([[H[0, 0] - u * H[2, 0], H[0, 1] - u * H[2, 1]],
                  [H[1, 0] - v * H[2, 0], H[1, 1] - v * H[2, 1]]]) / d
    return float(np.sqrt(abs(np.linalg.det(J))))


def _patches(gray, centers, half):
    """(N, 2h+1, 2h+1) float32 patches at the rounded centres (clipped to the image)."""
    h, w = gray.shape
    c = np.round(centers).astype(int)
    c[:, 0] = np.clip(c[:, 0], half, w - half - 1)
    c[:, 1] = np.clip(c[:, 1], half, h - half - 1)
    offs = np.arange(-half, half + 1)
    rows = c[:, 1, None, None] + offs[None, :, None]
    cols = c[:, 0, None, None] + offs[None, None, :]
    return gray[rows, cols].astype(np.float32)


def _ncc(img_a, centers_a, img_b, centers_b, half) -> np.ndarray:
    """Normalised cross-correlation of patches around matching centres, (N,) in -1..1."""
    a = _patches(img_a, centers_a, half).reshape(len(centers_a), -1)
    b = _patches(img_b, centers_b, half).reshape(len(centers_b), -1)
    a -= a.mean(1, keepdims=True)
    b -= b.mean(1, keepdims=True)
    denom = np.sqrt((a * a).sum(1) * (b * b).sum(1))
    return np.where(denom > 0, (a * b).sum(1) / np.maximum(denom, 1e-12), -1.0)


def _local_warps(local_H, k: int) -> np.ndarray | None:
    """``local_H`` as (k, 3, 3) finite homographies, or None."""
    if local_H is None:
        return None
    local_H = np.asarray(local_H, np.float64)
    if local_H.shape != (k, 3, 3):
        raise TrackingError(f'{local_H.shape[0]} local homographies for a cue of {k} points'
                            if local_H.ndim == 3 else 'local homographies must be (K, 3, 3)')
    return local_H if np.all(np.isfinite(local_H)) else None


def _moved(points: np.ndarray, H: np.ndarray | None) -> np.ndarray | None:
    """``points`` (N, 2) carried by homography ``H``; None without ``H`` or where it
    does not map them to finite pixels (a start that Lucas-Kanade cannot take)."""
    if H is None:
        return None
    moved = cv2.perspectiveTransform(points.reshape(-1, 1, 2).astype(np.float64),
                                     np.asarray(H, np.float64)).reshape(-1, 2)
    return moved if np.all(np.isfinite(moved)) else None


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
        # OpenCV draws a line of thickness t about t + 1 pixels wide.
        cv2.polylines(mask, [poly], bool(cue.closed), 255,
                      max(1, int(round(cue.width_px)) - 1), cv2.LINE_AA, shift)
    return mask
