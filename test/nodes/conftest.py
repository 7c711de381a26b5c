"""The in-process node tests share one rclpy context per test."""
import pytest


@pytest.fixture
def ros():
    """rclpy initialised for one test, shut down after it."""
    rclpy = pytest.importorskip('rclpy')
    rclpy.init()
    yield
    rclpy.try_shutdown()
