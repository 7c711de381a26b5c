"""What the asynchronous hybrid's refinement can add to PnP in this graph, whatever the
machine's speed: a recording is tracked by the cores, every frame in turn, and each frame
is posed by PnP and by ``async_hybrid`` with its refinement waited for after every frame
(so every frame's correction is there for the next: the best case of the graph, where
the refinement runs behind and skips frames). Prints the median and p90 TRE of both.

    python bench/async_refinement.py --recording bags/default [--frames 300]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from overlay_nodes.case import cast_cue_points, cue_ribbon
from overlay_nodes.evaluation.metrics import target_points, tre_mm
from overlay_nodes.evaluation.replay import open_replay
from overlay_nodes.registration.async_hybrid import AsyncHybridRegistrar
from overlay_nodes.registration.frames import PnPRegistrar, SilhouetteRegistrar
from overlay_nodes.registration.pnp import PnPSettings
from overlay_nodes.registration.session import method_settings
from overlay_nodes.settings import SilhouetteSettings


def _tre(result, T_true, targets) -> float:
    return float('nan') if result.T_cam_model is None else \
        tre_mm(result.T_cam_model, T_true, targets)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--recording', default='bags/default',
                   help='a folder with bag/ and case/ (overlay-make-surgery)')
    p.add_argument('--frames', type=int, default=0, help='the first N frames (0: all)')
    a = p.parse_args()
    torch.set_num_threads(1)
    recording = Path(a.recording)
    replay = open_replay(recording / 'bag', recording / 'case' / 'case.yaml',
                         frames=a.frames or None)
    case, camera = replay.case, replay.camera
    targets = target_points(case.targets[0].mesh, 500)
    points_3d = np.concatenate(cast_cue_points(case, camera))
    pnp = replay.registrar
    refiner = SilhouetteRegistrar('hybrid', cue_ribbon(case, camera), points_3d, case.cues,
                                  case.keyframe_T_cam_model,
                                  settings=method_settings(PnPSettings(), SilhouetteSettings()))
    refiner.warm_up(camera)
    hybrid = AsyncHybridRegistrar(PnPRegistrar(points_3d, case.keyframe_T_cam_model), refiner)
    rows = []
    for k, (stamp, gray) in enumerate(replay.frames()):
        tracked = replay.session.process(gray, stamp).result
        replay.session.settle()
        T_true = replay.truth[stamp]
        a_res = pnp.register(tracked.points, tracked.visible, camera)
        b_res = hybrid.register(tracked.points, tracked.visible, camera)
        hybrid.wait_idle(10.0)
        rows.append((_tre(a_res, T_true, targets), _tre(b_res, T_true, targets)))
        if (k + 1) % 50 == 0:
            print(f'frame {k + 1}/{len(replay.images)}', file=sys.stderr, flush=True)
    tre = np.array(rows)
    print(f'{len(rows)} frames of {recording}; TRE median / p90 (mm), frames posed')
    for name, col in (('pnp', tre[:, 0]), ('async_hybrid', tre[:, 1])):
        posed = np.isfinite(col)
        print(f'{name:13s} {np.median(col[posed]):.3f} / {np.percentile(col[posed], 90):.3f}'
              f'  {posed.sum()}/{len(col)}')
    print(f'refinements applied {hybrid.refined}, dropped {hybrid.dropped}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
