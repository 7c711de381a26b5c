"""Cue warnings: symmetric, tiny and too-close cues are named, a good cue is not."""
import numpy as np

from overlay_nodes.cue_quality import cue_warnings, symmetry_order
from overlay_nodes.geometry import make_pose


def test_symmetry_order_of_simple_shapes():
    assert symmetry_order(np.array([[0, 0], [100, 0], [50, 86.6]]), True) == 3
    assert symmetry_order(np.array([[0, 0], [80, 0], [80, 80], [0, 80]]), True) == 4
    assert symmetry_order(np.array([[0, 0], [100, 10]]), False) == 2        # a line flips
    assert symmetry_order(np.array([[0, 0], [120, 0], [30, 70]]), True) == 1
    assert symmetry_order(np.array([[0, 0], [100, 0], [100, 40]]), False) == 1


def test_warnings_name_each_problem():
    T = make_pose(np.eye(3), [0, 0, 0.1])
    good = np.array([[0, 0], [120, 0], [30, 70]]) + 500.0
    p3 = np.array([[0, 0, 0], [0.012, 0, 0], [0.003, 0.007, 0]])
    assert cue_warnings(good, True, p3, T) == []
    tiny = cue_warnings(good / 10, True, p3 / 10, T)
    assert any('px' in w for w in tiny) and any('mm of the organ' in w for w in tiny)
    close = cue_warnings(good, True, p3, make_pose(np.eye(3), [0, 0, 0.02]))
    assert any('from the camera' in w for w in close)
    sym = cue_warnings(np.array([[0, 0], [100, 0], [50, 86.6]]) + 300, True, p3, T)
    assert any('3-fold' in w for w in sym)
