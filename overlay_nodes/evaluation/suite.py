"""The tracking suite: recordings that vary what a real surgery varies, in two splits.

Each recording's variation is drawn from its seed (:func:`suite_spec`): the camera's
turns (up to 35°), zoom and a fast pan, an occluder over the whole cue for 1–3 s, a cut
of 5–10 frames, a key frame off by up to 3 mm / 3°, the instrument, smoke, motion blur,
exposure changes, breathing, low-contrast tissue, the cue's shape (a loop, an open
stroke, two loops) and point count (4–6 or 12–16), the JPEG quality, and the anatomy and
tissue texture that the seed draws anyway. Split ``A`` (seeds 1–32) is the one to tune
on; split ``B`` (seeds 101–124) is the one to report. :func:`judge_run` computes the figures of
one replayed recording against its ground truth; :func:`replay_cores` computes the same
figures from the tracking and registration cores run in one process on every frame, the
method's figures whatever the machine's speed (in the graph, a busy tracker skips
frames), or on every n-th frame only: a tracker behind its stream, the same frames on
every machine.

Convention: TRE in millimetres over points inside the registration target; times in
seconds from the first frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..case import Case, cast_rays, load_case
from ..geometry import facing, project_points
from ..synthetic.surgery import SurgerySpec, occluder_disc
from ..tracking.surface import SurfaceSettings
from ..tracking.tracker import TrackerSettings
from .bound import bound_medians, exact_tracks_tre
from .metrics import target_points, tre_mm
from .replay import open_replay
from .runs import read_run

__all__ = ['SPLITS', 'Trackable', 'Trace', 'suite_spec', 'judge_run', 'replay_cores',
           'replay_trace']

# Dozens of recordings a split: one recording's figures swing widely under small changes,
# and two halves of the tuning split differ widely at one build (docs/benchmarks.md), so
# a split of a few recordings cannot tell a change of a few percent.
SPLITS = {'A': range(1, 33), 'B': range(101, 125)}
REGISTERED = 1
# A frame is trackable (the issue's "at least half of the cue or 30 surface features
# visible") when half of the cue's points are in view and not under the occluder, or when
# this many of SURFACE_SAMPLES points on the organ face the camera inside the view and
# outside the occluder.
SURFACE_SAMPLES = 300
SURFACE_VISIBLE = 30
WRONG_MM = 5.0      # a REGISTERED pose with a TRE above this is wrong (the target)
FAR_MM = 10.0       # a pose drawn with a TRE above this is far off


class Trackable:
    """Whether a frame at its true pose shows enough to track (see SURFACE_VISIBLE)."""

    def __init__(self, case: Case, spec: SurgerySpec, T_key_true: np.ndarray):
        self.spec, self.camera = spec, spec.camera()
        self.cue = np.vstack([cast_rays(case.target_intersector, T_key_true, self.camera,
                                        cue.points_px) for cue in case.cues])
        mesh = case.targets[0].mesh
        self.points, faces = trimesh.sample.sample_surface(mesh, SURFACE_SAMPLES, seed=0)
        self.normals = mesh.face_normals[faces]

    def __call__(self, T_true: np.ndarray, t: float) -> bool:
        if not self.spec.cue_covered(t):
            cue_seen = self.camera.in_view(*project_points(self.camera, T_true, self.cue))
            if cue_seen.sum() >= len(self.cue) / 2:
                return True
        return self.surface_seen(T_true, t) >= SURFACE_VISIBLE

    def surface_seen(self, T_true: np.ndarray, t: float) -> int:
        """How many of the organ's sample points face the camera in view, and are not
        under the occluder, at ``t`` seconds."""
        uv, depth = project_points(self.camera, T_true, self.points)
        seen = facing(T_true, self.points, self.normals) & self.camera.in_view(uv, depth)
        if self.spec.cue_covered(t):
            centre, radius = occluder_disc(self.spec, project_points(self.camera, T_true,
                                                                      self.cue)[0])
            seen &= np.linalg.norm(uv - centre, axis=1) > radius
        return int(seen.sum())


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
    base = dict(width=width, height=height, fps=fps, seconds=seconds, seed=seed,
                motion=float(rng.uniform(0.8, 2.0)),
                instrument=bool(rng.random() < 0.5),
                jpeg_quality=int(rng.integers(50, 91)),
                cue_points=int(rng.integers(4, 13)), cover_cue_s=cover,
                drop_frames=drop,
                keyframe_error=(float(rng.uniform(0, 3)), float(rng.uniform(0, 3))))
    # The rest is drawn from a generator of its own, so that the draws above (the
    # occluder, the cut, the key frame's error) stay those of the suite's earlier runs;
    # it widens the camera's turns and the cue's point counts.
    return SurgerySpec(**{**base, **_conditions(np.random.default_rng(20_000 + seed),
                                                seconds)})


def _conditions(rng: np.random.Generator, seconds: float) -> dict:
    """What a real surgery varies beside the occluder and the cut: turns of up to 35°,
    zoom, a fast pan, smoke, motion blur, exposure, low-contrast tissue, breathing, and
    cues of 4–6 or 12–16 points as one loop, an open stroke or two loops."""
    shape = str(rng.choice(['loop', 'stroke', 'two']))
    points = int(rng.integers(4, 7)) if rng.random() < 0.4 else int(rng.integers(12, 17))
    smoke_at = float(rng.uniform(0.5, seconds - 1.5))
    pan_at = float(rng.uniform(0.5, seconds - 1.0))
    return dict(
        motion=float(rng.uniform(0.8, 2.5)),     # turns of up to 35 degrees
        zoom=float(rng.uniform(0.0, np.log(2.0) * 0.8)),
        pan=(pan_at, float(rng.uniform(10, 30)), float(rng.uniform(0, 360)))
        if rng.random() < 0.5 else (),
        haze=(smoke_at, smoke_at + float(rng.uniform(0.5, 1.5)), float(rng.uniform(0.3, 0.7)))
        if rng.random() < 0.5 else (),
        motion_blur=float(rng.uniform(0.0, 0.6)),
        exposure=float(rng.uniform(0.0, 0.3)),
        texture_detail=float(rng.uniform(0.3, 1.0)),
        breathing_mm=float(rng.uniform(1.0, 3.0)),
        cue_shape=shape, cue_points=max(points, 6 if shape == 'two' else 4),
        auto_exposure=True)


def judge_run(run_path, case_path, spec: SurgerySpec) -> dict:
    """The figures of one recorded run of a suite recording.

    Returns:
        ``frames``, ``posed`` (share of frames with a pose), ``trackable`` (share of
        frames that show enough to track, :class:`Trackable`), ``posed_trackable``
        (share of those with a pose), ``tre_p50`` / ``tre_p90``
        (where posed), ``keyframe_tre`` (the key frame's own error: the floor),
        ``recovery_frames`` (after the occluder leaves, frames until a REGISTERED pose
        within 5 mm; 0 if it never went), ``wrong_registered`` (share of frames shown
        REGISTERED with TRE > 5 mm), ``wrong_registered_exact`` (the share of frames
        shown REGISTERED with TRE > 5 mm where exact tracks of the cue and of the organ
        would be above 5 mm too, :func:`.bound.exact_tracks_tre`: beyond any rigid pose
        from points cast at the key pose), ``drawn_far`` (share drawn, faded or not, with
        TRE > 10 mm), and :func:`.bound.tracking_bound`'s ``bound_cue_p50`` and
        ``bound_surface_p50`` (the TRE that exact tracks would give).
    """
    case = load_case(case_path)
    run = read_run(run_path)
    targets = target_points(case.targets[0].mesh, 500)
    key = run.frames[0]
    trackable = Trackable(case, spec, key.T_true)
    rows = []
    for f in run.frames:
        tre = (tre_mm(f.T_est, f.T_true, targets)
               if f.T_est is not None and f.T_true is not None else None)
        state = f.status.state if f.status is not None else -1
        seen = f.T_true is not None and trackable(f.T_true, (f.stamp_ns - key.stamp_ns) / 1e9)
        rows.append((f.stamp_ns, tre, state, seen))
    keyframe_tre = (tre_mm(case.keyframe_T_cam_model, key.T_true, targets)
                    if key.T_true is not None else float('nan'))
    truth = {f.stamp_ns: f.T_true for f in run.frames if f.T_true is not None}
    return Trace(rows, keyframe_tre, exact_tracks_tre(case, spec, truth)).figures(spec)


@dataclass(frozen=True)
class Trace:
    """A replay frame by frame: what :func:`judge_run`'s figures are computed from."""

    rows: list                 # (stamp ns, TRE mm or None, state, trackable) per frame
    keyframe_tre: float        # mm
    exact: dict                # .bound.exact_tracks_tre of the recording
    every: int = 1             # every every-th frame of the stream replayed

    def figures(self, spec: SurgerySpec) -> dict:
        """:func:`judge_run`'s figures."""
        return {**_figures(self.rows, self.keyframe_tre, spec, self.every, self.exact),
                **bound_medians(self.exact)}


def replay_cores(recording_dir, spec: SurgerySpec, **kwargs) -> dict:
    """The figures of :func:`judge_run` for a recording replayed by the cores
    (:func:`replay_trace`, the same arguments)."""
    return replay_trace(recording_dir, spec, **kwargs).figures(spec)


def replay_trace(recording_dir, spec: SurgerySpec, *,
                 features: int = SurfaceSettings.features,
                 tracking: TrackerSettings = TrackerSettings(), method: str = 'pnp',
                 every: int = 1) -> Trace:
    """A recording (``overlay-make-surgery``'s folder) tracked (with ``tracking`` and
    ``features``) and registered by ``method`` (:meth:`.replay.Replay.register`) by the
    cores, every frame in turn, or every ``every``-th only (a tracker behind its stream,
    deterministically): the figures' shares are then of the frames tracked, the frames
    until the pose is back counted in the stream's frames."""
    if every < 1:
        raise ValueError(f'every must be at least 1, got {every}')
    recording = Path(recording_dir)
    replay = open_replay(recording / 'bag', recording / 'case' / 'case.yaml',
                         surface=SurfaceSettings(features=features), tracking=tracking,
                         method=method)
    case, truth = replay.case, replay.truth
    targets = target_points(case.targets[0].mesh, 500)
    first = replay.stamps[0]
    trackable = Trackable(case, spec, truth[first])
    rows = []
    for stamp, _, result in replay.run(every):
        tre = None if result.T_cam_model is None else tre_mm(result.T_cam_model,
                                                             truth[stamp], targets)
        rows.append((stamp, tre, int(result.state),
                     trackable(truth[stamp], (stamp - first) / 1e9)))
    keyframe_tre = tre_mm(case.keyframe_T_cam_model, truth[first], targets)
    return Trace(rows, keyframe_tre, exact_tracks_tre(case, spec, truth), every)


def _figures(rows, keyframe_tre: float, spec: SurgerySpec, every: int = 1,
             exact: dict[str, dict[int, float]] | None = None) -> dict:
    """:func:`judge_run`'s figures from ``(stamp_ns, TRE or None, state, trackable)`` per
    frame, of every ``every``-th frame of the stream, and :func:`.bound.exact_tracks_tre`
    of the recording (``wrong_registered_exact`` is 0 without it)."""
    exact = exact or {}
    wrong = [r[0] for r in rows if r[2] == REGISTERED and r[1] is not None and
             r[1] > WRONG_MM]
    # A frame no exact set poses (too few of its points in view) is not counted as beyond
    # them: nothing shows that a rigid pose could not be found there.
    beyond = [stamp for stamp in wrong if any(stamp in tre for tre in exact.values())
              and all(tre.get(stamp, np.inf) > WRONG_MM for tre in exact.values())]
    t0 = rows[0][0]
    seen = [r[3] for r in rows]
    rows = [((stamp - t0) / 1e9, tre, state) for stamp, tre, state, _ in rows]
    posed = [r[1] for r in rows if r[1] is not None]
    after = [r for r in rows if r[0] >= spec.cover_cue_s[1]] if spec.cover_cue_s else []
    recovery = next((k for k, r in enumerate(after) if r[2] == REGISTERED and
                     r[1] is not None and r[1] <= WRONG_MM), len(after))
    n = max(len(rows), 1)
    return {
        'frames': len(rows),
        'posed': len(posed) / n,
        'trackable': sum(seen) / n,
        'posed_trackable': (sum(r[1] is not None for r, s in zip(rows, seen) if s)
                            / max(sum(seen), 1)),
        'tre_p50': float(np.median(posed)) if posed else None,
        'tre_p90': float(np.percentile(posed, 90)) if posed else None,
        'keyframe_tre': float(keyframe_tre),
        'recovery_frames': int(recovery) * every,
        'wrong_registered': len(wrong) / n,
        'wrong_registered_exact': len(beyond) / n,
        'drawn_far': sum(r[1] is not None and r[1] > FAR_MM for r in rows) / n,
    }
