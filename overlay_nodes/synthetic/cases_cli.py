"""``overlay-make-cases``: write a split of the paper-style synthetic dataset."""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from ..errors import OverlayError
from .cases import SPLITS, make_cases


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description='Generate the paper-style synthetic cases: '
                                'OUT/cases.jsonl, meshes/, masks/ and the ground truth.')
    p.add_argument('--split', choices=sorted(SPLITS), default='test')
    p.add_argument('--out', required=True)
    p.add_argument('--scenes', type=int, default=0, help='fewer scenes than the split (0: all)')
    a = p.parse_args(argv)
    split = SPLITS[a.split]
    if a.scenes > 0:
        split = dataclasses.replace(split, scenes=min(a.scenes, split.scenes))
    start = time.monotonic()

    def progress(done, total):
        if done % 10 == 0 or done == total:
            print(f'scene {done}/{total} ({time.monotonic() - start:.0f} s)', file=sys.stderr)
    try:
        path = make_cases(a.out, split, progress=progress)
    except (OverlayError, OSError) as exc:
        print(f'overlay-make-cases: {exc}', file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == '__main__':
    sys.exit(main())
