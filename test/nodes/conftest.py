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
