"""``overlay-register-cases``: single-frame registration of every case of a cases.jsonl."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from ..errors import OverlayError
from ..registration.single import METHODS, register_frame
from .cases_io import load_frame, read_cases

__all__ = ['main']


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description='Register each case of CASES.jsonl with METHOD '
                                'and write one result line per case to OUT.')
    p.add_argument('--cases', required=True)
    p.add_argument('--method', required=True, choices=METHODS)
    p.add_argument('--out', required=True)
    p.add_argument('--limit', type=int, default=0, help='only the first N cases (0: all)')
    p.add_argument('--threads', type=int, default=0, help='torch threads (0: default)')
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    try:
        cases = read_cases(a.cases)
    except OverlayError as exc:
        print(f'overlay-register-cases: {exc}', file=sys.stderr)
        return 2
    if a.limit > 0:
        cases = cases[:a.limit]
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    failed = 0
    with open(out, 'w') as f:
        for case in tqdm(cases, desc=f'{a.method}', unit='case', file=sys.stderr,
                         mininterval=2.0):
            start = time.perf_counter()
            line = {'id': case.id}
            try:
                frame = load_frame(case, need_mask=a.method != 'pnp')
                line['T_est'] = register_frame(a.method, frame).T_cam_model.tolist()
            except OverlayError as exc:
                line.update(T_est=None, error=str(exc))
                failed += 1
            line['time_s'] = round(time.perf_counter() - start, 5)
            f.write(json.dumps(line) + '\n')
    print(f'{len(cases)} cases, {failed} without a pose: {out}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
