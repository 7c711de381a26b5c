"""Bags: the project's own types round-trip; damaged or incomplete bags are refused."""
import numpy as np
import pytest

from overlay_nodes import graph
from overlay_nodes.io import bagio
from overlay_nodes.errors import BagError


def _status_bag(path, n=5):
    types = bagio.typestore().types
    with bagio.BagWriter(path) as bag:
        for i in range(n):
            msg = types['overlay_msgs/msg/TrackedKeypoints'](
                header=bagio.make_header(i * 1000, 'cam'), state=1, frame_index=i,
                keypoints=[types['overlay_msgs/msg/Keypoint2D'](
                    cue=0, index=0, u=1.5 * i, v=2.0, status=0, confidence=1.0)],
                processing_time_ms=0.5,
                feature_pixels=np.array([3.0, 4.0 * i], np.float32),
                feature_points=np.array([0.01, 0.02, 0.001 * i], np.float32))
            bag.write(graph.KEYPOINTS.path, i * 1000, msg, 'overlay_msgs/msg/TrackedKeypoints')


def test_own_types_round_trip(tmp_path):
    _status_bag(tmp_path / 'bag')
    msgs = [bagio.deserialize(raw, t) for _, t, _, raw in bagio.iter_messages(tmp_path / 'bag')]
    assert [m.frame_index for m in msgs] == list(range(5))
    assert np.isclose(msgs[3].keypoints[0].u, 4.5)
    assert np.isclose(msgs[3].feature_pixels[1], 12.0)
    assert np.isclose(msgs[3].feature_points[2], 0.003)


def test_missing_camera_topics_and_damaged_files(tmp_path):
    _status_bag(tmp_path / 'bag')
    with pytest.raises(BagError, match='no images'):
        bagio.inspect_bag(tmp_path / 'bag')
    with pytest.raises(BagError, match='does not exist'):
        bagio.inspect_bag(tmp_path / 'nothing')
    mcap = next((tmp_path / 'bag').glob('*.mcap'))
    broken = tmp_path / 'broken.mcap'
    broken.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(BagError):
        list(bagio.iter_messages(broken))
    with pytest.raises(BagError, match='exists already'):
        bagio.BagWriter(tmp_path / 'bag')
