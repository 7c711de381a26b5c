"""Per-frame registration with memory: the previous pose seeds and disambiguates the next."""
from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass

import numpy as np

from ..errors import RegistrationError
from ..geometry import (CameraModel, invert_pose, polyline_arc, pose_distance,
                        pose_spread_m, project_points)
from ..tracking.tracker import draw_cue_mask
from .pnp import WELL_TRACKED_RMS_PX, PnPResult, PnPSettings, solve_pnp, well_seen

__all__ = ['RegistrationState', 'FrameResult', 'PnPRegistrar', 'SilhouetteRegistrar']


class RegistrationState(enum.IntEnum):
    """Values of ``overlay_msgs/RegistrationStatus.state``."""

    INITIALISING = 0
    REGISTERED = 1
    DEGRADED = 2
    LOST = 3


@dataclass(frozen=True)
class FrameResult:
    """The outcome for one frame; ``T_cam_model`` is None unless a pose was found."""

    state: RegistrationState
    T_cam_model: np.ndarray | None
    confidence: float = 0.0
    rms_px: float = float('nan')
    loss: float = float('nan')
    num_points: int = 0
    num_visible: int = 0
    num_inliers: int = 0
    num_solutions: int = 0
    solution_index: int = 0
    solution_margin: float = float('nan')
    message: str = ''
    num_features: int = 0
    num_feature_inliers: int = 0


JUMP_RADIUS_M = 0.03   # lever arm turning a rotation into metres, as in PnP's continuity


def spread_m(camera: CameraModel, T: np.ndarray, points: np.ndarray) -> float:
    """How far the pose that ``points`` give spreads at 1 px (:func:`pose_spread_m` at
    :data:`JUMP_RADIUS_M`): what ``join_spread_mm`` and ``doubt_spread_mm`` are
    compared with."""
    return pose_spread_m(camera, T, points, radius=JUMP_RADIUS_M)


# A pose at most this many frames old is a prior to refine too few points from. From an
# older one, the camera having moved on, three cue points converged to poses centimetres
# off that agreed with each other frame after frame, and so were shown.
FRESH_PRIOR_FRAMES = 3


class _Continuity:
    """The previous pose and the judgement of a new one against it (points 3 cm from the
    model origin measure the motion).

    A pose that moved more than ``max_jump_m`` is doubted. One that moved more than
    ``reject_jump_m`` is far off and not shown at all, unless the next frame's pose agrees
    with it within ``max_jump_m``: then the view really changed (a cut in the video, a cue
    found again elsewhere), and that pose is shown, doubted.
    """

    def __init__(self, T: np.ndarray, max_jump_m: float, reject_jump_m: float):
        self.previous = np.asarray(T, dtype=np.float64)
        self.max_jump_m, self.reject_jump_m = max_jump_m, reject_jump_m
        self.candidate: np.ndarray | None = None
        self.age = 0           # frames registered since the previous pose was shown

    @property
    def fresh(self) -> bool:
        """Whether the previous pose is recent enough to refine too few points from."""
        return self.age <= FRESH_PRIOR_FRAMES

    def judge(self, T: np.ndarray) -> tuple[float, str, bool]:
        """(confidence factor, message, rejected) of pose ``T``; a pose not rejected
        becomes the previous one."""
        jump = pose_distance(self.previous, T, radius=JUMP_RADIUS_M)
        message = f'jumped {jump * 1e3:.1f} mm from the previous pose'
        if jump > self.reject_jump_m:
            confirmed = self.candidate is not None and pose_distance(
                self.candidate, T, radius=JUMP_RADIUS_M) <= self.max_jump_m
            self.candidate = None if confirmed else T
            if not confirmed:
                return 0.0, f'pose not shown: {message}', True
            message += ', confirmed by two frames'
        self.candidate = None
        self.previous, self.age = T, 0
        return (0.5, message, False) if jump > self.max_jump_m else (1.0, '', False)


def _checked(points_2d, visible, n: int):
    """``(points (N, 2), usable (N,), counts)`` of a frame's key points, or the LOST result
    of a frame whose point count does not match the cue's."""
    points_2d = np.asarray(points_2d, dtype=np.float64).reshape(-1, 2)
    visible = np.asarray(visible, bool).ravel()
    if len(points_2d) != n or len(visible) != n:
        return FrameResult(RegistrationState.LOST, None, num_points=len(points_2d),
                           message=f'{len(points_2d)} key points for a cue of {n}')
    visible = visible & np.all(np.isfinite(points_2d), axis=1)
    return points_2d, visible, dict(num_points=n, num_visible=int(visible.sum()))


