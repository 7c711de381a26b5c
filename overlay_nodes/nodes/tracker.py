"""Tracker node: follows the case's cue key points from the key frame through the video.

Subscribes the frames (``endoscope/image_raw``, or its ``compressed`` sibling with the
parameter ``image_transport``), ``endoscope/camera_info`` and, latched,
``registration/confident_pose``; publishes ``tracking/keypoints`` for every processed image
and ``tracking/cue_mask`` (mono8) when someone listens. The tracking, the key frame and a
restart's resume are :class:`overlay_nodes.tracking.session.TrackingSession`'s.
"""
from __future__ import annotations

import array
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from overlay_msgs.msg import Keypoint2D, TrackedKeypoints
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

from .. import graph
from ..case import load_case
from ..errors import OverlayError
from ..geometry import CameraModel, pose_from_msg
from ..imaging import frame_to_gray, mono_to_image_fields
from ..tracking.resume_state import ResumeState
from ..tracking.session import TrackingSession
from ..tracking.tracker import draw_cue_mask
from . import qos
from .common import (declare_node_settings, image_msg, msg_class, raw_image, ros_header,
                     spin_node, stamp_ns, warm_up, when_spinning)
from .diagnostics import OK, WARN, NodeDiagnostics

DIAG = graph.DIAG
WARN_PERIOD_S = 5.0     # the same tracking warning is logged at most this often
WARNINGS_KEPT = 64      # distinct warnings remembered for that (then forgotten at once)


class TrackerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('tracker', **kwargs)
        self._warned: dict[str, float] = {}     # message -> when it was last logged
        node, tracking, surface, self.camera_settings = declare_node_settings(self, 'tracker')
        self.frames = graph.image_topic(node.image_transport)
        # The endpoints come first, so that the graph discovers them while the node loads
        # the case; no callback runs before the node spins.
        self.pub = self.create_publisher(TrackedKeypoints, graph.KEYPOINTS.name,
                                         qos.profile(graph.KEYPOINTS.qos))
        self.diag = NodeDiagnostics(self)
        self.mask_pub = self.create_publisher(Image, graph.CUE_MASK.name,
                                              qos.profile(graph.CUE_MASK.qos))
        qos.camera_subscription(self, CameraInfo, graph.CAMERA_INFO.name, self._on_info,
                                qos.STATE)
        self.create_subscription(PoseStamped, graph.CONFIDENT_POSE.name,
                                 self._on_confident_pose, qos.LATCHED)
        # At the graph's start the replay begins once it sees this subscription, so the
        # tracker subscribes only from its first executor turn, warmed up. A tracker
        # restarted mid-run (a key frame kept) subscribes now: the replay is under way.
        if node.state_dir and ResumeState.has_keyframe(node.state_dir):
            self._subscribe_images()
        else:
            when_spinning(self, self._subscribe_images)
        self.case = load_case(node.case)
        self.session = TrackingSession(
            self.case, tracking, keyframe_stamp_ns=node.keyframe_stamp_ns,
            min_points=node.min_points, state_dir=node.state_dir, surface=surface,
            warn=self._warn)
        warm_up()
        if self.session.from_key_image:
            self.get_logger().info(
                f'starting from the key-frame image {self.case.keyframe_image}')
        elif self.session.resuming:
            self.get_logger().warning(
                f'restarted: resuming from the key frame in {node.state_dir}'
                + (' and the last confident pose kept there'
                   if self.session.confident_T is not None else ''))
        self.get_logger().info(f'ready: {len(self.session.points_px)} key points in '
                               f'{len(self.case.cues)} cue(s)')

    def _warn(self, message: str) -> None:
        """A tracking session's warning: a new message at once, the same one again only
        after WARN_PERIOD_S (some repeat on every frame while their cause lasts)."""
        now = time.monotonic()
        if now - self._warned.get(message, float('-inf')) < WARN_PERIOD_S:
            return
        if len(self._warned) >= WARNINGS_KEPT:
            self._warned.clear()
        self._warned[message] = now
        self.get_logger().warning(message)

    def _subscribe_images(self) -> None:
        qos.camera_subscription(self, msg_class(self.frames.msgtype), self.frames.name,
                                self._on_image, qos.IMAGE_SUB, raw=True)

    def _on_info(self, msg: CameraInfo) -> None:
        try:
            self.session.set_camera(CameraModel.from_info(
                msg, rectified=self.camera_settings.rectified))
        except OverlayError as exc:
            self.get_logger().warning(f'camera_info skipped: {exc}', throttle_duration_sec=2.0)

    def _on_confident_pose(self, msg: PoseStamped) -> None:
        try:
            T = pose_from_msg(msg.pose)
        except OverlayError as exc:      # NaN, inf or a non-unit quaternion
            self.get_logger().warning(f'confident pose ignored: {exc}',
                                      throttle_duration_sec=2.0)
            return
        self.session.set_confident_pose(T, time.monotonic())

    def _on_image(self, raw: bytes) -> None:
        t0 = time.perf_counter()
        try:
            msg = raw_image(raw, self.frames.msgtype)
            gray = frame_to_gray(msg)
        except OverlayError as exc:
            self.session.skip()
            return self._skipped(exc)
        try:
            outcome = self.session.process(gray, stamp_ns(msg.header.stamp))
        except OverlayError as exc:
            return self._skipped(exc)
        except Exception as exc:  # noqa: BLE001 (a bad frame must not stop the node)
            self.get_logger().error(f'image skipped: {exc}', throttle_duration_sec=2.0)
            self.diag.count(DIAG.images_skipped)
            return None
        if outcome.log:
            self.get_logger().info(outcome.log, throttle_duration_sec=1.0)
        if outcome.error:
            self.get_logger().error(outcome.error, throttle_duration_sec=5.0)
        out = TrackedKeypoints(header=ros_header(msg.header), state=int(outcome.state),
                               frame_index=self.session.frame_index)
        if outcome.result is not None:
            out.keypoints = self._keypoints(outcome.result)
        if outcome.surface is not None:
            out.feature_pixels = array.array('f', outcome.surface.pixels.astype(
                np.float32).tobytes())
            out.feature_points = array.array('f', outcome.surface.points.astype(
                np.float32).tobytes())
        out.processing_time_ms = (time.perf_counter() - t0) * 1e3
        self.pub.publish(out)
        self.diag.count(DIAG.images_tracked)
        self.diag.stage_time(out.processing_time_ms)
        tracking = outcome.state == TrackedKeypoints.STATE_TRACKING
        self.diag.set_state(OK if tracking else WARN, outcome.summary)
        if outcome.result is not None and self.mask_pub.get_subscription_count() > 0:
            self._publish_mask(out.header, gray.shape, outcome.result.points)

    def _skipped(self, exc: OverlayError) -> None:
        self.get_logger().warning(f'image skipped: {exc}', throttle_duration_sec=2.0)
        self.diag.count(DIAG.images_skipped)
        self.diag.set_state(WARN, f'image skipped: {exc}')

    def _keypoints(self, result) -> list:
        points, k = [], 0
        for ci, cue in enumerate(self.case.cues):
            for pi in range(len(cue.points_px)):
                points.append(Keypoint2D(
                    cue=ci, index=pi, u=float(result.points[k, 0]),
                    v=float(result.points[k, 1]), status=int(result.status[k]),
                    confidence=float(result.confidence[k])))
                k += 1
        return points

    def _publish_mask(self, header, shape, points) -> None:
        self.mask_pub.publish(image_msg(header, mono_to_image_fields(
            draw_cue_mask(shape, self.case.cues, points))))


def main(args=None):
    spin_node(TrackerNode, args, executor='single')


if __name__ == '__main__':
    main()
