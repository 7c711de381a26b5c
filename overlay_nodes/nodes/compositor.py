"""Compositor node: the patient model drawn over each endoscope frame for the surgeon.

Subscribes the frames (raw or ``compressed``: ``image_transport``), camera_info and
``registration/status``; publishes ``overlay/image`` (rgb8, the source header),
``overlay/image/compressed`` (jpeg) and ``overlay/layer`` (the model apart from the frame,
``overlay_msgs/OverlayLayer``, for a display that lays it over the camera's image itself),
each only while subscribed. A frame is drawn only with the pose computed from it, and never
later than a bound after its arrival (:mod:`..render.sync`); what is shown is
:func:`..render.compose.present`'s. A frame's pixels are decoded only while someone
subscribes to a composited overlay: the layer needs the frame's size alone. They are
decoded while the frame waits for its result, unless the display is dropping frames: then
only what is drawn is decoded. Drawing runs in the executor's thread (a worker thread's GIL
hand-offs cost latency); a helper thread encodes half of each JPEG.
"""
from __future__ import annotations

import array
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from overlay_msgs.msg import OverlayLayer, RegistrationStatus
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import ColorRGBA

from .. import graph
from ..case import load_case
from ..errors import OverlayError
from ..geometry import CameraModel, pose_from_msg, stereo_transform
from ..imaging import encode_jpeg, frame_size
from ..render.compose import (EAGER_AFTER_S, ArrivedFrame, FpsMeter, FrameStatus,
                              check_size, present)
from ..registration.worker import SKIPPED
from ..render.layer import layer_fields
from ..render.lens import lens_map
from ..render.overlay import (OverlayModel, apply_layer, draw_status_bar, load_kernels,
                              model_layer, warm_up_overlay)
from ..render.sync import DisplayQueue, StampMatcher
from . import qos
from .common import (ImageOutputs, declare_node_settings, image_msg, msg_class, raw_image,
                     ros_header, spin_node, stamp_ns, steady_clock, warm_up, when_spinning)
from .diagnostics import OK, WARN, NodeDiagnostics

DIAG = graph.DIAG
# At import, so that the launcher's fork server does it once and every compositor forked
# from it, first or restarted, starts with the kernels ready.
load_kernels()


