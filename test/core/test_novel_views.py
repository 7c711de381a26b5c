"""The key frame re-rendered from virtual cameras (tracking/novel_views.py): its texture
lands where the model's points project, and a frame seen from a camera that turned 40°
and came twice as near, which no real view of the bank finds, is found by them."""
import dataclasses
from concurrent.futures import Future
from pathlib import Path

import cv2
import numpy as np
import pytest

from overlay_nodes.case import load_case
from overlay_nodes.evaluation.load import read_stream
from overlay_nodes.evaluation.metrics import target_points, tre_mm
from overlay_nodes.geometry import (CameraModel, invert_pose, pose_from_msg, project_points,
                                    rotation_angle_deg, transform_points)
from overlay_nodes.imaging import frame_to_gray
from overlay_nodes.io import bagio
from overlay_nodes.tracking.novel_views import (NEARER, TILTS_DEG, _virtual_camera,
                                                novel_poses, rerender)
from overlay_nodes.tracking.surface import SurfaceSettings, SurfaceTracker
from overlay_nodes.tracking.views import ModelSurface

BUNDLED = Path(__file__).resolve().parents[2] / 'bags' / 'default'


@pytest.fixture(scope='module')
def bundled():
    case = load_case(BUNDLED / 'case' / 'case.yaml')
    _, info, _ = read_stream(BUNDLED / 'bag')
    return case, CameraModel.from_info(info), ModelSurface.from_structures(case.structures)


def test_the_grid_orbits_the_organ_and_comes_nearer(bundled):
    case, camera, surface = bundled
    T_key = case.keyframe_T_cam_model
    centre = surface.vertices.mean(axis=0)
    poses = novel_poses(T_key, centre)
    rings = 1 + sum(n for _, n in TILTS_DEG)
    assert len(poses) == rings * len(NEARER) - 1            # not the key frame itself
    key_px, key_depth = project_points(camera, T_key, centre.reshape(1, 3))
    tilts = sorted({round(rotation_angle_deg(T_key[:3, :3], T[:3, :3])) for T in poses})
    assert tilts == [0] + [round(t) for t, _ in TILTS_DEG]
    nearer = set()
    for T in poses:
        px, depth = project_points(camera, T, centre.reshape(1, 3))
        assert np.linalg.norm(px - key_px) < 1e-6          # the centre keeps its pixel
        nearer.add(round(float(depth[0] / key_depth[0]), 6))
    assert nearer == {round(n, 6) for n in NEARER}


def test_the_key_frames_texture_lands_where_the_model_projects(bundled):
    """Dots painted on the key frame at model points' projections appear, in the view of
    a camera turned 20° and nearer by 0.6, where those points project; a point the key
    frame sees hidden behind the organ shows nothing."""
    case, camera, surface = bundled
    T_key = case.keyframe_T_cam_model
    key_depth = surface.depth(camera, T_key)
    h, w = key_depth.shape
    ys, xs = np.nonzero(np.isfinite(key_depth))
    rng = np.random.default_rng(0)
    pick = rng.choice(len(xs), 30, replace=False)
    pixels = np.column_stack([xs[pick], ys[pick]]).astype(float)
    z = key_depth[ys[pick], xs[pick]].astype(float)
    ideal = camera.ideal_pixels(pixels)
    K = camera.K
    cam = np.column_stack([(ideal[:, 0] - K[0, 2]) / K[0, 0] * z,
                           (ideal[:, 1] - K[1, 2]) / K[1, 1] * z, z])
    points = transform_points(invert_pose(T_key), cam)
    key = np.full((h, w), 60, np.uint8)
    for u, v in pixels:
        cv2.circle(key, (int(u), int(v)), 3, 255, -1)
    virtual = _virtual_camera(camera, camera.height)
    centre = surface.vertices.mean(axis=0).reshape(1, 3)
    T_v = next(T for T in novel_poses(T_key, centre[0])
               if 19 < rotation_angle_deg(T_key[:3, :3], T[:3, :3]) < 21 and
               transform_points(T, centre)[0, 2] < 0.7 * transform_points(T_key, centre)[0, 2])
    image, depth = rerender(key, key_depth, T_key, camera, virtual, T_v, surface)
    uv, z_v = project_points(virtual, T_v, points)
    seen = np.isfinite(depth)
    model = surface.depth(virtual, T_v)
    found = 0
    r = 6
    for (u, v), z in zip(uv, z_v):
        iu, iv = int(round(u)), int(round(v))
        if not (r <= iu < virtual.width - r and r <= iv < virtual.height - r) or \
                not seen[iv - r:iv + r + 1, iu - r:iu + r + 1].all() or \
                abs(model[iv, iu] - z) > 1e-3:          # in front of the point there
            continue
        found += 1
        bright = np.argwhere(image[iv - r:iv + r + 1, iu - r:iu + r + 1] > 158)
        assert len(bright) >= 9, (u, v)
        centroid = bright.mean(axis=0)[::-1] + [iu - r, iv - r]
        assert np.linalg.norm(centroid - [u, v]) < 1.0, (u, v, centroid)
    assert found >= 8, found
    assert np.all(image[~seen] == 0)
    assert seen.sum() > 1000


