"""A camera driver's QoS: a best-effort (sensor data) publisher is refused by the default
reliable subscription, which says so once and names the override; with the overrides
(reliability, depth) the frames arrive and are drawn."""
import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')
from overlay_msgs.msg import RegistrationStatus  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from overlay_nodes import graph  # noqa: E402
from overlay_nodes.case import load_case  # noqa: E402
from overlay_nodes.nodes.common import pose_to_msg  # noqa: E402
from overlay_nodes.nodes.compositor import CompositorNode  # noqa: E402

OVERRIDE = f'qos_overrides.{graph.IMAGE.path}.subscription.reliability'


def _run(small_surgery, spinner, camera_info, overrides):
    """Publish camera_info and a frame best effort; the compositor's node and overlays."""
    _, case_path, spec = small_surgery
    cam = spec.camera()
    node = CompositorNode(parameter_overrides=[Parameter('case', value=str(case_path)),
                                               Parameter('image_transport', value='raw'),
                                               *overrides])
    probe = rclpy.create_node('driver')
    out = []
    probe.create_subscription(Image, graph.OVERLAY.path, out.append, 10)
    info_pub = probe.create_publisher(CameraInfo, graph.CAMERA_INFO.path,
                                      qos_profile_sensor_data)
    image_pub = probe.create_publisher(Image, graph.IMAGE.path, qos_profile_sensor_data)
    status_pub = probe.create_publisher(RegistrationStatus, graph.STATUS.name, 10)
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(probe)
    spin_until = spinner(executor, 15.0)
    rgb = np.full((cam.height, cam.width, 3), 90, np.uint8)
    status = RegistrationStatus(method='pnp', state=RegistrationStatus.STATE_REGISTERED,
                                pose_valid=True, confidence=0.9,
                                pose=pose_to_msg(load_case(case_path).keyframe_T_cam_model))

    def publish(sec):
        info_pub.publish(camera_info(cam))
        img = Image(height=cam.height, width=cam.width, encoding='rgb8', step=cam.width * 3)
        img.data = rgb.tobytes()
        img.header.stamp.sec = status.header.stamp.sec = sec
        image_pub.publish(img)
        status_pub.publish(status)
    return node, out, spin_until, publish, (executor, node, probe)


def _close(executor, *nodes):
    executor.shutdown()
    for n in nodes:
        n.destroy_node()


def test_a_best_effort_camera_is_reported_once_by_the_default_subscription(
        ros, small_surgery, spinner, camera_info):
    node, out, spin_until, publish, handles = _run(small_surgery, spinner, camera_info, [])
    try:
        spin_until(lambda: graph.IMAGE.path in getattr(node, 'qos_problems', {}))
        assert node.qos_problems[graph.IMAGE.path] == 'reliability'
        assert graph.CAMERA_INFO.path in node.qos_problems
        for sec in range(1, 4):
            publish(sec)
            for _ in range(10):
                handles[0].spin_once(timeout_sec=0.02)
        assert not out                       # nothing matched, nothing drawn
    finally:
        _close(*handles)


def test_with_the_override_a_best_effort_camera_is_drawn(ros, small_surgery, spinner,
                                                        camera_info):
    overrides = [Parameter(OVERRIDE, value='best_effort'),
                 Parameter(f'qos_overrides.{graph.IMAGE.path}.subscription.depth', value=3),
                 Parameter(f'qos_overrides.{graph.CAMERA_INFO.path}.subscription.reliability',
                           value='best_effort')]
    node, out, spin_until, publish, handles = _run(small_surgery, spinner, camera_info,
                                                   overrides)
    try:
        sec = [0]

        def drawn():
            sec[0] += 1
            publish(sec[0])
            return bool(out)
        spin_until(drawn)
        assert not getattr(node, 'qos_problems', {})
        assert out[0].height == handles[1].camera.height
        depths = [sub.qos_profile.depth for sub in node.subscriptions
                  if sub.topic_name == graph.IMAGE.path]
        assert depths == [3]
    finally:
        _close(*handles)


def test_an_override_leaves_the_nodes_other_endpoints_as_they_were(ros, small_surgery,
                                                                  spinner, camera_info):
    """rclpy writes a QoS override into the profile it is given: the graph's shared
    profiles must not take it (the status a later node publishes stays reliable)."""
    from overlay_nodes.nodes import qos
    from rclpy.qos import ReliabilityPolicy
    overrides = [Parameter(f'qos_overrides.{graph.CAMERA_INFO.path}.subscription.reliability',
                           value='best_effort')]
    node, _, _, _, handles = _run(small_surgery, spinner, camera_info, overrides)
    try:
        assert qos.STATE.reliability == ReliabilityPolicy.RELIABLE
        assert qos.IMAGE_SUB_DISPLAY.reliability == ReliabilityPolicy.RELIABLE
    finally:
        _close(*handles)
