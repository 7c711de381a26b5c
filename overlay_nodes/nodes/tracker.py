"""Tracker node: follows the case's cue key points from the key frame through the video.

Subscribes ``/endoscope/image_raw`` (or its ``compressed`` sibling, with the parameter
``image_transport``); publishes ``tracking/keypoints``
(``overlay_msgs/TrackedKeypoints``) for every processed image and ``tracking/cue_mask``
(mono8, the polyline through the points ``width_px`` wide) when someone listens.

With ``state_dir`` set, the tracker keeps there what a restarted tracker resumes from
(:mod:`overlay_nodes.tracking.resume_state`): the key frame, the camera and the newest confident
pose (``registration/confident_pose``, latched). A tracker restarted mid-replay (the key
frame long gone) reads them back, predicts the cue's view on its first image and finds the
cue around that prediction; a newer confident pose from the graph replaces the kept one.
"""
from __future__ import annotations

import math
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from overlay_msgs.msg import Keypoint2D, TrackedKeypoints
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

from ..case import cast_cue_points, load_case
from ..errors import OverlayError
from ..geometry import CameraModel, project_points
from ..imaging import frame_to_gray, mono_to_image_fields
from ..tracking.resume_state import ResumeState
from ..tracking.tracker import KeypointTracker, TrackerSettings, draw_cue_mask, homography_between
from . import qos
from .common import (declare_settings, image_input, msg_class, msg_to_pose, raw_image,
                     spin_node, stamp_ns, warm_up, when_spinning)
from .diagnostics import OK, WARN, NodeDiagnostics

# The confident pose is kept at most this often: each write costs about half a millisecond
# of the tracker's frame time, and a restart takes longer than this anyway.
VIEW_KEEP_PERIOD_S = 0.2


class TrackerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('tracker', **kwargs)
        self.settings = declare_settings(self, TrackerSettings)
        case_path = self.declare_parameter('case', '').value
        # The launcher resolves the key frame to its stamp; live sources count images.
        self.keyframe_stamp = int(self.declare_parameter('keyframe_stamp_ns', 0).value)
        self.min_points = int(self.declare_parameter('min_points', 4).value)
        self.input = image_input(self)
        state_dir = self.declare_parameter('state_dir', '').value
        # The endpoints come first, so that the graph discovers them while the node loads
        # the case; no callback runs before the node spins.
        self.pub = self.create_publisher(TrackedKeypoints, 'tracking/keypoints', qos.STATE)
        self.diag = NodeDiagnostics(self)
        self.mask_pub = self.create_publisher(Image, 'tracking/cue_mask', qos.IMAGE_PUB)
        self.create_subscription(CameraInfo, '/endoscope/camera_info', self._on_info,
                                 qos.STATE)
        self.create_subscription(PoseStamped, 'registration/confident_pose',
                                 self._on_confident_pose, qos.LATCHED)
        # At the graph's start the replay begins once it sees this subscription, so the
        # tracker subscribes only from its first executor turn, warmed up. A tracker
        # restarted mid-run (a key frame kept) subscribes now: the replay is under way.
        if state_dir and ResumeState.has_keyframe(state_dir):
            self._subscribe_images()
        else:
            when_spinning(self, self._subscribe_images)
        self.case = load_case(case_path)
        self.points_px = np.concatenate([c.points_px for c in self.case.cues])
        self.state = ResumeState(state_dir, self.points_px) if state_dir else None
        self.view_saved = -math.inf      # monotonic time the view was last kept
        self.camera: CameraModel | None = None
        self.confident_T: np.ndarray | None = None
        self.resume_points_3d: np.ndarray | None = None   # the cue in 3D, for a resume
        self.cached_key = self._read_state()
        self.tracker = KeypointTracker(self.settings)
        self.tracker.warm_up()
        warm_up()
        self.frame_index = -1
        if self.cached_key is not None:
            self.get_logger().warning(f'restarted: resuming from the key frame in {state_dir}'
                                      + (' and the last confident pose kept there'
                                         if self.confident_T is not None else ''))
        self.get_logger().info(f'ready: {len(self.points_px)} key points in '
                               f'{len(self.case.cues)} cue(s)')

    def _subscribe_images(self) -> None:
        self.create_subscription(msg_class(self.input.msgtype), self.input.topic,
                                 self._on_image, qos.IMAGE_SUB, raw=True)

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
            self.get_logger().warning(f'starting afresh: {exc}')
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
            self.get_logger().warning(f'cannot keep the {what} for a restart: {exc}',
                                      throttle_duration_sec=5.0)

    def _on_info(self, msg: CameraInfo) -> None:
        if self.camera is None:
            try:
                self.camera = CameraModel.from_fields(msg.k, msg.d, msg.width, msg.height)
            except OverlayError as exc:
                self.get_logger().warning(f'camera_info skipped: {exc}',
                                          throttle_duration_sec=2.0)

    def _on_confident_pose(self, msg: PoseStamped) -> None:
        try:
            self.confident_T = msg_to_pose(msg.pose)
        except OverlayError as exc:      # NaN, inf or a non-unit quaternion
            self.get_logger().warning(f'confident pose ignored: {exc}',
                                      throttle_duration_sec=2.0)
            return
        now = time.monotonic()
        if self.state is not None and self.camera is not None and \
                now - self.view_saved >= VIEW_KEEP_PERIOD_S:
            self.view_saved = now
            self._keep('last confident pose', self.state.save_view, self.camera,
                       self.confident_T)

    def _resume(self, gray: np.ndarray):
        """Start tracking again from the cached key frame, at the view predicted by the
        last confident pose; None while the pose or the camera is still unknown."""
        if self.camera is None or self.confident_T is None:
            self.get_logger().info('resuming: waiting for camera_info and the last '
                                   'confident pose', throttle_duration_sec=1.0)
            return None
        predicted, _ = project_points(self.camera, self.confident_T, self._cue_3d())
        self.tracker.resume(self.cached_key, self.points_px,
                            homography_between(self.points_px, predicted))
        self.cached_key = None
        result = self.tracker.track(gray)
        self.get_logger().info(f'resumed: {int(result.visible.sum())}/{len(result.visible)} '
                               'key points found again')
        return result

    def _is_keyframe(self, stamp: int) -> bool:
        if self.keyframe_stamp:
            return stamp == self.keyframe_stamp
        return self.frame_index == self.case.keyframe_index

    def _on_image(self, raw: bytes) -> None:
        self.frame_index += 1
        t0 = time.perf_counter()
        try:
            msg = raw_image(raw, self.input.msgtype)
            stamp = stamp_ns(msg.header.stamp)
            out = TrackedKeypoints()
            out.header.stamp.sec, out.header.stamp.nanosec = (int(msg.header.stamp.sec),
                                                              int(msg.header.stamp.nanosec))
            out.header.frame_id = str(msg.header.frame_id)
            out.frame_index = self.frame_index
            gray = frame_to_gray(msg)
            if self._is_keyframe(stamp):
                result = self.tracker.initialise(gray, self.points_px)
                self.cached_key = None
                if self.state is not None:
                    self._keep('key frame', self.state.save_keyframe, gray)
            elif self.tracker.initialised:
                result = self.tracker.track(gray)
            elif self.cached_key is not None:
                result = self._resume(gray)
            else:
                result = None
                if self.keyframe_stamp and stamp > self.keyframe_stamp:
                    self.get_logger().error(
                        f'the key frame (stamp {self.keyframe_stamp} ns) never arrived; '
                        'nothing can be tracked until it is replayed',
                        throttle_duration_sec=5.0)
        except OverlayError as exc:
            self.get_logger().warning(f'image skipped: {exc}', throttle_duration_sec=2.0)
            self.diag.count('images skipped')
            self.diag.set_state(WARN, f'image skipped: {exc}')
            return
        if result is None:
            out.state = TrackedKeypoints.STATE_WAITING_FOR_KEYFRAME
        else:
            visible = int(result.visible.sum())
            out.state = (TrackedKeypoints.STATE_TRACKING if visible >= self.min_points
                         else TrackedKeypoints.STATE_LOST)
            out.keypoints = self._keypoints(result)
        out.processing_time_ms = (time.perf_counter() - t0) * 1e3
        self.pub.publish(out)
        self.diag.count('images')
        self.diag.stage_time(out.processing_time_ms)
        if result is None:
            self.diag.set_state(WARN, 'waiting for the key frame')
        else:
            self.diag.set_state(OK if out.state == TrackedKeypoints.STATE_TRACKING else WARN,
                                f'{int(result.visible.sum())}/{len(result.visible)} points '
                                'tracked')
        if result is not None and self.mask_pub.get_subscription_count() > 0:
            self._publish_mask(out.header, gray.shape, result.points)

    def _keypoints(self, result) -> list:
        points, k = [], 0
        for ci, cue in enumerate(self.case.cues):
            for pi in range(len(cue.points_px)):
                kp = Keypoint2D()
                kp.cue, kp.index = ci, pi
                kp.u, kp.v = float(result.points[k, 0]), float(result.points[k, 1])
                kp.status = int(result.status[k])
                kp.confidence = float(result.confidence[k])
                points.append(kp)
                k += 1
        return points

    def _publish_mask(self, header, shape, points: np.ndarray) -> None:
        fields = mono_to_image_fields(draw_cue_mask(shape, self.case.cues, points))
        msg = Image(header=header, height=fields.height, width=fields.width,
                    encoding=fields.encoding, is_bigendian=fields.is_bigendian,
                    step=fields.step)
        msg.data = fields.data
        self.mask_pub.publish(msg)


def main(args=None):
    spin_node(TrackerNode, args, executor='single')


if __name__ == '__main__':
    main()
