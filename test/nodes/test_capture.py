"""``overlay-init --live``'s capture: the next frame of a best-effort camera with its
camera_info, in the camera's namespace; saved beside the case as its key frame."""
import threading

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage  # noqa: E402

from overlay_nodes.case import load_case  # noqa: E402
from overlay_nodes.errors import OverlayError  # noqa: E402
from overlay_nodes.imaging import encode_jpeg  # noqa: E402
from overlay_nodes.init_tool.session import InitSession  # noqa: E402
from overlay_nodes.nodes.capture import capture_frame  # noqa: E402


def test_a_live_frame_is_frozen_and_saved_with_the_case(ros, small_surgery, camera_info,
                                                        tmp_path):
    _, case_path, spec = small_surgery
    cam = spec.camera()
    rgb = np.zeros((cam.height, cam.width, 3), np.uint8)
    rgb[:, : cam.width // 2] = (200, 120, 60)
    driver = rclpy.create_node('driver', namespace='/left')
    info_pub = driver.create_publisher(CameraInfo, 'camera_info', qos_profile_sensor_data)
    image_pub = driver.create_publisher(CompressedImage, 'image_raw/compressed',
                                        qos_profile_sensor_data)
    stop = threading.Event()

    def publish():
        while not stop.is_set():
            info_pub.publish(camera_info(cam))
            msg = CompressedImage(format='jpeg')
            msg.data = encode_jpeg(rgb, 95)
            image_pub.publish(msg)
            stop.wait(0.05)
    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        frame, camera = capture_frame('/left', timeout_s=20)
    finally:
        stop.set()
        thread.join()
        driver.destroy_node()
    assert frame.shape == rgb.shape and np.abs(frame.astype(int) - rgb).mean() < 3
    assert np.allclose(camera.K, cam.K)
    case = tmp_path / 'case' / 'case.yaml'
    session = InitSession(frame, camera, 0, case, model_from=case_path, save_image=True)
    session.save()
    saved = load_case(case)
    assert saved.keyframe_image == case.parent / 'keyframe.png'
    assert saved.keyframe_image.is_file()


def test_no_camera_is_one_clear_error(ros):
    with pytest.raises(OverlayError, match='no frame with camera_info on /nobody/'):
        capture_frame('/nobody', timeout_s=1.0)
    with pytest.raises(OverlayError, match='--camera-ns'):
        capture_frame('/9bad', timeout_s=1.0)
