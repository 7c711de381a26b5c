"""Per-frame cost of each stage's pieces at one size, in this process, printed.

What a frame costs the tracker (JPEG to grey) and the compositor (JPEG to RGB, drawing the
model at the true pose, the status bar, JPEG encoding in one pass and in two halves),
median milliseconds over the frames of the default bag rescaled to the size. A quiet
machine gives the floor of what the graph can do; the load benchmark gives the rest.

    python bench/stage_profile.py                          # 1920x1080
    python bench/stage_profile.py --width 1280 --height 720
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from overlay_nodes.case import load_case
from overlay_nodes.errors import OverlayError
from overlay_nodes.evaluation.load import make_load_bag, read_stream
from overlay_nodes.geometry import CameraModel, pose_from_msg
from overlay_nodes.imaging import decode_compressed, encode_jpeg
from overlay_nodes.io import bagio
from overlay_nodes.render.overlay import (OverlayModel, draw_status_bar, load_kernels,
                                          render_overlay)

ROOT = Path(__file__).resolve().parents[1]


def profile(bag, case) -> dict[str, float]:
    """Median ms per frame of each piece."""
    images, info, truth = read_stream(bag)
    camera = CameraModel.from_info(info)
    model = OverlayModel.from_structures(load_case(case).structures)
    load_kernels()
    pool = ThreadPoolExecutor(1)
    times: dict[str, list[float]] = {}

    def timed(name, f):
        t = time.perf_counter()
        out = f()
        times.setdefault(name, []).append(1e3 * (time.perf_counter() - t))
        return out

    for msg in images:
        stamp = bagio.stamp_ns(msg.header.stamp)
        T = pose_from_msg(truth[stamp].pose) if stamp in truth else None
        timed('tracker: JPEG to grey', lambda: decode_compressed(msg, gray=True))
        rgb = timed('compositor: JPEG to RGB', lambda: decode_compressed(msg)).copy()
        if T is not None:
            timed('compositor: draw the model', lambda: render_overlay(
                rgb, camera, model, T, in_place=True))
        timed('compositor: status bar', lambda: draw_status_bar(rgb, 'REGISTERED', ok=True))
        timed('compositor: JPEG, one pass', lambda: encode_jpeg(rgb, 80))
        timed('compositor: JPEG, two halves (wall)', lambda: encode_jpeg(rgb, 80, pool=pool))
    pool.shutdown()
    return {name: float(np.median(v[5:] if len(v) > 10 else v)) for name, v in times.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--width', type=int, default=1920)
    p.add_argument('--height', type=int, default=1080)
    p.add_argument('--frames', type=int, default=60)
    a = p.parse_args(argv)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            bag, case = make_load_bag(ROOT / 'bags/default/bag',
                                      ROOT / 'bags/default/case/case.yaml', tmp,
                                      width=a.width, height=a.height, frames=a.frames)
            figures = profile(bag, case)
    except OverlayError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1
    print(f'{a.width}x{a.height}, median ms per frame over {a.frames} frames:')
    for name, ms in figures.items():
        print(f'  {name:<40}{ms:7.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
