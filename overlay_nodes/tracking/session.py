"""One tracking run of the cue: the key frame, the frames after it, and a resume.

What the tracker node does per frame, without ROS: it recognises the key frame (by stamp,
or by its index in a live stream), tracks the cue after it with the surface features
beside it (:mod:`.surface`), and keeps in a state folder what a restarted tracker
resumes from (:mod:`.resume_state`). A tracker restarted mid-replay, the key frame long
gone, predicts the cue's view on its first frame from the surface features (found again
against the kept key frame) or the kept camera and newest confident pose, and finds the
cue around that prediction.

Convention: pixels ``(u, v)``; ``T_cam_model`` in metres; times in seconds (monotonic).
"""
from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from ..case import Case, cast_cue_points
from ..errors import OverlayError
from ..geometry import CameraModel, invert_pose, pose_distance, project_points, transform_points
from ..imaging import read_gray_image
from ..registration.frames import JUMP_RADIUS_M, spread_m
from ..registration.pnp import WELL_TRACKED_RMS_PX, PnPSettings, well_seen
from ..render.lens import lens_map
from .resume_state import ResumeState
from .surface import SurfaceResult, SurfaceSettings, SurfaceTracker, fit_pose, predict_pose
from .tracker import KeypointTracker, TrackerSettings, TrackResult, homography_between
from .views import ModelSurface
from .work_scale import FrameRefiner, WorkScale

__all__ = ['TrackingSession', 'TrackingState', 'FrameOutcome', 'VIEW_KEEP_PERIOD_S']

# The confident pose is kept at most this often: each write costs some of the tracker's
# frame time, and a restart takes longer than this anyway.
VIEW_KEEP_PERIOD_S = 0.2
# A well-seen cue (registration.pnp.well_seen) gives the pose alone, unless that pose is
# one the registration solves with the features (its join_spread_mm): a small cue or an
# open stroke fits a pose that is still far off elsewhere on the organ.
WELL_CONSTRAINED_M = PnPSettings.join_spread_mm * 1e-3
# The features' frame is corrected into the cue's by at most this much (points 3 cm from
# the model origin, as the registration's jumps are measured): more means one of the two
# poses was wrong when they were compared.
MAX_CORRECTION_M = 0.005
# Lucas-Kanade starts from the cue's predicted motion only where the prediction moves it
# at least this far (working pixels): nearer, it converges from the last positions, and
# the velocity of a poorly constrained cue's pose would only add its noise.
PREDICT_MOTION_PX = 6.0
# Half the side of the square on the organ's tangent plane at a cue point whose corners
# give that point's own homography (_local_warps): about the Lucas-Kanade window's reach
# on the organ at the suite's scale; the plane is the same whatever its size.
TANGENT_HALF_M = 0.0015


class TrackingState(enum.IntEnum):
    """As ``TrackedKeypoints.state``."""

    WAITING_FOR_KEYFRAME = 0
    TRACKING = 1
    LOST = 2


@dataclass(frozen=True)
class FrameOutcome:
    """What one frame gave: the tracked points (None before the key frame), the state and
    a line for the logs when something is worth saying."""

    result: TrackResult | None
    state: TrackingState
    summary: str
    log: str = ''
    error: str = ''
    surface: SurfaceResult | None = None    # the surface features, when followed


