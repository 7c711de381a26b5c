"""Registration node: the pose of the patient model in each frame from the tracked cue.

Subscribes ``/endoscope/camera_info`` and ``tracking/keypoints``; publishes
``/registration/pose`` (only for frames it registered) and ``registration/status`` for
every frame, with the pose inside when there is one.
"""
from __future__ import annotations

import collections
import math
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from overlay_msgs.msg import RegistrationStatus, TrackedKeypoints
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo

from ..case import cast_cue_points, load_case
from ..errors import ConfigError, OverlayError
from ..geometry import CameraModel
from ..registration import PnPRegistrar, PnPSettings
from . import qos
from .common import declare_settings, pose_to_msg, spin_node

METHODS = ('pnp',)


class RegistrationNode(Node):
    def __init__(self, **kwargs):
        super().__init__('registration', **kwargs)
        self.pnp_settings = declare_settings(self, PnPSettings, 'pnp.')
        self.method = self.declare_parameter('method', 'pnp').value
        self.frame_id = self.declare_parameter('frame_id', 'endoscope_optical_frame').value
        self.degraded_rms_px = float(self.declare_parameter('degraded_rms_px', 1.5).value)
        if self.method not in METHODS:
            raise ConfigError(f'unknown registration method {self.method!r} '
                              f'(available: {", ".join(METHODS)})')
        self.case = load_case(self.declare_parameter('case', '').value)
        self.case.target_intersector            # build the ray-casting tree before frames come
        self.camera: CameraModel | None = None
        self.registrar: PnPRegistrar | None = None
        # Key points that came before the first camera_info (the two race at start-up):
        # registered as soon as the camera is known, so the key frame still gets its pose.
        self.pending: collections.deque = collections.deque(maxlen=30)
        self.pose_pub = self.create_publisher(PoseStamped, '/registration/pose', qos.STATE)
        self.status_pub = self.create_publisher(RegistrationStatus, 'registration/status',
                                                qos.STATE)
        self.create_subscription(CameraInfo, '/endoscope/camera_info', self._on_info, qos.STATE)
        self.create_subscription(TrackedKeypoints, 'tracking/keypoints', self._on_keypoints,
                                 qos.STATE)
        self.get_logger().info(f'ready: method {self.method}')

    def _on_info(self, msg: CameraInfo) -> None:
        if self.camera is not None:
            return
        try:
            self.camera = CameraModel.from_fields(msg.k, msg.d, msg.width, msg.height)
            points_3d = np.concatenate(cast_cue_points(self.case, self.camera))
        except OverlayError as exc:
            self.camera = None
            self.get_logger().error(f'cannot initialise the cue: {exc}',
                                    throttle_duration_sec=5.0)
            return
        self.registrar = PnPRegistrar(points_3d, self.case.keyframe_T_cam_model,
                                      settings=self.pnp_settings,
                                      degraded_rms_px=self.degraded_rms_px)
        self.get_logger().info(f'cue initialised: {len(points_3d)} 3D key points')
        while self.pending:
            self._on_keypoints(self.pending.popleft())

    def _on_keypoints(self, msg: TrackedKeypoints) -> None:
        if self.registrar is None and msg.state != TrackedKeypoints.STATE_WAITING_FOR_KEYFRAME:
            self.pending.append(msg)
            return
        t0 = time.perf_counter()
        status = RegistrationStatus(header=msg.header, method=self.method)
        if not status.header.frame_id:
            status.header.frame_id = self.frame_id
        status.tracking_time_ms = msg.processing_time_ms
        status.reprojection_error_px = status.loss = status.solution_margin = math.nan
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
        if status.pose_valid:
            self.pose_pub.publish(PoseStamped(header=status.header, pose=status.pose))
        self.status_pub.publish(status)

    @staticmethod
    def _fill(status: RegistrationStatus, r) -> None:
        status.state = int(r.state)
        status.pose_valid = r.T_cam_model is not None
        if status.pose_valid:
            status.pose = pose_to_msg(r.T_cam_model)
        status.confidence = float(r.confidence)
        status.reprojection_error_px = float(r.rms_px)
        status.num_points, status.num_visible = r.num_points, r.num_visible
        status.num_inliers, status.num_solutions = r.num_inliers, r.num_solutions
        status.solution_index, status.solution_margin = r.solution_index, float(r.solution_margin)
        status.message = r.message


def main(args=None):
    spin_node(RegistrationNode, args)


if __name__ == '__main__':
    main()
