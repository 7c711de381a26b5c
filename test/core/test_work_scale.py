"""The working size: a frame taller than the trackers' working height is tracked resized,
with its pixels, its camera and the cue mapped alike, and the cue refined in the frame."""
import cv2
import numpy as np
import pytest

from overlay_nodes.errors import TrackingError
from overlay_nodes.geometry import CameraModel, make_pose, project_points
from overlay_nodes.tracking.tracker import KeypointTracker, TrackerSettings
from overlay_nodes.tracking.work_scale import FrameRefiner, WorkScale


def _blobs(shape, centres, sigma=3.0):
    """Gaussian spots at sub-pixel ``centres`` (N, 2), (u, v) with integer u at a pixel's
    centre."""
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    img = np.zeros(shape)
    for cu, cv in centres:
        img += np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma ** 2))
    return np.clip(img * 250, 0, 255).astype(np.uint8)


def _centroid(img, around, half):
    u0, v0 = np.round(around).astype(int)
    patch = img[v0 - half:v0 + half + 1, u0 - half:u0 + half + 1].astype(np.float64)
    v, u = np.mgrid[-half:half + 1, -half:half + 1]
    return np.array([(patch * u).sum(), (patch * v).sum()]) / patch.sum() + [u0, v0]


def test_the_working_frame_shows_each_pixel_where_the_scale_maps_it():
    centres = np.array([[200.3, 150.7], [1000.6, 600.2], [640.0, 360.5]])
    work = WorkScale.for_frame((720, 1280), 360)
    assert work.work_shape == (360, 640) and work.resizes
    small = work.frame(_blobs((720, 1280), centres))
    mapped = work.to_work(centres)
    for p in mapped:
        assert np.linalg.norm(_centroid(small, p, 8) - p) < 0.03
    np.testing.assert_allclose(work.to_frame(mapped), centres, atol=1e-9)


def test_the_working_camera_projects_where_the_scale_maps_the_frames_projection():
    K = np.array([[1100.0, 0, 630.0], [0, 1090.0, 370.0], [0, 0, 1]])
    camera = CameraModel(K, np.array([-0.3, 0.1, 0.001, -0.002, 0.0]), 1280, 720)
    work = WorkScale.for_frame((720, 1280), 360)
    small = work.camera(camera)
    assert (small.width, small.height) == (640, 360)
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-0.03, 0.03, (40, 2)), rng.uniform(0.08, 0.12, 40)])
    T = make_pose(np.eye(3), [0.0, 0.0, 0.0])
    frame_px, _ = project_points(camera, T, points)
    work_px, _ = project_points(small, T, points)
    np.testing.assert_allclose(work_px, work.to_work(frame_px), atol=1e-9)


def test_a_frame_no_taller_than_the_working_height_is_tracked_as_it_comes():
    work = WorkScale.for_frame((360, 640), 360)
    gray = np.zeros((360, 640), np.uint8)
    assert not work.resizes and work.frame(gray) is gray
    assert not WorkScale.for_frame((1080, 1920), 0).resizes       # 0: never resized
    camera = CameraModel(np.eye(3), np.zeros(5), 640, 360)
    assert work.camera(camera) is camera


def test_a_frame_of_another_size_is_refused_in_one_line():
    work = WorkScale.for_frame((720, 1280), 360)
    with pytest.raises(TrackingError, match='1920x1080.*1280x720'):
        work.frame(np.zeros((1080, 1920), np.uint8))


def _texture(shape, seed=3):
    """Tissue-like grey texture: blurred noise at two scales."""
    rng = np.random.default_rng(seed)
    fine = cv2.GaussianBlur(rng.normal(0, 1, shape), (0, 0), 1.2)
    coarse = cv2.GaussianBlur(rng.normal(0, 1, shape), (0, 0), 6.0)
    img = 128 + 40 * fine / fine.std() + 30 * coarse / coarse.std()
    return np.clip(img, 0, 255).astype(np.uint8)


def test_the_cue_is_refined_in_the_frame_to_finer_than_a_working_pixel():
    """Tracked at half the frame's height, the cue is placed as finely as a working pixel
    allows; refined in the frame, as finely as the frame allows."""
    shift = np.array([5, -3])           # odd: half a working pixel
    big = _texture((760, 1320))
    key = big[20:740, 20:1300]
    frame = big[20 + shift[1]:740 + shift[1], 20 + shift[0]:1300 + shift[0]]
    points = np.array([[600, 330], [680, 320], [700, 380], [660, 420], [590, 410],
                       [570, 370]], np.float64)
    truth = points - shift
    work = WorkScale.for_frame(key.shape, 360)
    tracker = KeypointTracker()
    tracker.initialise(work.frame(key), work.to_work(points))
    result = tracker.track(work.frame(frame))
    assert result.visible.all()
    coarse = work.to_frame(result.points)
    fine = FrameRefiner(work, key, points, TrackerSettings()).refine(
        frame, coarse, result.visible, tracker.homography)
    coarse_err = np.linalg.norm(coarse - truth, axis=1)
    fine_err = np.linalg.norm(fine - truth, axis=1)
    assert np.median(fine_err) < 0.02, fine_err
    assert np.median(fine_err) < 0.7 * np.median(coarse_err), (coarse_err, fine_err)
