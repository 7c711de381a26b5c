"""Benchmark of the node graph on a bag: accuracy, coverage, drops and latency, printed.

Runs ``overlay-launch`` as a user would and judges the recorded bag. End-to-end latency is
the recorder's receive time of ``/overlay/image/compressed`` minus that of the input
image of the same stamp (ingest publishes the recorded JPEG next to the decoded raw frame):
it includes the compositor's JPEG encoding, so it bounds the raw overlay's latency from
above. ``--raw`` also records both raw topics (heavier: two raw 720p streams to disk).

    python bench/graph_latency.py --bag bags/default/bag --case bags/default/case/case.yaml
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from overlay_nodes import graph
from overlay_nodes.case import load_case
from overlay_nodes.evaluation.metrics import target_points
from overlay_nodes.evaluation.report import format_summary, summarise
from overlay_nodes.evaluation.runs import read_run
from overlay_nodes.imaging import frame_to_rgb
from overlay_nodes.io import bagio
from overlay_nodes.settings import RecorderSettings

TARGETS = {'tre_median_mm': 2.0, 'pose_fraction': 0.98, 'latency_p50_ms': 30.0,
           'latency_p95_ms': 50.0}


def reference_workload(bag: str, repeats: int = 30):
    """A timer of a fixed workload that no change of this project alters: calling it gives
    the median time (ms) of decoding the bag's first frame with OpenCV, converting, blurring
    and halving it, in this process (single-threaded OpenCV, as the nodes). The frame is
    read once, here."""
    topic = bagio.inspect_bag(bag).image_topic
    msg = next(bagio.deserialize(raw, mt) for _, mt, _, raw in bagio.iter_messages(bag, [topic]))
    data = cv2.imencode('.jpg', cv2.cvtColor(frame_to_rgb(msg), cv2.COLOR_RGB2BGR))[1]
    cv2.setNumThreads(1)

    def time_ms() -> float:
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            frame = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            cv2.resize(cv2.GaussianBlur(frame, (5, 5), 0), None, fx=0.5, fy=0.5)
            times.append(1e3 * (time.perf_counter() - started))
        return float(np.median(times[1:]))
    return time_ms


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--bag', required=True)
    p.add_argument('--case', required=True)
    p.add_argument('--out', default='out/bench', help='folder for the run and its summary')
    p.add_argument('--method', default='pnp')
    p.add_argument('--raw', action='store_true',
                   help='also record /endoscope/image_raw and /overlay/image')
    a = p.parse_args(argv)
    out = Path(a.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    topics = list(RecorderSettings.topics)
    if a.raw:
        topics += [graph.IMAGE.path, graph.OVERLAY.path]
    params = out / 'bench_params.yaml'
    params.write_text(yaml.safe_dump({'recorder': {'ros__parameters': {'topics': topics}}}))
    cmd = [sys.executable, '-m', 'overlay_nodes.launcher.cli', '--bag', a.bag, '--case',
           a.case,
           '--method', a.method, '--record', str(out / 'run'), '--params', str(params),
           '--log-dir', str(out / 'logs')]
    print('running:', ' '.join(cmd), flush=True)
    reference = reference_workload(a.bag)
    speed_before = reference()
    proc = subprocess.run(cmd)
    if proc.returncode != 0:
        return proc.returncode
    speed_after = reference()
    run = read_run(out / 'run')
    summary = summarise(run, target_points(load_case(a.case).targets[0].mesh, 1000))
    (out / 'summary.json').write_text(json.dumps(summary, indent=2))
    print(format_summary(summary))
    dropped = summary['frames'] - summary['overlays']
    lat = summary['latency_ms_from_input'][graph.OVERLAY_COMPRESSED.path]
    checks = {
        'tre_median_mm': (summary['tre_mm']['p50'], '<='),
        'pose_fraction': (summary['pose_fraction'], '>='),
        'latency_p50_ms': (lat['p50'], '<='),
        'latency_p95_ms': (lat['p95'], '<='),
    }
    print(f'dropped frames (input without overlay): {dropped}')
    cpu = json.loads((out / 'logs' / 'cpu.json').read_text())
    wall = cpu['replay_wall_s']
    print(f'CPU per node over the {wall:.1f} s replay (100 % = one core):')
    for node, seconds in sorted(cpu['cpu_s'].items(), key=lambda kv: -kv[1]):
        print(f'  {node:13s} {seconds:7.2f} s  {100 * seconds / wall:5.1f} %  '
              f'{1000 * seconds / max(summary["frames"], 1):6.2f} ms/frame')
    # The machine is shared and its speed drifts: a fixed workload timed around the run
    # tells a slow period from a slow change.
    print(f'machine speed: the reference workload (OpenCV decoding, blurring and halving '
          f'the first frame, alone) took {speed_before:.1f} ms before the run and '
          f'{speed_after:.1f} ms after; compare runs whose reference agrees')
    for name, (value, op) in checks.items():
        ok = value <= TARGETS[name] if op == '<=' else value >= TARGETS[name]
        print(f'  {name:16s} {value:8.3f}  target {op} {TARGETS[name]:<6}  '
              f'{"ok" if ok else "MISSED"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
