"""Registration node: the pose of the patient model in each frame from the tracked cue.

Subscribes ``/endoscope/camera_info`` and ``tracking/keypoints``; publishes
``/registration/pose`` (only for frames it registered) and ``registration/status`` for
every frame, with the pose inside when there is one; and, latched,
``registration/confident_pose``: the newest pose registered with confidence, from which a
restarted tracker resumes.

PnP runs in the subscription callback. A silhouette method (tens of milliseconds) runs in
a worker thread on the newest key points only: a frame that arrives while the worker is
busy replaces the one waiting, and the replaced frame gets a status that says it was
skipped, without a pose (latest frame wins; no queue builds up).
"""
from __future__ import annotations

import collections
import math
import threading
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from overlay_msgs.msg import RegistrationStatus, TrackedKeypoints
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo

from ..case import cast_cue_points, cue_ribbon, load_case
from ..cue_quality import cue_warnings
from ..errors import ConfigError, OverlayError
from ..geometry import CameraModel
from ..registration import (PnPRegistrar, PnPSettings, RegistrationState,
                            SilhouetteRegistrar)
from ..registration.methods import METHODS
from . import qos
from .common import declare_settings, pose_to_msg, spin_node
from .diagnostics import OK, WARN, NodeDiagnostics


class RegistrationNode(Node):
    def __init__(self, **kwargs):
        super().__init__('registration', **kwargs)
        self.pnp_settings = declare_settings(self, PnPSettings, 'pnp.')
        self.method = self.declare_parameter('method', 'pnp').value
        self.frame_id = self.declare_parameter('frame_id', 'endoscope_optical_frame').value
        self.degraded_rms_px = float(self.declare_parameter('degraded_rms_px', 1.5).value)
        self.degraded_iou = float(self.declare_parameter('degraded_iou', 0.6).value)
        self.max_jump_m = float(self.declare_parameter('max_jump_m', 0.01).value)
        self.silhouette_settings = self._silhouette_settings()
        if self.method not in METHODS:
            raise ConfigError(f'unknown registration method {self.method!r} '
                              f'(available: {", ".join(METHODS)})')
        case_path = self.declare_parameter('case', '').value
        self.camera: CameraModel | None = None
        self.registrar: PnPRegistrar | None = None
        # Key points that came before the first camera_info (the two race at start-up):
        # registered as soon as the camera is known, so the key frame still gets its pose.
        self.pending: collections.deque = collections.deque(maxlen=30)
        self.mailbox: TrackedKeypoints | None = None     # the newest frame for the worker
        self.wake = threading.Condition()
        self.worker = threading.Thread(target=self._work, daemon=True)
        self.pose_pub = self.create_publisher(PoseStamped, '/registration/pose', qos.STATE)
        self.status_pub = self.create_publisher(RegistrationStatus, 'registration/status',
                                                qos.STATE)
        self.confident_pub = self.create_publisher(PoseStamped, 'registration/confident_pose',
                                                   qos.LATCHED)
        self.diag = NodeDiagnostics(self)
        self.create_subscription(CameraInfo, '/endoscope/camera_info', self._on_info, qos.STATE)
        self.create_subscription(TrackedKeypoints, 'tracking/keypoints', self._on_keypoints,
                                 qos.STATE)
        # After the endpoints, so that the graph discovers them meanwhile; no callback runs
        # before the node spins, and the subscriptions keep 30 messages each.
        self.case = load_case(case_path)
        self.case.target_intersector            # build the ray-casting tree before frames come
        self.get_logger().info(f'ready: method {self.method}')

    def _silhouette_settings(self):
        """Per-frame silhouette options: one sharp level from the previous pose."""
        grid = int(self.declare_parameter('silhouette.grid_px', 64).value)
        sigma = float(self.declare_parameter('silhouette.sigma', 0.7).value)
        iterations = int(self.declare_parameter('silhouette.iterations', 2).value)
        steps = int(self.declare_parameter('silhouette.adam_steps', 20).value)
        if grid < 16 or not sigma > 0 or iterations < 1 or steps < 1:
            raise ConfigError('silhouette.grid_px >= 16, sigma > 0, iterations and '
                              'adam_steps >= 1 are required')
        if self.method == 'pnp':
            return None
        import dataclasses   # torch is imported only where a silhouette method runs

        from ..registration.single import MethodSettings
        base = MethodSettings()
        level = ((grid, sigma, iterations),)
        return MethodSettings(
            pnp=self.pnp_settings,
            adam=dataclasses.replace(base.adam, grid_px=grid, sigma=sigma, steps=steps),
            lm=dataclasses.replace(base.lm, levels=level, align_moments=False),
            hybrid=dataclasses.replace(base.hybrid, levels=level))

    def _on_info(self, msg: CameraInfo) -> None:
        if self.camera is not None:
            return
        try:
            self.camera = CameraModel.from_fields(msg.k, msg.d, msg.width, msg.height)
            per_cue = cast_cue_points(self.case, self.camera)
            points_3d = np.concatenate(per_cue)
        except OverlayError as exc:
            self.camera = None
            self.get_logger().error(f'cannot initialise the cue: {exc}',
                                    throttle_duration_sec=5.0)
            return
        for cue, p3 in zip(self.case.cues, per_cue):
            for warning in cue_warnings(cue.points_px, cue.closed, p3,
                                        self.case.keyframe_T_cam_model):
                self.get_logger().warning(f'cue "{cue.name}": {warning}')
        if self.method == 'pnp':
            self.registrar = PnPRegistrar(points_3d, self.case.keyframe_T_cam_model,
                                          settings=self.pnp_settings,
                                          degraded_rms_px=self.degraded_rms_px,
                                          max_jump_m=self.max_jump_m)
        else:
            try:
                ribbon = cue_ribbon(self.case, self.camera)
            except OverlayError as exc:
                self.camera = None
                self.get_logger().error(f'cannot build the cue ribbon: {exc}',
                                        throttle_duration_sec=5.0)
                return
            self.registrar = SilhouetteRegistrar(self.method, ribbon, points_3d,
                                                 self.case.cues,
                                                 self.case.keyframe_T_cam_model,
                                                 settings=self.silhouette_settings,
                                                 degraded_iou=self.degraded_iou,
                                                 max_jump_m=self.max_jump_m)
            self.registrar.warm_up(self.camera)
            self.worker.start()
        self.get_logger().info(f'cue initialised: {len(points_3d)} 3D key points')
        while self.pending:   # in order, none skipped: the key frame is among them
            self._register(self.pending.popleft())

    def _on_keypoints(self, msg: TrackedKeypoints) -> None:
        if self.registrar is None and msg.state != TrackedKeypoints.STATE_WAITING_FOR_KEYFRAME:
            self.pending.append(msg)
            return
        if self.method == 'pnp' or self.registrar is None:
            self._register(msg)
            return
        with self.wake:
            skipped, self.mailbox = self.mailbox, msg
            self.wake.notify()
        if skipped is not None:
            status = self._status(skipped)
            status.state = RegistrationStatus.STATE_DEGRADED
            status.message = 'skipped: registration busy with an earlier frame'
            self.status_pub.publish(status)
            self.diag.count('frames skipped')

    def _work(self) -> None:
        while True:
            with self.wake:
                while self.mailbox is None:
                    self.wake.wait()
                msg, self.mailbox = self.mailbox, None
            try:
                self._register(msg)
            except Exception as exc:  # noqa: BLE001 (a bad frame must not end the worker)
                self.get_logger().error(f'frame skipped: {exc}', throttle_duration_sec=2.0)

    def _status(self, msg: TrackedKeypoints) -> RegistrationStatus:
        status = RegistrationStatus(header=msg.header, method=self.method)
        if not status.header.frame_id:
            status.header.frame_id = self.frame_id
        status.tracking_time_ms = msg.processing_time_ms
        status.reprojection_error_px = status.loss = status.solution_margin = math.nan
        return status

    def _register(self, msg: TrackedKeypoints) -> None:
        t0 = time.perf_counter()
        status = self._status(msg)
        if self.registrar is None or msg.state == TrackedKeypoints.STATE_WAITING_FOR_KEYFRAME:
            status.state = RegistrationStatus.STATE_INITIALISING
            status.message = ('waiting for camera_info' if self.registrar is None
                              else 'waiting for the key frame')
        else:
            uv = np.array([[k.u, k.v] for k in msg.keypoints], dtype=np.float64).reshape(-1, 2)
            visible = np.array([k.status != k.STATUS_LOST for k in msg.keypoints], bool)
            result = self.registrar.register(uv, visible, self.camera)
            self._fill(status, result)
        status.registration_time_ms = (time.perf_counter() - t0) * 1e3
        self.status_pub.publish(status)    # first: the compositor waits for it
        if status.pose_valid:
            pose = PoseStamped(header=status.header, pose=status.pose)
            self.pose_pub.publish(pose)
            if status.state == RegistrationStatus.STATE_REGISTERED:
                self.confident_pub.publish(pose)
        name = RegistrationState(status.state).name
        self.diag.count(f'frames {name.lower()}')
        self.diag.stage_time(status.registration_time_ms)
        self.diag.set_state(OK if status.state in (RegistrationStatus.STATE_REGISTERED,
                                                   RegistrationStatus.STATE_INITIALISING)
                            else WARN, f'{self.method}: {name}'
                            + (f' ({status.message})' if status.message else ''))

    @staticmethod
    def _fill(status: RegistrationStatus, r) -> None:
        status.state = int(r.state)
        status.pose_valid = r.T_cam_model is not None
        if status.pose_valid:
            status.pose = pose_to_msg(r.T_cam_model)
        status.confidence = float(r.confidence)
        status.reprojection_error_px = float(r.rms_px)
        status.loss = float(r.loss)
        status.num_points, status.num_visible = r.num_points, r.num_visible
        status.num_inliers, status.num_solutions = r.num_inliers, r.num_solutions
        status.solution_index, status.solution_margin = r.solution_index, float(r.solution_margin)
        status.message = r.message


def main(args=None):
    spin_node(RegistrationNode, args)


if __name__ == '__main__':
    main()
