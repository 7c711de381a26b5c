"""Compositor node: the patient model drawn over each endoscope frame for the surgeon.

Subscribes the frames (raw or ``compressed``: ``image_transport``), camera_info and
``registration/status``; publishes ``overlay/image`` (rgb8, the source header) and
``overlay/image/compressed`` (jpeg), each only while subscribed. A frame is drawn only with
the pose computed from it (:mod:`..render.sync`), decoded while it waits for that result;
what is shown is :func:`..render.compose.present`'s. Drawing runs in the executor's thread
(a worker thread's GIL hand-offs cost latency); a helper thread encodes half of each JPEG.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import numpy as np
from overlay_msgs.msg import RegistrationStatus
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo

from .. import graph
from ..case import load_case
from ..errors import OverlayError
from ..geometry import CameraModel
from ..imaging import encode_jpeg, frame_to_rgb
from ..render.compose import FpsMeter, FrameStatus, check_size, present
from ..render.overlay import (OverlayModel, draw_status_bar, load_kernels, render_overlay,
                              warm_up_overlay)
from ..render.sync import DisplayQueue, StampMatcher
from . import qos
from .common import (ImageOutputs, declare_node_settings, msg_class, msg_to_pose,
                     raw_image, spin_node, stamp_ns, steady_clock, warm_up, when_spinning)
from .diagnostics import OK, WARN, NodeDiagnostics

DIAG = graph.DIAG
# At import, so that the launcher's fork server does it once and every compositor forked
# from it, first or restarted, starts with the kernels ready.
load_kernels()


class _Frame(NamedTuple):
    header: Any             # the message's (rosbags) header
    rgb: np.ndarray         # possibly a read-only view of the message
    decode_s: float


class CompositorNode(Node):
    def __init__(self, **kwargs):
        super().__init__('compositor', **kwargs)
        self.settings, self.style = declare_node_settings(self, 'compositor')
        s = self.settings
        self.frames = graph.image_topic(s.image_transport)
        self.encoder = ThreadPoolExecutor(1, thread_name_prefix='jpeg')
        self.doubtful_style = self.style.faded(s.doubtful_alpha)
        self.model = OverlayModel.from_structures(load_case(s.case).structures)
        self.matcher = StampMatcher(timeout_s=s.result_timeout_s,
                                    max_pending=s.max_pending_frames)
        self.camera: CameraModel | None = None
        self.fps = FpsMeter()
        self.ready = DisplayQueue(  # (image, status) pairs
            s.max_lag_s, has_pose=lambda pair: pair[1] is not None and pair[1].pose_valid)
        # Warm up before subscribing: once the subscriptions are visible, frames may come.
        warm_up()
        encode_jpeg(warm_up_overlay(self.model), s.jpeg_quality, pool=self.encoder)
        self.outputs = ImageOutputs(self, graph.OVERLAY, graph.OVERLAY_COMPRESSED,
                                    s.jpeg_quality, self.encoder)
        self.diag = NodeDiagnostics(self)
        self.create_subscription(CameraInfo, graph.CAMERA_INFO.name, self._on_info, qos.STATE)
        self.create_subscription(RegistrationStatus, graph.STATUS.name, self._on_status,
                                 qos.STATE)
        when_spinning(self, lambda: self.create_subscription(
            msg_class(self.frames.msgtype), self.frames.name, self._on_image,
            qos.IMAGE_SUB_DISPLAY, raw=True))
        self.create_timer(0.05, lambda: self._emit(self.matcher.expire(time.monotonic())),
                          clock=steady_clock())
        self.get_logger().info(f'ready: {len(self.model.names)} structures')

    def _on_info(self, msg: CameraInfo) -> None:
        try:
            self.camera = CameraModel.from_fields(msg.k, msg.d, msg.width, msg.height)
        except OverlayError as exc:
            self.get_logger().warning(f'camera_info ignored: {exc}', throttle_duration_sec=5.0)

    def _on_image(self, raw: bytes) -> None:
        started = time.perf_counter()
        self.diag.count(DIAG.images_in)
        try:
            msg = raw_image(raw, self.frames.msgtype)
            frame = _Frame(msg.header, frame_to_rgb(msg), time.perf_counter() - started)
        except OverlayError as exc:
            return self._skipped(exc)
        self._emit(self.matcher.add_image(stamp_ns(msg.header.stamp), frame,
                                          time.monotonic()))

    def _on_status(self, msg: RegistrationStatus) -> None:
        late = self.matcher.late_results
        self._emit(self.matcher.add_result(stamp_ns(msg.header.stamp), msg, time.monotonic()))
        if self.matcher.late_results > late:     # its frame was shown without it
            self.diag.count(DIAG.results_too_late)

    def _emit(self, ready) -> None:
        for _, image, status in ready:
            self.ready.put((image, status), time.monotonic())
        while len(self.ready):
            (image, status), late, superseded = self.ready.take(time.monotonic())
            if late:
                self.diag.count(DIAG.dropped_late, late)
                self.get_logger().warning(
                    f'over {self.settings.max_lag_s:.2f} s behind: {late} frame(s) dropped '
                    'for the newest', throttle_duration_sec=2.0)
            if superseded:
                self.diag.count(DIAG.dropped_superseded, superseded)
            try:
                started = time.perf_counter()
                self._compose(image, status)
                self.diag.stage_time(1e3 * (time.perf_counter() - started + image.decode_s))
            except OverlayError as exc:
                self._skipped(exc)
            except Exception as exc:  # noqa: BLE001 (a bad frame must not stop the node)
                self.get_logger().error(f'frame skipped: {exc}', throttle_duration_sec=2.0)
                self.diag.count(DIAG.frames_skipped)

    def _skipped(self, exc: OverlayError) -> None:
        self.get_logger().warning(f'frame skipped: {exc}', throttle_duration_sec=2.0)
        self.diag.count(DIAG.frames_skipped)
        self.diag.set_state(WARN, f'frame skipped: {exc}')

    def _compose(self, image: _Frame, status: RegistrationStatus | None) -> None:
        rgb, camera = image.rgb, self.camera
        check_size(camera, rgb)
        T = None
        if status is not None and status.pose_valid:
            try:
                T = msg_to_pose(status.pose)
            except OverlayError as exc:     # NaN, inf or a non-unit quaternion
                self.get_logger().warning(f'pose ignored: {exc}', throttle_duration_sec=2.0)
                self.diag.count(DIAG.bad_poses)
        shown = present(FrameStatus.of(status), posed=T is not None and camera is not None,
                        min_confidence=self.settings.min_confidence,
                        fps=self.fps.tick(time.monotonic()))
        if not rgb.flags.writeable:     # a view of the received message
            rgb = rgb.copy()
        if shown.draw:
            render_overlay(rgb, camera, self.model, T,
                           self.doubtful_style if shown.doubtful else self.style, in_place=True)
        draw_status_bar(rgb, shown.text, ok=shown.ok)
        self.diag.count(shown.counter)
        self.diag.set_state(OK if shown.ok else WARN, shown.counter.replace(' out', ' frame'))
        self.outputs.publish(image.header, rgb)

    def destroy_node(self):
        self.get_logger().info(f'frames: {dict(self.diag.totals)}')
        self.encoder.shutdown(wait=False)
        return super().destroy_node()


def main(args=None):
    spin_node(CompositorNode, args, executor='single')


if __name__ == '__main__':
    main()
