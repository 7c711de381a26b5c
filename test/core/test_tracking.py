"""Key-point tracking on synthetic motion, with occlusion and recovery."""
import cv2
import numpy as np
import pytest

from overlay_nodes.errors import TrackingError
from overlay_nodes.tracking.tracker import (KeypointTracker, PointStatus, TrackerSettings,
                                           draw_cue_mask, homography_between)


def _texture(size=(360, 480), seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.random((size[0] // 4, size[1] // 4)).astype(np.float32)
    img = cv2.resize(noise, size[::-1], interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    shading = np.linspace(0.6, 1.0, size[1])[None, :]
    return np.clip(img * 255 * shading, 0, 255).astype(np.uint8)


def _warp(img, H):
    return cv2.warpPerspective(img, H, img.shape[::-1], flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)


def _motion(t):
    """A smooth homography sequence: translation, rotation and scale about the centre."""
    a, s = np.radians(4 * np.sin(t / 9)), 1 + 0.06 * np.sin(t / 13)
    c = np.array([240, 180])
    R = np.array([[s * np.cos(a), -s * np.sin(a)], [s * np.sin(a), s * np.cos(a)]])
    H = np.eye(3)
    H[:2, :2] = R
    H[:2, 2] = c - R @ c + [1.2 * t, 0.5 * t]
    return H


KEY_POINTS = np.array([[200, 150], [260, 140], [300, 190], [270, 240], [210, 230],
                       [180, 190]], np.float64)


def test_tracks_smooth_motion_without_drift():
    base = _texture()
    tracker = KeypointTracker()
    tracker.initialise(base, KEY_POINTS)
    errors = []
    for t in range(1, 40):
        H = _motion(t)
        res = tracker.track(_warp(base, H))
        truth = cv2.perspectiveTransform(KEY_POINTS.reshape(-1, 1, 2), H).reshape(-1, 2)
        assert np.all(res.status != PointStatus.LOST)
        errors.append(np.linalg.norm(res.points - truth, axis=1).max())
    assert max(errors) < 0.25
    assert np.mean(errors[-10:]) < 0.2   # no accumulated drift


def test_occluded_points_are_lost_then_recovered():
    base = _texture(seed=3)
    tracker = KeypointTracker()
    tracker.initialise(base, KEY_POINTS)
    statuses = []
    for t in range(1, 30):
        H = _motion(t)
        frame = _warp(base, H)
        truth = cv2.perspectiveTransform(KEY_POINTS.reshape(-1, 1, 2), H).reshape(-1, 2)
        if 10 <= t < 18:   # a grey instrument covers points 1 and 2
            x0, y0 = truth[1:3].min(0).astype(int) - 12
            x1, y1 = truth[1:3].max(0).astype(int) + 12
            frame[y0:y1, x0:x1] = 128
        res = tracker.track(frame)
        statuses.append(res.status.copy())
        visible = res.status != PointStatus.LOST
        assert np.all(np.linalg.norm(res.points - truth, axis=1)[visible] < 0.5)
    statuses = np.array(statuses)
    assert np.all(statuses[12:17, 1:3] == PointStatus.LOST)
    assert np.all(statuses[12:17, [0, 3, 4, 5]] != PointStatus.LOST)
    assert np.all(statuses[-5:] != PointStatus.LOST)          # all back
    assert (statuses[17:, 1:3] == PointStatus.RECOVERED).any()


def test_bad_input():
    tracker = KeypointTracker()
    with pytest.raises(TrackingError, match='not initialised'):
        tracker.track(_texture())
    with pytest.raises(TrackingError, match='outside'):
        tracker.initialise(_texture(), [[1000, 5]])
    tracker.initialise(_texture(), KEY_POINTS)
    with pytest.raises(TrackingError, match='differs'):
        tracker.track(_texture((100, 100)))


def test_cue_mask_is_the_polyline_width_wide():
    cue = type('Cue', (), {'points_px': np.zeros((3, 2)), 'closed': True, 'width_px': 6})
    pts = np.array([[20.0, 20.0], [80.0, 20.0], [50.0, 70.0]])
    mask = draw_cue_mask((100, 100), [cue], pts)
    assert mask[20, 50] == 255 and mask[45, 35] > 0      # on the edges (closed: 3 edges)
    assert mask[40, 50] == 0                             # inside the triangle: not the cue
    col = mask[:, 50]
    assert 4 <= np.count_nonzero(col[10:30]) <= 9        # about width_px across the stroke


def test_relocates_after_a_gap_between_frames():
    """A stalled stage skips frames: the cue jumps far beyond Lucas-Kanade's reach and is
    found again by correlation with the warped key frame."""
    base = _texture(seed=5)
    tracker = KeypointTracker()
    tracker.initialise(base, KEY_POINTS)
    for t in range(1, 5):
        tracker.track(_warp(base, _motion(t)))
    H = _motion(4)
    H[:2, 2] += [70, -45]                 # about 85 px in one step
    truth = cv2.perspectiveTransform(KEY_POINTS.reshape(-1, 1, 2), H).reshape(-1, 2)
    res = tracker.track(_warp(base, H))
    res = tracker.track(_warp(base, H)) if not res.visible.all() else res
    assert res.visible.sum() >= 5
    assert np.all(np.linalg.norm(res.points - truth, axis=1)[res.visible] < 0.5)


def test_resumes_from_a_predicted_view_after_a_restart():
    """A tracker restarted mid-video has the key frame and a prediction of the current view
    (from the last confident pose, a second or more old): it finds the cue again."""
    base = _texture(seed=5)
    truth_H = _motion(45)                     # far from the key frame
    stale_H = _motion(20)                     # where the cue was when the pose was taken
    frame = _warp(base, truth_H)
    tracker = KeypointTracker()
    predicted = cv2.perspectiveTransform(KEY_POINTS.reshape(-1, 1, 2), stale_H).reshape(-1, 2)
    tracker.resume(base, KEY_POINTS, homography_between(KEY_POINTS, predicted))
    res = tracker.track(frame)
    truth = cv2.perspectiveTransform(KEY_POINTS.reshape(-1, 1, 2), truth_H).reshape(-1, 2)
    assert np.linalg.norm(predicted - truth, axis=1).min() > 25     # the gap was real
    assert np.all(res.status == PointStatus.RECOVERED)
    assert np.linalg.norm(res.points - truth, axis=1).max() < 0.5
    with pytest.raises(TrackingError, match='4 finite'):
        homography_between(KEY_POINTS[:3], predicted[:3])
    with pytest.raises(TrackingError, match='3x3'):
        tracker.resume(base, KEY_POINTS, np.full((3, 3), np.nan))


def test_the_cue_is_found_again_after_a_gap_in_the_video(tmp_path):
    """A rendered surgery with a second of frames left out (a cut, a stalled stream): the
    view has turned and zoomed meanwhile, and the cue tracker alone finds it again on the
    first frame after the gap, where it truly is."""
    from overlay_nodes.case import cast_cue_points, load_case
    from overlay_nodes.evaluation.load import read_stream
    from overlay_nodes.geometry import CameraModel, pose_from_msg, project_points
    from overlay_nodes.imaging import frame_to_gray
    from overlay_nodes.io import bagio
    from overlay_nodes.synthetic.surgery import SurgerySpec, make_surgery
    bag, case_path = make_surgery(tmp_path, SurgerySpec(width=480, height=270, seconds=3.0,
                                                        fps=30.0, seed=4, instrument=False))
    case = load_case(case_path)
    images, info, truth = read_stream(bag)
    camera = CameraModel.from_info(info)
    cue_3d = np.concatenate(cast_cue_points(case, camera))
    tracker = KeypointTracker()
    tracker.initialise(frame_to_gray(images[0]), np.concatenate([c.points_px for c in
                                                                  case.cues]))
    gap = range(30, 60)
    errors = []
    for i, msg in enumerate(images[1:], start=1):
        if i in gap:
            continue
        result = tracker.track(frame_to_gray(msg))
        if i >= gap.stop:
            true, _ = project_points(camera, pose_from_msg(
                truth[bagio.stamp_ns(msg.header.stamp)].pose), cue_3d)
            assert result.visible.sum() >= 4, f'frame {i}: the cue is still lost'
            errors.append(np.linalg.norm(result.points - true, axis=1)[result.visible].max())
    assert max(errors) < 2.0


def test_the_cue_is_held_while_the_view_turns_far_from_the_key_frame(tmp_path):
    """A fast, wide camera path: after a second the key frame's texture, warped, no longer
    correlates with most of the cue (with the key frame as the only template, fewer than
    half its points were held in more than half of the frames). The recent views keep it,
    where it truly is."""
    import dataclasses

    from overlay_nodes.case import cast_cue_points, load_case
    from overlay_nodes.evaluation.load import read_stream
    from overlay_nodes.geometry import CameraModel, pose_from_msg, project_points
    from overlay_nodes.imaging import frame_to_gray
    from overlay_nodes.io import bagio
    from overlay_nodes.synthetic.surgery import SurgerySpec, make_surgery
    from overlay_nodes.tracking.session import TrackingSession
    bag, case_path = make_surgery(tmp_path, SurgerySpec(width=480, height=270, seconds=4.0,
                                                        fps=30.0, seed=21, motion=1.8,
                                                        instrument=False))
    case = load_case(case_path)
    images, info, truth = read_stream(bag)
    camera = CameraModel.from_info(info)
    stamps = [bagio.stamp_ns(m.header.stamp) for m in images]
    # Where the cue truly is: its key-frame pixels cast with the true key-frame pose.
    true_key = pose_from_msg(truth[stamps[0]].pose)
    cue_3d = np.concatenate(cast_cue_points(
        dataclasses.replace(case, keyframe_T_cam_model=true_key), camera))
    session = TrackingSession(case, TrackerSettings(), keyframe_stamp_ns=stamps[0])
    held, errors = [], []
    for stamp, msg in zip(stamps, images):
        result = session.process(frame_to_gray(msg), stamp).result
        true, _ = project_points(camera, pose_from_msg(truth[stamp].pose), cue_3d)
        held.append(result.visible.mean() >= 0.5)
        errors.extend(np.linalg.norm(result.points - true, axis=1)[result.visible])
    assert np.mean(held) >= 0.95, np.mean(held)
    assert np.median(errors) < 1.0 and np.percentile(errors, 95) < 2.0


def test_a_hinted_point_that_moved_with_the_others_needs_only_the_relocation_correlation():
    """The surface pose predicts the cue with that pose's own error: the whole region
    shifted and turned a little. Points the refinement found moved from that prediction
    alike, and at a correlation below min_ncc (the view has changed since the key frame)
    they are accepted; one that moved otherwise, or that correlates less than
    relocate_ncc, is not; without the hint none of them is."""
    s = TrackerSettings()
    tracker = KeypointTracker(s)
    rng = np.random.default_rng(3)
    pred = rng.uniform(100, 300, (12, 2))
    angle = np.radians(1.5)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    centre = pred.mean(0)
    points = (pred - centre) @ R.T + centre + [9.0, -6.0] + rng.normal(0, 0.3, (12, 2))
    points[11] += [7.0, 5.0]                   # moved otherwise
    fb = np.full(12, 0.2)
    ncc = np.full(12, 0.6)                     # between relocate_ncc and min_ncc
    ncc[10] = 0.3                              # below relocate_ncc
    assert s.relocate_ncc < 0.6 < s.min_ncc
    good = np.zeros(12, bool)
    hinted = tracker._passes(points, fb, ncc, pred, good, True)
    assert hinted[:10].all() and not hinted[10] and not hinted[11]
    assert not tracker._passes(points, fb, ncc, pred, good, False).any()


def test_the_search_region_of_points_predicted_off_the_image_is_not_empty():
    """A cue predicted far outside the frame (a fast pan while it was hidden) left an
    empty region to high-pass, and the frame failed with an OpenCV error."""
    from overlay_nodes.tracking.reacquire import roi
    for points in ([[900.0, 50.0], [950.0, 80.0]], [[-300.0, -200.0], [-250.0, -150.0]],
                   [[np.nan, 10.0], [np.inf, 20.0]], [[100.0, 900.0], [120.0, 950.0]]):
        x0, y0, x1, y1 = roi(np.array(points), 16, (360, 640))
        assert 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 360, (points, (x0, y0, x1, y1))
    assert roi(np.array([[100.0, 50.0], [200.0, 80.0]]), 10, (360, 640)) == (90, 40, 211, 91)
    tracker = KeypointTracker(TrackerSettings())
    gray = np.random.default_rng(0).integers(0, 255, (360, 640)).astype(np.uint8)
    out = tracker._prepare(gray, around=np.array([[2000.0, 100.0], [2100.0, 150.0]]))
    assert out.shape == gray.shape


def _tissue(shape, pixel_m, seed=5):
    """The synthetic surgeries' prostate tissue on a plane facing the camera, grey, a
    pixel ``pixel_m`` across (2x2 samples a pixel): a nearer camera, smaller pixels."""
    from overlay_nodes.synthetic.texture import make_tissues
    tissue = make_tissues(np.random.default_rng(seed))['prostate']
    h, w = shape
    v, u = np.mgrid[0:2 * h, 0:2 * w]
    points = np.column_stack([(u.ravel() + 0.5) / 2 - w / 2, (v.ravel() + 0.5) / 2 - h / 2,
                              np.zeros(u.size)]) * pixel_m + 0.03
    gray = tissue.albedo(points).mean(axis=1).reshape(2 * h, 2 * w)
    gray = gray.reshape(h, 2, w, 2).mean(axis=(1, 3))
    return np.clip(255 * gray, 0, 255).astype(np.uint8)


def test_the_cue_is_found_again_three_times_as_near_as_on_the_key_frame(monkeypatch):
    """The camera came three times as near while the cue was hidden: the frame shows
    texture finer than the key frame holds, and the key frame's high-pass spans a third
    as much of it. Predicted exactly where it lies, the cue is confirmed at the key
    frame's detail; compared with the frame prepared as usual, the enlarged key frame no
    longer correlates and too few points are accepted to find the cue."""
    from overlay_nodes.tracking import tracker as module
    key = _tissue((360, 480), 1.5e-4)
    frame = _tissue((360, 480), 0.5e-4)                    # three times as near
    H = np.array([[3.0, 0, -479], [0, 3.0, -359], [0, 0, 1]])  # key frame into the frame
    points = np.array([[200, 150], [260, 140], [280, 190], [260, 220], [210, 215],
                       [190, 180]], np.float64)
    truth = cv2.perspectiveTransform(points.reshape(-1, 1, 2), H).reshape(-1, 2)

    def track():
        tracker = KeypointTracker()
        tracker.resume(key, points, H)      # the view predicted exactly, every point lost
        return tracker.track(frame)

    res = track()
    assert res.visible.all(), res.status
    assert np.linalg.norm(res.points - truth, axis=1).max() < 1.0
    monkeypatch.setattr(module, 'DETAIL_FROM_SCALE', np.inf)   # prepared as usual
    assert track().visible.sum() < 4
