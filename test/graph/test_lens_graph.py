"""Cameras as they come through the whole graph: a distorted endoscope posed, accurate and
drawn where the lens puts the model; the same surgery already rectified, replayed with
``--image-rect``; a stereo pair whose eyes are both drawn, from the first eye's pose, where
their true poses put the model."""
import subprocess
import sys

import cv2
import numpy as np
import pytest

from overlay_nodes import graph
from overlay_nodes.case import load_case
from overlay_nodes.evaluation.metrics import target_points
from overlay_nodes.evaluation.runs import read_run
from overlay_nodes.geometry import project_points
from overlay_nodes.imaging import frame_to_rgb
from overlay_nodes.io import bagio
from overlay_nodes.render.overlay import OverlayModel, render_overlay

pytestmark = pytest.mark.graph

BARREL = (-0.35, 0.12, 0.0, 0.0, 0.0)


def _surgery(root, **lens):
    from overlay_nodes.synthetic.surgery import SurgerySpec, make_surgery
    # Nearer the organ than by default, so that it spans enough of the field for the lens
    # to move its outline by several pixels (near the image's centre it hardly moves).
    spec = SurgerySpec(width=640, height=360, seconds=2.0, fps=30.0, seed=4,
                       distance_m=0.075, instrument=False, distortion=BARREL, **lens)
    bag, case = make_surgery(root, spec)
    return bag, case, spec


def _replay(bag, case, out, *args):
    # At half speed: what is checked is where and how well the frames are drawn and posed,
    # not how many a busy machine keeps up with (the load benchmark's question).
    proc = subprocess.run([sys.executable, '-m', 'overlay_nodes.launcher.cli', '--bag',
                           str(bag), '--case', str(case), '--record', str(out / 'rec'),
                           '--log-dir', str(out / 'logs'), '--rate', '0.5', *args],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    return read_run(out / 'rec')


def _posed_and_tre(run, case):
    targets = target_points(load_case(case).targets[0].mesh, 500)
    errors = run.tre_mm(targets)
    return len(errors) / len(run.frames), float(np.median(errors))


def _frames(bag, rec, index, eye='', drawn_ns=None):
    """Image ``index`` of the eye under namespace ``eye`` in the bag (the first: ''): as it
    came in and as the overlay drew it (RGB, int), recorded under ``drawn_ns`` (default
    ``eye``: the graph ran at the root)."""
    def image(path, topic):
        stamp = stamps[index]
        for _, msgtype, _, raw in bagio.iter_messages(path, [topic]):
            msg = bagio.deserialize(raw, msgtype)
            if bagio.stamp_ns(msg.header.stamp) == stamp:
                return frame_to_rgb(msg).astype(int)
    stamps = [bagio.stamp_ns(bagio.deserialize(raw, t).header.stamp) for _, t, _, raw in
              bagio.iter_messages(bag, [graph.COMPRESSED.path])]
    return (image(bag, graph.resolve(graph.COMPRESSED.path, eye)),
            image(rec, graph.resolve(graph.OVERLAY_COMPRESSED.path,
                                     eye if drawn_ns is None else drawn_ns)))


def _changed_box(bag, rec, index, eye=''):
    """The box of the pixels that the overlay changed in image ``index`` (below the
    status bar) of the eye under namespace ``eye`` (the first: '')."""
    before, after = _frames(bag, rec, index, eye)
    return _mask_box(_changed(after, before))


def test_a_distorted_surgery_is_posed_and_drawn_through_its_lens(tmp_path):
    bag, case, spec = _surgery(tmp_path / 'surgery')
    run = _replay(bag, case, tmp_path)
    posed, median = _posed_and_tre(run, case)
    assert posed >= 0.98 and median <= 1.0, (posed, median)
    # The drawn model's extent is where OpenCV's projection of its pose puts it.
    index = len(run.frames) // 2
    T = run.frames[index].T_est
    assert T is not None
    verts = np.vstack([s.mesh.vertices for s in load_case(case).structures])
    camera = spec.camera()
    drawn = _changed_box(bag, tmp_path / 'rec', index)
    through_lens, pinhole = (_box(verts, T, camera.K, d, spec) for d in (camera.dist, None))
    # Within the reach of the outline (2 px wide) and of the reduced-resolution raster.
    assert np.abs(drawn - through_lens).max() <= 4, (drawn, through_lens)
    assert np.abs(pinhole - through_lens).max() > 7, pinhole   # the check tells them apart


def _box(verts, T, K, dist, spec):
    """The box of the projected vertices inside the image, below the status bar."""
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(verts, rvec, T[:3, 3], K, dist)
    uv = uv.reshape(-1, 2)
    uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < spec.width) & (uv[:, 1] >= 30)
            & (uv[:, 1] < spec.height)]
    return np.array([*uv.min(0), *uv.max(0)])


