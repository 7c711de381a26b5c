"""Per-frame registration with memory: the previous pose seeds and disambiguates the next."""
from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from ..errors import RegistrationError
from ..geometry import CameraModel
from .pnp import PnPSettings, solve_pnp

__all__ = ['RegistrationState', 'FrameResult', 'PnPRegistrar']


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
    num_points: int = 0
    num_visible: int = 0
    num_inliers: int = 0
    num_solutions: int = 0
    solution_index: int = 0
    solution_margin: float = float('nan')
    message: str = ''


class PnPRegistrar:
    """PnP registration of a sequence of frames.

    Args:
        points_3d: (N, 3) cue key points in the model frame (from the key frame's rays).
        keyframe_T_cam_model: the key frame's pose, the first frame's continuity prior.
        settings: PnP options.
        degraded_rms_px: above this RMS (or with fewer than half the points as inliers) a
            pose is reported DEGRADED rather than REGISTERED.
    """

    method = 'pnp'

    def __init__(self, points_3d: np.ndarray, keyframe_T_cam_model: np.ndarray, *,
                 settings: PnPSettings = PnPSettings(), degraded_rms_px: float = 1.5):
        self.points_3d = np.asarray(points_3d, dtype=np.float64).reshape(-1, 3)
        self.settings = settings
        self.degraded_rms_px = degraded_rms_px
        self.previous = np.asarray(keyframe_T_cam_model, dtype=np.float64)

    def register(self, points_2d: np.ndarray, visible: np.ndarray,
                 camera: CameraModel) -> FrameResult:
        """Register one frame from its tracked key points (N, 2) and visibility (N,)."""
        n = len(self.points_3d)
        points_2d = np.asarray(points_2d, dtype=np.float64).reshape(-1, 2)
        visible = np.asarray(visible, bool).ravel()
        if len(points_2d) != n or len(visible) != n:
            return FrameResult(RegistrationState.LOST, None, num_points=len(points_2d),
                               message=f'{len(points_2d)} key points for a cue of {n}')
        visible = visible & np.all(np.isfinite(points_2d), axis=1)
        counts = dict(num_points=n, num_visible=int(visible.sum()))
        try:
            res = solve_pnp(self.points_3d[visible], points_2d[visible], camera,
                            previous=self.previous, settings=self.settings)
        except RegistrationError as exc:
            return FrameResult(RegistrationState.LOST, None, message=str(exc), **counts)
        self.previous = res.T_cam_model
        inliers = len(res.inliers)
        degraded = res.rms_px > self.degraded_rms_px or inliers < max(4, n / 2)
        confidence = (inliers / n) * float(np.clip(1 - res.rms_px / self.settings.max_rms_px,
                                                   0, 1))
        return FrameResult(
            RegistrationState.DEGRADED if degraded else RegistrationState.REGISTERED,
            res.T_cam_model, confidence=confidence, rms_px=res.rms_px, num_inliers=inliers,
            num_solutions=res.num_candidates, solution_index=res.chosen,
            solution_margin=res.margin,
            message=f'{inliers} of {n} points, {res.rms_px:.2f} px' if degraded else '',
            **counts)
