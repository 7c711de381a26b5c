"""How far both eyes of a stereo scope are drawn from where the model truly is.

A stereo surgery is rendered (``overlay-make-surgery --stereo``'s generator) and replayed
through the graph with ``overlay-launch --stereo /right``; for every posed frame, the
model's vertices are projected at the estimated pose and at the true pose, in the first
eye and, through the stereo calibration, in the second. Prints, per eye, the median and
the largest vertex error of a frame (pixels), as the median and p90 over frames.

    python bench/stereo.py --out out/stereo [--seed 2] [--baseline-mm 5] [--seconds 1.5]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

from overlay_nodes.case import load_case
from overlay_nodes.evaluation.runs import read_run
from overlay_nodes.geometry import project_points
from overlay_nodes.synthetic.surgery import RIGHT_EYE_NS, SurgerySpec, make_surgery


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--out', default='out/stereo', help='where the surgery and its run go')
    p.add_argument('--seed', type=int, default=2)
    p.add_argument('--baseline-mm', type=float, default=5.0)
    p.add_argument('--seconds', type=float, default=1.5)
    p.add_argument('--size', default='640x360', help='WIDTHxHEIGHT')
    a = p.parse_args(argv)
    try:
        width, height = (int(v) for v in a.size.lower().split('x'))
    except ValueError:
        p.error(f'--size must be WIDTHxHEIGHT, got {a.size!r}')
    if not a.baseline_mm > 0 or not a.seconds > 0:
        p.error('--baseline-mm and --seconds must be positive')
    out = Path(a.out)
    spec = SurgerySpec(width=width, height=height, seconds=a.seconds, fps=30.0, seed=a.seed,
                       instrument=False, stereo_baseline_mm=a.baseline_mm)
    print(f'rendering a {a.size} stereo surgery, seed {a.seed}', file=sys.stderr, flush=True)
    bag, case = make_surgery(out / 'surgery', spec)
    proc = subprocess.run([sys.executable, '-m', 'overlay_nodes.launcher.cli', '--bag',
                           str(bag), '--case', str(case), '--record', str(out / 'rec'),
                           '--log-dir', str(out / 'logs'), '--stereo', RIGHT_EYE_NS],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        print(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else
              f'overlay-launch exited {proc.returncode}', file=sys.stderr)
        return 1
    run = read_run(out / 'rec')
    verts = np.vstack([s.mesh.vertices for s in load_case(case).structures])
    camera, D = spec.camera(), spec.right_from_left()
    errors = []     # per posed frame: (first eye median, largest, second eye median, largest)
    for frame in run.frames:
        if frame.T_est is None or frame.T_true is None:
            continue
        row = []
        for to_eye in (np.eye(4), D):
            est, _ = project_points(camera, to_eye @ frame.T_est, verts)
            true, _ = project_points(camera, to_eye @ frame.T_true, verts)
            d = np.linalg.norm(est - true, axis=1)
            row += [np.median(d), d.max()]
        errors.append(row)
    if not errors:
        print('no frame was posed', file=sys.stderr)
        return 1
    e = np.array(errors)
    print(f'{len(e)} of {len(run.frames)} frames posed; vertex error (px), median / p90 '
          'over frames')
    for eye, col in (('first eye', 0), ('second eye', 2)):
        print(f'  {eye:10s} median of a frame {np.median(e[:, col]):.2f} / '
              f'{np.percentile(e[:, col], 90):.2f}   largest of a frame '
              f'{np.median(e[:, col + 1]):.2f} / {np.percentile(e[:, col + 1], 90):.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