class TrackingSession:
    """The cue's key points through one video.

    Args:
        case: the loaded case (its cues and key-frame index).
        settings: tracking options.
        keyframe_stamp_ns: the key frame's stamp; 0 counts frames instead (live streams).
        min_points: fewer visible points than this is LOST.
        state_dir: where a restart's state is kept ('' keeps nothing).
        surface: the surface features' options (:mod:`.surface`; ``features=0``: none).
        warn: called with a message when the state cannot be kept or read, or a part
            of the re-detection cannot be had.
    """

    def __init__(self, case: Case, settings: TrackerSettings, *, keyframe_stamp_ns: int = 0,
                 min_points: int = 4, state_dir: str = '',
                 surface: SurfaceSettings = SurfaceSettings(),
                 warn: Callable[[str], None] = lambda message: None):
        self.case = case
        self.keyframe_stamp = int(keyframe_stamp_ns)
        self.min_points = min_points
        self.warn = warn
        self.points_px = np.concatenate([c.points_px for c in case.cues])
        self.state = ResumeState(state_dir, self.points_px) if state_dir else None
        self.view_saved = -math.inf      # monotonic time the view was last kept
        self.camera: CameraModel | None = None
        # The frames' size, fixed by the first frame, and the size they are tracked at
        # (.work_scale): the trackers, the features and the camera they see work there,
        # and what leaves process() is in the frames' pixels.
        self.work: WorkScale | None = None
        self.refiner: FrameRefiner | None = None    # the cue in the frame's own pixels
        self.confident_T: np.ndarray | None = None
        self.resume_points_3d: np.ndarray | None = None   # the cue in 3D, for a resume
        self.cached_key = self._read_state()
        self.tracker = KeypointTracker(settings)
        self.tracker.warm_up()
        self.frame_index = -1
        self.surface_settings = surface
        self.model_surface = ModelSurface.from_structures(case.structures)
        if surface.features:
            self.model_surface.warm_up()
        self.surface: SurfaceTracker | None = None
        self._seeding: tuple[SurfaceTracker, Future] | None = None   # seeded beside
        self.surface_key: tuple[np.ndarray, int] | None = None   # key frame, its stamp
        self.cue_weak = False      # the last frame's cue did not give a pose on its own
        self._beside_in = 0        # well-tracked frames until the features are tracked too
        self._cue_led = 0          # frames in a row the cue gave the pose on its own
        self._cue_frames: tuple[np.ndarray, np.ndarray] | None = None   # 3D points, normals
        self._cue_seen = True      # the cue was well seen on the last frame (well_seen)
        # The features' pose into the cue's, in the model frame (see _track_both); None
        # while the cue gives the pose, or when the two were never compared.
        self.correction: np.ndarray | None = None
        self.from_key_image = self.cached_key is None and case.keyframe_image is not None
        if self.from_key_image:
            # A key frame frozen from a live stream: tracking starts from that image, as a
            # restart resumes from its kept one, at the view the features find (or, until
            # they do, at the key frame's own: the camera has not moved far since).
            self.cached_key = read_gray_image(case.keyframe_image, 'keyframe.image')
        if self.cached_key is not None:
            self.surface_key = (self.cached_key, 0)

    @property
    def resuming(self) -> bool:
        """Whether a kept key frame waits to be resumed from."""
        return self.cached_key is not None

    def _read_state(self) -> np.ndarray | None:
        """The kept key frame (grey), with the camera and pose kept beside it, if any."""
        if self.state is None:
            return None
        try:
            gray = self.state.load_keyframe()
            view = self.state.load_view() if gray is not None else None
            if view is not None:
                self.camera, self.confident_T = view
                self._cue_3d()                 # cast now, not on the first frame
        except OverlayError as exc:
            self.warn(f'starting afresh: {exc}')
            self.camera = self.confident_T = self.resume_points_3d = None
            return None
        return gray

    def _cue_3d(self) -> np.ndarray:
        """The cue's 3D key points seen by the known camera (ray casting, done once)."""
        if self.resume_points_3d is None:
            self.resume_points_3d = np.concatenate(cast_cue_points(self.case, self.camera))
        return self.resume_points_3d

    def _keep(self, what: str, save, *args) -> None:
        try:
            save(*args)
        except OverlayError as exc:
            self.warn(f'cannot keep the {what} for a restart: {exc}')

    def set_camera(self, camera: CameraModel) -> None:
        """The first camera is kept: a resume needs the one the pose was estimated with."""
        if self.camera is None:
            self.camera = camera
            # The surface features' views take their depth through the lens: the map now,
            # not on the key frame. Without them nothing here needs it, and computing it
            # would hold up the frames that come with the first camera_info.
            if camera.distorted and self.surface_settings.features:
                shape = (camera.height, camera.width)
                lens_map(WorkScale.for_frame(shape, self._work_height).camera(camera))

    @property
    def _work_height(self) -> int:
        return self.tracker.settings.work_height_px

    @property
    def wcam(self) -> CameraModel | None:
        """The camera of the working frames (None until the camera and a frame came)."""
        if self.camera is None or self.work is None:
            return None
        return self.work.camera(self.camera)

    def _to_work(self, gray: np.ndarray) -> np.ndarray:
        """A frame at the working size; the first one fixes the frames' size.

        Raises:
            TrackingError: a frame of another size than the first.
        """
        if self.work is None:
            self.work = WorkScale.for_frame(gray.shape, self._work_height)
        return self.work.frame(gray)

    def _in_frame(self, outcome: FrameOutcome, frame: np.ndarray) -> FrameOutcome:
        """The outcome's pixels in the pixels of ``frame``, the cue refined there."""
        result, surface = outcome.result, outcome.surface
        if self.work is None or not self.work.resizes:
            return outcome
        if result is not None:
            points = self.work.to_frame(result.points)
            if self.refiner is not None:
                points = self.refiner.refine(frame, points, result.visible,
                                             self.tracker.homography)
            result = dataclasses.replace(result, points=points)
        if surface is not None:
            surface = dataclasses.replace(surface, pixels=self.work.to_frame(surface.pixels))
        return dataclasses.replace(outcome, result=result, surface=surface)

    def set_confident_pose(self, T_cam_model: np.ndarray, now_s: float) -> None:
        """The newest REGISTERED pose; kept for a restart at most every
        :data:`VIEW_KEEP_PERIOD_S`."""
        self.confident_T = T_cam_model
        if self.state is not None and self.camera is not None and \
                now_s - self.view_saved >= VIEW_KEEP_PERIOD_S:
            self.view_saved = now_s
            self._keep('last confident pose', self.state.save_view, self.camera, T_cam_model)

    def _is_keyframe(self, stamp_ns: int) -> bool:
        if self.case.keyframe_image is not None:     # the key frame is not in the stream
            return False
        if self.keyframe_stamp:
            return stamp_ns == self.keyframe_stamp
        return self.frame_index == self.case.keyframe_index

    def _resume(self, gray: np.ndarray, surface: SurfaceResult | None
                ) -> tuple[TrackResult | None, str]:
        """Track again from the kept key frame, at the view the surface features or the
        newest confident pose predict (a key-frame image: else at its own view); no
        result while none is known."""
        seen = surface.T_cam_model if surface is not None else None
        T = seen if seen is not None else self.confident_T
        if T is None and self.from_key_image:
            T = self.case.keyframe_T_cam_model
        if self.camera is None or T is None:
            return None, 'resuming: waiting for camera_info and the last confident pose'
        predicted, _ = project_points(self.wcam, T, self._cue_3d())
        points = self.work.to_work(self.points_px)
        self.tracker.resume(self.work.frame(self.cached_key), points,
                            homography_between(points, predicted))
        self._refine_from(self.cached_key)
        self.cached_key = None
        result = self.tracker.track(gray, self._hint(seen))
        self._cue_seen = well_seen(int(result.visible.sum()), len(result.visible))
        return result, (f'resumed: {int(result.visible.sum())}/{len(result.visible)} '
                        'key points found again')

    def settle(self) -> None:
        """Wait for the work the surface features do beside the frames (a reference view,
        a re-detection), so that it is ready for the next frame: a machine fast enough
        for it, for evaluation and tests."""
        if self._seeding is not None:
            self._seeding[1].exception()
        if self.surface is not None:
            self.surface.wait()

    def skip(self) -> None:
        """A frame that could not be decoded: it still counts in the stream's index."""
        self.frame_index += 1

    def process(self, gray: np.ndarray, stamp_ns: int) -> FrameOutcome:
        """Track one frame (grey, ``(H, W)`` uint8) stamped ``stamp_ns``.

        Raises:
            TrackingError: a frame the tracker cannot take.
        """
        self.frame_index += 1
        frame, gray = gray, self._to_work(gray)
        return self._in_frame(self._process(frame, gray, stamp_ns), frame)

    def _process(self, frame: np.ndarray, gray: np.ndarray, stamp_ns: int) -> FrameOutcome:
        """:meth:`process` on ``gray``, the ``frame`` at the working size."""
        log = error = ''
        surface = None
        if self._is_keyframe(stamp_ns):
            result = self.tracker.initialise(gray, self.work.to_work(self.points_px))
            self.cached_key = None
            self.surface, self.surface_key, self._seeding = None, (frame, stamp_ns), None
            self._cue_led = 0
            self._refine_from(frame)
            self._start_surface(beside=True)
            if self.state is not None:
                self._keep('key frame', self.state.save_keyframe, frame)
        elif self.tracker.initialised:
            result, surface = self._track_both(gray, stamp_ns)
        elif self.cached_key is not None:
            surface = self._track_surface(gray, stamp_ns)
            result, log = self._resume(gray, surface)
            self.cue_weak, self._cue_led = True, 0
        else:
            result = None
            if self.keyframe_stamp and stamp_ns > self.keyframe_stamp:
                error = (f'the key frame (stamp {self.keyframe_stamp} ns) never arrived; '
                         'nothing can be tracked until it is replayed')
        if result is None:
            return FrameOutcome(None, TrackingState.WAITING_FOR_KEYFRAME,
                                'waiting for the key frame', log, error)
        if surface is not None and surface.redetected:
            log = 'the organ was found again against the reference views'
        visible = int(result.visible.sum())
        features = 0 if surface is None else len(surface.pixels)
        posed = surface is not None and surface.T_cam_model is not None
        state = (TrackingState.TRACKING if visible >= self.min_points or posed
                 else TrackingState.LOST)
        return FrameOutcome(result, state, f'{visible}/{len(result.visible)} points, '
                            f'{features} surface features tracked', log, error, surface)

    def _refine_from(self, key: np.ndarray) -> None:
        """Refine the cue in the frames' pixels from the key frame ``key`` (as it came)."""
        settings = self.tracker.settings
        self.refiner = FrameRefiner(self.work, key, self.points_px, settings) \
            if self.work.resizes and settings.refine_in_frame else None

    def _start_surface(self, *, beside: bool = False) -> None:
        """Seed the surface features on the key frame once its camera is known; ``beside``:
        in the features' helper thread, joining on a later frame once seeded. The key
        frame's view (the model's depth, corners, descriptors) takes several frames'
        time, which would hold up the frames behind the key frame; the cue is tracked
        alone meanwhile. A resume needs the features on its own frame: not beside."""
        if self.surface is not None or self.surface_key is None or self.camera is None or \
                self.surface_settings.features == 0:
            return
        if self._seeding is not None:
            tracker, job = self._seeding
            if job.done():
                self._seeding = None
                self._seeded(tracker, job.result())
            return
        frame, stamp = self.surface_key
        tracker = SurfaceTracker(self.model_surface, self.wcam, self.surface_settings,
                                 warn=self.warn)
        args = (self.work.frame(frame), stamp, self.case.keyframe_T_cam_model)
        if beside:
            self._seeding = (tracker, tracker.beside(tracker.start, *args))
        else:
            self._seeded(tracker, tracker.start(*args))

    def _seeded(self, tracker: SurfaceTracker, started: bool) -> None:
        if started:
            self.surface = tracker
        else:
            self.warn('the model is not seen on the key frame: no surface features')
            self.surface_key = None

    def _track_surface(self, gray: np.ndarray, stamp_ns: int) -> SurfaceResult | None:
        self._start_surface()
        return None if self.surface is None else self.surface.track(gray, stamp_ns)

    def _track_both(self, gray: np.ndarray, stamp_ns: int):
        """The cue, and the surface features when the cue is not enough.

        While the cue is well tracked its pose places the features (no image work). When
        it is not, the features are tracked and give the pose; the cue is then predicted,
        from the next frame on, where that pose projects it.

        The two poses differ where the model is aligned by hand: the features span much
        more of the organ than the cue, and a model that is off by millimetres fits them
        at another pose than it fits the cue. On the frame the cue turns weak both are
        known (the cue's predicted from its last two), and the difference is kept in the
        model frame, ``D = inv(T_features) @ T_cue``: the features' pose and their model
        points are carried into the cue's frame while the cue is weak, so that the cue is
        predicted where it reappears and the pose shown does not jump."""
        self._start_surface(beside=True)
        hint = motion = local = None
        if self.surface is not None and self.cue_weak:
            T_hint = self._corrected(predict_pose(self.surface.poses, stamp_ns))
            hint = self._hint(T_hint)
            local = None if hint is None or self._cue_seen else self._local_warps(T_hint)
        elif self.surface is not None and self._cue_led >= 2:
            motion = self._motion(stamp_ns)
        result = self.tracker.track(gray, hint, motion, local)
        self._cue_seen = well_seen(int(result.visible.sum()), len(result.visible))
        if self.surface is None:
            return result, None
        T = self._cue_pose(result)
        was_weak, self.cue_weak = self.cue_weak, T is None
        self._cue_led = 0 if T is None else self._cue_led + 1
        if T is not None:
            self.correction = None
            every = self.surface_settings.beside_every
            self._beside_in = (self._beside_in - 1) % every if every else 1
            if self._beside_in == 0:
                return result, self.surface.track_beside(gray, stamp_ns, T)
            self.surface.follow(gray, stamp_ns, T)
            return result, None
        T_cue = None if was_weak else predict_pose(self.surface.poses, stamp_ns)
        surface = self.surface.track(gray, stamp_ns)
        if T_cue is not None and surface.T_cam_model is not None:
            D = invert_pose(surface.T_cam_model) @ T_cue
            far = pose_distance(np.eye(4), D, radius=JUMP_RADIUS_M) > MAX_CORRECTION_M
            self.correction = None if far else D
        if surface.redetected:
            self.correction = None       # found again from the bank: another frame
        return result, self._correct(surface)

    def _motion(self, stamp_ns: int) -> np.ndarray | None:
        """The cue's image motion from the last frame to this one (working pixels, a
        similarity) at the constant velocity of the cue's last two poses, or None.

        Lucas-Kanade converges only so far from the last positions; a fast pan, or a
        tracker behind its stream that skips frames, moves the cue further, and points
        lost that way cost a frame of features and a search. A similarity, as an open
        stroke's points do not determine a homography."""
        poses = self.surface.poses
        if len(poses) < 2:
            return None
        points = self._cue_3d()
        before, d0 = project_points(self.wcam, poses[-1][1], points)
        after, d1 = project_points(self.wcam, predict_pose(poses, stamp_ns), points)
        ok = (d0 > 0) & (d1 > 0)
        if ok.sum() < 2 or np.median(np.linalg.norm(after[ok] - before[ok], axis=1)) < \
                PREDICT_MOTION_PX:
            return None
        A, _ = cv2.estimateAffinePartial2D(before[ok], after[ok], method=cv2.LMEDS)
        return None if A is None else np.vstack([A, [0.0, 0.0, 1.0]])

    def _corrected(self, T: np.ndarray | None) -> np.ndarray | None:
        """The features' pose ``T`` in the cue's frame."""
        return T if T is None or self.correction is None else T @ self.correction

    def _correct(self, surface: SurfaceResult) -> SurfaceResult:
        """The features with their model points in the cue's frame: PnP on them gives
        ``T_features @ D``."""
        if self.correction is None:
            return surface
        points = transform_points(invert_pose(self.correction), surface.points)
        return dataclasses.replace(surface, points=points,
                                   T_cam_model=self._corrected(surface.T_cam_model))

    def _cue_pose(self, result: TrackResult) -> np.ndarray | None:
        """The pose of a well-tracked cue (most points, fitting one pose that they pin
        down), or None."""
        visible = result.visible
        if not well_seen(int(visible.sum()), len(visible)):
            return None
        prior = self.surface.poses[-1][1] if self.surface.poses else None
        points = self._cue_3d()[visible]
        T = fit_pose(points, result.points[visible], self.wcam, prior,
                     max_rms_px=WELL_TRACKED_RMS_PX)
        if T is None or spread_m(self.wcam, T, points) > WELL_CONSTRAINED_M:
            return None
        return T

    def _local_warps(self, T: np.ndarray) -> np.ndarray | None:
        """For each cue point, the key frame into a working frame at pose ``T`` through
        the model's tangent plane at the point (K, 3, 3), or None where a corner of a
        plane falls behind a camera."""
        points = self._cue_3d()
        if self._cue_frames is None or self._cue_frames[0] is not points:
            mesh = self.case.target_intersector.mesh
            _, _, faces = trimesh.proximity.closest_point(mesh, points)
            self._cue_frames = (points, mesh.face_normals[faces])
        normals = self._cue_frames[1]
        # Two directions in each tangent plane (across the axis least along the normal);
        # the corners of a square around the point.
        a = np.cross(normals, np.eye(3)[np.argmin(np.abs(normals), axis=1)])
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b = np.cross(normals, a)
        corners = points[:, None] + TANGENT_HALF_M * np.stack([a + b, a - b, -a - b, -a + b], 1)
        flat = corners.reshape(-1, 3)
        src, d0 = project_points(self.wcam, self.case.keyframe_T_cam_model, flat)
        dst, d1 = project_points(self.wcam, T, flat)
        if np.any(d0 <= 0) or np.any(d1 <= 0):
            return None
        src, dst = src.reshape(-1, 4, 2), dst.reshape(-1, 4, 2)
        return np.stack([cv2.getPerspectiveTransform(s.astype(np.float32), t.astype(np.float32))
                         for s, t in zip(src, dst)])

    def _hint(self, T: np.ndarray | None) -> np.ndarray | None:
        """The key frame's cue in a frame at pose ``T`` (a homography), or None."""
        if T is None or self.camera is None:
            return None
        predicted, depth = project_points(self.wcam, T, self._cue_3d())
        if np.any(depth <= 0):
            return None
        return homography_between(self.work.to_work(self.points_px), predicted)
