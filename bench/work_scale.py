"""The tracker's working size on the default bag, by the cores in this process, printed.

For each configuration (the tracker's ``work_height_px``, the refinement in the frame, the
surface features, every frame or every Nth as an overloaded tracker gets them): frames
posed by PnP, median and p90 TRE, how far the tracked cue points lie from where the true
pose puts them (their 3D points cast at the key frame's true pose), and the tracking
session's time a frame (p50 / p95; the features' helper thread waits between frames and
is not counted). ``--size`` resizes the bag first, as the load benchmark does (the frames
of the default bag, forth and back, at 60 fps).

    python bench/work_scale.py                         # the bag at 720p
    python bench/work_scale.py --size 1920x1080
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from overlay_nodes.case import cast_rays
from overlay_nodes.evaluation.load import make_load_bag
from overlay_nodes.evaluation.metrics import target_points, tre_mm
from overlay_nodes.evaluation.replay import open_replay
from overlay_nodes.geometry import project_points
from overlay_nodes.tracking.surface import SurfaceSettings
from overlay_nodes.tracking.tracker import TrackerSettings

ROOT = Path(__file__).resolve().parents[1]
# (work_height_px, refine_in_frame, features, every Nth frame)
CONFIGS = {
    '720p': [(0, True, 0, 1), (360, False, 0, 1), (360, True, 0, 1), (0, True, 160, 1)],
    '1080p': [(0, True, 0, 1), (0, True, 160, 1), (720, True, 160, 1), (360, True, 160, 1),
              (0, True, 0, 4), (0, True, 160, 4), (720, True, 160, 4), (360, True, 160, 4)],
}


def run(bag, case, work: int, refine: bool, features: int, step: int) -> str:
    tracking = TrackerSettings(work_height_px=work, refine_in_frame=refine)
    replay = open_replay(bag, case, surface=SurfaceSettings(features=features),
                         tracking=tracking)
    session, camera = replay.session, replay.camera
    targets = target_points(replay.case.targets[0].mesh, 500)
    first = replay.stamps[0]
    cue = np.vstack([cast_rays(replay.case.target_intersector, replay.truth[first], camera,
                               c.points_px) for c in replay.case.cues])
    tre, err, ms, frames = [], [], [], 0
    for k, (stamp, gray) in enumerate(replay.frames()):
        if k % step:
            continue
        frames += 1
        t0 = time.perf_counter()
        outcome = session.process(gray, stamp)
        ms.append((time.perf_counter() - t0) * 1e3)
        session.settle()
        result = replay.register(stamp, outcome)
        if result.T_cam_model is not None:
            tre.append(tre_mm(result.T_cam_model, replay.truth[stamp], targets))
        if k:
            truth, _ = project_points(camera, replay.truth[stamp], cue)
            seen = outcome.result.visible
            err.extend(np.linalg.norm(outcome.result.points[seen] - truth[seen], axis=1))
    ms = ms[1:]                     # the key frame seeds the views
    return (f'{work or "as it comes":>10} {"yes" if refine else "no":>6} {features:>8} '
            f'{step:>5} {len(tre):>4}/{frames:<4} {np.median(tre):>7.3f} '
            f'{np.percentile(tre, 90):>6.3f} {np.median(err):>8.3f} '
            f'{np.percentile(err, 90):>6.3f} {np.median(ms):>7.1f} {np.percentile(ms, 95):>6.1f}')


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--bag', default=str(ROOT / 'bags/default/bag'))
    p.add_argument('--case', default=str(ROOT / 'bags/default/case/case.yaml'))
    p.add_argument('--size', choices=sorted(CONFIGS), default='720p',
                   help='720p: the bag as it is; 1080p: resized first')
    p.add_argument('--out', default='out/work_scale', help='where a resized bag is kept')
    a = p.parse_args(argv)
    bag, case = a.bag, a.case
    if a.size == '1080p':
        print('resizing the bag to 1920x1080 ...', file=sys.stderr, flush=True)
        bag, case = make_load_bag(bag, case, Path(a.out), width=1920, height=1080,
                                  fps=60.0, frames=120, bounce=True)
    print(f"{'work rows':>10} {'refine':>6} {'features':>8} {'every':>5} {'posed':>9} "
          f"{'TRE p50':>7} {'p90':>6} {'cue px':>8} {'p90':>6} {'ms p50':>7} {'p95':>6}")
    for config in CONFIGS[a.size]:
        print(run(bag, case, *config), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
