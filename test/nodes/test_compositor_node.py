"""The compositor in-process: a doubtful pose is drawn faded, a confident one is not."""
import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')
from overlay_msgs.msg import RegistrationStatus  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from overlay_nodes.case import load_case  # noqa: E402
from overlay_nodes.nodes.common import pose_to_msg  # noqa: E402
from overlay_nodes.nodes.compositor import CompositorNode  # noqa: E402


def test_doubtful_poses_are_faded(ros, small_surgery, spinner):
    _, case_path, spec = small_surgery
    cam = spec.camera()
    case = load_case(case_path)
    node = CompositorNode(parameter_overrides=[Parameter('case', value=str(case_path))])
    probe = rclpy.create_node('probe')
    out = {}
    probe.create_subscription(Image, '/overlay/image',
                              lambda m: out.__setitem__(m.header.stamp.sec, m), 10)
    info_pub = probe.create_publisher(CameraInfo, '/endoscope/camera_info', 10)
    image_pub = probe.create_publisher(Image, '/endoscope/image_raw', 10)
    status_pub = probe.create_publisher(RegistrationStatus, 'registration/status', 10)
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(probe)

    spin_until = spinner(executor, 15.0)

    spin_until(lambda: image_pub.get_subscription_count() > 0 and
               status_pub.get_subscription_count() > 0 and
               info_pub.get_subscription_count() > 0 and
               node.pub.get_subscription_count() > 0)
    info = CameraInfo(width=cam.width, height=cam.height, distortion_model='plumb_bob')
    info.k = cam.K.ravel().tolist()
    info.d = cam.dist.tolist()
    info_pub.publish(info)
    spin_until(lambda: node.camera is not None)
    plain = np.full((cam.height, cam.width, 3), 90, np.uint8)
    cases = {1: (RegistrationStatus.STATE_REGISTERED, 0.9),
             2: (RegistrationStatus.STATE_DEGRADED, 0.9),
             3: (RegistrationStatus.STATE_REGISTERED, 0.05)}
    for sec, (state, confidence) in cases.items():
        img = Image(height=cam.height, width=cam.width, encoding='rgb8', step=cam.width * 3)
        img.header.stamp.sec = sec
        img.data = plain.tobytes()
        image_pub.publish(img)
        status = RegistrationStatus(method='pnp', state=state, pose_valid=True,
                                    confidence=confidence)
        status.header.stamp.sec = sec
        status.pose = pose_to_msg(case.keyframe_T_cam_model)
        status_pub.publish(status)
    spin_until(lambda: len(out) == 3)

    def drawn(sec):   # how much the overlay changed the frame, below the status line
        rgb = np.frombuffer(bytes(out[sec].data), np.uint8).reshape(cam.height, cam.width, 3)
        return np.abs(rgb[40:].astype(int) - plain[40:]).mean()
    assert drawn(1) > 1.0
    assert drawn(2) < 0.6 * drawn(1) and drawn(3) < 0.6 * drawn(1)
    executor.shutdown()
    node.destroy_node()
    probe.destroy_node()