class CompositorNode(Node):
    def __init__(self, **kwargs):
        super().__init__('compositor', **kwargs)
        self.settings, self.style, self.camera_settings = declare_node_settings(self, 'compositor')
        s = self.settings
        self.frames = graph.image_topic(s.image_transport)
        self.encoder = ThreadPoolExecutor(1, thread_name_prefix='jpeg')
        self.doubtful_style = self.style.faded(s.doubtful_alpha)
        self.model = OverlayModel.from_structures(load_case(s.case).structures)
        self.matcher = StampMatcher(max_pending=s.max_pending_frames)   # timeout: per expiry
        self.camera: CameraModel | None = None
        self._camera_changed = False       # a later camera_info differed (warned once)
        self.fps = FpsMeter()
        self.ready = DisplayQueue(  # (image, status) pairs
            s.max_frame_age_s, s.result_timeout_s,
            has_pose=lambda pair: pair[1] is not None and pair[1].pose_valid,
            has_result=lambda pair: pair[1] is not None and pair[1].message != SKIPPED)
        self.last_drop = -np.inf
        # Warm up before subscribing: once the subscriptions are visible, frames may come.
        warm_up()
        encode_jpeg(warm_up_overlay(self.model), s.jpeg_quality, pool=self.encoder)
        self.outputs = ImageOutputs(self, graph.OVERLAY, graph.OVERLAY_COMPRESSED,
                                    s.jpeg_quality, self.encoder)
        self.layers = self.create_publisher(OverlayLayer, graph.OVERLAY_LAYER.name,
                                            qos.profile(graph.OVERLAY_LAYER.qos))
        self.diag = NodeDiagnostics(self)
        qos.camera_subscription(self, CameraInfo, graph.CAMERA_INFO.name, self._on_info,
                                qos.STATE)
        self.right_from_left = None     # a second eye: T_this_registering
        self.infos: dict[str, CameraInfo] = {}
        status_topic = graph.STATUS.name
        if s.stereo_of:       # a second eye: the registering eye's results and camera
            eye = graph.check_namespace(s.stereo_of)
            status_topic = graph.resolve(graph.STATUS.path, eye)
            qos.camera_subscription(self, CameraInfo, graph.resolve(graph.CAMERA_INFO.path, eye),
                                    lambda m: self._on_stereo_info('registering', m),
                                    qos.STATE)
        self.create_subscription(RegistrationStatus, status_topic, self._on_status, qos.STATE)
        when_spinning(self, lambda: qos.camera_subscription(
            self, msg_class(self.frames.msgtype), self.frames.name, self._on_image,
            qos.IMAGE_SUB_DISPLAY, raw=True))
        self.create_timer(0.01, self._expire, clock=steady_clock())
        self.get_logger().info(f'ready: {len(self.model.names)} structures')

    def _on_info(self, msg: CameraInfo) -> None:
        try:
            camera = CameraModel.from_info(msg, rectified=self.camera_settings.rectified)
            if self.camera is None:
                self.camera = camera
                if camera.distorted:   # computed once, here rather than on a frame
                    lens_map(camera)
            elif not self._camera_changed:
                change = camera.change_from(self.camera)
                if change:
                    # The poses come from the first camera (the registration keeps it):
                    # drawn through it, they stay where they were found.
                    self._camera_changed = True
                    self.get_logger().warning(f'camera_info changed ({change}): drawing '
                                              'through the first camera, as the poses '
                                              'were found')
            if self.settings.stereo_of:
                self._on_stereo_info('this', msg)
        except OverlayError as exc:
            self.get_logger().warning(f'camera_info ignored: {exc}', throttle_duration_sec=5.0)

    def _on_stereo_info(self, eye: str, msg: CameraInfo) -> None:
        """Both eyes' camera_info give the transform from the registering eye to this one."""
        self.infos[eye] = msg
        if len(self.infos) == 2:
            # Rectified images (image_rect) are already in the rectified frames: no R.
            r = None if self.camera_settings.rectified else \
                (self.infos['registering'].r, self.infos['this'].r)
            try:
                self.right_from_left = stereo_transform(
                    *(r or (np.eye(3), np.eye(3))), self.infos['this'].p)
            except OverlayError as exc:
                self.right_from_left = None
                self.get_logger().error(f'no stereo calibration: {exc}',
                                        throttle_duration_sec=5.0)

    def _expire(self) -> None:
        # A frame waits for its result only as long as it can still be drawn in time.
        self._emit(self.matcher.expire(time.monotonic(), self.ready.result_wait_s()))

    def _on_image(self, raw: bytes, info) -> None:
        # Its age counts from the middleware's reception (system clock), not from this
        # callback, which waits while a frame is drawn.
        now = time.monotonic()
        arrived = now - max(0.0, time.time() - info['received_timestamp'] / 1e9)
        self.diag.count(DIAG.images_in)
        try:
            frame = ArrivedFrame(raw_image(raw, self.frames.msgtype), None, 0.0, arrived)
            self.ready.saw_image(stamp_ns(frame.msg.header.stamp) / 1e9, arrived)
            if now - self.last_drop > EAGER_AFTER_S and self.outputs.wanted():
                frame = frame.decoded()
        except OverlayError as exc:
            return self._skipped(exc)
        self._emit(self.matcher.add_image(stamp_ns(frame.msg.header.stamp), frame, arrived))

    def _on_status(self, msg: RegistrationStatus) -> None:
        late, stamp, now = self.matcher.late_results, stamp_ns(msg.header.stamp), time.monotonic()
        if (arrived := self.matcher.arrival(stamp)) is not None:
            self.ready.saw_result(now - arrived)
        self._emit(self.matcher.add_result(stamp, msg, now))
        if self.matcher.late_results > late:     # its frame was shown without it
            self.diag.count(DIAG.results_too_late)

    def _emit(self, ready) -> None:
        for _, image, status in ready:
            self.ready.put((image, status), image.arrived)
        while True:      # until nothing is to be drawn now (a frame may be held)
            pair, late, superseded = self.ready.take(time.monotonic())
            if late or superseded:
                self.last_drop = time.monotonic()
            if late:
                self.diag.count(DIAG.dropped_late, late)
                self.get_logger().warning(
                    f'behind: {late} frame(s) dropped that could not be drawn within '
                    f'{1e3 * self.ready.bound_s:.0f} ms of their arrival',
                    throttle_duration_sec=2.0)
            if superseded:
                self.diag.count(DIAG.dropped_superseded, superseded)
            if pair is None:
                break
            image, status = pair
            try:
                started = time.perf_counter()
                earlier = image.decode_s if image.rgb is not None else 0.0
                posed = self._compose(image, status)
                spent = time.perf_counter() - started
                self.ready.drawn(spent, posed, time.monotonic())
                self.diag.stage_time(1e3 * (spent + earlier))
            except OverlayError as exc:
                self._skipped(exc)
            except Exception as exc:  # noqa: BLE001 (a bad frame must not stop the node)
                self.get_logger().error(f'frame skipped: {exc}', throttle_duration_sec=2.0)
                self.diag.count(DIAG.frames_skipped)

    def _skipped(self, exc: OverlayError) -> None:
        self.get_logger().warning(f'frame skipped: {exc}', throttle_duration_sec=2.0)
        self.diag.count(DIAG.frames_skipped)
        self.diag.set_state(WARN, f'frame skipped: {exc}')

    def _compose(self, image: ArrivedFrame, status: RegistrationStatus | None) -> bool:
        """Draw and publish one frame (its layer, the composited overlay: what is
        subscribed); whether the model was drawn on it."""
        camera = self.camera
        composite, layered = self.outputs.wanted(), self.layers.get_subscription_count() > 0
        if composite:
            image = image.decoded()
            rgb = image.rgb
            check_size(camera, rgb.shape[1::-1])
        else:
            check_size(camera, frame_size(image.msg))
        T = None
        if status is not None and status.pose_valid:
            try:
                T = pose_from_msg(status.pose)
            except OverlayError as exc:     # NaN, inf or a non-unit quaternion
                self.get_logger().warning(f'pose ignored: {exc}', throttle_duration_sec=2.0)
                self.diag.count(DIAG.bad_poses)
            if T is not None and self.settings.stereo_of:     # seen from this eye
                T = None if self.right_from_left is None else self.right_from_left @ T
        shown = present(FrameStatus.of(status), posed=T is not None and camera is not None,
                        min_confidence=self.settings.min_confidence,
                        fps=self.fps.tick(time.monotonic()))
        layer = None
        if shown.draw and (composite or layered):
            layer = model_layer(camera, self.model, T,
                                self.doubtful_style if shown.doubtful else self.style)
        self.diag.count(shown.counter)
        self.diag.set_state(OK if shown.ok else WARN, shown.counter.replace(' out', ' frame'))
        if layered:
            self._publish_layer(image.msg.header, layer, shown)
        if composite:
            if not rgb.flags.writeable:     # a view of the received message
                rgb = rgb.copy()
            if layer is not None:
                apply_layer(rgb, layer)
            draw_status_bar(rgb, shown.text, ok=shown.ok)
            self.outputs.publish(image.msg.header, rgb)
        return shown.draw

    def _publish_layer(self, source_header, layer, shown) -> None:
        width, height = (self.camera.width, self.camera.height) if self.camera else (0, 0)
        fields = layer_fields(layer, width=width, height=height, text=shown.text, ok=shown.ok,
                              doubtful=shown.doubtful)
        header = ros_header(source_header)
        fields['fill'] = image_msg(header, fields['fill'])
        fields['outline_colors'] = [ColorRGBA(r=r, g=g, b=b, a=a)
                                    for r, g, b, a in fields['outline_colors']]
        fields['outline_points'] = array.array('f', fields['outline_points'].tobytes())
        fields['outline_lengths'] = array.array('I', fields['outline_lengths'].tobytes())
        self.layers.publish(OverlayLayer(header=header, **fields))

    def destroy_node(self):
        self.get_logger().info(f'frames: {dict(self.diag.totals)}')
        self.encoder.shutdown(wait=False)
        return super().destroy_node()


def main(args=None):
    spin_node(CompositorNode, args, executor='single')


if __name__ == '__main__':
    main()
