"""The in-process node tests share one rclpy context per test."""
import time

import pytest


@pytest.fixture
def ros():
    """rclpy initialised for one test, shut down after it."""
    rclpy = pytest.importorskip('rclpy')
    rclpy.init()
    yield
    rclpy.try_shutdown()


@pytest.fixture
def spinner():
    """``spinner(executor, timeout_s)`` gives ``spin_until(cond)``: spin the executor until
    ``cond()`` holds, and fail if it does not within the timeout."""
    def make(executor, timeout_s):
        def spin_until(cond):
            end = time.monotonic() + timeout_s
            while not cond() and time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            assert cond()
        return spin_until
    return make


@pytest.fixture
def camera_info():
    """``camera_info(camera)``: the rclpy CameraInfo message of a CameraModel."""
    from sensor_msgs.msg import CameraInfo

    def make(cam):
        msg = CameraInfo(width=cam.width, height=cam.height, distortion_model='plumb_bob')
        msg.k = cam.K.ravel().tolist()
        msg.d = cam.dist.tolist()
        return msg
    return make
