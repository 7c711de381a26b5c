"""What exact tracks would give: the TRE of the rigid pose fitted to them.

The key frame is aligned by hand, off by millimetres, and the tissue breathes. A point's
3D position comes from the ray through its pixel cast onto the model at that misaligned
pose, so it lies beside the tissue point it stands for, and the tissue moves under it
non-rigidly. Even where every point is followed to the exact pixel, the rigid pose that
fits them best lies off the key frame's error, by an amount the recording decides: on a
breathing recording it can lie far above the key frame's TRE.

:func:`tracking_bound` computes that pose on every frame of a suite recording from its
ground truth and its generator's breathing: the exact projections of (a) the cue's
points and (b) points spread over the organ's face in the key frame, each with its 3D
point cast at the case's key pose, solved by PnP (the reprojection error's least
squares, from the last frame's pose). What lies between the product's TRE and this bound
is the tracker's and the registration's; what lies between the bound and the key frame's
TRE is the recording's. It is a reference, not a strict floor: a registration that
weighs or drops points otherwise than least squares can land nearer the truth.
:func:`exact_tracks_tre` gives the same per frame: the suite counts the frames shown
REGISTERED far off where neither set of exact tracks would be near (beyond any rigid pose
from these points) apart from the rest (the method's).

Convention: TRE in millimetres over points inside the registration target.
"""
from __future__ import annotations

import cv2
import numpy as np
import trimesh

from ..case import Case, cast_rays
from ..geometry import facing, pose_from_rvec_tvec, project_points, rvec_tvec_from_pose
from ..synthetic.conditions import Breathing
from ..synthetic.surgery import SurgerySpec
from .metrics import target_points, tre_mm

__all__ = ['tracking_bound', 'exact_tracks_tre', 'bound_medians', 'BOUND_GRID_PX',
           'EXACT_SETS']

BOUND_GRID_PX = 12       # spacing of the organ's points in the key frame (at 640 wide)
_MIN_POINTS = {'cue': 4, 'surface': 30}
EXACT_SETS = tuple(_MIN_POINTS)   # 'cue': the cue's points; 'surface': the organ's face


def tracking_bound(case: Case, spec: SurgerySpec, truth: dict[int, np.ndarray]) -> dict:
    """The median TRE of the rigid poses that exact tracks give (see the module).

    Args:
        case: the recording's case (its key pose is the hand alignment).
        spec: the recording's generator settings (its camera and breathing).
        truth: stamp ns -> the true ``T_cam_model``; the first stamp is the key frame.

    Returns:
        :func:`bound_medians` of :func:`exact_tracks_tre`.
    """
    return bound_medians(exact_tracks_tre(case, spec, truth))


def bound_medians(exact: dict[str, dict[int, float]]) -> dict:
    """``bound_cue_p50`` (the cue's points alone) and ``bound_surface_p50`` (points over
    the organ's face) of :func:`exact_tracks_tre`'s frames (those with enough points in
    view: 4 of the cue, 30 of the organ's), None where no frame has them."""
    return {f'bound_{name}_p50': float(np.median(list(tre.values()))) if tre else None
            for name, tre in exact.items()}


def exact_tracks_tre(case: Case, spec: SurgerySpec, truth: dict[int, np.ndarray]
                     ) -> dict[str, dict[int, float]]:
    """Per frame, the TRE (mm) of the rigid pose that exact tracks give: for each set of
    :data:`EXACT_SETS`, stamp ns -> TRE, on the frames after the key frame with enough of
    its points in view (arguments as :func:`tracking_bound`)."""
    camera = spec.camera()
    stamps = sorted(truth)
    T_key_true, T_key = truth[stamps[0]], case.keyframe_T_cam_model
    mesh = case.target_intersector.mesh
    targets = target_points(case.targets[0].mesh, 500)
    breathing = Breathing(spec.breathing_mm * 1e-3, spec.seed + 11)
    step = BOUND_GRID_PX * camera.width / 640
    u, v = np.meshgrid(np.arange(step / 2, camera.width, step),
                       np.arange(step / 2, camera.height, step))
    pixels = {'cue': np.vstack([c.points_px for c in case.cues]),
              'surface': np.column_stack([u.ravel(), v.ravel()])}
    out = {}
    for name, px in pixels.items():
        est, true = (cast_rays(case.target_intersector, T, camera, px)
                     for T in (T_key, T_key_true))
        hit = np.isfinite(est).all(axis=1) & np.isfinite(true).all(axis=1)
        est, true = est[hit], true[hit]
        normals = mesh.face_normals[trimesh.proximity.closest_point(mesh, true)[2]] \
            if len(true) else np.zeros((0, 3))
        tre, T = {}, T_key
        for stamp in stamps[1:]:
            T_true = truth[stamp]
            seen = breathing(true, (stamp - stamps[0]) / 1e9)
            uv, depth = project_points(camera, T_true, seen)
            ok = facing(T_true, seen, normals) & camera.in_view(uv, depth)
            if ok.sum() < _MIN_POINTS[name]:
                continue
            T = _pnp(est[ok], uv[ok], camera, T)
            tre[stamp] = tre_mm(T, T_true, targets)
        out[name] = tre
    return out


def _pnp(points: np.ndarray, pixels: np.ndarray, camera, T_guess: np.ndarray) -> np.ndarray:
    """The pose that fits ``points`` to ``pixels`` in least squares, from ``T_guess``."""
    rvec, tvec = rvec_tvec_from_pose(T_guess)
    _, rvec, tvec = cv2.solvePnP(points, pixels, camera.K, camera.dist, rvec.copy(),
                                 tvec.copy(), useExtrinsicGuess=True,
                                 flags=cv2.SOLVEPNP_ITERATIVE)
    return pose_from_rvec_tvec(rvec, tvec)
