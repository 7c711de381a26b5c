"""PnP-RANSAC with refinement, keeping both solutions of a near-planar cue.

A cue drawn on an organ is nearly planar, and a planar target has two poses that explain
its image almost equally well (the paper's flips). Both are kept (IPPE on the best-fit
plane, each refined with Levenberg-Marquardt on the true 3D points) together with the
refinement of the previous pose; among the candidates whose reprojection error is close to
the best, the one closest to the previous pose wins.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import RegistrationError
from ..geometry import (CameraModel, pose_distance, pose_from_rvec_tvec, reprojection_rms_px,
                        rvec_tvec_from_pose)

__all__ = ['PnPSettings', 'PnPResult', 'solve_pnp', 'well_seen']


# A cue seen this well (most of its points, fitting one pose within this many pixels
# RMS) leads: the tracker places the surface features by its pose, and features beside
# it join it only at seen_cue_weight. One definition for the tracker and the registration.
WELL_SEEN_SHARE = 0.75
WELL_SEEN_MIN_POINTS = 6
WELL_TRACKED_RMS_PX = 2.0


def well_seen(seen: int, total: int) -> bool:
    """Whether ``seen`` of a cue's ``total`` points are enough for it to lead."""
    return seen >= max(WELL_SEEN_MIN_POINTS, WELL_SEEN_SHARE * total)


@dataclass(frozen=True)
class PnPSettings:
    """PnP options."""

    ransac_threshold_px: float = 3.0
    ransac_iterations: int = 300
    ransac_confidence: float = 0.999
    min_inliers: int = 4
    min_points_with_prior: int = 3   # with fewer than min_inliers points, refine the previous
                                     # pose on this many (no RANSAC, no outlier check)
    max_rms_px: float = 3.0          # a pose explaining the points worse than this fails
    ambiguity_ratio: float = 2.0     # candidates within this factor of the best rms compete
    ambiguity_slack_px: float = 0.5  # ... or within this many pixels of it
    continuity_radius_m: float = 0.03  # lever arm turning rotation into metres
    distinct_m: float = 0.002        # candidates closer than this are the same solution
    cue_weight: int = 3              # each cue point counts as this many surface features
    seen_cue_weight: int = 0         # ... where the cue is seen well and features join it
                                     # (0: they do not; tracker surface.beside_every sends them)
    carry_frames: int = 15           # the cue's offset from the features holds this long
    min_feature_inliers: int = 20    # this many agreeing features pose a hidden cue
    # A features' pose is REGISTERED, not doubted, when this many of the cue's points are
    # seen, each within confirm_cue_mm of where the pose puts it.
    confirm_cue_points: int = 2
    confirm_cue_mm: float = 1.5
    # A cue seen but solved with the features (it does not pin the pose down) is
    # REGISTERED only where the features alone give a pose within confirm_features_mm of
    # the joint one (at the registration's jump radius; 0: not checked).
    confirm_features_mm: float = 1.5
    # How well the points pin the pose down (geometry.pose_spread_m, at 1 px): a cue that
    # spreads more than join_spread_mm is solved with the surface features when there are
    # any, and a pose that spreads more than doubt_spread_mm is doubted.
    join_spread_mm: float = 3.0
    doubt_spread_mm: float = 6.0

    def __post_init__(self):
        if self.min_inliers < 4:
            raise RegistrationError('min_inliers must be at least 4')
        if not 3 <= self.min_points_with_prior <= self.min_inliers:
            raise RegistrationError('min_points_with_prior must be in 3..min_inliers')
        if not self.ransac_threshold_px > 0 or not self.max_rms_px > 0:
            raise RegistrationError('PnP thresholds must be positive')
        if self.cue_weight < 1 or self.seen_cue_weight < 0 or self.carry_frames < 0 or \
                self.min_feature_inliers < 4 or self.confirm_cue_points < 1 or \
                not self.confirm_cue_mm >= 0 or not self.confirm_features_mm >= 0 or \
                not 0 < self.join_spread_mm <= self.doubt_spread_mm:
            raise RegistrationError('cue_weight >= 1, seen_cue_weight and carry_frames >= 0, '
                                    'min_feature_inliers >= 4, confirm_cue_points >= 1, '
                                    'confirm_cue_mm and confirm_features_mm >= 0 and '
                                    '0 < join_spread_mm <= doubt_spread_mm are required')


@dataclass(frozen=True)
class PnPResult:
    """The chosen pose and how it was chosen."""

    T_cam_model: np.ndarray       # (4, 4)
    inliers: np.ndarray           # indices into the input points
    rms_px: float                 # reprojection RMS over the inliers
    num_candidates: int           # distinct candidate poses compared
    chosen: int                   # 0 when the winner is also the lowest-error candidate
    margin: float                 # runner-up's rms over the winner's; nan if none


def _refine(obj, img, T, camera) -> np.ndarray | None:
    rvec, tvec = rvec_tvec_from_pose(T)
    try:
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec)
    except cv2.error:
        return None
    T = pose_from_rvec_tvec(rvec, tvec)
    if not np.all(np.isfinite(T)):
        return None
    return T