@pytest.fixture(scope='module')
def turned_and_near(tmp_path_factory):
    """Tuning seed 20 at five frames a second: by its last frame the camera has turned
    about 40° round the organ and come more than twice as near as on the key frame."""
    from overlay_nodes.evaluation.suite import SPLITS, suite_spec
    from overlay_nodes.synthetic.surgery import make_surgery
    assert 20 in SPLITS['A']
    spec = dataclasses.replace(suite_spec(20), fps=5.0, seconds=5.2, drop_frames=())
    bag, case_path = make_surgery(tmp_path_factory.mktemp('turned_near'), spec)
    case = load_case(case_path)
    images, info, truth_msgs = read_stream(bag)
    stamps = [bagio.stamp_ns(m.header.stamp) for m in images]
    truth = [pose_from_msg(truth_msgs[s].pose) for s in stamps]
    return case, CameraModel.from_info(info), images, stamps, truth


def test_a_frame_far_from_every_view_is_found_by_the_novel_views(turned_and_near):
    """The bank holds the key frame only; its descriptors do not find the last frame, the
    novel views do, at the right pose, and the frame becomes a view of its own whose
    features then lead (the nearest real view is too far to follow)."""
    case, camera, images, stamps, truth = turned_and_near
    first, last = truth[0], truth[-1]
    assert rotation_angle_deg(first[:3, :3], last[:3, :3]) > 35
    assert first[2, 3] / last[2, 3] > 2.0
    targets = target_points(case.targets[0].mesh, 300)
    surface = ModelSurface.from_structures(case.structures)
    raw = frame_to_gray(images[-1])
    found = {}
    for novel in (False, True):
        tracker = SurfaceTracker(surface, camera, SurfaceSettings(novel_views=novel))
        assert tracker.start(frame_to_gray(images[0]), stamps[0], case.keyframe_T_cam_model)
        assert tracker._searched()[1] is None           # made only once wanted
        tracker._make_novel_views()
        found[novel] = tracker._redetect_at(tracker._searched(), raw, tracker._prepare(raw),
                                            stamps[-1])
    assert found[False] is None
    T, _, stamp, view = found[True]
    assert stamp == stamps[-1] and tre_mm(T, last, targets) < 2.0
    assert view is not None and np.array_equal(view.T_cam_model, T)
    # Handed over as the helper thread's job would be.
    job = Future()
    job.set_result(found[True])
    tracker.poses, tracker._redetecting = [], job
    assert tracker._take_redetection()
    assert tracker.bank[-1] is view and len(tracker.bank) == 2
    assert tracker._owners[0] is view
    # Novel views that could not be made are said once, and searched no more.
    said, failed, nothing = [], Future(), Future()
    failed.set_exception(MemoryError('no memory for the views'))
    nothing.set_result(None)
    tracker.warn, tracker._novel, tracker._redetecting = said.append, failed, nothing
    assert not tracker._take_redetection()
    assert tracker._searched()[1] is None
    tracker._redetecting = nothing
    assert not tracker._take_redetection()
    assert len(said) == 1 and 'novel views could not be made (no memory' in said[0], said


def test_a_virtual_camera_that_sees_no_model_gives_no_view(bundled):
    """Behind a lens with distortion too: the grid's view is left out, nothing raises."""
    from overlay_nodes.tracking.novel_views import novel_view
    from overlay_nodes.tracking.views import Describer
    case, camera, surface = bundled
    lens = CameraModel(camera.K, np.array([-0.1, 0.02, 0.0, 0.0, 0.0]), camera.width,
                       camera.height)
    T_key = case.keyframe_T_cam_model
    away = T_key.copy()
    away[:3, 3] += [0.0, 0.0, -1.0]               # the model behind the virtual camera
    virtual = _virtual_camera(lens, 180)
    key = np.zeros((lens.height, lens.width), np.uint8)
    key_depth = surface.depth(lens, T_key)
    image, depth = rerender(key, key_depth, T_key, lens, virtual, away, surface)
    assert not np.isfinite(depth).any() and image.shape == depth.shape
    settings = SurfaceSettings()
    assert novel_view(key, key_depth, T_key, lens, virtual, away, surface, settings,
                      Describer(settings, virtual.height, 180)) is None
