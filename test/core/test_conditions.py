"""What the generator's real-surgery conditions do to a recording (synthetic/conditions.py
and the camera path): each does what its option says, and all are off by default."""
import numpy as np
import pytest

from overlay_nodes.geometry import project_points
from overlay_nodes.synthetic.conditions import (Breathing, Smoke, exposure_gain, motion_blur,
                                                smoke_opacity)
from overlay_nodes.synthetic.surgery import SurgerySpec, camera_path


def test_breathing_bends_the_organ_around_its_fixed_centre():
    breathing = Breathing(0.002, seed=3)
    rng = np.random.default_rng(0)
    rim = rng.normal(size=(500, 3))
    rim = 0.02 * rim / np.linalg.norm(rim, axis=1, keepdims=True)
    centre = np.zeros((1, 3))
    at_rest, full = breathing(rim, 0.0), breathing(rim, 1.0)     # sin^2: 0, then 1
    np.testing.assert_allclose(at_rest, rim, atol=1e-12)
    np.testing.assert_allclose(breathing(centre, 1.0), centre, atol=1e-12)
    moved = np.linalg.norm(full - rim, axis=1)
    assert 0.0005 < moved.max() <= 0.002 + 1e-9
    # Not a rigid motion: the distances between rim points change.
    before = np.linalg.norm(rim[:250] - rim[250:], axis=1)
    after = np.linalg.norm(full[:250] - full[250:], axis=1)
    assert np.abs(after - before).max() > 0.0002
    assert np.array_equal(Breathing(0.0, seed=3)(rim, 1.0), rim)


def test_smoke_veils_the_view_between_its_times():
    haze = (1.0, 2.0, 0.6)
    assert smoke_opacity(haze, 0.5) == 0 and smoke_opacity(haze, 2.5) == 0
    assert smoke_opacity(haze, 1.5) == pytest.approx(0.6)
    assert 0 < smoke_opacity(haze, 0.85) < 0.6          # it thickens, then clears
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 120, (90, 160, 3), dtype=np.uint8)
    veiled = Smoke(160, 90, seed=2).apply(frame, 0.6, 1.5)
    assert veiled.mean() > frame.mean() + 40                # brighter
    assert veiled.astype(float).std() < 0.7 * frame.astype(float).std()   # less contrast
    assert np.array_equal(Smoke(160, 90, seed=2).apply(frame, 0.0, 1.5), frame)


def test_motion_blur_smears_along_the_motion_only():
    frame = np.zeros((41, 41, 3), np.uint8)
    frame[20, 20] = 255
    smeared = motion_blur(frame, np.array([10.0, 0.0]))
    row = smeared[20, :, 0]
    assert np.count_nonzero(row) >= 9 and np.count_nonzero(smeared[:, 20, 0]) <= 3
    assert np.array_equal(motion_blur(frame, np.array([0.3, 0.2])), frame)


def test_exposure_swings_around_one():
    gains = [exposure_gain(0.25, t) for t in np.linspace(0, 8, 200)]
    assert min(gains) == pytest.approx(0.75, abs=0.01)
    assert max(gains) == pytest.approx(1.25, abs=0.01)
    assert exposure_gain(0.0, 3.0) == 1.0


def test_a_fast_pan_moves_the_view_at_its_speed_and_comes_back():
    spec = SurgerySpec(width=640, height=360, motion=0.0, pan=(1.0, 25.0, 0.0))
    still = SurgerySpec(width=640, height=360, motion=0.0)
    camera = spec.camera()
    origin = np.zeros((1, 3))

    def u(s, t):
        return project_points(camera, camera_path(s, t), origin)[0][0, 0]
    times = np.arange(0.0, 2.5, 1 / spec.fps)
    track = np.array([u(spec, t) for t in times])
    speed = np.abs(np.diff(track))
    assert speed.max() == pytest.approx(25.0, rel=0.1)          # pixels a frame
    assert np.ptp(track) == pytest.approx(0.25 * 640, rel=0.1)  # a quarter of the width
    assert track[-1] == pytest.approx(u(still, times[-1]), abs=0.5)   # and back


def test_zoom_spans_the_distance_it_says():
    spec = SurgerySpec(motion=0.0, zoom=np.log(2.0))
    distances = [np.linalg.norm(camera_path(spec, t)[:3, 3]) / spec.distance_m
                 for t in np.linspace(0, 8.3, 300)]
    assert min(distances) == pytest.approx(0.5, rel=0.02)
    assert max(distances) == pytest.approx(2.0, rel=0.02)


def test_the_default_surgery_has_none_of_them():
    spec = SurgerySpec()
    assert spec.zoom == 0 and not spec.pan and not spec.haze and spec.motion_blur == 0
    assert spec.exposure == 0 and spec.texture_detail == 1 and spec.breathing_mm == 0
    assert spec.cue_shape == 'loop' and not spec.auto_exposure
    with pytest.raises(ValueError, match='cue_shape'):
        SurgerySpec(cue_shape='spiral')


@pytest.mark.parametrize('shape, cues, closed', [('stroke', 1, False), ('two', 2, True)])
def test_cues_come_as_open_strokes_or_two_loops(tmp_path, shape, cues, closed):
    from overlay_nodes.case import load_case
    from overlay_nodes.synthetic.surgery import make_surgery
    spec = SurgerySpec(width=320, height=180, seconds=0.1, fps=30.0, seed=3, cue_points=7,
                       cue_shape=shape, haze=(0.0, 0.1, 0.5), motion_blur=0.5,
                       breathing_mm=2.0, auto_exposure=True, instrument=False)
    _, case_path = make_surgery(tmp_path, spec)
    case = load_case(case_path)
    assert len(case.cues) == cues and all(c.closed == closed for c in case.cues)
    assert sum(len(c.points_px) for c in case.cues) == 7


@pytest.mark.parametrize('args, message', [
    (['--fps', 'nan'], 'fps/seconds positive'),
    (['--jpeg-quality', '500'], '--jpeg-quality must be in 1..100'),
    (['--keyframe-error', 'nan,5'], 'take finite numbers'),
    (['--cover-cue', '5,1'], '--cover-cue START,END'),
    (['--drop-frames', '0,1000'], '--drop-frames FIRST,END'),
])
def test_make_surgery_refuses_settings_it_cannot_render_and_writes_nothing(tmp_path, args,
                                                                           message):
    import subprocess
    import sys
    out = tmp_path / 'surgery'
    run = subprocess.run([sys.executable, '-m', 'overlay_nodes.synthetic.cli', '--out',
                          str(out), '--width', '96', '--height', '64', '--seconds', '1', *args],
                         capture_output=True, text=True)
    assert run.returncode == 2 and message in run.stderr, run.stderr
    assert 'Traceback' not in run.stderr and not out.exists()
