"""``overlay-make-cases``: write a split of a synthetic single-frame dataset: the paper-style
one (``--generator paper``, the default) or the one that varies every factor
(``--generator varied``)."""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from ..errors import OverlayError
from .cases import SPLITS, make_cases
from .cases_varied import VARIED_SPLITS, make_varied_cases


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description='Generate synthetic single-frame cases: '
                                'OUT/cases.jsonl, meshes/, masks/ and the ground truth.')
    p.add_argument('--generator', choices=('paper', 'varied'), default='paper',
                   help='paper: as Bender et al.; varied: organ family, tessellation, cue '
                   'shape, distance, angle and occlusion drawn wide (its factors are kept '
                   'with the truth)')
    p.add_argument('--split', choices=sorted(SPLITS), default='test',
                   help='param: the tuning split; test: the report split')
    p.add_argument('--out', required=True)
    p.add_argument('--scenes', type=int, default=0, help='fewer scenes than the split (0: all)')
    a = p.parse_args(argv)
    split = (SPLITS if a.generator == 'paper' else VARIED_SPLITS)[a.split]
    if a.scenes > 0:
        split = dataclasses.replace(split, scenes=min(a.scenes, split.scenes))
    make = make_cases if a.generator == 'paper' else make_varied_cases
    start = time.monotonic()

    def progress(done, total):
        if done % 10 == 0 or done == total:
            print(f'scene {done}/{total} ({time.monotonic() - start:.0f} s)', file=sys.stderr)
    try:
        path = make(a.out, split, progress=progress)
    except (OverlayError, OSError) as exc:
        print(f'overlay-make-cases: {exc}', file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == '__main__':
    sys.exit(main())
