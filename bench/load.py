"""Load benchmark: 1920x1080 at 60 fps through the graph for 60 s, per method, printed.

The default bag's frames are rescaled to 1080p and re-timed at 60 fps (120 frames, played
forth and back in a loop, so that the stream has no cut), so the stream is the bundled
surgery at the console's resolution and twice its rate.

    python bench/load.py --out out/load                  # pnp and silhouette, 60 s each
    python bench/load.py --seconds 10 --methods pnp      # a quick look
    python bench/load.py --output layer                  # for a display that composites

``--output layer`` watches ``overlay/layer`` instead of the composited overlay: nobody then
subscribes to the composited overlay, so the compositor neither decodes, draws nor encodes
frames (what ``overlay-console --layer`` asks of the graph).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from overlay_nodes import graph
from overlay_nodes.errors import OverlayError
from overlay_nodes.evaluation.load import format_load, make_load_bag
from overlay_nodes.launcher.load import run_load

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--out', default='out/load', help='folder for the bag, logs and results')
    p.add_argument('--methods', nargs='+', default=['pnp', 'silhouette'])
    p.add_argument('--seconds', type=float, default=60.0)
    p.add_argument('--width', type=int, default=1920)
    p.add_argument('--height', type=int, default=1080)
    p.add_argument('--fps', type=float, default=60.0)
    p.add_argument('--output', choices=('compressed', 'layer'), default='compressed',
                   help='what the benchmark watches: the composited overlay (JPEG) or the '
                        'overlay layer')
    a = p.parse_args(argv)
    out = Path(a.out)
    src_bag, src_case = ROOT / 'bags/default/bag', ROOT / 'bags/default/case/case.yaml'
    results = []
    try:
        bag, case = make_load_bag(src_bag, src_case,
                                  out / f'bag_{a.width}x{a.height}_{a.fps:g}_bounce',
                                  width=a.width, height=a.height, fps=a.fps, bounce=True)
        for method in a.methods:
            result = run_load(bag, case, method=method, seconds=a.seconds,
                              log_dir=out / f'logs_{method}',
                              output=(graph.OVERLAY_LAYER if a.output == 'layer'
                                      else graph.OVERLAY_COMPRESSED),
                              progress=lambda m: print(m, file=sys.stderr))
            print(format_load(result), flush=True)
            results.append(result)
    except OverlayError as exc:
        print(f'load benchmark failed: {exc}', file=sys.stderr)
        return 1
    (out / 'load.json').write_text(json.dumps(results, indent=2))
    print(f'results: {out / "load.json"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
