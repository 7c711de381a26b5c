"""The floor of a recording's TRE (overlay_nodes/evaluation/bound.py): the rigid poses that
exact tracks of the cue and of the organ give, against a recording's ground truth."""
import dataclasses

import numpy as np
import pytest

from overlay_nodes.case import load_case
from overlay_nodes.evaluation.bound import EXACT_SETS, exact_tracks_tre, tracking_bound
from overlay_nodes.evaluation.metrics import target_points, tre_mm
from overlay_nodes.evaluation.suite import suite_spec
from overlay_nodes.synthetic.surgery import START_NS, camera_path, make_surgery


def _bound(tmp_path, **changes):
    """The bound of a two-second suite recording (its case written from one frame; the
    truth is the generator's camera path)."""
    spec = dataclasses.replace(suite_spec(1, width=480, height=270, seconds=2.0), **changes)
    _, case_path = make_surgery(tmp_path, dataclasses.replace(spec, seconds=1 / spec.fps))
    case = load_case(case_path)
    truth = {START_NS + int(round(i / spec.fps * 1e9)): camera_path(spec, i / spec.fps)
             for i in range(spec.num_frames)}
    key_tre = tre_mm(case.keyframe_T_cam_model, truth[START_NS],
                     target_points(case.targets[0].mesh, 500))
    return tracking_bound(case, spec, truth), key_tre


def test_exact_tracks_of_a_rigid_organ_aligned_exactly_give_the_true_pose(tmp_path):
    bound, key_tre = _bound(tmp_path, keyframe_error=(0.0, 0.0), breathing_mm=0.0)
    assert key_tre < 1e-6
    assert bound['bound_cue_p50'] < 0.02 and bound['bound_surface_p50'] < 0.02, bound


def test_breathing_moves_the_best_rigid_pose_off_the_truth(tmp_path):
    """The tissue moves under the points non-rigidly: exact tracks no longer fit one pose
    at the truth, the cue's few points further off than the organ's many."""
    bound, _ = _bound(tmp_path, keyframe_error=(0.0, 0.0), breathing_mm=3.0)
    assert bound['bound_surface_p50'] > 0.1, bound
    assert bound['bound_cue_p50'] > bound['bound_surface_p50'], bound


@pytest.mark.parametrize('error', [(2.0, 0.0), (0.0, 2.0)])
def test_a_hand_alignment_that_is_off_bounds_the_tre_near_its_own(tmp_path, error):
    """Without breathing, the organ's points carry the key frame's error along: the pose
    they give stays near the key frame's TRE, not at the truth."""
    bound, key_tre = _bound(tmp_path, keyframe_error=error, breathing_mm=0.0)
    assert key_tre > 0.3
    assert abs(bound['bound_surface_p50'] - key_tre) < 0.5 * key_tre, (bound, key_tre)


def test_the_bound_is_the_median_of_the_exact_tracks_tre_per_frame(tmp_path):
    spec = dataclasses.replace(suite_spec(1, width=480, height=270, seconds=2.0),
                               breathing_mm=2.0)
    _, case_path = make_surgery(tmp_path, dataclasses.replace(spec, seconds=1 / spec.fps))
    case = load_case(case_path)
    truth = {START_NS + int(round(i / spec.fps * 1e9)): camera_path(spec, i / spec.fps)
             for i in range(spec.num_frames)}
    exact = exact_tracks_tre(case, spec, truth)
    assert set(exact) == set(EXACT_SETS)
    for name, tre in exact.items():
        assert set(tre) <= set(truth) - {START_NS} and len(tre) > spec.num_frames / 2
        assert tracking_bound(case, spec, truth)[f'bound_{name}_p50'] == \
            pytest.approx(float(np.median(list(tre.values()))))
