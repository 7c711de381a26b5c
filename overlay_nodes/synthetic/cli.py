"""``overlay-make-surgery``: write a synthetic recorded surgery (bag + case)."""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from ..errors import OverlayError
from .surgery import CUE_SHAPES, SurgerySpec, make_surgery


def _progress(done: int, total: int, start: float) -> None:
    tty = sys.stderr.isatty()
    if not tty and done % 30 and done != total:
        return
    rate = done / max(time.monotonic() - start, 1e-9)
    eta = (total - done) / max(rate, 1e-9)
    end = '\n' if not tty or done == total else ''
    sys.stderr.write(f'\rrendering frame {done}/{total} ({rate:.1f} fps, {eta:.0f} s left)'
                     + end)


def _numbers(kind, count: int = 2):
    """An argparse type: ``count`` comma-separated numbers."""
    def parse(text: str) -> tuple:
        try:
            values = tuple(kind(x) for x in text.split(','))
        except ValueError:
            values = ()
        if len(values) != count:
            raise argparse.ArgumentTypeError(
                f'expected {count} comma-separated numbers, got {text!r}')
        return values
    return parse


def _coefficients(text: str) -> tuple[float, ...]:
    """An argparse type: plumb_bob's five comma-separated coefficients."""
    try:
        values = tuple(float(x) for x in text.split(','))
    except ValueError:
        values = ()
    if len(values) != 5:
        raise argparse.ArgumentTypeError(f'expected k1,k2,p1,p2,k3, got {text!r}')
    return values


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description='Generate a synthetic prostatectomy recording: '
                                'OUT/bag (rosbag2 mcap) and OUT/case/case.yaml.')
    p.add_argument('--out', required=True, help='output folder (must not hold a bag yet)')
    p.add_argument('--width', type=int, default=1280)
    p.add_argument('--height', type=int, default=720)
    p.add_argument('--fps', type=float, default=30.0)
    p.add_argument('--seconds', type=float, default=10.0)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--raw', action='store_true', help='raw rgb8 images instead of JPEG')
    p.add_argument('--jpeg-quality', type=int, default=70)
    p.add_argument('--no-instrument', action='store_true',
                   help='no instrument sweeping over the organ')
    p.add_argument('--motion', type=float, default=1.0,
                   help='scale of the camera path (turns, zoom, pans); 1: the default tour')
    p.add_argument('--cover-cue', type=_numbers(float), default=(), metavar='START,END',
                   help='an occluder over the whole cue from START to END seconds')
    p.add_argument('--drop-frames', type=_numbers(int), default=(), metavar='FIRST,END',
                   help='frames FIRST..END-1 left out of the bag (a cut in the video)')
    p.add_argument('--keyframe-error', type=_numbers(float), default=(0.0, 0.0), metavar='MM,DEG',
                   help="the case's key-frame pose off by MM and DEG in random directions")
    p.add_argument('--distortion', type=_coefficients, default=(), metavar='K1,K2,P1,P2,K3',
                   help='lens distortion (plumb_bob) of the images and their camera_info')
    p.add_argument('--rectified', action='store_true',
                   help='with --distortion: write rectified images (as image_rect) with '
                        'the distorted camera_info; replay with overlay-launch --image-rect')
    p.add_argument('--stereo', type=float, default=0.0, metavar='BASELINE_MM',
                   help='also render a right eye this far to the right, on /right/image_raw'
                        '[/compressed] and /right/camera_info (a rectified pair)')
    c = p.add_argument_group('what a real surgery varies (all off by default)')
    c.add_argument('--cue-points', type=int, default=8, help='key points of the cue(s)')
    c.add_argument('--cue-shape', choices=CUE_SHAPES, default='loop',
                   help='a closed loop, an open stroke, or two loops')
    c.add_argument('--zoom', type=float, default=0.0, metavar='LOG',
                   help='the distance swings by exp(+-LOG) (0.69: 0.5-2x)')
    c.add_argument('--pan', type=_numbers(float, 3), default=(), metavar='START,PX,DEG',
                   help='a fast pan from START s, at up to PX pixels a frame, towards DEG')
    c.add_argument('--haze', type=_numbers(float, 3), default=(),
                   metavar='START,END,OPACITY', help='smoke over the view')
    c.add_argument('--motion-blur', type=float, default=0.0, metavar='SHARE',
                   help='the shutter is open this share of a frame (0..1)')
    c.add_argument('--exposure', type=float, default=0.0, metavar='AMPLITUDE',
                   help='the gain swings slowly by this much around 1')
    c.add_argument('--texture-detail', type=float, default=1.0, metavar='SCALE',
                   help="contrast of the tissue's fine texture (below 1: smoother)")
    c.add_argument('--breathing', type=float, default=0.0, metavar='MM',
                   help='the tissue deforms by up to MM with each breath')
    c.add_argument('--auto-exposure', action='store_true',
                   help='the light follows the distance to the organ (a scope\'s AE)')
    a = p.parse_args(argv)
    if a.stereo < 0:
        p.error('--stereo needs a positive baseline in millimetres')
    if a.rectified and not any(a.distortion):
        p.error('--rectified needs --distortion')
    if a.cue_points < (6 if a.cue_shape == 'two' else 4) or \
            not 0 <= a.motion_blur <= 1 or a.texture_detail < 0 or a.breathing < 0:
        p.error('--cue-points must be >= 4 (6 for two loops), --motion-blur in 0..1, '
                '--texture-detail and --breathing >= 0')
    if a.width < 64 or a.height < 64 or not 0 < a.fps < 1000 or not 0 < a.seconds < 1e5:
        p.error('width/height must be >= 64 and fps/seconds positive (fps below 1000, '
                'seconds below 100000)')
    if not 1 <= a.jpeg_quality <= 100:
        p.error(f'--jpeg-quality must be in 1..100, got {a.jpeg_quality}')
    if not all(math.isfinite(v) for v in a.keyframe_error + a.cover_cue + a.pan + a.haze):
        p.error('--keyframe-error, --cover-cue, --pan and --haze take finite numbers')
    if a.cover_cue and not 0 <= a.cover_cue[0] < a.cover_cue[1] <= a.seconds:
        p.error(f'--cover-cue START,END must lie in 0..--seconds ({a.seconds:g}) with '
                'START < END')
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        p.error(f'--out {out} is a file, not a folder')
    spec = SurgerySpec(width=a.width, height=a.height, fps=a.fps, seconds=a.seconds,
                       seed=a.seed, compressed=not a.raw, jpeg_quality=a.jpeg_quality,
                       instrument=not a.no_instrument, motion=a.motion,
                       cover_cue_s=a.cover_cue, drop_frames=a.drop_frames,
                       keyframe_error=a.keyframe_error, distortion=a.distortion,
                       rectified=a.rectified, stereo_baseline_mm=a.stereo,
                       cue_points=a.cue_points, cue_shape=a.cue_shape, zoom=a.zoom,
                       pan=a.pan, haze=a.haze, motion_blur=a.motion_blur,
                       exposure=a.exposure, texture_detail=a.texture_detail,
                       breathing_mm=a.breathing, auto_exposure=a.auto_exposure)
    if a.drop_frames and not 0 < a.drop_frames[0] < a.drop_frames[1] <= spec.num_frames:
        p.error(f'--drop-frames FIRST,END must lie inside the {spec.num_frames} frames after '
                'the first (the key frame) with FIRST < END')
    start = time.monotonic()
    try:
        bag, case = make_surgery(a.out, spec, progress=lambda d, t: _progress(d, t, start))
    except OverlayError as exc:
        print(f'overlay-make-surgery: {exc}', file=sys.stderr)
        return 1
    print(f'bag: {bag}\ncase: {case}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
