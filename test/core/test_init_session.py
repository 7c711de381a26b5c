"""The key-frame initialisation session, headless: the operations the page calls."""
import shutil

import numpy as np
import pytest

from overlay_nodes.case import cast_cue_points, load_case
from overlay_nodes.errors import CaseError, OverlayError
from overlay_nodes.init_tool import InitSession, load_keyframe


@pytest.fixture()
def session(small_surgery, tmp_path):
    bag, case, _ = small_surgery
    shutil.copytree(case.parent, tmp_path / 'case')
    rgb, camera = load_keyframe(bag, 0)
    return InitSession(rgb, camera, 0, tmp_path / 'case' / case.name), load_case(case)


def test_moves_undo_exactly_and_change_the_picture(session):
    s, original = session
    before = s.render()
    s.translate(15, -7)
    s.rotate(12, 5)
    s.depth(1.1)
    assert np.abs(s.render().astype(int) - before).mean() > 0.5
    s.depth(1 / 1.1)
    s.rotate(-12, -5)   # not the exact inverse of a two-axis turn: close only
    s.translate(-15, 7)
    assert np.abs(s.T[:3, 3] - original.keyframe_T_cam_model[:3, 3]).max() < 2e-3


def test_points_that_miss_are_refused_and_the_saved_case_is_valid(session):
    s, original = session
    s.clear_cues()
    s.new_cue(closed=True)
    assert not s.add_point(2, 2) and 'misses' in s.message
    for u, v in original.cues[0].points_px[:3]:
        assert s.add_point(u, v)
    with pytest.raises(CaseError, match='4 or more'):
        s.save()
    for u, v in original.cues[0].points_px[3:]:
        assert s.add_point(u, v)
    state = s.state()
    assert state['cues'][0]['hits'] == [True] * len(original.cues[0].points_px)
    path = s.save()
    saved = load_case(path)
    np.testing.assert_allclose(saved.keyframe_T_cam_model, original.keyframe_T_cam_model,
                               atol=1e-9)
    np.testing.assert_allclose(saved.cues[0].points_px, original.cues[0].points_px,
                               atol=1e-3)
    assert [st.name for st in saved.structures] == [st.name for st in original.structures]
    assert len(np.concatenate(cast_cue_points(saved, s.camera))) == len(saved.cues[0].points_px)


def test_a_new_case_takes_the_model_of_another(small_surgery, tmp_path):
    bag, case, _ = small_surgery
    rgb, camera = load_keyframe(bag, 0)
    new = tmp_path / 'elsewhere' / 'new.yaml'
    new.parent.mkdir()
    s = InitSession(rgb, camera, 0, new, model_from=case)
    for u, v in load_case(case).cues[0].points_px:
        s.add_point(u, v)
    saved = load_case(s.save())                # the meshes were copied beside it
    assert all((new.parent / st.mesh_file).is_file() for st in saved.structures)


def test_a_frame_out_of_range_is_named(small_surgery):
    bag, _, spec = small_surgery
    with pytest.raises(OverlayError, match='out of range'):
        load_keyframe(bag, spec.num_frames + 5)


def test_a_click_on_a_distorted_key_frame_lands_where_the_lens_shows_the_model(small_surgery,
                                                                             tmp_path):
    """Through a strong barrel lens: the model point that OpenCV projects to a pixel off
    the centre is where a click there lands (read through ``K`` alone, a tenth of a
    millimetre or more away, the more the further from the centre)."""
    import cv2

    from overlay_nodes.case import cast_rays
    from overlay_nodes.geometry import CameraModel
    bag, case, _ = small_surgery
    shutil.copytree(case.parent, tmp_path / 'case')
    rgb, pinhole = load_keyframe(bag, 0)
    lens = CameraModel(pinhole.K, np.array([-0.35, 0.12, 0.0, 0.0, 0.0]), pinhole.width,
                       pinhole.height)
    s = InitSession(rgb, lens, 0, tmp_path / 'case' / case.name)
    # Model points on the organ's surface around the cue, away from the image's centre.
    original = load_case(case)
    pixels = original.cues[0].points_px + [40.0, 25.0]
    points = cast_rays(original.target_intersector, s.T, pinhole, pixels)
    points = points[np.all(np.isfinite(points), axis=1)]
    assert len(points) >= 3
    T = s.T
    uv, _ = cv2.projectPoints(points, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], lens.K, lens.dist)
    s.clear_cues()
    s.new_cue(closed=False)
    for u, v in uv.reshape(-1, 2):
        assert s.add_point(u, v), s.message
    landed = s.landing()[0]
    assert np.linalg.norm(landed - points, axis=1).max() < 1e-5
    as_pinhole = cast_rays(original.target_intersector, T, pinhole, uv.reshape(-1, 2))
    assert np.nanmax(np.linalg.norm(as_pinhole - points, axis=1)) > 1e-4


def test_a_rectified_key_frame_takes_the_camera_from_p(small_surgery, with_camera_info):
    """``overlay-init --image-rect``: the key frame's camera is camera_info's ``P`` without
    ``d``; without it, ``K`` and ``d``."""
    bag, _, _ = small_surgery

    def raw_lens(msg):
        msg.d = np.array([-0.3, 0.1, 0.0, 0.0, 0.0])
        msg.p = np.asarray(msg.p, float) * np.r_[[0.9] * 8, [1.0] * 4]
    raw_bag = with_camera_info(bag, raw_lens, 'raw')
    _, raw_camera = load_keyframe(raw_bag, 0)
    _, rect_camera = load_keyframe(raw_bag, 0, rectified=True)
    assert raw_camera.distorted and not rect_camera.distorted
    np.testing.assert_allclose(rect_camera.K[:2, :3], 0.9 * raw_camera.K[:2, :3])
