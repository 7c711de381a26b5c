"""Model-based tracking of texture features on the organ, and the pose they give.

Beside the user's cue, many texture corners on the visible model are followed, each with
its model point (:mod:`.views`). While the cue gives the pose, that pose only places the
features (:meth:`SurfaceTracker.follow`). Otherwise, every frame
(:meth:`SurfaceTracker.track`):
1. the pose is predicted from the last two (constant velocity, scaled by the stamps);
2. every feature is predicted by projecting its model point with that pose, and refined
   by Lucas–Kanade from the previous frame, high-passed;
3. PnP-RANSAC gives the pose; each feature is then refined against the view it was
   seeded on, warped into the frame by that pose, and the pose solved again, so that the
   features do not drift; a feature that disagrees is kept at its projection and may
   come back, and too few agreeing brings the nearest view's corners in.
When too few features agree (an instrument, smoke, a cut, a restart) the organ is found
again anywhere by descriptor matching (SIFT, :class:`.views.Describer`) against a bank of
reference views with known poses (the key frame and views added while the pose was
confident), verified by PnP-RANSAC. That search costs several frames' time: it runs in a
helper thread on the newest lost frame, and the pose it finds is carried by the flow
into the frame it is ready on, so that no frame waits for it.

Convention: pixels ``(u, v)``; ``T_cam_model`` and model points in metres; stamps in ns.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import (CameraModel, invert_pose, pose_distance, pose_from_rvec_tvec,
                        project_points, reprojection_rms_px, rvec_tvec_from_pose)
from ..errors import TrackingError
from ..registration.frames import JUMP_RADIUS_M
from .reacquire import roi
from .tracker import _ncc, at_detail, highpass, homography_scale
from .surroundings import described, surroundings_view
from .novel_views import NovelViews, novel_views
from .views import DESCRIPTORS, Describer, ModelSurface, ReferenceView, make_view, match_views

__all__ = ['SurfaceSettings', 'SurfaceResult', 'SurfaceTracker', 'predict_pose', 'fit_pose']

# The first refinement of features placed by another pose may move them this many times
# anchor_px.
PLACED_REACH = 3
# Half the side of the patch an anchored feature is compared on with its view.
ANCHOR_PATCH_HALF = 5
# Fewer features on the model than this many times min_inliers agreeing do not hold the
# pose alone: the surroundings are followed too, and a pose they carry is checked against
# the bank by a re-detection beside the frames, and moved onto the bank's pose when the
# two differ by more than CHECK_MOVE_M (at the registration's jump radius).
CHECK_MODEL_FEATURES = 2
CHECK_MOVE_M = 0.001
# ... at most once in so many frames: each check is a whole frame's re-detection, and the
# helper thread shares the cores with the graph.
CHECK_EVERY = 10


@dataclass(frozen=True)
class SurfaceSettings:
    """Surface-feature tracking options."""

    features: int = 160            # features followed at most; 0 turns them off
    beside_every: int = 0          # a well-tracked cue: features tracked every so many frames
                                   # too, for the registration to solve with it (0: never)
    win_size: int = 21             # Lucas-Kanade window, pixels
    highpass_px: int = 9           # box size of the shading removed first (0: off)
    max_level: int = 3             # pyramid levels above the base
    backward_check: bool = False   # Lucas-Kanade back again (else RANSAC alone rejects)
    anchor: bool = True            # refine the features against their views (no drift)
    anchor_px: float = 4.0         # ... which may move a feature this far at most
    anchor_ncc: float = 0.2        # ... and must then look like its view (correlation)
    fb_threshold_px: float = 1.0   # forward-backward error above which a feature is dropped
    ransac_px: float = 3.0         # PnP-RANSAC inlier threshold
    min_inliers: int = 12          # fewer agreeing features: the pose is lost
    redetect_inliers: int = 15     # a re-detection needs this many agreeing matches
    bank_size: int = 8             # reference views kept
    bank_turn_deg: float = 12.0    # a confident view this far from every view is added
    surroundings_turn_deg: float = 6.0  # the key frame's surroundings, from a frame this far
    bank_every: int = 15           # frames between two additions at least
    corners: int = 160             # Lucas-Kanade corners seeded per view, on the model only
    surroundings: int = 60         # ... and beside it, triangulated against the bank (0: none)
    corner_quality: float = 0.01
    corner_spacing_px: float = 12.0
    edge_margin_px: int = 8        # corners keep this far inside the model's silhouette
    max_depth_step_m: float = 0.002  # corners next to a depth edge are dropped
    descriptor: str = 'sift'       # re-detection's key points: 'sift' or 'orb' (views.py)
    descriptor_features: int = 800  # ... at most so many per view and per frame
    descriptor_height_px: int = 180  # ... found on the frame scaled to this height
    view_descriptor_height_px: int = 180  # ... and on a reference view (finer: see design)
    redetect_verify_inliers: int = 8  # fewer than redetect_inliers: the corners verify
    match_ratio: float = 0.8       # Lowe's ratio test of a descriptor match
    novel_views: bool = True       # re-detection matches the key frame re-rendered from
                                   # virtual cameras around it too (novel_views.py)

    def __post_init__(self):
        if self.features < 0 or self.beside_every < 0 or self.min_inliers < 6 or \
                self.surroundings < 0 or \
                not 6 <= self.redetect_verify_inliers <= self.redetect_inliers:
            raise TrackingError('surface.features, beside_every and surroundings >= 0, '
                                'min_inliers >= 6 '
                                'and 6 <= redetect_verify_inliers <= redetect_inliers are '
                                'required')
        if self.win_size < 5 or self.win_size % 2 == 0 or not 0 <= self.max_level <= 6:
            raise TrackingError('surface.win_size must be odd and >= 5, max_level 0..6')
        if not self.fb_threshold_px > 0 or not self.ransac_px > 0 or self.bank_size < 1 or \
                not self.surroundings_turn_deg > 0:
            raise TrackingError('surface thresholds and surroundings_turn_deg must be '
                                'positive, bank_size >= 1')
        if not 0 < self.match_ratio <= 1:
            raise TrackingError('surface.match_ratio must be in (0, 1]')
        if self.descriptor not in DESCRIPTORS or self.descriptor_features < 16 or \
                min(self.descriptor_height_px, self.view_descriptor_height_px) < 64:
            raise TrackingError(f'surface.descriptor must be one of {", ".join(DESCRIPTORS)}'
                                ', descriptor_features >= 16, descriptor_height_px and '
                                'view_descriptor_height_px >= 64')


@dataclass(frozen=True)
class SurfaceResult:
    """The features of one frame and the pose they give (None: lost)."""

    pixels: np.ndarray        # (M, 2) features that agree with the pose
    points: np.ndarray        # (M, 3) their model points
    T_cam_model: np.ndarray | None
    redetected: bool = False  # the pose came from the bank, not from the last frame


def predict_pose(poses: list[tuple[int, np.ndarray]], stamp_ns: int) -> np.ndarray | None:
    """Constant-velocity prediction of ``T_cam_model`` at ``stamp_ns`` from the last two
    ``(stamp, pose)`` (the last one alone: no motion); None without a pose."""
    if not poses:
        return None
    t1, T1 = poses[-1]
    if len(poses) < 2 or poses[-2][0] >= t1:
        return T1.copy()
    t0, T0 = poses[-2]
    step = T1 @ invert_pose(T0)            # the camera's motion over one interval
    k = float(np.clip((stamp_ns - t1) / (t1 - t0), 0.0, 3.0))
    rvec, _ = cv2.Rodrigues(step[:3, :3])
    R, _ = cv2.Rodrigues(rvec * k)
    delta = np.eye(4)
    delta[:3, :3], delta[:3, 3] = R, step[:3, 3] * k
    return delta @ T1


def _cv(call, *args, **kwargs):
    """An OpenCV solver's result, or None when it refuses degenerate input (it raises)."""
    try:
        return call(*args, **kwargs)
    except cv2.error:
        return None


