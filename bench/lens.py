"""What drawing through a distorted lens costs, two ways, beside the pinhole drawing.

On the frames of the default bag rescaled to each size, with the true poses, median
milliseconds per frame of drawing the model:
- pinhole: through K alone (what a distortion-free camera costs);
- through the lens: rasterize in ideal pixels, resample at the raw pixels (what the
  product does: the video stays as the scope sends it);
- undistort the frame: remap the whole frame to ideal pixels with a cached map, then draw
  through K (the alternative: it changes the video the surgeon sees and costs a remap of
  every pixel of every frame).
The three are timed frame by frame in turn, in one run.

    python bench/lens.py                     # 1280x720 and 1920x1080, k1 -0.35, k2 0.12
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from overlay_nodes.case import load_case
from overlay_nodes.errors import OverlayError
from overlay_nodes.evaluation.load import make_load_bag, read_stream
from overlay_nodes.geometry import CameraModel, pose_from_msg
from overlay_nodes.imaging import decode_compressed
from overlay_nodes.io import bagio
from overlay_nodes.render.lens import lens_map
from overlay_nodes.render.overlay import OverlayModel, load_kernels, render_overlay

ROOT = Path(__file__).resolve().parents[1]


def profile(bag, case, dist) -> dict[str, float]:
    images, info, truth = read_stream(bag)
    pinhole = CameraModel.from_info(info)
    lens = CameraModel(pinhole.K, np.asarray(dist, float), pinhole.width, pinhole.height)
    model = OverlayModel.from_structures(load_case(case).structures)
    load_kernels()
    t = time.perf_counter()
    lens_map(lens)
    setup_ms = 1e3 * (time.perf_counter() - t)
    maps = cv2.initUndistortRectifyMap(lens.K, lens.dist, None, lens.K,
                                       (lens.width, lens.height), cv2.CV_16SC2)
    ways = {
        'pinhole': lambda rgb, T: render_overlay(rgb, pinhole, model, T, in_place=True),
        'through the lens': lambda rgb, T: render_overlay(rgb, lens, model, T,
                                                          in_place=True),
        'undistort the frame': lambda rgb, T: render_overlay(
            cv2.remap(rgb, *maps, cv2.INTER_LINEAR), pinhole, model, T, in_place=True),
    }
    times: dict[str, list[float]] = {name: [] for name in ways}
    for msg in images:
        stamp = bagio.stamp_ns(msg.header.stamp)
        if stamp not in truth:
            continue
        T = pose_from_msg(truth[stamp].pose)
        rgb = decode_compressed(msg)
        for name, draw in ways.items():
            frame = rgb.copy()
            t = time.perf_counter()
            draw(frame, T)
            times[name].append(1e3 * (time.perf_counter() - t))
    out = {name: float(np.median(v[5:])) for name, v in times.items()}
    out['lens map, once per camera'] = setup_ms
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--frames', type=int, default=60)
    p.add_argument('--distortion', default='-0.35,0.12,0,0,0', help='k1,k2,p1,p2,k3')
    a = p.parse_args(argv)
    dist = [float(x) for x in a.distortion.split(',')]
    try:
        for width, height in ((1280, 720), (1920, 1080)):
            with tempfile.TemporaryDirectory() as tmp:
                bag, case = make_load_bag(ROOT / 'bags/default/bag',
                                          ROOT / 'bags/default/case/case.yaml', tmp,
                                          width=width, height=height, frames=a.frames)
                figures = profile(bag, case, dist)
            print(f'{width}x{height}, d = {a.distortion}, median ms per frame over '
                  f'{a.frames} frames:')
            for name, ms in figures.items():
                print(f'  {name:<28}{ms:7.2f}')
    except OverlayError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