class PnPRegistrar:
    """PnP registration of a sequence of frames.

    Args:
        points_3d: (N, 3) cue key points in the model frame (from the key frame's rays).
        keyframe_T_cam_model: the key frame's pose, the first frame's continuity prior.
        settings: PnP options.
        degraded_rms_px: above this RMS (or with fewer than half the points as inliers,
            unless the surface features' pose is confirmed by the cue points seen) a pose
            is reported DEGRADED rather than REGISTERED.
        max_jump_m: a pose that moved more than this from the previous one is DEGRADED.
        reject_jump_m: a pose that moved more than this is not shown (LOST) until a second
            frame confirms it.

    Confidence: the inlier fraction, times ``1 - rms / max_rms_px``, halved when the two
    planar solutions fit within ``ambiguity_ratio`` of each other (continuity chose) and
    halved again on a jump.
    """

    method = 'pnp'

    def __init__(self, points_3d: np.ndarray, keyframe_T_cam_model: np.ndarray, *,
                 settings: PnPSettings = PnPSettings(), degraded_rms_px: float = 1.5,
                 max_jump_m: float = 0.01, reject_jump_m: float = 0.03):
        self.points_3d = np.asarray(points_3d, dtype=np.float64).reshape(-1, 3)
        self.settings = settings
        self.degraded_rms_px = degraded_rms_px
        self.continuity = _Continuity(keyframe_T_cam_model, max_jump_m, reject_jump_m)
        self.join_spread_m = settings.join_spread_mm * 1e-3
        self.doubt_spread_m = settings.doubt_spread_mm * 1e-3
        self._offset: np.ndarray | None = None   # the features' pose in the cue's frame
        self._offset_age = 0                     # cue-alone frames since it was measured

    def _beside_seen_cue(self, obj, img, fpx, fpts, camera, cue) -> PnPResult | None:
        """Cue and features solved together where the cue is seen well (``cue``: its own
        pose), each cue point weighted ``seen_cue_weight`` times; None unless most of the
        cue agrees. A hand alignment a millimetre off, on tissue that breathes, fits the
        few cue points at a pose that is millimetres off elsewhere on the organ; the
        features span it. Their difference from the cue's pose is kept (``_offset``)
        and carried onto the frames the cue is solved on without them."""
        w, k = self.settings.seen_cue_weight, len(obj)
        try:
            res = solve_pnp(np.vstack([np.tile(obj, (w, 1)), fpts]),
                            np.vstack([np.tile(img, (w, 1)), fpx]), camera,
                            previous=cue.T_cam_model, settings=self.settings)
        except RegistrationError:
            return None
        on_cue = np.unique(res.inliers[res.inliers < w * k] % k)
        if len(on_cue) < max(4, 0.75 * k):
            return None
        self._offset = invert_pose(cue.T_cam_model) @ res.T_cam_model
        self._offset_age = 0
        return res

    def _cue_confirms(self, obj, img, camera: CameraModel, T: np.ndarray) -> bool:
        """Whether the cue points seen (``obj`` model, ``img`` pixels) confirm the pose
        shown ``T`` (the features', carried into the cue's frame): at least
        ``confirm_cue_points`` of them, each within ``confirm_cue_mm`` (at its depth) of
        where ``T`` puts it, whether or not RANSAC kept them (the two sets of model points
        carry a hand alignment's error differently, by pixels).

        The tracker looks for a weak cue's points near where this pose predicts them and
        keeps one only where it looks like the key frame there (correlation, forward-
        backward check): not independent of the pose, but the user's own marks found at
        it. How often that agreed with a wrong pose was measured on the tuning split (the
        design notes)."""
        if len(obj) < self.settings.confirm_cue_points:
            return False
        # In ideal pixels (the lens taken off) a pixel offset over the focal length is a
        # sideways distance at the point's depth.
        projected, depth = project_points(camera.pinhole(), T, obj)
        if np.any(depth <= 0):
            return False
        off = (projected - camera.ideal_pixels(img)) / np.diag(camera.K)[:2]
        off_m = np.linalg.norm(off, axis=1) * depth
        return bool(np.all(off_m <= self.settings.confirm_cue_mm * 1e-3))

    def _features_disagree(self, fpx, fpts, camera: CameraModel, T: np.ndarray) -> float:
        """How far (metres, at the jump radius) the features' own pose lies from ``T``,
        the pose solved from them with a cue that is seen but does not pin it down; 0
        when they give none. The cue's model points and the features' carry a hand
        alignment's error (and the tissue's motion since the key frame) differently:
        where they disagree, RANSAC keeps the cue and the features nearest it, drops the
        features across the organ that disagree, and the joint pose fits neither."""
        try:
            alone = solve_pnp(fpts, fpx, camera, previous=T, settings=self.settings,
                              planar=False)
        except RegistrationError:
            return 0.0
        if len(alone.inliers) < self.settings.min_feature_inliers:
            return 0.0
        return pose_distance(T, alone.T_cam_model, radius=JUMP_RADIUS_M)

    def _carried(self, res: PnPResult, *, seen: bool) -> PnPResult:
        """``res`` (the cue's pose, or a hidden cue's from features placed in the cue's
        frame) moved by the offset last measured beside the cue, while it holds: for
        ``carry_frames`` frames of a ``seen`` cue without features, and through a hidden
        cue (the tracker carries its features in the cue's frame meanwhile)."""
        if self._offset is None:
            return res
        if seen:
            self._offset_age += 1
            if self._offset_age > self.settings.carry_frames:
                self._offset = None
                return res
        return dataclasses.replace(res, T_cam_model=res.T_cam_model @ self._offset)

    def register(self, points_2d: np.ndarray, visible: np.ndarray, camera: CameraModel,
                 features: tuple[np.ndarray, np.ndarray] | None = None) -> FrameResult:
        """Register one frame from its tracked key points (N, 2) and visibility (N,), and
        the surface features' ``(pixels (M, 2), model points (M, 3))`` when there are any.

        While at least half the cue is seen and pins the pose down, it is solved with the
        features beside it, each cue point weighted ``seen_cue_weight`` times, or alone
        (moved by the features' last difference from it) when there are none; with less,
        cue points and features are solved together, each cue point weighted
        ``cue_weight`` times, and enough agreeing features give a pose for the hidden
        cue, reported DEGRADED unless the cue points seen confirm it
        (:meth:`_cue_confirms`). A cue seen but solved with the features is DEGRADED
        where the features alone give another pose (:meth:`_features_disagree`).
        """
        n = len(self.points_3d)
        self.continuity.age += 1
        checked = _checked(points_2d, visible, n)
        if isinstance(checked, FrameResult):
            return checked
        points_2d, visible, counts = checked
        obj, img = self.points_3d[visible], points_2d[visible]
        k, w = len(obj), self.settings.cue_weight
        fpx, fpts = (np.zeros((0, 2)), np.zeros((0, 3))) if features is None else (
            np.asarray(features[0], np.float64).reshape(-1, 2),
            np.asarray(features[1], np.float64).reshape(-1, 3))
        counts['num_features'] = len(fpx)
        # The cue, anchored to the key frame, leads: the features drift a little over
        # time. They join it at their own weight when too little of it is seen, when it
        # gives no pose, or when what is seen does not pin the pose down (a small cue, an
        # open stroke: its pose fits it and is still far off elsewhere on the organ).
        joined = len(fpx) > 0 and k < max(self.settings.min_inliers, n / 2)
        res = error = cue_spread = None
        beside = None
        if not joined:
            try:
                res = solve_pnp(obj, img, camera, previous=self.continuity.previous,
                                refine_previous=self.continuity.fresh,
                                settings=self.settings)
            except RegistrationError as exc:
                error = exc
            if res is not None and len(fpx):
                cue_spread = spread_m(camera, res.T_cam_model, obj[res.inliers])
            joined = len(fpx) > 0 and (res is None or cue_spread > self.join_spread_m)
            if res is not None and len(fpx) and not joined and self.settings.seen_cue_weight \
                    and well_seen(k, n) and res.rms_px <= WELL_TRACKED_RMS_PX:
                beside = self._beside_seen_cue(obj, img, fpx, fpts, camera, res)
                if beside is not None:
                    res, joined, w, cue_spread = beside, True, self.settings.seen_cue_weight, None
        if joined and beside is None:
            try:
                res = solve_pnp(np.vstack([np.tile(obj, (w, 1)), fpts]),
                                np.vstack([np.tile(img, (w, 1)), fpx]), camera,
                                previous=self.continuity.previous,
                                refine_previous=self.continuity.fresh, settings=self.settings)
            except RegistrationError as exc:
                # The cue's own pose, if it had one, stands (doubted if it spreads).
                joined, error = False, exc if res is None else error
        if res is None:
            self._offset = None
            return FrameResult(RegistrationState.LOST, None, message=str(error), **counts)
        if beside is None:
            res = self._carried(res, seen=not joined)
        m = len(fpx) if joined else 0
        jump_factor, jump_message, rejected = self.continuity.judge(res.T_cam_model)
        if rejected:
            self._offset = None
            return FrameResult(RegistrationState.LOST, None, message=jump_message,
                               rms_px=res.rms_px, **counts)
        on_cue = np.unique(res.inliers[res.inliers < w * k] % k) if m and k else \
            res.inliers[res.inliers < k]
        on_features = res.inliers[res.inliers >= w * k] - w * k if m else np.zeros(0, int)
        inliers, feature_inliers = len(on_cue), len(on_features)
        # The cue's own pose was measured already when the features did not join it.
        spread = cue_spread if cue_spread is not None and not m else spread_m(
            camera, res.T_cam_model, np.vstack([obj[on_cue], fpts[on_features]]))
        loose = spread > self.doubt_spread_m
        # Without the cue the pose is the features' alone: they cover a wide area of the
        # model, where a hand alignment that is off (or a model that does not fit the
        # tissue) shows as the view turns. Such a pose is drawn, doubted, unless the part
        # of the cue that is seen confirms it.
        cue_short = inliers < max(4, n / 2)
        from_features = cue_short and feature_inliers >= self.settings.min_feature_inliers
        confirmed = from_features and self._cue_confirms(obj, img, camera, res.T_cam_model)
        cue_hidden = from_features and not confirmed
        # A cue seen but not pinning the pose down, solved with the features: the
        # features alone must agree with that pose.
        disagree = 0.0
        if m >= self.settings.min_feature_inliers and not cue_short and beside is None \
                and self.settings.confirm_features_mm:
            disagree = self._features_disagree(fpx, fpts, camera, res.T_cam_model)
        apart = disagree > self.settings.confirm_features_mm * 1e-3
        few = res.rms_px > self.degraded_rms_px or (cue_short and not from_features)
        ambiguous = res.num_candidates > 1 and res.margin < self.settings.ambiguity_ratio
        share = (inliers + feature_inliers) / (n + m)
        confidence = share * float(np.clip(1 - res.rms_px / self.settings.max_rms_px, 0, 1)) \
            * (0.5 if ambiguous else 1.0) * jump_factor
        features_text = f'{feature_inliers} of {m} features, ' if m else ''
        messages = [f'{inliers} of {n} points, {features_text}{res.rms_px:.2f} px'] if few \
            else []
        if cue_hidden:
            messages.append(f'cue hidden: pose from {feature_inliers} surface features')
        elif confirmed:
            messages.append(f'{k} cue points seen where the pose of {feature_inliers} '
                            'surface features puts them')
        if apart:
            messages.append(f'the cue and {m} surface features disagree: their poses lie '
                            f'{disagree * 1e3:.1f} mm apart')
        if loose:
            messages.append(f'pose poorly constrained: {spread * 1e3:.1f} mm at 1 px')
        messages += [jump_message] if jump_message else []
        if ambiguous:
            messages.append(f'planar solutions {res.margin:.2f}x apart')
        return FrameResult(
            RegistrationState.DEGRADED if few or cue_hidden or apart or jump_message or loose
            else RegistrationState.REGISTERED,
            res.T_cam_model, confidence=confidence, rms_px=res.rms_px, num_inliers=inliers,
            num_solutions=res.num_candidates, solution_index=res.chosen,
            solution_margin=res.margin, message='; '.join(messages),
            num_feature_inliers=feature_inliers, **counts)