def _ransac_pose(obj: np.ndarray, img: np.ndarray, camera: CameraModel,
                 prior: np.ndarray | None, threshold_px: float, *, iterations: int,
                 min_inliers: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """PnP-RANSAC (from ``prior`` when given, else SQPnP), refined by Levenberg-Marquardt
    on its inliers; ``(T, inlier indices)``, or None when it fails, finds fewer than
    ``min_inliers`` or gives a non-finite pose."""
    K, dist = camera.K, camera.dist
    if prior is not None:
        rvec, tvec = rvec_tvec_from_pose(prior)
        found = _cv(cv2.solvePnPRansac, obj, img, K, dist, rvec.copy(), tvec.copy(),
                    useExtrinsicGuess=True, iterationsCount=iterations,
                    reprojectionError=threshold_px, confidence=0.999,
                    flags=cv2.SOLVEPNP_ITERATIVE)
    else:
        found = _cv(cv2.solvePnPRansac, obj, img, K, dist, iterationsCount=iterations,
                    reprojectionError=threshold_px, confidence=0.999,
                    flags=cv2.SOLVEPNP_SQPNP)
    if found is None or not found[0] or found[3] is None or len(found[3]) < min_inliers:
        return None
    _, rvec, tvec, inl = found
    inl = inl.ravel()
    refined = _cv(cv2.solvePnPRefineLM, obj[inl], img[inl], K, dist, rvec, tvec)
    if refined is None:
        return None
    T = pose_from_rvec_tvec(*refined)
    if not np.all(np.isfinite(T)):
        return None
    return T, inl


def fit_pose(points: np.ndarray, pixels: np.ndarray, camera: CameraModel,
             prior: np.ndarray | None, *, max_rms_px: float) -> np.ndarray | None:
    """The pose that puts ``points`` (N >= 6, 3) at ``pixels`` (N, 2), refined from
    ``prior`` when given; None unless every point fits within ``max_rms_px`` RMS."""
    obj = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(pixels, np.float64).reshape(-1, 2)
    if len(obj) < 6:
        return None
    if prior is not None:
        rvec, tvec = rvec_tvec_from_pose(prior)
        found = _cv(cv2.solvePnP, obj, img, camera.K, camera.dist, rvec.copy(),
                    tvec.copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    else:
        found = _cv(cv2.solvePnP, obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_SQPNP)
    if found is None or not found[0]:
        return None
    _, rvec, tvec = found
    T = pose_from_rvec_tvec(rvec, tvec)
    _, depth = project_points(camera, T, obj)
    rms = reprojection_rms_px(camera, T, obj, img)
    if not np.all(np.isfinite(T)) or np.any(depth <= 0) or not rms <= max_rms_px:
        return None
    return T


class SurfaceTracker:
    """Texture features on the model through one video.

    Args:
        surface: the model's surface.
        camera: the camera of every frame.
        settings: options.
        warn: called (on the frames' thread) with a message when a part of the
            re-detection cannot be had and it goes on without it.
    """

    def __init__(self, surface: ModelSurface, camera: CameraModel,
                 settings: SurfaceSettings = SurfaceSettings(), *,
                 warn: Callable[[str], None] = lambda message: None):
        self.surface, self.camera, self.settings = surface, camera, settings
        self.warn = warn
        self._lk = dict(winSize=(settings.win_size,) * 2, maxLevel=settings.max_level,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        self.bank: list[ReferenceView] = []
        self.poses: list[tuple[int, np.ndarray]] = []
        self._points = np.zeros((0, 3))       # model points of the followed features
        self._pixels = np.zeros((0, 2))       # where they were in the previous frame
        self._owners: list[ReferenceView] = []   # the view each was seeded on
        self._seeds = np.zeros((0, 2))        # and where it lies there
        self._prev = None                     # the previous frame, prepared
        self._prev_raw = None                 # ... or as it came (prepared when needed)
        self._since_added = 0
        self._executor: ThreadPoolExecutor | None = None
        self._pending: Future | None = None   # a view being made
        self._pending_around: Future | None = None   # the key frame's surroundings, too
        self._key_tried = False               # ... asked for once
        self._redetecting: Future | None = None   # a re-detection running
        self._novel: Future | None = None     # the key frame's novel views, being made
        self._novel_key = None                 # ... from (key frame, pose), until needed
        self._placed = False                   # the features were placed by a pose
        self._checking: np.ndarray | None = None   # the pose a re-detection checks
        self._lost = False                     # the last frame tracked gave no pose
        self._model_agreeing = 0               # features on the model that agreed last
        self._around_agreeing = 0              # ... and beside it
        self._model_held = True                # ... enough to leave the surroundings out
        self._since_check = CHECK_EVERY        # frames since a check was started
        # Detectors are not shared between threads: one for the key frame's view, two in
        # the helper thread (reference views; the frames re-detected). Views may be
        # described finer than frames: a camera that comes nearer sees their detail at
        # the frame's scale, at the cost of each view's description.
        rows = settings.view_descriptor_height_px
        self._describe = Describer(settings, camera.height, rows)
        self._describe_view = Describer(settings, camera.height, rows)
        self._describe_helper = Describer(settings, camera.height)

    @property
    def started(self) -> bool:
        return bool(self.bank)

    def _prepare(self, gray: np.ndarray) -> np.ndarray:
        """The frame high-passed as the cue tracker does it (:func:`.tracker.highpass`)."""
        k = self.settings.highpass_px
        return gray if k <= 1 else highpass(gray, k)

    def start(self, gray: np.ndarray, stamp_ns: int, T_cam_model: np.ndarray) -> bool:
        """Seed from the key frame (or a kept one) at its pose; False when the model is
        not seen there."""
        raw, gray = gray, self._prepare(gray)
        view = self._made(gray, raw, T_cam_model, self._describe)
        if view is None:
            return False
        self.bank = [view]
        self._points, self._pixels = view.corner_points, view.corners.copy()
        self._owners, self._seeds = [view] * len(view.corners), view.corners.copy()
        self._prev = view.gray
        self.poses = [(int(stamp_ns), np.asarray(T_cam_model, np.float64))]
        self._since_added = 0
        self._pending = self._pending_around = self._redetecting = None
        self._key_tried = False
        self._novel = None
        self._novel_key = (raw.copy(), self.poses[0][1]) if self.settings.novel_views else None
        return True

    def _make_novel_views(self) -> None:
        """Start making the key frame's novel views (once, in the helper thread) the first
        time the bank alone did not find a frame: they cost the helper seconds of work,
        which a stream whose organ the bank finds need not spend, and which beside the
        frames of a busy graph held them up."""
        if self._novel_key is not None:
            raw, T = self._novel_key
            self._novel_key = None
            self._novel = self._pool().submit(novel_views, raw, T, self.camera, self.surface,
                                              self.settings)

    def _view(self, bank, gray, raw, T) -> ReferenceView | None:
        """A reference view (in the helper thread) at the pose the bank gives the frame:
        a view's model points take the error of the pose they are cast with, and a pose
        from the cue (fitted to a few points, on tissue that breathes) may be off the
        bank's by millimetres, which every later pose from that view would carry. None
        when the bank does not find the frame."""
        T = self._bank_pose(bank, gray, raw, T)
        if T is None:
            return None
        view = self._made(gray, raw, T, self._describe_view)
        if view is None:
            return None
        nearest = min(bank, key=lambda v: v.turned_from(T))
        around = surroundings_view(view, nearest, self.camera, self.settings,
                                   self._describe_view)
        return view if around is None else dataclasses.replace(view, surroundings=around)

    def _key_surroundings(self, bank, gray, raw, T) -> ReferenceView | None:
        """The key frame's surroundings (in the helper thread), triangulated against a
        view of this frame (``gray`` prepared, ``raw`` as it came) at the pose the bank
        gives it; the view itself does not join the bank. None when not placed."""
        T = self._bank_pose(bank, gray, raw, T)
        view = None if T is None else self._made(gray, raw, T, self._describe_view)
        return None if view is None else surroundings_view(bank[0], view, self.camera,
                                                           self.settings,
                                                           self._describe_view)

    def _made(self, gray, raw, T, describer) -> ReferenceView | None:
        """:func:`.views.make_view`, its surroundings described when they are followed."""
        depth = self.surface.depth(self.camera, T)
        view = make_view(gray, raw, self.camera, T, self.surface, self.settings, describer,
                         depth)
        if view is None or self.settings.surroundings == 0:
            return view
        return described(view, raw, depth, describer)

    def _bank_pose(self, bank, gray: np.ndarray, raw: np.ndarray,
                   T: np.ndarray) -> np.ndarray | None:
        """The pose of ``gray`` (prepared; ``raw`` as it came) from the corners of the
        bank's view nearest ``T``, matched from where ``T`` puts them; None when too few
        agree."""
        s = self.settings
        view = min(bank, key=lambda v: v.turned_from(T))
        uv, depth = project_points(self.camera, T, view.corner_points)
        inside = self.camera.in_view(uv, depth)
        pixels, good = self._match_view(view, view.corners[inside], uv[inside], uv[inside],
                                        gray, raw, PLACED_REACH * s.anchor_px)
        T_bank, agree = self._pose(view.corner_points[inside][good], pixels[good], T)
        return T_bank if agree.sum() >= 2 * s.min_inliers else None

    def follow(self, gray: np.ndarray, stamp_ns: int, T_cam_model: np.ndarray) -> None:
        """A frame whose pose is known otherwise (the cue, well tracked): the features are
        where that pose projects them, and no image work is done unless a view is due."""
        self._prev, self._prev_raw = None, gray
        self._pixels, _ = project_points(self.camera, T_cam_model, self._points)
        self._placed, self._checking = True, None
        self.poses = (self.poses + [(int(stamp_ns), T_cam_model)])[-2:]
        self._maybe_add_view(None, T_cam_model, len(self._points))

    def track_beside(self, gray: np.ndarray, stamp_ns: int,
                     T_cam_model: np.ndarray) -> SurfaceResult | None:
        """A frame whose pose is known otherwise (the cue's), its features tracked all the
        same, for the registration to solve with the cue. The known pose stays the
        motion's (the next prediction's): it and the features' differ by the hand
        alignment's error, not by motion. None where the features give no pose: the frame
        is followed, and no re-detection starts (the cue holds the pose)."""
        if self._prev is None:
            self._prev = self._prepare(self._prev_raw)
        raw, prepared = gray, self._prepare(gray)
        poses = self.poses
        T, pixels, ok, inliers = self._step(prepared, raw, stamp_ns)
        if T is None:
            self.poses = poses
            self.follow(raw, stamp_ns, T_cam_model)
            return None
        self._prev, self._prev_raw = prepared, raw
        self.poses = (poses + [(int(stamp_ns), T_cam_model)])[-2:]
        self._checking = None
        return self._tracked(prepared, T, pixels, ok, inliers)

    def track(self, gray: np.ndarray, stamp_ns: int) -> SurfaceResult:
        """Follow the features into ``gray`` (stamped ``stamp_ns``) and estimate its pose."""
        if self._prev is None:
            self._prev = self._prepare(self._prev_raw)
        self._prev_raw = raw = gray
        gray = self._prepare(gray)
        redetected = self._take_redetection()
        T, pixels, ok, inliers = self._step(gray, raw, stamp_ns)
        self._lost = T is None
        if T is None:
            self._model_held = False
            self._prev, self._pixels = gray, pixels
            # Matching the whole frame against the bank costs several frames' time: it runs
            # beside the frames, on the newest one whenever it is free, and its pose is
            # carried into the frame it is ready on (_take_redetection).
            if self._redetecting is None:
                self._redetecting = self._pool().submit(
                    self._redetect_at, self._searched(), raw.copy(), gray.copy(),
                    int(stamp_ns))
            return SurfaceResult(np.zeros((0, 2)), np.zeros((0, 3)), None)
        self._prev = gray
        self.poses = (self.poses + [(int(stamp_ns), T)])[-2:]
        result = self._tracked(gray, T, pixels, ok, inliers, redetected)
        self._since_check += 1
        if self._redetecting is None and self._around_agreeing and \
                self._since_check >= CHECK_EVERY and \
                self._model_agreeing < CHECK_MODEL_FEATURES * self.settings.min_inliers:
            # The surroundings carry the pose: their points drift with the tissue around
            # the organ and the pose with them, and a pose that does not get lost is
            # never found again. The bank checks it.
            self._checking, self._since_check = T, 0
            self._redetecting = self._pool().submit(
                self._redetect_at, self._searched(), raw.copy(), gray.copy(), int(stamp_ns),
                True)
        return result

    def _tracked(self, gray: np.ndarray, T: np.ndarray, pixels: np.ndarray, ok: np.ndarray,
                 inliers: np.ndarray, redetected: bool = False) -> SurfaceResult:
        """The features of a frame (``gray`` prepared) that ``T`` was found on
        (:meth:`_step`'s ``pixels, usable, inliers``): those that agree, the others kept
        at their projection (they may come back), refilled when too few agree."""
        agree = np.zeros(len(ok), bool)
        agree[np.flatnonzero(ok)[inliers]] = True
        around = sum(self._owners[i].beside_model for i in np.flatnonzero(agree))
        self._model_agreeing, self._around_agreeing = int(agree.sum()) - around, around
        self._model_held = self._model_agreeing >= CHECK_MODEL_FEATURES * \
            self.settings.min_inliers
        projected, _ = project_points(self.camera, T, self._points)
        self._pixels = np.where(agree[:, None], pixels, projected)
        result = SurfaceResult(pixels[agree], self._points[agree], T, redetected)
        if agree.sum() < self.settings.features // 2:
            self._refill(T, agree)
        # Anchored features drift little: a pose that many of them agree on may add a
        # view, so that the bank keeps up with a camera that turns while the cue is hidden.
        self._maybe_add_view(gray, T, int(agree.sum()) // 2)
        return result

    def _step(self, gray: np.ndarray, raw: np.ndarray, stamp_ns: int):
        """Flow, pose, anchoring and the pose again from the previous frame into ``gray``
        (prepared; ``raw`` as it came); ``(T or None, pixels, usable, inliers among the
        usable)``."""
        predicted = predict_pose(self.poses, stamp_ns)
        # The surroundings are followed only while the model's own features are too few
        # to hold the pose (the last frame's, or this one's): they cost a frame's
        # anchoring over the whole view, and the model's features are the more accurate.
        around = np.array([o.beside_model for o in self._owners], bool)
        enough = CHECK_MODEL_FEATURES * self.settings.min_inliers
        pixels, ok = self._flow(gray, predicted, ~around if self._model_held else None)
        T, inliers = self._pose(self._points[ok], pixels[ok], predicted)
        if self._model_held and around.any() and (T is None or inliers.sum() < enough):
            more, also = self._flow(gray, predicted, around)
            pixels, ok = np.where(around[:, None], more, pixels), ok | also
            T, inliers = self._pose(self._points[ok], pixels[ok], predicted)
        if T is not None and self.settings.anchor:
            # Frame-to-frame flow drifts; each feature is refined against the view it was
            # seeded on, warped to this frame by the pose, and the pose solved again.
            # Features placed by another pose (the cue's, a re-detection's) start where
            # that pose puts them, not on their texture: the first refinement may move
            # them further.
            reach = self.settings.anchor_px * (PLACED_REACH if self._placed else 1)
            pixels, ok = self._anchor(gray, raw, T, pixels, ok, reach)
            T, inliers = self._pose(self._points[ok], pixels[ok], T)
        if T is not None and self._placed and predicted is not None:
            # The poses before were another's (the cue's, a re-detection's), which differ
            # from the features' by the hand alignment's error: carried into the features'
            # frame, so that the next prediction extrapolates the motion, not that error.
            E = invert_pose(predicted) @ T
            self.poses = [(t, P @ E) for t, P in self.poses]
        self._placed = False
        return T, pixels, ok, inliers

    def _searched(self) -> tuple:
        """What a re-detection searches: the bank as it is now, and the future of the key
        frame's novel views once started (done before a re-detection submitted after it
        runs: one helper thread), else None."""
        return tuple(self.bank), self._novel

    def _redetect_at(self, searched, raw: np.ndarray, gray: np.ndarray, stamp_ns: int,
                     checking: bool = False):
        """The pose of one frame found against ``searched`` (:meth:`_searched`, in the
        helper thread), with that frame (prepared), its stamp and a view of it, or None.
        The view (None when not made, and never for ``checking``, a check of a pose the
        surroundings carry) is of a frame found turned at least ``bank_turn_deg`` from
        every view of the bank (by the novel views, or by a view it is turned from): the
        features that follow it then start from this frame's own texture, not from a view
        turned far from it, which they would not match. Novel views that could not be
        made are left out (:meth:`_take_redetection` says so)."""
        bank, novel = searched
        if novel is not None and novel.exception() is not None:
            novel = None
        T = self._redetect(raw, gray, bank, None if novel is None else novel.result())
        if T is None:
            return None
        far = not checking and \
            min(v.turned_from(T) for v in bank) >= self.settings.bank_turn_deg
        return T, gray, stamp_ns, self._made(gray, raw, T, self._describe_view) if far else None

    def _take_redetection(self) -> bool:
        """A re-detection that is ready replaces the lost features: they are placed on
        its frame by its pose and followed from that frame into the next as if it had
        been the previous one; one that checked a pose the surroundings carried moves
        that pose instead (:meth:`_take_check`). A view made of its frame joins the bank
        first; one that found nothing starts the novel views. True when one did."""
        if self._redetecting is None or not self._redetecting.done():
            return False
        found, self._redetecting = self._redetecting.result(), None
        if self._novel is not None and self._novel.done() and \
                self._novel.exception() is not None:
            self.warn('the organ is searched for against the real views only: the key '
                      f'frame\'s novel views could not be made ({self._novel.exception()})')
            self._novel = None
        checked, self._checking = self._checking, None
        if found is None:
            self._make_novel_views()
            return False
        T, gray, stamp, view = found
        if checked is not None and not self._lost:
            return self._take_check(checked, T)
        # A pose found since (the cue came back) is newer than the re-detection's frame.
        if self.poses and self.poses[-1][0] > stamp:
            return False
        self._bank_add(view)      # _reseed then follows its corners: the view nearest T
        self._reseed(T)
        self._prev, self._placed = gray, True
        self.poses = [(stamp, T)]
        return True

    def _take_check(self, checked: np.ndarray, T: np.ndarray) -> bool:
        """The bank's pose ``T`` of a frame whose tracked pose was ``checked``: where they
        differ, the difference (model frame) moves the last pose, and the features are
        placed again by it. True when it did."""
        if not self.poses or pose_distance(checked, T, radius=JUMP_RADIUS_M) <= CHECK_MOVE_M:
            return False
        stamp, last = self.poses[-1]
        moved = last @ invert_pose(checked) @ T
        self._reseed(moved)
        self._placed = True
        self.poses = [(stamp, moved)]
        return True

    def beside(self, call, *args) -> Future:
        """``call(*args)`` in the helper thread (where the views are made)."""
        return self._pool().submit(call, *args)

    def wait(self) -> None:
        """Let the helper thread finish what it has (a view, a re-detection): a machine
        fast enough that its result is ready for the next frame (evaluation, tests)."""
        for job in (self._pending, self._pending_around, self._redetecting):
            if job is not None:
                job.exception()

    def _refill(self, T: np.ndarray, agree: np.ndarray) -> None:
        """Too few features agree (they left the view, or went under an instrument):
        keep those that do and add the corners of the bank's views that are not followed
        yet, nearest view to ``T`` first, placed by ``T``. Their model points come from
        confident views, so the pose's own error does not enter them; a view's
        surroundings come after its own corners."""
        keep = np.flatnonzero(agree)
        owners = [self._owners[i] for i in keep]
        followed = {(id(o), tuple(p)) for o, p in zip(owners, self._seeds[keep])}
        points, pixels, seeds = [self._points[keep]], [self._pixels[keep]], [self._seeds[keep]]
        around = sum(o.beside_model for o in owners)
        room = {False: self.settings.features - (len(keep) - around),
                True: self.settings.surroundings - around}
        for view in (g for v in sorted(self.bank, key=lambda v: v.turned_from(T))
                     for g in v.groups()):
            if max(room.values()) <= 0:
                break
            fresh = [i for i, p in enumerate(view.corners)
                     if (id(view), tuple(p)) not in followed]
            uv, depth = project_points(self.camera, T, view.corner_points[fresh])
            inside = self.camera.in_view(uv, depth)
            fresh = np.array(fresh, int)[inside][:max(room[view.beside_model], 0)]
            points.append(view.corner_points[fresh])
            pixels.append(uv[inside][:len(fresh)])
            seeds.append(view.corners[fresh])
            owners += [view] * len(fresh)
            room[view.beside_model] -= len(fresh)
        self._points, self._pixels = np.vstack(points), np.vstack(pixels)
        self._owners, self._seeds = owners, np.vstack(seeds)

    def _flow(self, gray, predicted, use: np.ndarray | None = None):
        """Lucas-Kanade from the previous frame with the prediction as the start, and the
        backward check, for the features in ``use`` (all when None); (pixels, usable):
        the others at the prediction, not usable."""
        s = self.settings
        n = len(self._points)
        guess = self._pixels
        if predicted is not None and n:
            guess, depth = project_points(self.camera, predicted, self._points)
            guess = np.where((depth > 0)[:, None], guess, self._pixels)
        idx = np.arange(n) if use is None else np.flatnonzero(use)
        new, ok = np.array(guess, np.float64).reshape(-1, 2), np.zeros(n, bool)
        if not len(idx):
            return new, ok
        h, w = gray.shape[:2]
        # Only the region the features can reach is searched: a full HD frame's pyramids
        # cost more than the flow itself.
        both = np.vstack([self._pixels[idx], guess[idx]])
        margin = 2 ** s.max_level * (s.win_size // 2 + 2)
        x0, y0, x1, y1 = roi(both, margin, (h, w))
        off = np.array([x0, y0], np.float32)
        a, b = self._prev[y0:y1, x0:x1], gray[y0:y1, x0:x1]
        p0 = (self._pixels[idx] - off).astype(np.float32).reshape(-1, 1, 2)
        p1 = (guess[idx] - off).astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, p1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                             **self._lk)
        good = st.ravel() == 1
        if s.backward_check:
            back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, p0.copy(),
                                                    flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                    **self._lk)
            fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
            good &= (st2.ravel() == 1) & (fb < s.fb_threshold_px)
        moved = p1.reshape(-1, 2).astype(np.float64) + off
        good &= np.all((moved >= 0) & (moved <= [w - 1, h - 1]), axis=1)
        new[idx], ok[idx] = moved, good
        return new, ok

    def _anchor(self, gray: np.ndarray, raw: np.ndarray, T: np.ndarray, pixels: np.ndarray,
                ok: np.ndarray, anchor_px: float):
        """Refine the features from their views (:meth:`_match_view`, starting where the
        flow put them); a feature the refinement moves more than ``anchor_px``, or that
        no longer looks like its view, is dropped. ``(pixels, usable)``."""
        out, keep = pixels.copy(), ok.copy()
        projected, depth = project_points(self.camera, T, self._points)
        groups: dict[int, list[int]] = {}
        for i in np.flatnonzero(ok & (depth > 0)):
            groups.setdefault(id(self._owners[i]), []).append(i)
        for members in groups.values():
            idx = np.array(members)
            new, good = self._match_view(self._owners[idx[0]], self._seeds[idx],
                                         projected[idx], pixels[idx], gray, raw, anchor_px)
            out[idx[good]] = new[good]
            keep[idx[~good]] = False
        return out, keep

    def _match_view(self, view: ReferenceView, seeds: np.ndarray, projected: np.ndarray,
                    guess: np.ndarray, gray: np.ndarray, raw: np.ndarray | None,
                    max_move: float):
        """Lucas-Kanade of ``view``'s texture at its pixels ``seeds`` (N, 2) into ``gray``
        (prepared), the view warped by the homography that takes ``seeds`` to
        ``projected`` (where a pose puts them), from ``guess``. Where that homography
        enlarges the view, the frame is compared at the view's detail
        (:func:`.tracker.at_detail`, from ``raw``, the frame as it came, when given). A
        point is good when it moved at most ``max_move`` from ``guess`` and correlates
        with the view at least ``anchor_ncc``. ``(pixels (N, 2), good (N,))``."""
        s = self.settings
        h, w = gray.shape
        if len(seeds) < 4:
            return guess, np.zeros(len(seeds), bool)
        found = _cv(cv2.findHomography, seeds, projected, 0)
        H = None if found is None else found[0]
        if H is None or not np.all(np.isfinite(H)):
            return guess, np.zeros(len(seeds), bool)
        reach = 4 * (s.win_size // 2 + 2) + int(np.ceil(max_move))
        x0, y0, x1, y1 = roi(np.vstack([projected, guess]), reach, (h, w))
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
        warped = cv2.warpPerspective(view.gray, shift @ H, (x1 - x0, y1 - y0),
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        start = cv2.perspectiveTransform(seeds.reshape(-1, 1, 2), shift @ H)
        crop = at_detail(gray, raw, (x0, y0, x1, y1), homography_scale(H, seeds.mean(axis=0)),
                         s.highpass_px)
        new, st, _ = cv2.calcOpticalFlowPyrLK(
            warped, crop, start.astype(np.float32),
            (guess - [x0, y0]).astype(np.float32).reshape(-1, 1, 2),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **dict(self._lk, maxLevel=2))
        local = new.reshape(-1, 2).astype(np.float64)
        good = (st.ravel() == 1) & (np.linalg.norm(local + [x0, y0] - guess, axis=1)
                                    <= max_move)
        good &= _ncc(warped, start.reshape(-1, 2), crop, local, ANCHOR_PATCH_HALF) >= \
            s.anchor_ncc
        return local + [x0, y0], good

    def _pose(self, points, pixels, prior):
        """PnP-RANSAC on the features, refined on its inliers; ``(T or None, inlier mask
        over the features)``."""
        s = self.settings
        m = len(points)
        if m < s.min_inliers:
            return None, np.zeros(m, bool)
        obj = np.ascontiguousarray(points, np.float64)
        img = np.ascontiguousarray(pixels, np.float64)
        found = _ransac_pose(obj, img, self.camera, prior, s.ransac_px,
                             iterations=300 if prior is None else 100)
        if found is None:
            return None, np.zeros(m, bool)
        T, _ = found
        proj, depth = project_points(self.camera, T, obj)
        agree = (np.linalg.norm(proj - img, axis=1) <= s.ransac_px) & (depth > 0)
        if agree.sum() < s.min_inliers:
            return None, np.zeros(m, bool)
        return T, agree

    def _redetect(self, raw: np.ndarray, gray: np.ndarray, bank,
                  novel: NovelViews | None = None) -> np.ndarray | None:
        """The pose on which the most descriptor matches of ``raw`` (``gray``
        prepared) against one view of ``bank`` (reference views), or against the key
        frame's ``novel`` views pooled, agree, or None. Fewer
        than ``redetect_inliers`` but at least ``redetect_verify_inliers`` count when
        the bank's corners, matched from where that pose puts them, agree on it: on
        smooth tissue a right pose often has few descriptor matches, and a wrong one
        puts the corners on texture that is not theirs."""
        s = self.settings
        describe = self._describe_helper
        threshold = describe.ransac_px(2 * s.ransac_px)
        best, most = None, s.redetect_verify_inliers - 1
        described = describe.describe(raw)
        candidates = [(*m, None) for m in match_views(raw, bank, s, describe, described)]
        if novel is not None:
            candidates.append((*novel.match(*described, s.match_ratio), novel.reaches))
        for points, pixels, plausible in candidates:
            if len(points) <= most:
                continue
            found = _ransac_pose(np.ascontiguousarray(points), np.ascontiguousarray(pixels),
                                 self.camera, None, threshold, iterations=500,
                                 min_inliers=most + 1)
            if found is not None and found[0][2, 3] > 0 and \
                    (plausible is None or plausible(found[0])):
                best, most = found[0], len(found[1])
        if best is None or most >= s.redetect_inliers:
            return best
        return self._bank_pose(bank, gray, raw, best)

    def _reseed(self, T: np.ndarray) -> None:
        """Follow the features of the view nearest ``T`` (and the key frame's)."""
        nearest = min(self.bank, key=lambda v: v.turned_from(T))
        views = nearest.groups() + ([self.bank[0]] if nearest is not self.bank[0] else [])
        self._points = np.vstack([v.corner_points for v in views])
        self._pixels, _ = project_points(self.camera, T, self._points)
        self._owners = [v for v in views for _ in v.corners]
        self._seeds = np.vstack([v.corners for v in views])
        self._capped()

    def _maybe_add_view(self, gray: np.ndarray | None, T: np.ndarray, agreeing: int) -> None:
        """A confident view far from every view joins the bank and brings its features
        (``gray`` prepared, or None: the raw frame is). The view is made in a helper
        thread (rendering, corners and descriptors release the GIL), so that the frame does not
        wait for it; it joins once made, its corners placed by the pose of that frame."""
        s = self.settings
        self._since_added += 1
        self._maybe_key_surroundings(gray, T)
        if self._pending is not None:
            if self._pending.done():
                view, self._pending = self._pending.result(), None
                self._join(view, T)
            return
        if self._since_added < s.bank_every or agreeing < 2 * s.min_inliers or \
                min(v.turned_from(T) for v in self.bank) < s.bank_turn_deg:
            return
        self._since_added = 0
        frame = self._prepare(self._prev_raw) if gray is None else gray
        self._pending = self._pool().submit(self._view, tuple(self.bank), frame.copy(),
                                            self._prev_raw.copy(), T)

    def _maybe_key_surroundings(self, gray: np.ndarray | None, T: np.ndarray) -> None:
        """The key frame has no surroundings (a view's are triangulated against the view
        it was posed from, and it is the first): unless a view with them has joined, they
        are triangulated for it, once, against the first frame turned
        ``surroundings_turn_deg`` from it, so that they are there when an occluder hides
        the organ before the camera has turned far enough for a view to join. They join
        when ready, beside a view's that joined meanwhile."""
        s, key = self.settings, self.bank[0]
        if self._pending_around is not None:
            if self._pending_around.done():
                around, self._pending_around = self._pending_around.result(), None
                if around is not None and key.surroundings is None:
                    self._key_joins(around, T)
            return
        if self._key_tried or s.surroundings == 0 or \
                any(v.surroundings is not None for v in self.bank) or \
                key.turned_from(T) < s.surroundings_turn_deg:
            return
        self._key_tried = True
        frame = self._prepare(self._prev_raw) if gray is None else gray
        self._pending_around = self._pool().submit(self._key_surroundings, (key,),
                                                   frame.copy(), self._prev_raw.copy(), T)

    def _key_joins(self, around: ReferenceView, T: np.ndarray) -> None:
        """The key frame's ``around`` (surroundings) are followed from now on."""
        old = self.bank[0]
        self.bank[0] = key = dataclasses.replace(old, surroundings=around)
        self._owners = [key if o is old else o for o in self._owners]
        self._follow_first([around], T)

    def _pool(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix='views')
        return self._executor

    def _bank_add(self, view: ReferenceView | None) -> bool:
        """A made view with enough corners joins the bank (the oldest but the key frame
        leaves a full one); True when it did."""
        s = self.settings
        if view is None or len(view.corners) < s.min_inliers:
            return False
        self.bank.append(view)
        if len(self.bank) > s.bank_size:
            del self.bank[1]
        return True

    def _join(self, view: ReferenceView | None, T: np.ndarray) -> None:
        """A made view joins the bank; its corners come first among the features."""
        if self._bank_add(view):
            self._follow_first(view.groups(), T)

    def _follow_first(self, groups: list[ReferenceView], T: np.ndarray) -> None:
        """The corners of ``groups`` (views or surroundings) are followed, first among
        the features, placed by ``T``."""
        points = np.vstack([g.corner_points for g in groups])
        pixels, _ = project_points(self.camera, T, points)
        self._points = np.vstack([points, self._points])
        self._pixels = np.vstack([pixels, self._pixels])
        self._owners = [g for g in groups for _ in g.corners] + self._owners
        self._seeds = np.vstack([g.corners for g in groups] + [self._seeds])
        self._capped()

    def _capped(self) -> None:
        """The first ``features`` of the features on the model and the first
        ``surroundings`` of those beside it are followed, the rest dropped."""
        around = np.array([o.beside_model for o in self._owners], bool)
        keep = np.zeros(len(around), bool)
        keep[np.flatnonzero(~around)[:self.settings.features]] = True
        keep[np.flatnonzero(around)[:self.settings.surroundings]] = True
        self._points, self._pixels = self._points[keep], self._pixels[keep]
        self._seeds = self._seeds[keep]
        self._owners = [o for o, k in zip(self._owners, keep) if k]
