"""This tree against another checkout under load, alternated, at 720p30, 1080p30 and 1080p60.

Each round runs, at each size, the other tree with the composited overlay, this tree with
the composited overlay and this tree with the overlay layer (what ``overlay-console
--layer`` asks of the graph), one after the other, so that a slow period of the machine
falls on all three. Every run is the load benchmark's (:mod:`overlay_nodes.launcher.load`,
PnP) on the forth-and-back stream of the default surgery at that size; the other tree is
put first on ``PYTHONPATH`` for its runs, which run in its folder (a tree from before the
launcher started its fork server from its own folder forks its nodes with the code of the
folder it is run from). Prints a table of latency p50 / p95 (overlays per second) and
writes every run's figures.

    git worktree add /tmp/main main
    python bench/load_compare.py --against /tmp/main --out out/compare
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIZES = ((1280, 720, 30.0), (1920, 1080, 30.0), (1920, 1080, 60.0))
VARIANTS = ('against, composited', 'this, composited', 'this, layer')


def _child(bag: str, case: str, output: str, seconds: float, out: str) -> int:
    """One run in this process, with whichever ``overlay_nodes`` comes first on the path."""
    from overlay_nodes import graph
    from overlay_nodes.evaluation.load import format_load
    from overlay_nodes.launcher.load import run_load
    extra = {'output': graph.OVERLAY_LAYER} if output == 'layer' else {}
    result = run_load(bag, case, method='pnp', seconds=seconds,
                      log_dir=Path(out).with_suffix(''), progress=lambda m: None, **extra)
    print(format_load(result), flush=True)
    Path(out).write_text(json.dumps(result))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--against', help="the other checkout's root (its overlay_nodes/ is used)")
    p.add_argument('--out', default='out/compare')
    p.add_argument('--rounds', type=int, default=2)
    p.add_argument('--seconds', type=float, default=20.0)
    p.add_argument('--child', nargs=5, metavar=('BAG', 'CASE', 'OUTPUT', 'SECONDS', 'OUT'),
                   help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        bag, case, output, seconds, out = a.child
        return _child(bag, case, output, float(seconds), out)
    if not a.against or not (Path(a.against) / 'overlay_nodes').is_dir():
        p.error('--against must name a checkout that holds overlay_nodes/')
    from overlay_nodes.errors import OverlayError
    from overlay_nodes.evaluation.load import make_load_bag
    out = Path(a.out).resolve()
    try:
        bags = {size: make_load_bag(ROOT / 'bags/default/bag',
                                    ROOT / 'bags/default/case/case.yaml',
                                    out / f'bag_{size[0]}x{size[1]}_{size[2]:g}_bounce',
                                    width=size[0], height=size[1], fps=size[2], bounce=True)
                for size in SIZES}
    except OverlayError as exc:
        print(f'load comparison failed: {exc}', file=sys.stderr)
        return 1
    table: dict[tuple, list[str]] = {}
    for round_ in range(1, a.rounds + 1):
        for size, (bag, case) in bags.items():
            for variant in VARIANTS:
                env, cwd = dict(os.environ), ROOT
                if variant.startswith('against'):
                    cwd = Path(a.against).resolve()
                    env['PYTHONPATH'] = os.pathsep.join(
                        [str(Path(a.against).resolve())]
                        + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
                name = f"r{round_}_{size[0]}x{size[1]}_{size[2]:g}_{variant.replace(', ', '_')}"
                print(f'{name} ...', file=sys.stderr, flush=True)
                run = subprocess.run(
                    [sys.executable, __file__, '--child', str(bag), str(case),
                     'layer' if variant.endswith('layer') else 'compressed',
                     str(a.seconds), str(out / f'{name}.json')], env=env, cwd=cwd)
                if run.returncode:
                    print(f'{name} failed (exit {run.returncode})', file=sys.stderr)
                    cell = 'failed'
                else:
                    r = json.loads((out / f'{name}.json').read_text())
                    cell = (f"{r['latency_ms']['p50']} / {r['latency_ms']['p95']} "
                            f"({r['overlay_fps']})")
                table.setdefault((round_, size), []).append(cell)
    print('\nPnP, latency p50 / p95 ms (overlays per second)')
    print('| size, round | ' + ' | '.join(VARIANTS) + ' |')
    print('|---|' + '---|' * len(VARIANTS))
    for (round_, (w, h, fps)), cells in table.items():
        print(f'| {w}x{h}, {fps:g} fps, round {round_} | ' + ' | '.join(cells) + ' |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
