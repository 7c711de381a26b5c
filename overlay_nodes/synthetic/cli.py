"""``overlay-make-surgery``: write a synthetic recorded surgery (bag + case)."""
from __future__ import annotations

import argparse
import sys
import time

from ..errors import OverlayError
from .surgery import SurgerySpec, make_surgery


def _progress(done: int, total: int, start: float) -> None:
    tty = sys.stderr.isatty()
    if not tty and done % 30 and done != total:
        return
    rate = done / max(time.monotonic() - start, 1e-9)
    eta = (total - done) / max(rate, 1e-9)
    end = '\n' if not tty or done == total else ''
    sys.stderr.write(f'\rrendering frame {done}/{total} ({rate:.1f} fps, {eta:.0f} s left)'
                     + end)


def _pair(kind):
    """An argparse type: two comma-separated numbers."""
    def parse(text: str) -> tuple:
        try:
            a, b = (kind(x) for x in text.split(','))
        except ValueError:
            raise argparse.ArgumentTypeError(f'expected two numbers A,B, got {text!r}') \
                from None
        return a, b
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
    p.add_argument('--cover-cue', type=_pair(float), default=(), metavar='START,END',
                   help='an occluder over the whole cue from START to END seconds')
    p.add_argument('--drop-frames', type=_pair(int), default=(), metavar='FIRST,END',
                   help='frames FIRST..END-1 left out of the bag (a cut in the video)')
    p.add_argument('--keyframe-error', type=_pair(float), default=(0.0, 0.0), metavar='MM,DEG',
                   help="the case's key-frame pose off by MM and DEG in random directions")
    p.add_argument('--distortion', type=_coefficients, default=(), metavar='K1,K2,P1,P2,K3',
                   help='lens distortion (plumb_bob) of the images and their camera_info')
    p.add_argument('--rectified', action='store_true',
                   help='with --distortion: write rectified images (as image_rect) with '
                        'the distorted camera_info; replay with overlay-launch --image-rect')
    p.add_argument('--stereo', type=float, default=0.0, metavar='BASELINE_MM',
                   help='also render a right eye this far to the right, on /right/image_raw'
                        '[/compressed] and /right/camera_info (a rectified pair)')
    a = p.parse_args(argv)
    if a.stereo < 0:
        p.error('--stereo needs a positive baseline in millimetres')
    if a.rectified and not any(a.distortion):
        p.error('--rectified needs --distortion')
    if a.width < 64 or a.height < 64 or a.fps <= 0 or a.seconds <= 0:
        p.error('width/height must be >= 64 and fps/seconds positive')
    spec = SurgerySpec(width=a.width, height=a.height, fps=a.fps, seconds=a.seconds,
                       seed=a.seed, compressed=not a.raw, jpeg_quality=a.jpeg_quality,
                       instrument=not a.no_instrument, motion=a.motion,
                       cover_cue_s=a.cover_cue, drop_frames=a.drop_frames,
                       keyframe_error=a.keyframe_error, distortion=a.distortion,
                       rectified=a.rectified, stereo_baseline_mm=a.stereo)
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
