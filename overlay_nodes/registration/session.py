"""The registration of one video: the cue made 3D once the camera is known, then a pose
per frame by the configured method.

What the registration node does, without ROS. The cue's rays are cast when the first
camera arrives (key points that came before it wait in :attr:`pending`, so the key frame
still gets its pose); the method is PnP or a silhouette method (:mod:`.frames`).

Convention: pixels ``(u, v)``; ``T_cam_model`` in metres.
"""
from __future__ import annotations

import collections
import dataclasses

import numpy as np

from ..case import Case, cast_cue_points, cue_ribbon
from ..cue_quality import cue_warnings
from ..geometry import CameraModel
from .async_hybrid import AsyncHybridRegistrar
from .frames import FrameResult, PnPRegistrar, RegistrationState, SilhouetteRegistrar
from .methods import INLINE_METHODS
from .pnp import PnPSettings

__all__ = ['RegistrationSession', 'method_settings']


def method_settings(pnp: PnPSettings, silhouette) -> object:
    """The per-frame options of every method: one sharp level from the previous pose
    (``silhouette`` is :class:`overlay_nodes.settings.SilhouetteSettings`).

    In a sequence ``hybrid`` runs one level whether PnP finds a pose or not (then from the
    previous pose) and does not retry: the frame's time is one level's, and a pose that
    agrees poorly is judged by the registrar (its IoU limits and the jump check). Its mask
    is drawn from the tracked points, so it has no unknown occluder to look for.
    """
    from .single import MethodSettings   # torch only where a silhouette method runs
    base = MethodSettings()
    level = ((silhouette.grid_px, silhouette.sigma, silhouette.iterations),)
    hybrid = dataclasses.replace(base.hybrid, levels=level, occlusion_from_level=1,
                                 keypoint_weight=silhouette.keypoint_weight)
    return MethodSettings(
        pnp=pnp,
        adam=dataclasses.replace(base.adam, grid_px=silhouette.grid_px,
                                 sigma=silhouette.sigma, steps=silhouette.adam_steps),
        lm=dataclasses.replace(base.lm, levels=level, align_centroid=False),
        hybrid=hybrid, hybrid_retry_iou=0.0, hybrid_from_start=hybrid)


class RegistrationSession:
    """Poses of the patient model through one video.

    Args:
        case: the loaded case.
        settings: :class:`overlay_nodes.settings.RegistrationSettings`.
        pnp: PnP options.
        silhouette: :class:`overlay_nodes.settings.SilhouetteSettings` (silhouette methods).
        pending: key points held until the camera is known, at most.
        on_error: called with the exception of a failed background refinement
            (``async_hybrid``).
    """

    def __init__(self, case: Case, settings, pnp: PnPSettings, silhouette, *,
                 pending: int = 30, on_error=lambda exc: None):
        self.case = case
        self.on_error = on_error           # a failure of a background refinement
        self.settings = settings
        self.pnp = pnp
        self.silhouette = silhouette
        self.camera: CameraModel | None = None
        self.registrar: PnPRegistrar | SilhouetteRegistrar | None = None
        self.pending: collections.deque = collections.deque(maxlen=pending)
        self.camera_change = ''            # how a later camera_info differed from the first
        case.target_intersector            # build the ray-casting tree before frames come

    @property
    def method(self) -> str:
        return self.settings.method

    @property
    def ready(self) -> bool:
        """Whether the cue is 3D and frames can be registered."""
        return self.registrar is not None

    def set_camera(self, camera: CameraModel) -> list[str]:
        """Make the cue 3D for this camera (the first one only) and build the registrar;
        returns the cue warnings to report. A later camera that differs from the first is
        noted (a warning the first time): the poses it would have changed are doubted.

        Raises:
            OverlayError: a ray that misses the model, or a cue without a ribbon.
        """
        if self.registrar is not None:
            change = camera.change_from(self.camera)
            if not change or self.camera_change:
                return []
            self.camera_change = change
            return [f'camera_info changed ({change}): the graph keeps the first camera, and '
                    'its poses are doubted until it is restarted']
        per_cue = cast_cue_points(self.case, camera)
        points_3d = np.concatenate(per_cue)
        warnings = [f'cue "{cue.name}": {w}' for cue, p3 in zip(self.case.cues, per_cue)
                    for w in cue_warnings(cue.points_px, cue.closed, p3,
                                          self.case.keyframe_T_cam_model)]
        s = self.settings
        registrar = pnp = None
        if s.method in INLINE_METHODS:
            registrar = pnp = PnPRegistrar(
                points_3d, self.case.keyframe_T_cam_model, settings=self.pnp,
                degraded_rms_px=s.degraded_rms_px, max_jump_m=s.max_jump_m,
                reject_jump_m=s.reject_jump_m)
        if s.method != 'pnp':
            registrar = SilhouetteRegistrar(
                'hybrid' if pnp else s.method, cue_ribbon(self.case, camera), points_3d,
                self.case.cues, self.case.keyframe_T_cam_model,
                settings=method_settings(self.pnp, self.silhouette),
                degraded_iou=s.degraded_iou, max_jump_m=s.max_jump_m,
                reject_jump_m=s.reject_jump_m, reject_iou=s.reject_iou)
            if pnp:    # its refiner's first call is made in its worker
                registrar = AsyncHybridRegistrar(pnp, registrar, on_error=self.on_error,
                                                 period_s=s.refine_period_s, camera=camera)
            else:
                registrar.warm_up(camera)
        self.camera, self.registrar = camera, registrar
        return warnings

    @property
    def num_points(self) -> int:
        return 0 if self.registrar is None else len(self.registrar.points_3d)

    def register(self, points_px: np.ndarray, visible: np.ndarray,
                 features: tuple[np.ndarray, np.ndarray] | None = None,
                 stamp_s: float | None = None) -> FrameResult:
        """One frame's pose from its key points (N, 2) and their visibility (N,), with
        the surface features' ``(pixels (M, 2), model points (M, 3))`` for PnP and the
        frame's stamp (seconds; ``async_hybrid`` refines at most every
        ``refine_period_s`` of it)."""
        if isinstance(self.registrar, AsyncHybridRegistrar):
            result = self.registrar.register(points_px, visible, self.camera, features,
                                             stamp_s)
        elif isinstance(self.registrar, PnPRegistrar):
            result = self.registrar.register(points_px, visible, self.camera, features)
        else:
            result = self.registrar.register(points_px, visible, self.camera)
        if self.camera_change and result.state == RegistrationState.REGISTERED:
            # Tracked through another lens or zoom than the one the cue was cast with,
            # the pose can fit well and be far off: shown, doubted.
            result = dataclasses.replace(result, state=RegistrationState.DEGRADED,
                                         message=f'camera_info changed: {self.camera_change}')
        return result
