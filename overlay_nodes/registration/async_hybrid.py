"""PnP on every frame, the silhouette refinement behind it: every frame a pose at PnP's
rate, with the refinement's correction carried forward.

The hybrid method (PnP, then the silhouette and key points together) takes tens of
milliseconds, so in a stream it poses only the frames it is free for. Here PnP poses every
frame in the caller's thread; the newest frame is handed to a worker that refines it
(latest frame wins). The refinement starts from the pose shown and refines it by the
silhouette and PnP's own points (``silhouette.keypoint_weight`` weighs them: the mask is
drawn from those points, so where they are precise they should lead). Its correction is
kept in the model frame, ``D = inv(T_pnp) @ T_refined``: what it corrects is the cue's 3D
points (cast once on the key frame), which move with the model. Each later frame is shown
at ``T_pnp @ D``. Only a frame whose cue points are all tracked and all PnP's inliers is
refined: where some are predicted (hidden, lost) or off (an outlier), or PnP took the
surface features, a mask drawn through them is no evidence; the correction from before
carries on.

A correction larger than ``max_correction_m`` (points 3 cm from the model origin) is taken
for a failed refinement and dropped; a frame PnP could not pose has no pose.

The correction follows the model's offset, which changes slowly, so a frame is refined at
most every ``period_s`` of stream time (the frames' stamps): a refinement on every frame
would take a core from the stages a display waits on. The refiner's first call (torch's
set-up) runs in the worker too, so the first frames are posed by PnP meanwhile.
"""
from __future__ import annotations

import dataclasses
import threading

import numpy as np

from ..geometry import CameraModel, invert_pose, pose_distance
from .frames import JUMP_RADIUS_M, FrameResult, PnPRegistrar, RegistrationState
from .worker import LatestWorker

__all__ = ['AsyncHybridRegistrar']


class AsyncHybridRegistrar:
    """Args:
        pnp: the per-frame registrar.
        refiner: a :class:`.frames.SilhouetteRegistrar` of method ``hybrid``.
        max_correction_m: the largest correction applied.
        period_s: a frame is refined at most this often (stream seconds; 0: every frame
            the worker is free for).
        nice: the worker thread's added niceness (it yields the cores to the display).
        camera: where given, the refiner's first call is made in the worker first.
    """

    method = 'async_hybrid'

    def __init__(self, pnp: PnPRegistrar, refiner, *, max_correction_m: float = 0.005,
                 period_s: float = 0.0, nice: int = 5, on_error=lambda exc: None,
                 camera: CameraModel | None = None):
        self.pnp, self.refiner = pnp, refiner
        self.max_correction_m, self.period_s = max_correction_m, period_s
        self._last_s: float | None = None     # the stamp of the frame refined last
        self.points_3d = pnp.points_3d
        self._lock = threading.Lock()
        self._correction = np.eye(4)
        self.refined = 0                  # refinements done (their corrections applied)
        self.dropped = 0                  # refinements whose correction was dropped
        self._progress = threading.Condition()
        self._submitted = self._finished = 0     # frames handed over; refined or replaced
        self._on_error = on_error
        self.worker = LatestWorker(self._refine, self._failed, nice=nice, setup=None if
                                   camera is None else lambda: self._warm_up(camera))
        self.worker.start()

    @property
    def correction(self) -> np.ndarray:
        with self._lock:
            return self._correction.copy()

    def register(self, points_2d: np.ndarray, visible: np.ndarray, camera: CameraModel,
                 features: tuple[np.ndarray, np.ndarray] | None = None,
                 stamp_s: float | None = None) -> FrameResult:
        """This frame's pose: PnP's, corrected by the newest refinement. The frame is then
        handed to the refinement (replacing one that waits) if its cue points are all
        tracked and PnP's inliers, PnP did not take the surface features, and ``period_s``
        has passed since the last one handed over (``stamp_s``: the frame's stamp; None:
        always)."""
        res = self.pnp.register(points_2d, visible, camera, features)
        if res.T_cam_model is None:
            return res
        D = self.correction
        due = stamp_s is None or self._last_s is None or \
            not 0 <= stamp_s - self._last_s < self.period_s
        # A mask drawn through predicted points, or through one PnP took for an outlier,
        # is no evidence.
        if res.num_feature_inliers or res.num_inliers < res.num_points or not due:
            return dataclasses.replace(res, T_cam_model=res.T_cam_model @ D)
        self._last_s = stamp_s
        with self._progress:
            self._submitted += 1
            if self.worker.submit((np.array(points_2d, np.float64), np.array(visible, bool),
                                   camera, res.T_cam_model)) is not None:
                self._finished += 1      # the frame it replaced will not be refined
        return dataclasses.replace(res, T_cam_model=res.T_cam_model @ D)

    def wait_idle(self, timeout: float) -> bool:
        """Wait until the refinement has caught up with the newest frame (tests, replay
        ends); returns whether it did within ``timeout`` seconds."""
        with self._progress:
            return self._progress.wait_for(lambda: self._finished >= self._submitted,
                                           timeout)

    def _refine(self, item) -> None:
        points_2d, visible, camera, T_pnp = item
        try:
            start = self.refiner.continuity.previous = T_pnp @ self.correction
            r = self.refiner.register(points_2d, visible, camera, start=start)
            if r.T_cam_model is None or r.state != RegistrationState.REGISTERED:
                self.dropped += 1
                return
            D = invert_pose(T_pnp) @ r.T_cam_model
            if pose_distance(np.eye(4), D, radius=JUMP_RADIUS_M) > self.max_correction_m:
                self.dropped += 1
                return
            with self._lock:
                self._correction = D
            self.refined += 1
        finally:
            with self._progress:
                self._finished += 1
                self._progress.notify_all()

    def _warm_up(self, camera: CameraModel) -> None:
        try:      # no refinement was asked for yet: a failure here drops none
            self.refiner.warm_up(camera)
        except Exception as exc:  # noqa: BLE001 (the refinements may still work)
            self._on_error(exc)

    def _failed(self, exc: Exception) -> None:
        self.dropped += 1
        self._on_error(exc)
