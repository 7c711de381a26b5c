"""Compositor node: the patient model drawn over each endoscope frame for the surgeon.

Subscribes ``/endoscope/image_raw`` (or its ``compressed`` sibling, with the parameter
``image_transport``), ``/endoscope/camera_info`` and ``registration/status``;
publishes ``/overlay/image`` (rgb8, the source header) and ``/overlay/image/compressed``
(jpeg). A frame is drawn only with the pose computed from that very frame; a frame
without one is shown plainly marked as not registered. A frame is decoded as it arrives,
while it waits for its result.

Frames are drawn in order as the matcher releases them. When drawing falls behind (a
stream faster than the compositor) by more than ``max_lag_s``, it jumps to the newest
frame, and a frame without a pose is not drawn when a newer one with a pose waits
(``sync.DisplayQueue``; both counted in ``/diagnostics``): the display stays current
instead of queueing. Drawing happens in the executor's thread: a worker thread was
measured to double the latency at 720p30 (its GIL hand-offs with the executor), and while
a frame is drawn the newest frames wait in the subscription's short history. Only the
lower half of each JPEG is encoded by a helper thread, in OpenCV without the GIL, while
the executor's thread encodes the upper half.
"""
from __future__ import annotations

import collections
import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import numpy as np
from overlay_msgs.msg import RegistrationStatus
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from ..case import load_case
from ..errors import OverlayError
from ..geometry import CameraModel, make_pose
from ..imaging import encode_jpeg, frame_to_rgb, rgb_to_image_fields
from ..render.overlay import (OverlayModel, OverlayStyle, draw_status_bar, load_kernels,
                       render_overlay)
from ..render.sync import DisplayQueue, StampMatcher
from . import qos
from .common import (declare_settings, image_input, msg_class, msg_to_pose, raw_image,
                     spin_node, stamp_ns, steady_clock, warm_up, when_spinning)
from .diagnostics import OK, WARN, NodeDiagnostics


class _Frame(NamedTuple):
    """A received frame: its header, pixels (possibly a read-only view of the message)
    and the time its decoding took."""

    header: Any             # the message's (rosbags) header
    rgb: np.ndarray
    decode_s: float


# At import, so that the launcher's fork server does it once and every compositor forked
# from it, first or restarted, starts with the kernels ready.
load_kernels()

STATE_NAMES = {RegistrationStatus.STATE_INITIALISING: 'INITIALISING',
               RegistrationStatus.STATE_REGISTERED: 'REGISTERED',
               RegistrationStatus.STATE_DEGRADED: 'DEGRADED',
               RegistrationStatus.STATE_LOST: 'LOST'}


