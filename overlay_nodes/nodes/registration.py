"""Registration node: the pose of the patient model in each frame from the tracked cue.

Subscribes ``endoscope/camera_info`` and ``tracking/keypoints``; publishes
``registration/pose`` (only for frames it registered), ``registration/status`` for every
frame, with the pose inside when there is one, and, latched,
``registration/confident_pose``: the newest REGISTERED pose, from which a restarted
tracker resumes. The registration is
:class:`overlay_nodes.registration.session.RegistrationSession`'s.

PnP runs in the subscription callback, and so does ``async_hybrid`` (PnP, with the
refinement in its own worker behind it: :mod:`..registration.async_hybrid`). A silhouette
method (tens of milliseconds) runs in a worker thread on the newest key points only
(:class:`..registration.worker.LatestWorker`): a replaced frame gets a status that says it
was skipped, without a pose.
"""
from __future__ import annotations

import math
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from overlay_msgs.msg import RegistrationStatus, TrackedKeypoints
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo

from .. import graph
from ..case import load_case
from ..errors import OverlayError
from ..geometry import CameraModel
from ..registration import RegistrationState
from ..registration.methods import INLINE_METHODS
from ..registration.session import RegistrationSession
from ..registration.worker import SKIPPED, LatestWorker
from . import qos
from .common import declare_node_settings, pose_to_msg, spin_node, stamp_ns
from .diagnostics import OK, WARN, NodeDiagnostics

DIAG = graph.DIAG
WAITING = TrackedKeypoints.STATE_WAITING_FOR_KEYFRAME


class RegistrationNode(Node):
    def __init__(self, **kwargs):
        super().__init__('registration', **kwargs)
        self.settings, pnp, silhouette, self.camera_settings = declare_node_settings(
            self, 'registration')
        if self.settings.method != 'pnp':
            # Before the endpoints: the launcher starts the replay once they are found, and
            # torch's imports (seconds) would otherwise delay the first frames' poses.
            from ..registration.silhouette import preload
            preload()
        # The silhouette methods' worker yields the cores to the display's stages when
        # they are short (a third of their share), without being starved when they are not;
        # the whole process does (its main thread only hands frames over and says which
        # were skipped), else the kernel's share per session would undo the thread's.
        self.worker = LatestWorker(self._register, lambda exc: self.get_logger().error(
            f'frame skipped: {exc}', throttle_duration_sec=2.0), nice=5, whole_process=True)
        self.pose_pub = self.create_publisher(PoseStamped, graph.POSE.name, qos.STATE)
        self.status_pub = self.create_publisher(RegistrationStatus, graph.STATUS.name,
                                                qos.STATE)
        self.confident_pub = self.create_publisher(PoseStamped, graph.CONFIDENT_POSE.name,
                                                   qos.LATCHED)
        self.diag = NodeDiagnostics(self)
        qos.camera_subscription(self, CameraInfo, graph.CAMERA_INFO.name, self._on_info,
                                qos.STATE)
        self.create_subscription(TrackedKeypoints, graph.KEYPOINTS.name, self._on_keypoints,
                                 qos.STATE)
        # After the endpoints, so that the graph discovers them meanwhile; no callback runs
        # before the node spins, and the subscriptions keep 30 messages each.
        self.session = RegistrationSession(
            load_case(self.settings.case), self.settings, pnp, silhouette,
            on_error=lambda exc: self.get_logger().error(
                f'refinement failed: {exc}', throttle_duration_sec=2.0))
        self.get_logger().info(f'ready: method {self.settings.method}')

    def _on_info(self, msg: CameraInfo) -> None:
        ready = self.session.ready
        try:
            warnings = self.session.set_camera(
                CameraModel.from_info(msg, rectified=self.camera_settings.rectified))
        except OverlayError as exc:
            self.get_logger().error(f'camera_info ignored: {exc}' if ready else
                                    f'cannot initialise the cue: {exc}',
                                    throttle_duration_sec=5.0)
            return
        for warning in warnings:
            self.get_logger().warning(warning)
        if ready:
            return
        if self.settings.method not in INLINE_METHODS:
            self.worker.start()
        self.get_logger().info(f'cue initialised: {self.session.num_points} 3D key points')
        while self.session.pending:   # in order, none skipped: the key frame is among them
            self._register(self.session.pending.popleft())

    def _on_keypoints(self, msg: TrackedKeypoints) -> None:
        if not self.session.ready and msg.state != WAITING:
            self.session.pending.append(msg)
        elif self.settings.method in INLINE_METHODS or not self.session.ready:
            self._register(msg)
        else:
            skipped = self.worker.submit(msg)
            if skipped is not None:
                status = self._status(skipped)
                status.state = RegistrationStatus.STATE_DEGRADED
                status.message = SKIPPED
                self.status_pub.publish(status)
                self.diag.count(DIAG.frames_skipped)

    def _status(self, msg: TrackedKeypoints) -> RegistrationStatus:
        status = RegistrationStatus(header=msg.header, method=self.settings.method)
        if not status.header.frame_id:
            status.header.frame_id = self.settings.frame_id
        status.tracking_time_ms = msg.processing_time_ms
        status.reprojection_error_px = status.loss = status.solution_margin = math.nan
        return status

    def _register(self, msg: TrackedKeypoints) -> None:
        t0 = time.perf_counter()
        status = self._status(msg)
        if not self.session.ready or msg.state == WAITING:
            status.state = RegistrationStatus.STATE_INITIALISING
            status.message = ('waiting for camera_info' if not self.session.ready
                              else 'waiting for the key frame')
        else:
            uv = np.array([[k.u, k.v] for k in msg.keypoints], dtype=np.float64).reshape(-1, 2)
            visible = np.array([k.status != k.STATUS_LOST for k in msg.keypoints], bool)
            features = (np.asarray(msg.feature_pixels, np.float64).reshape(-1, 2),
                        np.asarray(msg.feature_points, np.float64).reshape(-1, 3))
            _fill(status, self.session.register(uv, visible, features,
                                                stamp_s=stamp_ns(msg.header.stamp) / 1e9))
        status.registration_time_ms = (time.perf_counter() - t0) * 1e3
        self.status_pub.publish(status)    # first: the compositor waits for it
        if status.pose_valid:
            pose = PoseStamped(header=status.header, pose=status.pose)
            self.pose_pub.publish(pose)
            if status.state == RegistrationStatus.STATE_REGISTERED:
                self.confident_pub.publish(pose)
        name = RegistrationState(status.state).name
        self.diag.count(DIAG.frames_in(name))
        self.diag.stage_time(status.registration_time_ms)
        self.diag.set_state(OK if status.state in (RegistrationStatus.STATE_REGISTERED,
                                                   RegistrationStatus.STATE_INITIALISING)
                            else WARN, f'{self.settings.method}: {name}'
                            + (f' ({status.message})' if status.message else ''))


def _fill(status: RegistrationStatus, r) -> None:
    """A registration result into its status message."""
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
    status.num_features, status.num_feature_inliers = r.num_features, r.num_feature_inliers
    status.message = r.message


def main(args=None):
    spin_node(RegistrationNode, args)


if __name__ == '__main__':
    main()