def test_a_rectified_surgery_with_its_raw_camera_info_runs_with_image_rect(tmp_path):
    bag, case, _ = _surgery(tmp_path / 'surgery', rectified=True)
    posed, median = _posed_and_tre(_replay(bag, case, tmp_path, '--image-rect'), case)
    assert posed >= 0.98 and median <= 1.0, (posed, median)


@pytest.mark.parametrize('first_ns', ['', '/left'])
def test_a_stereo_pairs_second_eye_is_drawn_from_the_first_eyes_pose(tmp_path, first_ns):
    """Each eye's overlay is the model drawn at that eye's pose within a pixel: the same
    frame drawn here at the pose the graph estimated, carried to the second eye through
    the stereo calibration, changes the same pixels. Against the true poses the registration's
    own error remains: seen from the second eye, an error along the first eye's line of
    sight shows, so the drawn box may be a few pixels off; the model's vertices lie within
    a pixel of their true projections in both eyes (median). The first eye registers at
    the root or, as a scope's driver names it, under ``/left`` beside ``/right``."""
    from overlay_nodes.synthetic.surgery import RIGHT_EYE_NS, SurgerySpec, make_surgery
    spec = SurgerySpec(width=640, height=360, seconds=1.5, fps=30.0, seed=2,
                       instrument=False, stereo_baseline_mm=5.0)
    bag, case = make_surgery(tmp_path / 'surgery', spec)
    run = _replay(bag, case, tmp_path, '--stereo', RIGHT_EYE_NS,
                  *(('--camera-ns', first_ns) if first_ns else ()))
    right = run.log_times(graph.resolve(graph.OVERLAY_COMPRESSED.path, RIGHT_EYE_NS))
    # A third drawing process on two cores drops frames when the machine is busy; how
    # many it keeps is the load benchmark's question, that it draws them right is this.
    assert np.isfinite(right).mean() >= 0.5
    structures = load_case(case).structures
    model = OverlayModel.from_structures(structures)
    verts = np.vstack([s.mesh.vertices for s in structures])
    camera, D = spec.camera(), spec.right_from_left()
    checked = 0
    for index in range(len(run.frames) // 3, len(run.frames)):
        frame = run.frames[index]
        if frame.T_est is None or not np.isfinite(right[index]):
            continue
        for eye, drawn_ns, T_est, T_true in (
                ('', first_ns, frame.T_est, frame.T_true),
                (RIGHT_EYE_NS, RIGHT_EYE_NS, D @ frame.T_est, D @ frame.T_true)):
            drawn, estimated, true = _drawn_and_at(bag, tmp_path / 'rec', index, eye, camera,
                                                   model, (T_est, T_true), drawn_ns)
            assert np.abs(_mask_box(drawn) - _mask_box(estimated)).max() <= 1, \
                (eye, _mask_box(drawn), _mask_box(estimated))
            assert np.abs(_centroid(drawn) - _centroid(estimated)).max() <= 0.5, \
                (eye, _centroid(drawn), _centroid(estimated))
            assert np.abs(_mask_box(drawn) - _mask_box(true)).max() <= 5, \
                (eye, _mask_box(drawn), _mask_box(true))
            # The model's vertices, projected at the estimated pose, lie within a pixel of
            # their true projections (median; the worst a little further, by the pose's
            # own error).
            est, _ = project_points(camera, T_est, verts)
            tru, _ = project_points(camera, T_true, verts)
            assert np.median(np.linalg.norm(est - tru, axis=1)) <= 1.0, eye
        # The first eye's pose drawn unchanged would be off by the disparity.
        assert np.abs(_mask_box(_drawn_and_at(bag, tmp_path / 'rec', index, RIGHT_EYE_NS,
                                              camera, model, (frame.T_est,))[1])
                      - _mask_box(drawn)).max() > 20
        checked += 1
        if checked == 3:
            break
    assert checked == 3, checked


def _drawn_and_at(bag, rec, index, eye, camera, model, poses, drawn_ns=None):
    """The pixels the overlay changed in image ``index`` of the eye under namespace
    ``eye`` (drawn under ``drawn_ns``, as :func:`_frames`), then those that the model
    drawn here at each of ``poses`` on the same frame changes."""
    before, after = _frames(bag, rec, index, eye, drawn_ns)
    return (_changed(after, before), *(
        _changed(render_overlay(before.astype(np.uint8), camera, model, T).astype(int), before)
        for T in poses))


def _changed(after, before):
    changed = np.abs(after - before).max(axis=2) > 40
    changed[:30] = False            # the status bar
    return changed


def _mask_box(mask):
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()])


def _centroid(mask):
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])
