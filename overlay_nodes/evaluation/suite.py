"""The tracking suite: recordings that vary what a real surgery varies, in two splits.

Each recording's variation is drawn from its seed (:func:`suite_spec`): the camera path's
scale, an occluder over the whole cue for 1–3 s, a cut of 5–10 frames, a key frame off
by up to 3 mm / 3°, the instrument, the cue's point count, the JPEG quality, and the
anatomy and tissue texture that the seed draws anyway. Split ``A`` is the one to tune on;
split ``B`` (other seeds) is the one to report. :func:`judge_run` computes the figures of
one replayed recording against its ground truth; :func:`replay_cores` computes the same
figures from the tracking and registration cores run in one process on every frame, the
method's figures whatever the machine's speed (in the graph, a busy tracker skips
frames).

Convention: TRE in millimetres over points inside the registration target; times in
seconds from the first frame.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..case import cast_cue_points, load_case
from ..geometry import CameraModel, pose_from_msg
from ..imaging import frame_to_gray
from ..io import bagio
from ..registration import PnPRegistrar, RegistrationState
from ..synthetic.surgery import SurgerySpec
from ..tracking.session import TrackingSession
from ..tracking.surface import SurfaceSettings
from ..tracking.tracker import TrackerSettings
from .load import read_stream
from .metrics import target_points, tre_mm
from .runs import read_run

__all__ = ['SPLITS', 'suite_spec', 'judge_run', 'replay_cores']

SPLITS = {'A': range(1, 9), 'B': range(101, 109)}
REGISTERED = 1


def suite_spec(seed: int, *, width: int = 640, height: int = 360,
               seconds: float = 7.0) -> SurgerySpec:
    """The recording of one seed."""
    rng = np.random.default_rng(10_000 + seed)
    start = float(rng.uniform(1.5, 2.5))
    cover = (start, min(start + float(rng.uniform(1.0, 3.0)), seconds - 1.0))
    fps = 30.0
    drop = ()
    if rng.random() < 0.5:
        first = int(rng.uniform(cover[1] + 0.3, seconds - 0.7) * fps)
        drop = (first, first + int(rng.integers(5, 11)))
    return SurgerySpec(width=width, height=height, fps=fps, seconds=seconds, seed=seed,
                       motion=float(rng.uniform(0.8, 2.0)),
                       instrument=bool(rng.random() < 0.5),
                       jpeg_quality=int(rng.integers(50, 91)),
                       cue_points=int(rng.integers(4, 13)), cover_cue_s=cover,
                       drop_frames=drop,
                       keyframe_error=(float(rng.uniform(0, 3)), float(rng.uniform(0, 3))))


def judge_run(run_path, case_path, spec: SurgerySpec) -> dict:
    """The figures of one recorded run of a suite recording.

    Returns:
        ``frames``, ``posed`` (share of frames with a pose), ``tre_p50`` / ``tre_p90``
        (where posed), ``keyframe_tre`` (the key frame's own error: the floor),
        ``recovery_frames`` (after the occluder leaves, frames until a REGISTERED pose
        within 5 mm; 0 if it never went), ``wrong_registered`` (share of frames shown
        REGISTERED with TRE > 5 mm), ``drawn_far`` (share drawn, faded or not, with TRE
        > 10 mm).
    """
    case = load_case(case_path)
    run = read_run(run_path)
    targets = target_points(case.targets[0].mesh, 500)
    rows = []
    for f in run.frames:
        tre = (tre_mm(f.T_est, f.T_true, targets)
               if f.T_est is not None and f.T_true is not None else None)
        state = f.status.state if f.status is not None else -1
        rows.append((f.stamp_ns, tre, state))
    key = run.frames[0]
    keyframe_tre = (tre_mm(case.keyframe_T_cam_model, key.T_true, targets)
                    if key.T_true is not None else float('nan'))
    return _figures(rows, keyframe_tre, spec)


def replay_cores(recording_dir, spec: SurgerySpec, *, features: int = 160) -> dict:
    """The figures of :func:`judge_run` for a recording (``overlay-make-surgery``'s
    folder) tracked and registered with PnP by the cores, every frame in turn."""
    recording = Path(recording_dir)
    case = load_case(recording / 'case' / 'case.yaml')
    images, info, truth = read_stream(recording / 'bag')
    camera = CameraModel.from_info(info)
    targets = target_points(case.targets[0].mesh, 500)
    stamps = [bagio.stamp_ns(m.header.stamp) for m in images]
    session = TrackingSession(case, TrackerSettings(), keyframe_stamp_ns=stamps[0],
                              surface=SurfaceSettings(features=features))
    session.set_camera(camera)
    registrar = PnPRegistrar(np.concatenate(cast_cue_points(case, camera)),
                             case.keyframe_T_cam_model)
    rows = []
    for stamp, msg in zip(stamps, images):
        outcome = session.process(frame_to_gray(msg), stamp)
        surface = outcome.surface
        result = registrar.register(outcome.result.points, outcome.result.visible, camera,
                                    None if surface is None else
                                    (surface.pixels, surface.points))
        if result.state == RegistrationState.REGISTERED:
            session.set_confident_pose(result.T_cam_model, stamp / 1e9)
        T_true = pose_from_msg(truth[stamp].pose)
        tre = None if result.T_cam_model is None else tre_mm(result.T_cam_model, T_true,
                                                             targets)
        rows.append((stamp, tre, int(result.state)))
    keyframe_tre = tre_mm(case.keyframe_T_cam_model, pose_from_msg(truth[stamps[0]].pose),
                          targets)
    return _figures(rows, keyframe_tre, spec)


def _figures(rows, keyframe_tre: float, spec: SurgerySpec) -> dict:
    """:func:`judge_run`'s figures from ``(stamp_ns, TRE or None, state)`` per frame."""
    t0 = rows[0][0]
    rows = [((stamp - t0) / 1e9, tre, state) for stamp, tre, state in rows]
    posed = [r[1] for r in rows if r[1] is not None]
    after = [r for r in rows if r[0] >= spec.cover_cue_s[1]] if spec.cover_cue_s else []
    recovery = next((k for k, r in enumerate(after) if r[2] == REGISTERED and
                     r[1] is not None and r[1] <= 5.0), len(after))
    n = max(len(rows), 1)
    return {
        'frames': len(rows),
        'posed': len(posed) / n,
        'tre_p50': float(np.median(posed)) if posed else None,
        'tre_p90': float(np.percentile(posed, 90)) if posed else None,
        'keyframe_tre': float(keyframe_tre),
        'recovery_frames': int(recovery),
        'wrong_registered': sum(r[2] == REGISTERED and r[1] is not None and r[1] > 5.0
                                for r in rows) / n,
        'drawn_far': sum(r[1] is not None and r[1] > 10.0 for r in rows) / n,
    }
