"""Finding the cue again from the key frame alone, checked against the true poses: can a
descriptor match place the cue once the occluder has gone, when tracking did not carry
the pose through?

For each recording of the tracking suite, frames after the occluder left (every
``--every``-th, with the whole cue in view) are searched for the key frame's cue region
with the tracker's own detector (``reacquire.CueDetector``: ORB on the high-passed
frame) and with SIFT on the frame as it came, its contrast equalised (CLAHE), at full and
half resolution; each gives a RANSAC homography from the key frame's cue region. A frame
counts as found when that homography puts the cue's points within ``--px`` (median) of
where the true pose puts them. Prints a row per recording and the totals.

    python bench/cue_redetect.py --out out/suite --seeds 4 15 17 19 20 24 26 29 31
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np

from overlay_nodes.case import cast_rays, load_case
from overlay_nodes.evaluation.load import read_stream
from overlay_nodes.evaluation.suite import SPLITS, suite_spec
from overlay_nodes.geometry import CameraModel, pose_from_msg, project_points
from overlay_nodes.imaging import frame_to_gray
from overlay_nodes.io import bagio
from overlay_nodes.synthetic.surgery import make_surgery
from overlay_nodes.tracking.reacquire import CueDetector, roi
from overlay_nodes.tracking.surface import SurfaceSettings
from overlay_nodes.tracking.tracker import TrackerSettings, highpass
from overlay_nodes.tracking.views import Describer

DETECTORS = ('orb (tracker)', 'sift full', 'sift half')
MIN_INLIERS = CueDetector.MIN_INLIERS


class _Sift:
    """SIFT key points of the key frame's cue region matched into a frame (ratio test,
    RANSAC homography), found as the surface features' re-detection finds them
    (``views.Describer``: CLAHE'd, scaled to ``rows``)."""

    def __init__(self, key: np.ndarray, mask: np.ndarray, rows: int):
        self.settings = dataclasses.replace(SurfaceSettings(), descriptor='sift',
                                            descriptor_features=1500,
                                            descriptor_height_px=rows)
        self.describer = Describer(self.settings, key.shape[0])
        self.points, self.descriptors = self.describer.describe(key, mask)

    def find(self, gray: np.ndarray) -> np.ndarray | None:
        if self.descriptors is None or len(self.points) < MIN_INLIERS:
            return None
        pixels, descriptors = self.describer.describe(gray)
        if descriptors is None or len(pixels) < 2:
            return None
        pairs = self.describer.matcher.knnMatch(self.descriptors, descriptors, k=2)
        good = [p[0] for p in pairs
                if len(p) == 2 and p[0].distance < self.settings.match_ratio * p[1].distance]
        if len(good) < MIN_INLIERS:
            return None
        src = self.points[[m.queryIdx for m in good]]
        dst = pixels[[m.trainIdx for m in good]]
        H, inliers = cv2.findHomography(src, dst, cv2.RANSAC,
                                        CueDetector.RANSAC_PX / self.describer.scale)
        if H is None or inliers is None or int(inliers.sum()) < MIN_INLIERS:
            return None
        return H


def _recording(out: Path, seed: int, every: int, px: float) -> tuple[int, list[int]]:
    """(frames tried, frames found by each of DETECTORS) for one recording."""
    rec = out / 'recordings' / f'seed_{seed}'
    spec = suite_spec(seed)
    if not (rec / 'case' / 'case.yaml').exists():
        print(f'rendering seed {seed}', file=sys.stderr, flush=True)
        make_surgery(rec, spec)
    case = load_case(rec / 'case' / 'case.yaml')
    images, info, truth = read_stream(rec / 'bag')
    camera = CameraModel.from_info(info)
    stamps = [bagio.stamp_ns(m.header.stamp) for m in images]
    cue = np.vstack([c.points_px for c in case.cues])
    # The cue's true model points: its pixels cast at the key frame's true pose.
    cue_points = cast_rays(case.target_intersector, pose_from_msg(truth[stamps[0]].pose),
                           camera, cue)
    settings = TrackerSettings()
    key = frame_to_gray(images[0])
    margin = 2 * settings.support_margin_px
    x0, y0, x1, y1 = roi(cue, margin, key.shape)
    mask = np.zeros_like(key)
    mask[y0:y1, x0:x1] = 255
    orb = CueDetector(highpass(key, settings.highpass_px), cue, margin)
    rows = camera.height
    finders = (lambda g: orb.find(highpass(g, settings.highpass_px)),
               _Sift(key, mask, rows).find, _Sift(key, mask, rows // 2).find)
    tried, found = 0, [0] * len(finders)
    for k in range(0, len(images), every):
        if (stamps[k] - stamps[0]) / 1e9 <= spec.cover_cue_s[1]:
            continue
        true_uv, depth = project_points(camera, pose_from_msg(truth[stamps[k]].pose),
                                        cue_points)
        if np.any(depth <= 0) or np.any((true_uv < 0) | (true_uv > [camera.width - 1,
                                                                    camera.height - 1])):
            continue
        tried += 1
        gray = frame_to_gray(images[k])
        for i, find in enumerate(finders):
            H = find(gray)
            if H is None:
                continue
            placed = cv2.perspectiveTransform(cue.reshape(-1, 1, 2), H).reshape(-1, 2)
            found[i] += bool(np.median(np.linalg.norm(placed - true_uv, axis=1)) <= px)
    return tried, found


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--out', default='out/suite', help="the suite's folder (recordings/)")
    p.add_argument('--seeds', type=int, nargs='+', default=list(SPLITS['A']))
    p.add_argument('--every', type=int, default=6, help='frames between two tries')
    p.add_argument('--px', type=float, default=3.0, help='found: the cue within this (median)')
    a = p.parse_args(argv)
    if a.every < 1 or not a.px > 0:
        p.error('--every must be >= 1 and --px > 0')
    cv2.setNumThreads(1)
    total, hits = 0, np.zeros(len(DETECTORS), int)
    print(f"{'seed':>5} {'frames':>6}  " + '  '.join(f'{d:>13}' for d in DETECTORS))
    for seed in a.seeds:
        tried, found = _recording(Path(a.out), seed, a.every, a.px)
        total, hits = total + tried, hits + found
        print(f'{seed:>5} {tried:>6}  ' + '  '.join(f'{n:>13}' for n in found), flush=True)
    print(f"{'all':>5} {total:>6}  " + '  '.join(f'{n:>13}' for n in hits))
    return 0


if __name__ == '__main__':
    sys.exit(main())
