"""What the asynchronous hybrid's refinement can add to PnP in this graph, whatever the
machine's speed: a recording is tracked by the cores, every frame in turn, once with
``pnp`` and once with ``async_hybrid``, as the registration node registers them (the
surface features too); the refinement is waited for after every frame it takes (so each
correction is there for the next frame: the best case of the graph, where the refinement
runs behind and may finish later). Prints the median and p90 TRE of both, the frames posed and
those posed more than 10 mm off.

    python bench/async_refinement.py --recording bags/default [--frames 300]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from overlay_nodes.evaluation.metrics import target_points, tre_mm
from overlay_nodes.evaluation.replay import open_replay


def _run(recording: Path, method: str, frames: int | None):
    """TRE per frame (NaN where not posed) and the registrar."""
    replay = open_replay(recording / 'bag', recording / 'case' / 'case.yaml',
                         frames=frames, method=method)
    targets = target_points(replay.case.targets[0].mesh, 500)
    tre = []
    for k, (stamp, _, res) in enumerate(replay.run()):
        tre.append(float('nan') if res.T_cam_model is None else
                   tre_mm(res.T_cam_model, replay.truth[stamp], targets))
        if (k + 1) % 50 == 0:
            print(f'{method}: frame {k + 1}/{len(replay.images)}', file=sys.stderr,
                  flush=True)
    return np.array(tre), replay.registrar


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--recording', default='bags/default',
                   help='a folder with bag/ and case/ (overlay-make-surgery)')
    p.add_argument('--frames', type=int, default=0, help='the first N frames (0: all)')
    a = p.parse_args()
    torch.set_num_threads(1)
    recording = Path(a.recording)
    runs = {m: _run(recording, m, a.frames or None) for m in ('pnp', 'async_hybrid')}
    n = len(runs['pnp'][0])
    print(f'{n} frames of {recording}; TRE median / p90 (mm), frames posed, posed > 10 mm')
    for name, (tre, _) in runs.items():
        posed = tre[np.isfinite(tre)]
        print(f'{name:13s} {np.median(posed):.3f} / {np.percentile(posed, 90):.3f}  '
              f'{len(posed)}/{n}  {int((posed > 10).sum())}')
    hybrid = runs['async_hybrid'][1]
    print(f'refinements applied {hybrid.refined}, dropped {hybrid.dropped}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
