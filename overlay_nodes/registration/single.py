"""Single-frame 2D-3D registration of a cue: every method behind one function.

Convention: poses are ``T_cam_model`` 4x4 in metres; ``T_init`` is the initial guess (in a
sequence, the previous frame's pose).

Methods:
    ``pnp``: PnP-RANSAC on the key points, both planar solutions kept, the one nearest
        ``T_init`` chosen (:mod:`.pnp`).
    ``silhouette``: the paper's method, Adam on the soft-silhouette MSE from ``T_init``.
    ``lm``: this project's silhouette refinement, coarse-to-fine Levenberg-Marquardt from
        ``T_init``, silhouette only.
    ``hybrid``: PnP-RANSAC, then the LM refinement on silhouette and key points together.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import RegistrationError
from ..geometry import CameraModel
from .methods import METHODS
from .pnp import PnPSettings, solve_pnp
from .silhouette import AdamSettings, LMSettings, SilhouetteProblem, fit_adam, fit_lm

__all__ = ['METHODS', 'FrameInput', 'MethodSettings', 'SingleResult', 'register_frame']


@dataclass(frozen=True)
class FrameInput:
    """What one frame offers: the cue, its mask and key points, and a start pose."""

    camera: CameraModel
    cue_vertices: np.ndarray          # (V, 3) model frame
    cue_faces: np.ndarray             # (F, 3)
    mask: np.ndarray | None           # (H, W), nonzero on the cue
    keypoints_3d: np.ndarray          # (N, 3)
    keypoints_2d: np.ndarray          # (N, 2)
    T_init: np.ndarray                # (4, 4)
    occluder: tuple[np.ndarray, np.ndarray] | None = None   # the organ (vertices, faces)


@dataclass(frozen=True)
class MethodSettings:
    """Options of every method, frozen together."""

    pnp: PnPSettings = PnPSettings()
    adam: AdamSettings = AdamSettings()
    lm: LMSettings = LMSettings()
    # From a PnP start one sharp level is enough; the key points replace the prior, and an
    # unknown occluder is looked for at once (the start is near).
    hybrid: LMSettings = LMSettings(levels=((160, 0.5, 2),), prior_weight=0.0,
                                    align_centroid=False, occlusion_px=6.0,
                                    occlusion_from_level=0)
    # Where PnP finds no pose, or its refined silhouette agrees poorly with the mask (few or
    # wrong key points), ``hybrid`` also runs the whole coarse-to-fine refinement from the
    # start pose, key points included, and keeps the pose whose silhouette agrees better.
    hybrid_retry_iou: float = 0.9
    hybrid_from_start: LMSettings = LMSettings()


@dataclass(frozen=True)
class SingleResult:
    """A frame's pose and the figures of merit the method measured."""

    T_cam_model: np.ndarray
    method: str
    loss: float = float('nan')        # silhouette MSE (silhouette methods)
    iou: float = float('nan')         # silhouette IoU on the render grid
    rms_px: float = float('nan')      # key point reprojection RMS (PnP)
    renders: int = 0
    extra: dict = field(default_factory=dict, repr=False)


def _problem(frame: FrameInput, *, keypoints: bool, seamless: bool = True
             ) -> SilhouetteProblem:
    if frame.mask is None:
        raise RegistrationError('a silhouette method needs a mask')
    return SilhouetteProblem(frame.cue_vertices, frame.cue_faces, frame.camera.K, frame.mask,
                             keypoints_3d=frame.keypoints_3d if keypoints else None,
                             keypoints_2d=frame.keypoints_2d if keypoints else None,
                             seamless=seamless, occluder=frame.occluder)


def register_frame(method: str, frame: FrameInput,
                   settings: MethodSettings = MethodSettings(), *,
                   solve: bool = True) -> SingleResult:
    """Register one frame with ``method`` (one of :data:`METHODS`).

    ``solve=False``: ``hybrid`` takes ``T_init`` for the pose found already (on the same
    key points: PnP's, or the pose shown) and only refines it.

    Raises:
        RegistrationError: the method found no pose (too few points, an empty mask...).
    """
    if method not in METHODS:
        raise RegistrationError(f'unknown method {method!r}; choose one of {", ".join(METHODS)}')
    T_init = np.asarray(frame.T_init, dtype=np.float64)
    if method == 'pnp':
        res = solve_pnp(frame.keypoints_3d, frame.keypoints_2d, frame.camera,
                        previous=T_init, settings=settings.pnp)
        return SingleResult(res.T_cam_model, method, rms_px=res.rms_px)
    if method == 'silhouette':
        # The paper's method as published: plain SoftRas edges (seams and all).
        fit = fit_adam(_problem(frame, keypoints=False, seamless=False), T_init,
                       settings.adam)
    elif method == 'lm':
        fit = fit_lm(_problem(frame, keypoints=False), T_init, settings.lm)
    elif solve:
        return _hybrid(frame, T_init, settings)
    else:    # hybrid from its PnP pose, found already
        fit = fit_lm(_problem(frame, keypoints=True), T_init, settings.hybrid)
    return SingleResult(fit.T_cam_model, method, fit.loss, fit.iou, renders=fit.renders)


def _hybrid(frame: FrameInput, T_init: np.ndarray, settings: MethodSettings) -> SingleResult:
    """PnP, then one sharp silhouette level from its pose; from the start pose through every
    level instead where PnP failed or its silhouette agrees poorly (IoU on the trusted
    pixels), keeping the better-agreeing pose."""
    problem = _problem(frame, keypoints=True)
    fit, rms, renders = None, float('nan'), 0
    try:
        pnp = solve_pnp(frame.keypoints_3d, frame.keypoints_2d, frame.camera,
                        previous=T_init, settings=settings.pnp)
        fit, rms = fit_lm(problem, pnp.T_cam_model, settings.hybrid), pnp.rms_px
        renders = fit.renders
    except RegistrationError:
        pass    # no PnP pose (too few or inconsistent key points), or no refinement from it
    if fit is None or fit.iou < settings.hybrid_retry_iou:
        alt = fit_lm(problem, T_init, settings.hybrid_from_start)
        renders += alt.renders
        if fit is None or alt.iou > fit.iou:
            fit, rms = alt, float('nan')
    return SingleResult(fit.T_cam_model, 'hybrid', fit.loss, fit.iou, rms, renders)
