"""Re-detection against the key frame: how many descriptor matches agree on a pose, by
detector, on the tracking suite's recordings.

For each recording, the key frame's reference view is made at the case's key-frame
pose (as the tracker makes it), and frames later in the video, every ``--every``-th
(some under the occluder or the smoke), are matched against it with each detector of
``views.Describer`` (SIFT, ORB) and each working height; the
matches are verified by PnP-RANSAC as the tracker verifies them. A frame needs
``redetect_inliers`` (15) agreeing matches to be found again. Prints a table per
recording and the detection time per frame (one thread).

    python bench/redetect.py --out out/suite --seeds 4 5 8
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from overlay_nodes.case import load_case
from overlay_nodes.evaluation.load import read_stream
from overlay_nodes.evaluation.suite import SPLITS, suite_spec
from overlay_nodes.geometry import CameraModel
from overlay_nodes.imaging import frame_to_gray
from overlay_nodes.synthetic.surgery import make_surgery
from overlay_nodes.tracking.surface import SurfaceSettings, _ransac_pose
from overlay_nodes.tracking.tracker import highpass
from overlay_nodes.tracking.views import Describer, ModelSurface, make_view, match_views

VARIANTS = (('orb', 360), ('orb', 180), ('sift', 360), ('sift', 180))


def _inliers(gray, view, camera, settings, describer) -> int:
    points, pixels = match_views(gray, [view], settings, describer)[0]
    if len(points) < 6:
        return 0
    found = _ransac_pose(points, pixels, camera, None,
                         describer.ransac_px(2 * settings.ransac_px), iterations=500,
                         min_inliers=1)
    return 0 if found is None else len(found[1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--out', default='out/suite', help="the suite's folder (recordings/)")
    p.add_argument('--seeds', type=int, nargs='+', default=list(SPLITS['A']))
    p.add_argument('--every', type=int, default=30, help='frames between two tries')
    a = p.parse_args(argv)
    cv2.setNumThreads(1)
    for seed in a.seeds:
        rec = Path(a.out) / 'recordings' / f'seed_{seed}'
        if not (rec / 'case' / 'case.yaml').exists():
            print(f'rendering seed {seed}', file=sys.stderr, flush=True)
            make_surgery(rec, suite_spec(seed))
        case = load_case(rec / 'case' / 'case.yaml')
        images, info, _ = read_stream(rec / 'bag')
        camera = CameraModel.from_info(info)
        surface = ModelSurface.from_structures(case.structures)
        frames = list(range(a.every, len(images), a.every))
        print(f'seed {seed}: frames {frames}')
        for name, height in VARIANTS:
            settings = dataclasses.replace(SurfaceSettings(features=160), descriptor=name,
                                           descriptor_height_px=height)
            describer = Describer(settings, camera.height)
            first = frame_to_gray(images[0])
            key = make_view(highpass(first, 9), first, camera, case.keyframe_T_cam_model,
                            surface, settings, describer)
            counts, times = [], []
            for k in frames:
                gray = frame_to_gray(images[k])
                started = time.perf_counter()
                describer.describe(gray)
                times.append(1e3 * (time.perf_counter() - started))
                counts.append(_inliers(gray, key, camera, settings, describer))
            found = sum(c >= settings.redetect_inliers for c in counts)
            print(f'  {name:4s} at {height:3d} rows: agreeing matches {counts}; found again '
                  f'{found}/{len(frames)}; {np.median(times):.1f} ms a frame')
    return 0


if __name__ == '__main__':
    sys.exit(main())
