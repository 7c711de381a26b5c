"""Tracker node: follows the case's cue key points from the key frame through the video.

Subscribes ``/endoscope/image_raw``; publishes ``tracking/keypoints``
(``overlay_msgs/TrackedKeypoints``) for every processed image and ``tracking/cue_mask``
(mono8, the polyline through the points ``width_px`` wide) when someone listens.
"""
from __future__ import annotations

import time

import numpy as np
from overlay_msgs.msg import Keypoint2D, TrackedKeypoints
from rclpy.node import Node
from sensor_msgs.msg import Image

from ..case import load_case
from ..errors import OverlayError
from ..imaging import image_to_gray, mono_to_image_fields
from ..tracking import KeypointTracker, TrackerSettings, draw_cue_mask
from . import qos
from .common import (declare_settings, raw_image, spin_node, stamp_ns, warm_up,
                     when_spinning)
from .diagnostics import OK, WARN, NodeDiagnostics


class TrackerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('tracker', **kwargs)
        self.settings = declare_settings(self, TrackerSettings)
        case_path = self.declare_parameter('case', '').value
        # The launcher resolves the key frame to its stamp; live sources count images.
        self.keyframe_stamp = int(self.declare_parameter('keyframe_stamp_ns', 0).value)
        self.min_points = int(self.declare_parameter('min_points', 4).value)
        self.case = load_case(case_path)
        self.points_px = np.concatenate([c.points_px for c in self.case.cues])
        self.tracker = KeypointTracker(self.settings)
        # Warm up before subscribing: once the subscription is visible, frames may come.
        self.tracker.warm_up()
        warm_up()
        self.frame_index = -1
        self.pub = self.create_publisher(TrackedKeypoints, 'tracking/keypoints', qos.STATE)
        self.diag = NodeDiagnostics(self)
        self.mask_pub = self.create_publisher(Image, 'tracking/cue_mask', qos.IMAGE_PUB)
        when_spinning(self, lambda: self.create_subscription(
            Image, '/endoscope/image_raw', self._on_image, qos.IMAGE_SUB, raw=True))
        self.get_logger().info(f'ready: {len(self.points_px)} key points in '
                               f'{len(self.case.cues)} cue(s)')

    def _is_keyframe(self, stamp: int) -> bool:
        if self.keyframe_stamp:
            return stamp == self.keyframe_stamp
        return self.frame_index == self.case.keyframe_index

    def _on_image(self, raw: bytes) -> None:
        self.frame_index += 1
        t0 = time.perf_counter()
        try:
            msg = raw_image(raw)
            stamp = stamp_ns(msg.header.stamp)
            out = TrackedKeypoints()
            out.header.stamp.sec, out.header.stamp.nanosec = (int(msg.header.stamp.sec),
                                                              int(msg.header.stamp.nanosec))
            out.header.frame_id = str(msg.header.frame_id)
            out.frame_index = self.frame_index
            if self._is_keyframe(stamp):
                result = self.tracker.initialise(image_to_gray(msg), self.points_px)
            elif self.tracker.initialised:
                result = self.tracker.track(image_to_gray(msg))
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
            self._publish_mask(out.header, (int(msg.height), int(msg.width)), result.points)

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
