"""The tracker's resume files: written atomically, read back exactly, refused clearly."""
import numpy as np
import pytest

from overlay_nodes.errors import OverlayError
from overlay_nodes.geometry import CameraModel, make_pose
from overlay_nodes.tracking.resume_state import ResumeState

POINTS = np.array([[10.0, 20.0], [30.5, 40.0], [50.0, 61.25], [70.0, 80.0]])
CAMERA = CameraModel(np.array([[800.0, 0, 320], [0, 800.0, 180], [0, 0, 1]]),
                     np.array([0.1, -0.02, 0, 0, 0]), 640, 360)


def test_keeps_the_key_frame_camera_and_pose(tmp_path):
    state = ResumeState(tmp_path / 'state', POINTS)
    assert state.load_keyframe() is None and state.load_view() is None   # a first start
    gray = np.arange(360 * 640, dtype=np.uint32).reshape(360, 640).astype(np.uint8)
    T = make_pose(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), [0.01, -0.02, 0.12])
    state.save_keyframe(gray)
    state.save_view(CAMERA, T)
    again = ResumeState(tmp_path / 'state', POINTS.copy())
    np.testing.assert_array_equal(again.load_keyframe(), gray)
    camera, T_back = again.load_view()
    np.testing.assert_array_equal(camera.K, CAMERA.K)
    np.testing.assert_array_equal(camera.dist, CAMERA.dist)
    assert (camera.width, camera.height) == (640, 360)
    np.testing.assert_array_equal(T_back, T)
    assert sorted(p.name for p in (tmp_path / 'state').iterdir()) == ['keyframe.npz',
                                                                      'view.npz']


def test_refuses_files_it_cannot_use(tmp_path):
    state = ResumeState(tmp_path, POINTS)
    state.save_keyframe(np.zeros((4, 4), np.uint8))
    with pytest.raises(OverlayError, match='other key points'):
        ResumeState(tmp_path, POINTS + 1).load_keyframe()
    state.view_path.write_bytes(b'PK\x03\x04 half a file')
    with pytest.raises(OverlayError, match='view.npz is unreadable'):
        state.load_view()
    bent = np.eye(4)
    bent[0, 0] = 2.0
    state.save_view(CAMERA, bent)
    with pytest.raises(OverlayError, match='not a rigid transform'):
        state.load_view()
    np.savez(state.view_path.with_name('view.npz'), K=np.zeros(9), dist=np.zeros(5),
             size=np.array([640, 360]), T=np.eye(4))
    with pytest.raises(OverlayError, match='no valid intrinsics'):
        state.load_view()


def test_a_write_that_fails_names_the_file(tmp_path):
    (tmp_path / 'state').write_text('a file where the folder should be')
    with pytest.raises(OverlayError, match='cannot write .*keyframe.npz'):
        ResumeState(tmp_path / 'state', POINTS).save_keyframe(np.zeros((2, 2), np.uint8))
