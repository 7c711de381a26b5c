"""A stereo scope's second eye: the transform between the eyes from camera_info's R and P,
checked against OpenCV's own stereo rectification and the synthetic pair's truth."""
import cv2
import numpy as np
import pytest

from overlay_nodes.errors import OverlayError
from overlay_nodes.geometry import make_pose, stereo_transform, transform_points

K = np.array([[800.0, 0, 639.5], [0, 800.0, 359.5], [0, 0, 1]])


def test_the_eyes_transform_is_the_one_opencv_rectified():
    R, _ = cv2.Rodrigues(np.array([0.01, -0.03, 0.02]))
    T = np.array([-0.0052, 0.0003, 0.0004])        # left to right: X_r = R X_l + T
    D = np.zeros(5)
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K, D, K, D, (1280, 720), R, T, alpha=0)
    T_rl = stereo_transform(R1.ravel(), R2.ravel(), P2.ravel())
    assert np.allclose(T_rl, make_pose(R, T), atol=1e-9)
    # A point seen by the left eye lands where OpenCV projects it in the right one.
    X = np.array([[0.01, -0.004, 0.09], [-0.02, 0.01, 0.11]])
    uv, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K, D)
    mine = transform_points(T_rl, X)
    mine = mine[:, :2] / mine[:, 2:] @ K[:2, :2].T + K[:2, 2]
    assert np.abs(mine - uv.reshape(-1, 2)).max() < 1e-6


def test_the_synthetic_pair_is_a_rectified_one():
    from overlay_nodes.synthetic.surgery import SurgerySpec, _camera_info
    spec = SurgerySpec(stereo_baseline_mm=5.0)
    cam = spec.camera()
    left, right = _camera_info(spec, cam, 0.0), _camera_info(spec, cam, -cam.K[0, 0] * 0.005)
    assert np.allclose(stereo_transform(left.r, right.r, right.p), spec.right_from_left())


def test_a_camera_info_without_a_stereo_calibration_is_refused():
    with pytest.raises(OverlayError, match='not a rotation'):
        stereo_transform(np.zeros(9), np.eye(3).ravel(), np.column_stack([K, np.zeros(3)]))
    with pytest.raises(OverlayError, match='no projection'):
        stereo_transform(np.eye(3).ravel(), np.eye(3).ravel(), np.zeros(12))
