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


@pytest.fixture()
def with_camera_info(tmp_path):
    """``make(bag, edit)``: a copy of ``bag`` in the test's folder whose camera_info
    messages ``edit(msg)`` has changed in place (every other message as it was)."""
    from overlay_nodes import graph
    from overlay_nodes.io import bagio

    def make(bag, edit, name='edited'):
        path = tmp_path / name
        with bagio.BagWriter(path) as out:
            for topic, msgtype, t_ns, raw in bagio.iter_messages(bag):
                if topic == graph.CAMERA_INFO.path:
                    msg = bagio.deserialize(raw, msgtype)
                    edit(msg)
                    out.write(topic, t_ns, msg, msgtype)
                else:
                    out.add_topic(topic, msgtype)
                    out.write_raw(topic, t_ns, raw)
        return path
    return make
