"""The registration node in-process: real messages in, real status and pose out."""
import math

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')
from geometry_msgs.msg import PoseStamped  # noqa: E402
from overlay_msgs.msg import Keypoint2D, RegistrationStatus, TrackedKeypoints  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo  # noqa: E402

from overlay_nodes import graph  # noqa: E402
from overlay_nodes.case import cast_cue_points, load_case  # noqa: E402
from overlay_nodes.geometry import project_points, rotation_angle_deg  # noqa: E402
from overlay_nodes.geometry import pose_from_msg  # noqa: E402
from overlay_nodes.nodes.registration import RegistrationNode  # noqa: E402
from overlay_nodes.synthetic.surgery import camera_path  # noqa: E402


def _keypoints(uv, stamp_sec):
    msg = TrackedKeypoints(state=TrackedKeypoints.STATE_TRACKING)
    msg.header.stamp.sec = stamp_sec
    msg.header.frame_id = 'endoscope_optical_frame'
    msg.keypoints = [Keypoint2D(cue=0, index=i, u=float(u), v=float(v),
                                status=Keypoint2D.STATUS_TRACKED, confidence=1.0)
                     for i, (u, v) in enumerate(uv)]
    return msg


def _node_with_probe(small_surgery, spinner, camera_info):
    """The node given the small surgery's case and camera, and a probe: ``(node, probe,
    statuses, poses, info_pub, kp_pub, executor, spin_until, points_3d)``."""
    _, case_path, spec = small_surgery
    node = RegistrationNode(parameter_overrides=[Parameter('case', value=str(case_path))])
    probe = rclpy.create_node('probe')
    statuses, poses = [], []
    probe.create_subscription(RegistrationStatus, graph.STATUS.path, statuses.append, 10)
    probe.create_subscription(PoseStamped, graph.POSE.path, poses.append, 10)
    info_pub = probe.create_publisher(CameraInfo, graph.CAMERA_INFO.path, 10)
    kp_pub = probe.create_publisher(TrackedKeypoints, graph.KEYPOINTS.path, 10)
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(probe)
    spin_until = spinner(executor, 10.0)
    cam = spec.camera()
    points_3d = np.concatenate(cast_cue_points(load_case(case_path), cam))
    spin_until(lambda: node.count_subscribers(graph.CAMERA_INFO.path) > 0 and
               info_pub.get_subscription_count() > 0 and kp_pub.get_subscription_count() > 0)
    info_pub.publish(camera_info(cam))
    spin_until(lambda: node.session.ready)
    return node, probe, statuses, poses, info_pub, kp_pub, executor, spin_until, points_3d


def test_status_and_pose_for_good_and_bad_frames(ros, small_surgery, spinner, camera_info):
    _, _, spec = small_surgery
    cam = spec.camera()
    node, probe, statuses, poses, _, kp_pub, executor, spin_until, points_3d = \
        _node_with_probe(small_surgery, spinner, camera_info)
    T = camera_path(spec, 0.5)
    uv, _ = project_points(cam, T, points_3d)
    kp_pub.publish(_keypoints(uv, 7))
    bad = uv.copy()
    bad[:] = np.nan                                  # a frame of garbage: skipped, not fatal
    kp_pub.publish(_keypoints(bad, 8))
    spin_until(lambda: len(statuses) == 2)

    good, lost = statuses
    assert good.state == RegistrationStatus.STATE_REGISTERED and good.pose_valid
    assert good.header.stamp.sec == 7 and good.num_inliers == len(points_3d)
    T_est = pose_from_msg(good.pose)
    assert np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 1e-4
    assert rotation_angle_deg(T_est[:3, :3], T[:3, :3]) < 0.05
    assert lost.state == RegistrationStatus.STATE_LOST and not lost.pose_valid
    assert 'usable key points' in lost.message and math.isnan(lost.reprojection_error_px)
    spin_until(lambda: len(poses) >= 1)
    executor.spin_once(timeout_sec=0.2)
    assert [p.header.stamp.sec for p in poses] == [7]   # no pose for the failed frame
    node.destroy_node()
    probe.destroy_node()


def test_a_camera_info_that_changes_mid_stream_doubts_the_poses(ros, small_surgery, spinner,
                                                                camera_info):
    """A later camera_info with another K (a zoom, a new calibration): the cue was cast
    with the first, so the poses keep it and are shown doubted, saying why; the same
    camera_info again changes nothing more."""
    import dataclasses
    _, _, spec = small_surgery
    cam = spec.camera()
    node, probe, statuses, _, info_pub, kp_pub, _, spin_until, points_3d = \
        _node_with_probe(small_surgery, spinner, camera_info)
    uv, _ = project_points(cam, camera_path(spec, 0.5), points_3d)
    kp_pub.publish(_keypoints(uv, 7))
    spin_until(lambda: len(statuses) == 1)
    zoomed = dataclasses.replace(cam, K=cam.K * [[1.25], [1.25], [1]])
    info_pub.publish(camera_info(zoomed))
    spin_until(lambda: bool(node.session.camera_change))
    info_pub.publish(camera_info(zoomed))
    kp_pub.publish(_keypoints(uv, 8))
    spin_until(lambda: len(statuses) == 2)
    before, after = statuses
    assert before.state == RegistrationStatus.STATE_REGISTERED
    assert after.state == RegistrationStatus.STATE_DEGRADED and after.pose_valid
    assert after.message.startswith('camera_info changed: K '), after.message
    assert np.allclose(node.session.camera.K, cam.K)        # the first camera is kept
    node.destroy_node()
    probe.destroy_node()

def test_the_node_declares_exactly_its_settings(ros, small_surgery):
    """What overlay_nodes.settings says a node declares is what the node declares, so the
    parameter-file check refuses only keys that no node would read."""
    from overlay_nodes.settings import parameter_names
    _, case_path, _ = small_surgery
    node = RegistrationNode(parameter_overrides=[Parameter('case', value=str(case_path)),
                                                 Parameter('pnp.min_inliers', value=5)])
    try:
        assert all(node.has_parameter(name) for name in parameter_names('registration'))
        assert node.session.pnp.min_inliers == 5
        declared = {name for name in node.list_parameters([], 0).names
                    if not name.startswith('qos_overrides.')}
        assert declared - set(parameter_names('registration')) <= {
            'use_sim_time', 'start_type_description_service'}
    finally:
        node.destroy_node()
