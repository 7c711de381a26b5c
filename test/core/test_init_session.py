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
