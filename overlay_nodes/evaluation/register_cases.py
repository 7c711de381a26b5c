"""``overlay-register-cases``: single-frame registration of every case of a cases.jsonl."""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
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
    p.add_argument('--threads', type=int, default=0,
                   help='torch threads per process (0: default; 1 with --jobs)')
    p.add_argument('--jobs', type=int, default=1,
                   help='spread the cases over this many processes, at most one a core '
                   'and a case (results stay in order)')
    a = p.parse_args(argv)
    if a.jobs < 1 or a.threads < 0:
        print('overlay-register-cases: --jobs must be >= 1 and --threads >= 0',
              file=sys.stderr)
        return 2
    threads = a.threads or (1 if a.jobs > 1 else 0)
    if threads:
        torch.set_num_threads(threads)
    try:
        cases = read_cases(a.cases)
    except OverlayError as exc:
        print(f'overlay-register-cases: {exc}', file=sys.stderr)
        return 2
    if a.limit < 0:
        print(f'overlay-register-cases: --limit must be >= 0, got {a.limit}', file=sys.stderr)
        return 2
    if a.limit > 0:
        cases = cases[:a.limit]
    out = Path(a.out)
    if out.exists() and out.resolve() == Path(a.cases).resolve():
        print(f'overlay-register-cases: --out {out} is the cases file; choose another',
              file=sys.stderr)
        return 2
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.open('a').close()      # writable, before any case is registered
    except OSError as exc:
        print(f'overlay-register-cases: cannot write --out {out}: {exc.strerror or exc}',
              file=sys.stderr)
        return 2
    failed = 0
    pool = None
    jobs = min(a.jobs, len(cases), os.cpu_count() or 1)   # more processes only wait
    if jobs > 1:
        pool = multiprocessing.get_context('spawn').Pool(jobs, _start_worker, (threads,))
        lines = pool.imap(_register, [(c, a.method) for c in cases], chunksize=4)
    else:
        lines = (_register((c, a.method)) for c in cases)
    try:
        with open(out, 'w') as f:
            for line in tqdm(lines, total=len(cases), desc=f'{a.method}', unit='case',
                             file=sys.stderr, mininterval=2.0):
                failed += line['T_est'] is None
                f.write(json.dumps(line) + '\n')
    finally:
        if pool is not None:
            pool.terminate()
    print(f'{len(cases)} cases, {failed} without a pose: {out}', file=sys.stderr)
    return 0


def _start_worker(threads: int) -> None:
    if threads:
        torch.set_num_threads(threads)


def _register(job) -> dict:
    """One case's result line (in whichever process runs it)."""
    case, method = job
    start = time.perf_counter()
    line = {'id': case.id}
    try:
        frame = load_frame(case, need_mask=method != 'pnp')
        line['T_est'] = register_frame(method, frame).T_cam_model.tolist()
    except OverlayError as exc:
        line.update(T_est=None, error=str(exc))
    line['time_s'] = round(time.perf_counter() - start, 5)
    return line


if __name__ == '__main__':
    sys.exit(main())