class SilhouetteRegistrar:
    """Registration of a sequence by a silhouette method (``silhouette``, ``lm``, ``hybrid``).

    Each frame's target mask is the polyline through the tracked key points, drawn as wide
    as on the key frame times the cue's change of size in the image (the drawn width is in
    pixels, the ribbon's in metres); the previous pose is the start.

    Args:
        method: one of :data:`.single.METHODS` other than ``pnp``.
        ribbon: ``(vertices, faces)`` of the cue on the model (:func:`..case.cue_ribbon`).
        points_3d: (N, 3) the cues' 3D key points.
        cues: the case's cues (their point counts, ``closed`` and ``width_px``).
        keyframe_T_cam_model: the first start pose.
        degraded_iou: below this silhouette IoU a pose is DEGRADED.
        max_jump_m: a pose that moved more than this from the previous one is DEGRADED.
        reject_jump_m: a pose that moved more than this is not shown (LOST) until a second
            frame confirms it.
        reject_iou: a pose whose silhouette IoU is below this is not shown (LOST) and is not
            the next frame's start.

    Confidence: the silhouette IoU, halved on a jump.
    """

    def __init__(self, method: str, ribbon, points_3d: np.ndarray, cues,
                 keyframe_T_cam_model: np.ndarray, *, settings=None,
                 degraded_iou: float = 0.6, max_jump_m: float = 0.01,
                 reject_jump_m: float = 0.03, reject_iou: float = 0.2):
        from .single import MethodSettings   # torch only where a silhouette method runs
        self.method = method
        self.vertices, self.faces = ribbon
        self.points_3d = np.asarray(points_3d, dtype=np.float64).reshape(-1, 3)
        self.cues = tuple(cues)
        self.settings = settings or MethodSettings()
        self.degraded_iou, self.reject_iou = degraded_iou, reject_iou
        self.continuity = _Continuity(keyframe_T_cam_model, max_jump_m, reject_jump_m)
        self.key_points = np.vstack([c.points_px for c in self.cues])   # the drawing
        self.key_length = self._length(self.key_points)

    def _length(self, points: np.ndarray) -> float:
        total, start = 0.0, 0
        for cue in self.cues:
            p = points[start:start + len(cue.points_px)]
            start += len(cue.points_px)
            total += float(polyline_arc(p, cue.closed)[1][-1])
        return total

    def warm_up(self, camera: CameraModel) -> None:
        """Register the key frame's own drawing once and forget the result: the first
        silhouette registration sets up torch (memory and most of a second), which should
        not fall on the first real frame."""
        previous = self.continuity.previous
        self.register(self.key_points, np.ones(len(self.key_points), bool), camera)
        self.continuity.previous = previous

    def register(self, points_2d: np.ndarray, visible: np.ndarray, camera: CameraModel,
                 start: np.ndarray | None = None) -> FrameResult:
        """Register one frame from its tracked key points (N, 2) and visibility (N,).

        ``start`` (``hybrid``): this frame's pose found already (the pose shown: PnP's on
        the same points, corrected); the silhouette and the points refine it instead of
        PnP solving again."""
        from .single import FrameInput, register_frame
        checked = _checked(points_2d, visible, len(self.points_3d))
        if isinstance(checked, FrameResult):
            return checked
        points_2d, visible, counts = checked
        if not np.all(np.isfinite(points_2d)):
            return FrameResult(RegistrationState.LOST, None, message='key points hold NaN',
                               **counts)
        if camera.distorted:   # the silhouette methods render through K alone
            points_2d, camera = camera.ideal_pixels(points_2d), camera.pinhole()
        zoom = self._length(points_2d) / max(self.key_length, 1e-9)
        cues = [dataclasses.replace(c, width_px=c.width_px * zoom) for c in self.cues]
        # The stroke's edge is where the anti-aliased line covers half a pixel: its faint
        # fringe is not the cue (a silhouette fit would widen the ribbon to cover it).
        mask = draw_cue_mask((camera.height, camera.width), cues, points_2d) >= 128
        frame = FrameInput(camera, self.vertices, self.faces, mask, self.points_3d[visible],
                           points_2d[visible],
                           self.continuity.previous if start is None else start)
        try:
            res = register_frame(self.method, frame, self.settings, solve=start is None)
        except RegistrationError as exc:
            return FrameResult(RegistrationState.LOST, None, message=str(exc), **counts)
        if not res.iou >= self.reject_iou:
            return FrameResult(RegistrationState.LOST, None, loss=res.loss, message=(
                f'pose not shown: silhouette IoU {res.iou:.2f}'), **counts)
        jump_factor, jump_message, rejected = self.continuity.judge(res.T_cam_model)
        if rejected:
            return FrameResult(RegistrationState.LOST, None, loss=res.loss,
                               message=jump_message, **counts)
        low = not res.iou >= self.degraded_iou
        messages = ([f'silhouette IoU {res.iou:.2f}'] if low else []) + \
            ([jump_message] if jump_message else [])
        return FrameResult(
            RegistrationState.DEGRADED if low or jump_message else RegistrationState.REGISTERED,
            res.T_cam_model, confidence=float(np.nan_to_num(res.iou)) * jump_factor,
            rms_px=res.rms_px, loss=res.loss, num_inliers=int(visible.sum()),
            message='; '.join(messages), **counts)
