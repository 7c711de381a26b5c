"""Test set-up shared by every tier: an isolated ROS domain on localhost per test run."""
import os
import random

import pytest

# Set before any rclpy import so each run (and each CI job) has its own DDS domain.
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(20, 200)))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'


@pytest.fixture(scope='session')
def small_surgery(tmp_path_factory):
    """A short synthetic surgery (640x360, compressed) generated once per test session."""
    from overlay_nodes.synthetic.surgery import SurgerySpec, make_surgery
    out = tmp_path_factory.mktemp('surgery')
    spec = SurgerySpec(width=640, height=360, seconds=3.0, fps=30.0, seed=1)
    bag, case = make_surgery(out, spec)
    return bag, case, spec