class CompositorNode(Node):
    def __init__(self, **kwargs):
        super().__init__('compositor', **kwargs)
        self.style = declare_settings(self, OverlayStyle, 'style.')
        self.jpeg_quality = int(self.declare_parameter('jpeg_quality', 80).value)
        # The lower half of each JPEG is encoded here while the executor's thread encodes
        # the upper (imaging.encode_jpeg): both in OpenCV, without the GIL.
        self.encoder = ThreadPoolExecutor(1, thread_name_prefix='jpeg')
        self.input = image_input(self)
        timeout = float(self.declare_parameter('result_timeout_s', 0.5).value)
        # A pose the registration doubts (DEGRADED, or confidence below this) is drawn
        # faded to doubtful_alpha and the status line says why.
        self.min_confidence = float(self.declare_parameter('min_confidence', 0.3).value)
        self.max_lag_s = float(self.declare_parameter('max_lag_s', 0.25).value)
        self.doubtful_style = dataclasses.replace(
            self.style, dim_alpha=float(self.declare_parameter('doubtful_alpha', 0.35).value))
        self.model = OverlayModel.from_structures(
            load_case(self.declare_parameter('case', '').value).structures)
        # Frames held for their result are bounded in number too (memory: 6 MB each at 1080p).
        self.matcher = StampMatcher(timeout_s=timeout, max_pending=int(
            self.declare_parameter('max_pending_frames', 30).value))
        self.camera: CameraModel | None = None
        self.published = collections.deque(maxlen=31)   # wall times, for the fps readout
        self.ready = DisplayQueue(  # (image, status) pairs
            self.max_lag_s, has_pose=lambda pair: pair[1] is not None and pair[1].pose_valid)
        # Warm up before subscribing: once the subscriptions are visible, frames may come.
        warm_up()
        self._warm_up_rendering()
        self.pub = self.create_publisher(Image, '/overlay/image', qos.IMAGE_PUB)
        self.diag = NodeDiagnostics(self)
        self.jpeg_pub = self.create_publisher(CompressedImage, '/overlay/image/compressed',
                                              qos.IMAGE_PUB)
        self.create_subscription(CameraInfo, '/endoscope/camera_info', self._on_info, qos.STATE)
        self.create_subscription(RegistrationStatus, 'registration/status', self._on_status,
                                 qos.STATE)
        when_spinning(self, lambda: self.create_subscription(
            msg_class(self.input.msgtype), self.input.topic, self._on_image,
            qos.IMAGE_SUB_DISPLAY, raw=True))
        self.create_timer(0.05, lambda: self._emit(self.matcher.expire(time.monotonic())),
                          clock=steady_clock())
        self.get_logger().info(f'ready: {len(self.model.names)} structures')

    def _warm_up_rendering(self, width: int = 1280, height: int = 720) -> None:
        """Render, annotate and encode one HD frame so that the first real frames are not
        slowed by lazy set-up (first-touch buffers, encoder initialisation)."""
        f = 0.8 * width
        camera = CameraModel(np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]),
                             np.zeros(5), width, height)
        T = make_pose(np.eye(3), [0, 0, 3 * float(np.ptp(self.model.vertices))])
        rgb = render_overlay(np.zeros((height, width, 3), np.uint8), camera, self.model, T)
        draw_status_bar(rgb, 'warm-up', ok=False)
        encode_jpeg(rgb, self.jpeg_quality, pool=self.encoder)

    def _on_info(self, msg: CameraInfo) -> None:
        try:
            camera = CameraModel.from_fields(msg.k, msg.d, msg.width, msg.height)
        except OverlayError as exc:
            self.get_logger().warning(f'camera_info ignored: {exc}', throttle_duration_sec=5.0)
            return
        self.camera = camera

    def _on_image(self, raw: bytes) -> None:
        """Decode (or view) the frame as it arrives: while it waits for its registration
        result, not after."""
        started = time.perf_counter()
        self.diag.count('images in')
        try:
            msg = raw_image(raw, self.input.msgtype)
            frame = _Frame(msg.header, frame_to_rgb(msg), time.perf_counter() - started)
        except OverlayError as exc:
            self._skipped(exc)
            return
        self._emit(self.matcher.add_image(stamp_ns(msg.header.stamp), frame,
                                          time.monotonic()))

    def _on_status(self, msg: RegistrationStatus) -> None:
        late = self.matcher.late_results
        self._emit(self.matcher.add_result(stamp_ns(msg.header.stamp), msg, time.monotonic()))
        if self.matcher.late_results > late:     # its frame was shown without it
            self.diag.count('results too late')

    def _emit(self, ready) -> None:
        now = time.monotonic()
        for _, image, status in ready:
            self.ready.put((image, status), now)
        while len(self.ready):
            (image, status), late, superseded = self.ready.take(time.monotonic())
            if late:
                self.diag.count('frames dropped (late)', late)
                self.get_logger().warning(
                    f'over {self.max_lag_s:.2f} s behind: {late} frame(s) dropped for the '
                    f'newest', throttle_duration_sec=2.0)
            if superseded:
                self.diag.count('frames dropped (superseded)', superseded)
            try:
                started = time.perf_counter()
                self._compose(image, status)
                self.diag.stage_time(1e3 * (time.perf_counter() - started + image.decode_s))
            except OverlayError as exc:
                self._skipped(exc)
            except Exception as exc:  # noqa: BLE001 (a bad frame must not stop the node)
                self.get_logger().error(f'frame skipped: {exc}', throttle_duration_sec=2.0)
                self.diag.count('frames skipped')

    def _skipped(self, exc: OverlayError) -> None:
        self.get_logger().warning(f'frame skipped: {exc}', throttle_duration_sec=2.0)
        self.diag.count('frames skipped')
        self.diag.set_state(WARN, f'frame skipped: {exc}')

    def _compose(self, image: '_Frame', status: RegistrationStatus | None) -> None:
        rgb = image.rgb
        camera = self.camera
        if camera is not None and (camera.width, camera.height) != (rgb.shape[1], rgb.shape[0]):
            raise OverlayError(f'image is {rgb.shape[1]}x{rgb.shape[0]} but camera_info says '
                               f'{camera.width}x{camera.height}')
        T = None
        if status is not None and status.pose_valid:
            try:
                T = msg_to_pose(status.pose)
            except OverlayError as exc:     # NaN, inf or a non-unit quaternion
                self.get_logger().warning(f'pose ignored: {exc}', throttle_duration_sec=2.0)
                self.diag.count('bad poses')
        registered = T is not None and camera is not None
        doubtful = registered and (status.state == RegistrationStatus.STATE_DEGRADED
                                   or not status.confidence >= self.min_confidence)
        if not rgb.flags.writeable:     # a view of the received message
            rgb = rgb.copy()
        if registered:
            render_overlay(rgb, camera, self.model, T,
                           self.doubtful_style if doubtful else self.style, in_place=True)
        now = time.monotonic()
        self.published.append(now)
        fps = ((len(self.published) - 1) / (now - self.published[0])
               if len(self.published) > 1 and now > self.published[0] else 0.0)
        text = self._status_text(status, fps, registered)
        if doubtful:
            text = (f'DOUBTFUL POSE (confidence {status.confidence:.2f}'
                    f'{", " + status.message if status.message else ""}) - model faded | '
                    + text)
        draw_status_bar(rgb, text, ok=registered and not doubtful)
        kind = 'doubtful out' if doubtful else 'overlays out' if registered else \
            'unregistered out'
        self.diag.count(kind)
        self.diag.set_state(OK if registered and not doubtful else WARN, kind.replace(
            ' out', ' frame'))
        # Like image_transport, each representation is made only when someone listens.
        header = Header(frame_id=str(image.header.frame_id))
        header.stamp.sec, header.stamp.nanosec = (int(image.header.stamp.sec),
                                                  int(image.header.stamp.nanosec))
        if self.pub.get_subscription_count() > 0:
            fields = rgb_to_image_fields(rgb)
            out = Image(header=header, height=fields.height, width=fields.width,
                        encoding=fields.encoding, is_bigendian=fields.is_bigendian,
                        step=fields.step)
            out.data = fields.data
            self.pub.publish(out)
        if self.jpeg_pub.get_subscription_count() > 0:
            jpeg = CompressedImage(header=header, format='jpeg')
            jpeg.data = encode_jpeg(rgb, self.jpeg_quality, pool=self.encoder)
            self.jpeg_pub.publish(jpeg)

    def destroy_node(self):
        self.get_logger().info(f'frames: {dict(self.diag.totals)}')
        self.encoder.shutdown(wait=False)
        return super().destroy_node()

    @staticmethod
    def _status_text(status, fps: float, registered: bool) -> str:
        if status is None:
            return f'NOT REGISTERED - no registration result for this frame | {fps:.1f} fps'
        state = STATE_NAMES.get(status.state, str(status.state))
        text = f'{status.method.upper()} | {state} | {fps:.1f} fps'
        if registered:
            text += (f' | {status.reprojection_error_px:.2f} px | '
                     f'{status.num_inliers}/{status.num_points} pts')
        else:
            text = f'NOT REGISTERED - {status.message or state} | {text}'
        return text


def main(args=None):
    spin_node(CompositorNode, args, executor='single')


if __name__ == '__main__':
    main()