def _planar_candidates(obj, img, camera) -> list[np.ndarray]:
    """Both IPPE solutions for the points flattened onto their best-fit plane."""
    centroid = obj.mean(0)
    _, _, vt = np.linalg.svd(obj - centroid)
    flat = obj - np.outer((obj - centroid) @ vt[2], vt[2])
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(flat, img, camera.K, camera.dist,
                                                 flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return []
    return [pose_from_rvec_tvec(r, t) for r, t in zip(rvecs[:n], tvecs[:n])]


def _refine_previous(obj, img, camera, previous, index, settings) -> PnPResult:
    """Too few points for RANSAC: the pose nearest the previous one that fits them."""
    T = _refine(obj, img, np.asarray(previous, dtype=np.float64), camera)
    if T is None or np.any((obj @ T[:3, :3].T + T[:3, 3])[:, 2] <= 0):
        raise RegistrationError(f'{len(obj)} key points do not fit a pose near the previous')
    rms = reprojection_rms_px(camera, T, obj, img)
    if rms > settings.max_rms_px:
        raise RegistrationError(f'{len(obj)} key points fit the previous pose with '
                                f'{rms:.2f} px RMS (limit {settings.max_rms_px} px)')
    return PnPResult(T, index, rms, 1, 0, float('nan'))


def solve_pnp(points_3d: np.ndarray, points_2d: np.ndarray, camera: CameraModel, *,
              previous: np.ndarray | None = None, refine_previous: bool = True,
              settings: PnPSettings = PnPSettings(), planar: bool = True) -> PnPResult:
    """Estimate ``T_cam_model`` from 2D-3D key-point correspondences.

    Args:
        points_3d: (N, 3) model-frame points, metres.
        points_2d: (N, 2) their observed pixels.
        camera: intrinsics and distortion.
        previous: the previous frame's pose, for continuity (None on the first frame);
            with it, ``min_points_with_prior`` points are enough (refined from it).
        refine_previous: False where ``previous`` is too old to refine from (the camera
            moved on): too few points are then refused.
        settings: options.
        planar: compare the two solutions of the points flattened onto a plane too (the
            ambiguity of a small, nearly flat cue; points spread over a curved organ
            have none, and the comparison costs about as much as the rest of the solve).

    Returns:
        The chosen pose with its inliers and the candidates' comparison.

    Raises:
        RegistrationError: too few points or inliers, or no pose explains the points.
    """
    obj = np.ascontiguousarray(points_3d, dtype=np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(points_2d, dtype=np.float64).reshape(-1, 2)
    if len(obj) != len(img):
        raise RegistrationError(f'{len(obj)} 3D points but {len(img)} 2D points')
    finite = np.all(np.isfinite(obj), 1) & np.all(np.isfinite(img), 1)
    index = np.flatnonzero(finite)
    obj, img = obj[index], img[index]
    if len(index) < settings.min_inliers:
        if previous is None or not refine_previous or \
                len(index) < settings.min_points_with_prior:
            raise RegistrationError(f'{len(index)} usable key points, PnP needs '
                                    f'{settings.min_inliers}')
        return _refine_previous(obj, img, camera, previous, index, settings)

    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, camera.K, camera.dist, iterationsCount=settings.ransac_iterations,
            reprojectionError=settings.ransac_threshold_px,
            confidence=settings.ransac_confidence, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error as exc:      # degenerate points (all on a line, repeated)
        raise RegistrationError(f'PnP-RANSAC refused the points: {exc.err}') from None
    if not ok or inl is None or len(inl) < settings.min_inliers:
        raise RegistrationError(f'PnP-RANSAC found {0 if inl is None else len(inl)} inliers, '
                                f'needs {settings.min_inliers}')
    inl = inl.ravel()
    o, p = obj[inl], img[inl]

    seeds = [pose_from_rvec_tvec(rvec, tvec)] + (_planar_candidates(o, p, camera)
                                                  if planar else [])
    if previous is not None:
        seeds.append(np.asarray(previous, dtype=np.float64))
    candidates: list[tuple[np.ndarray, float]] = []
    r = settings.continuity_radius_m
    for seed in seeds:
        T = _refine(o, p, seed, camera)
        if T is None or np.any((o @ T[:3, :3].T + T[:3, 3])[:, 2] <= 0):
            continue   # behind the camera
        if any(pose_distance(T, c, radius=r) < settings.distinct_m for c, _ in candidates):
            continue
        candidates.append((T, reprojection_rms_px(camera, T, o, p)))
    if not candidates:
        raise RegistrationError('no PnP candidate puts the cue in front of the camera')

    candidates.sort(key=lambda c: c[1])
    best_rms = candidates[0][1]
    limit = max(best_rms * settings.ambiguity_ratio, best_rms + settings.ambiguity_slack_px)
    admissible = [i for i, (_, e) in enumerate(candidates) if e <= limit]
    chosen = 0
    if previous is not None and len(admissible) > 1:
        chosen = min(admissible, key=lambda i: pose_distance(candidates[i][0], previous,
                                                             radius=r))
    T, rms = candidates[chosen]
    if rms > settings.max_rms_px:
        raise RegistrationError(f'best PnP pose reprojects the cue with {rms:.2f} px RMS '
                                f'(limit {settings.max_rms_px} px)')
    others = [e for i, (_, e) in enumerate(candidates) if i != chosen]
    margin = min(others) / max(rms, 1e-9) if others else float('nan')
    return PnPResult(T, index[inl], rms, len(candidates), chosen, float(margin))
