"""Pose conventions and projection agree with OpenCV."""
import cv2
import numpy as np
import pytest

from overlay_nodes.geometry import (CameraModel, check_rigid, invert_pose, is_rigid,
                                    pose_from_quaternion, pose_from_rvec_tvec, project_points,
                                    quaternion_from_pose, rvec_tvec_from_pose)
from overlay_nodes.errors import OverlayError

K = np.array([[800.0, 0, 320.5], [0, 790.0, 240.25], [0, 0, 1]])


def _pose(rng):
    return pose_from_rvec_tvec(rng.normal(0, 0.4, 3), [0.01, -0.02, 0.12])


@pytest.mark.parametrize('dist', [np.zeros(5), np.array([-0.2, 0.05, 0.001, -0.002, 0.0])])
def test_projection_matches_cv2(dist):
    rng = np.random.default_rng(0)
    cam = CameraModel(K, dist, 640, 480)
    T = _pose(rng)
    pts = rng.uniform(-0.02, 0.02, (50, 3))
    uv, depth = project_points(cam, T, pts)
    rvec, tvec = rvec_tvec_from_pose(T)
    ref, _ = cv2.projectPoints(pts, rvec, tvec, K, dist)
    assert np.allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    assert np.allclose(depth, (pts @ T[:3, :3].T + T[:3, 3])[:, 2])


def test_pose_round_trips():
    rng = np.random.default_rng(1)
    T = _pose(rng)
    assert is_rigid(T)
    assert np.allclose(invert_pose(T) @ T, np.eye(4))
    q = quaternion_from_pose(T)
    assert q[3] >= 0 and np.isclose(np.linalg.norm(q), 1)
    assert np.allclose(pose_from_quaternion(T[:3, 3], q), T)
    rvec, tvec = rvec_tvec_from_pose(T)
    assert np.allclose(pose_from_rvec_tvec(rvec, tvec), T)


def test_non_rigid_poses_are_refused():
    T = np.eye(4)
    T[0, 0] = 2.0
    with pytest.raises(OverlayError, match='not a rigid'):
        check_rigid(T, 'pose')
    with pytest.raises(OverlayError, match='4x4'):
        check_rigid(np.eye(3), 'pose')
    with pytest.raises(OverlayError, match='non-unit'):
        pose_from_quaternion([0, 0, 0], [0, 0, 0, 2])


def test_rays_through_pixels_hit_projected_points():
    rng = np.random.default_rng(2)
    cam = CameraModel(K, np.array([-0.1, 0.01, 0, 0, 0]), 640, 480)
    pts = np.column_stack([rng.uniform(-0.02, 0.02, (10, 2)), rng.uniform(0.08, 0.15, 10)])
    uv, _ = project_points(cam, np.eye(4), pts)
    rays = cam.pixel_rays(uv)
    along = rays * (pts[:, 2] / rays[:, 2])[:, None]
    assert np.allclose(along, pts, atol=1e-6)


def test_scaled_camera_keeps_pixel_centres():
    cam = CameraModel(K, np.zeros(5), 640, 480)
    half = cam.scaled(0.5)
    p = np.array([[0.01, 0.005, 0.1]])
    full_uv, _ = project_points(cam, np.eye(4), p)
    half_uv, _ = project_points(half, np.eye(4), p)
    assert np.allclose((full_uv + 0.5) * 0.5 - 0.5, half_uv)
    assert (half.width, half.height) == (320, 240)


@pytest.mark.parametrize('k', [
    [600, 0, 320, 0, 600, 240, 0, 0, 0],            # no bottom row
    [600, 0, 320, 0, 600, 240, 0, 0, 2],            # scaled as a whole
    [600, 0, 320, 5, 600, 240, 0, 0, 1],            # not upper triangular
    [0, 0, 320, 0, 600, 240, 0, 0, 1],              # no focal length
])
def test_camera_info_without_a_pinhole_k_is_refused(k):
    with pytest.raises(OverlayError, match='no valid intrinsics'):
        CameraModel.from_fields(k, [], 640, 480)
    assert CameraModel.from_fields([600, 0, 320, 0, 600, 240, 0, 0, 1], [], 640, 480).width \
        == 640


def test_a_camera_says_what_changed_from_another():
    import dataclasses
    cam = CameraModel(np.array([[800.0, 0, 639.5], [0, 800.0, 359.5], [0, 0, 1]]),
                      np.zeros(5), 1280, 720)
    assert cam.change_from(dataclasses.replace(cam, dist=np.zeros(8))) == ''
    zoomed = dataclasses.replace(cam, K=cam.K * [[1.25], [1.25], [1]])
    assert zoomed.change_from(cam).startswith('K [[800.0, 0.0, 639.5], ') and \
        '-> [[1000.0, 0.0, 799.375]' in zoomed.change_from(cam)
    lens = dataclasses.replace(cam, dist=np.array([-0.35, 0.12, 0, 0, 0]), width=640)
    assert lens.change_from(cam) == 'size 1280x720 -> 640x720, d [0.0, 0.0, 0.0, 0.0, 0.0] ' \
                                    '-> [-0.35, 0.12, 0.0, 0.0, 0.0]'
