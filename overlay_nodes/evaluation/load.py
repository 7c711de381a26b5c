"""Load test of the node graph: a high-resolution, high-rate stream for a fixed time.

:func:`make_load_bag` rescales a recorded surgery (its frames, camera_info and case) to
another size and rate; :func:`overlay_nodes.launcher.load.run_load` replays it in a loop
through the processing nodes (no recorder: nothing is written to disk) and measures, from
its own subscriber, what a console would see: frames in and out of every stage (from
``/diagnostics``), drops, latency from camera_info to compressed overlay of the same stamp,
and each node's resident memory once a second; :func:`summarise` makes the figures of it.
Latency figures and "start" memory are taken after the warm-up (the first tenth of the
run, at least 3 s: the first 1080p frames meet first-touch buffers and lazy set-up in
every stage); "end" is the last memory sample.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import yaml

from .. import graph
from ..io import bagio
from ..imaging import encode_jpeg, frame_to_rgb
from ..registration.frames import RegistrationState

__all__ = ['make_load_bag', 'read_stream', 'summarise', 'format_load', 'rss_mb', 'stage_counts', 'STAGES',
           'SETTLED_OUTPUTS']

STAGES = ('ingest', 'tracker', 'registration', 'compositor')   # no recorder
SETTLED_OUTPUTS = 5       # a stage's memory is judged once it has published this many


def read_stream(bag, frames: int | None = None):
    """``(images, camera_info, {stamp ns: ground truth message})`` of a surgery bag: the
    first ``frames`` images (all when None), raw or compressed, and its first camera_info.

    Raises:
        BagError: no camera_info or no images."""
    images, info, truth = [], None, {}
    for topic, msgtype, _, raw in bagio.iter_messages(bag):
        msg = bagio.deserialize(raw, msgtype)
        if topic == graph.CAMERA_INFO.path and info is None:
            info = msg
        elif topic == graph.GROUND_TRUTH.path:
            truth[bagio.stamp_ns(msg.header.stamp)] = msg
        elif topic in (graph.COMPRESSED.path, graph.IMAGE.path) and \
                (frames is None or len(images) < frames):
            images.append(msg)
    if info is None or not images:
        raise bagio.BagError(f'{bag} has no camera_info or no images')
    return images, info, truth


def make_load_bag(src_bag, src_case, out_dir, *, width: int = 1920, height: int = 1080,
                  fps: float = 60.0, frames: int = 120, bounce: bool = False):
    """The first ``frames`` images of ``src_bag`` resized to ``width`` x ``height`` and
    re-timed at ``fps``, with camera_info, ground truth and the case scaled to match.
    With ``bounce`` they run forth and back (``0 .. n-1, n-2 .. 1``), so that a stream
    looping over the bag has no cut: a cut every few seconds would measure how often the
    tracker finds the cue again, not what the graph costs.

    Returns ``(bag, case)`` paths under ``out_dir`` (reused when they exist already)."""
    out_dir = Path(out_dir)
    bag, case = out_dir / 'bag', out_dir / 'case' / Path(src_case).name
    if bag.exists() and case.exists():
        return bag, case
    shutil.rmtree(out_dir, ignore_errors=True)
    shutil.copytree(Path(src_case).parent, case.parent)
    period_ns = int(round(1e9 / fps))
    images, info, truth = read_stream(src_bag, frames)
    if bounce:
        images = images + images[-2:0:-1]
    sx, sy = width / info.width, height / info.height
    scale = np.diag([sx, sy, 1.0])
    info.k = (scale @ np.asarray(info.k, dtype=np.float64).reshape(3, 3)).ravel()
    info.p = (scale @ np.asarray(info.p, dtype=np.float64).reshape(3, 4)).ravel()
    info.width, info.height = width, height
    types = bagio.typestore().types
    start = bagio.stamp_ns(images[0].header.stamp)
    with bagio.BagWriter(bag) as writer:
        for i, msg in enumerate(images):
            t_ns = start + i * period_ns
            header = bagio.make_header(t_ns, msg.header.frame_id)
            rgb = frame_to_rgb(msg)
            rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR)
            jpeg = types['sensor_msgs/msg/CompressedImage'](
                header=header, format='jpeg', data=np.frombuffer(encode_jpeg(rgb, 90), np.uint8))
            info.header = header
            writer.write(graph.CAMERA_INFO.path, t_ns, info, 'sensor_msgs/msg/CameraInfo')
            writer.write(graph.COMPRESSED.path, t_ns, jpeg, 'sensor_msgs/msg/CompressedImage')
            gt = truth.get(bagio.stamp_ns(msg.header.stamp))
            if gt is not None:
                gt.header = header
                writer.write(graph.GROUND_TRUTH.path, t_ns, gt,
                             'geometry_msgs/msg/PoseStamped')
    doc = yaml.safe_load(case.read_text())
    for cue in doc['cues']:
        cue['points_px'] = [[u * sx, v * sy] for u, v in cue['points_px']]
        cue['width_px'] = float(cue.get('width_px', 10)) * (sx + sy) / 2
    case.write_text(yaml.safe_dump(doc, sort_keys=False))
    return bag, case


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float('nan')


def cpu_s(pid: int) -> float:
    """CPU seconds (user and system) a process has used, NaN when it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return float('nan')
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _cores(series: list[float], warm: int) -> float | None:
    """Cores used on average from the warm-up's end to the last sample (one a second)."""
    if len(series) <= warm + 1:
        return None
    return round((series[-1] - series[warm]) / (len(series) - 1 - warm), 2)


def _percentiles(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {'p50': None, 'p95': None, 'p99': None, 'max': None}
    return {k: round(float(np.percentile(v, q)), 1)
            for k, q in (('p50', 50), ('p95', 95), ('p99', 99), ('max', 100))}


def stage_counts(totals: dict) -> dict[str, tuple[int, int, str | None]]:
    """Per stage, from the nodes' last ``/diagnostics`` totals: (frames in, frames out,
    upstream stage). in: what reached the stage; out: what it published."""
    D = graph.DIAG
    get = lambda node, key: int(totals.get(node, {}).get(key, 0))   # noqa: E731
    registered = sum(get('registration', D.frames_in(s.name)) for s in RegistrationState)
    return {
        'ingest': (get('ingest', D.images_out), get('ingest', D.images_out), None),
        'tracker': (get('tracker', D.images_tracked) + get('tracker', D.images_skipped),
                    get('tracker', D.images_tracked), 'ingest'),
        'registration': (registered + get('registration', D.frames_skipped), registered,
                         'tracker'),
        'compositor': (get('compositor', D.images_in),
                       sum(get('compositor', k) for k in
                           (D.overlays_out, D.doubtful_out, D.unregistered_out)), 'ingest'),
    }


def _steady_memory(rss: list[float], outs: list[int], warm: int) -> dict:
    """Memory growth over the second half of a stage's settled part: from the first sample
    after the warm-up at which the stage had published :data:`SETTLED_OUTPUTS` frames (its
    own set-up done: the silhouette registration's first fit, say, which a loaded machine
    can push past any fixed warm-up) to the end."""
    settled = next((i for i, n in enumerate(outs)
                    if i >= warm and n >= SETTLED_OUTPUTS), len(rss))
    half = settled + (len(rss) - settled) // 2
    if len(rss) - half < 2:
        return {'samples': 0, 'growth': None, 'frames': 0}
    return {'samples': len(rss) - half, 'growth': round(rss[-1] - rss[half], 1),
            'frames': int(outs[-1] - outs[half])}


def summarise(method, seconds, probe, rss, start: float, outs=None,
              output: str = 'compressed overlay', cpu=None) -> dict:
    """The figures of one run; ``rss``, ``cpu`` and ``outs`` per stage: its resident
    memory (MB), CPU seconds used and frames out, sampled together once a second.
    Latency counts from the warm-up's end to the source's stop at ``start + seconds``
    (the drain after it shows the stream's last frame however late, by design)."""
    t = probe.totals
    # dropped: what a stage's upstream published that it did not (latest frame wins at the
    # subscriber, or skipped).
    counts = stage_counts(t)
    stages = {name: {'in': i, 'out': o,
                     'dropped': max(0, counts[up][1] - o) if up else 0,
                     'compute_ms_p50': (round(float(np.median(probe.stage_ms[name])), 1)
                                        if probe.stage_ms.get(name) else None)}
              for name, (i, o, up) in counts.items()}
    produced = stages['ingest']['out']
    warm = int(max(3.0, seconds / 10))          # seconds; memory samples are 1 s apart
    measured = probe.latency_ms()
    arrivals = np.array([a for a, _ in measured])
    span = float(arrivals[-1] - arrivals[0]) if arrivals.size > 1 else 0.0
    overlays = int(arrivals.size)
    settled = (arrivals >= start + warm) & (arrivals <= start + seconds)
    arrivals = arrivals[settled]
    latency = np.array([v for _, v in measured])[settled]
    thirds = []
    if latency.size >= 3:
        for part in np.array_split(latency, 3):
            thirds.append(round(float(np.median(part)), 1))
    return {
        'method': method, 'seconds': seconds, 'output': output,
        'input_fps': round(produced / seconds, 1),
        'overlay_fps': round(overlays / span, 1) if span else 0.0,
        'stages': stages,
        'overlays_received': overlays,
        'warm_up_s': warm,
        'cpu_cores': {n: _cores(v, warm) for n, v in (cpu or {}).items()},
        'latency_ms': _percentiles(latency),
        'latency_p50_by_third_ms': thirds,
        'counters': t,                  # every node's last /diagnostics totals
        'rss_mb': {n: {'start': round(v[min(len(v) - 1, warm)], 1),
                       'end': round(v[-1], 1), 'max': round(max(v), 1),
                       'steady': _steady_memory(v, (outs or {}).get(n, [0] * len(v)), warm),
                       'series': [round(x, 1) for x in v]}
                   for n, v in rss.items() if v},
    }


def format_load(result: dict) -> str:
    """A short table of one run, for the terminal."""
    lat = result['latency_ms']
    lines = [f"method {result['method']}: {result['seconds']:.0f} s, input "
             f"{result['input_fps']} fps, overlays {result['overlay_fps']} fps "
             f"({result['overlays_received']} received)",
             f"  latency camera_info -> {result.get('output', 'compressed overlay')} ms "
             f"(after {result['warm_up_s']} s): "
             f"p50 {lat['p50']}  "
             f"p95 {lat['p95']}  p99 {lat['p99']}  max {lat['max']}  "
             f"(p50 by third of the run: {result['latency_p50_by_third_ms']})",
             f"  {'stage':<13}{'in':>7}{'out':>7}{'dropped':>9}{'ms/frame':>10}"
             f"{'CPU cores':>11}{'RSS start MB':>14}{'RSS end MB':>12}"]
    cores = result.get('cpu_cores', {})
    for name, s in result['stages'].items():
        mem = result['rss_mb'].get(name, {})
        compute = '-' if s.get('compute_ms_p50') is None else s['compute_ms_p50']
        used = '-' if cores.get(name) is None else cores[name]
        lines.append(f"  {name:<13}{s['in']:>7}{s['out']:>7}{s['dropped']:>9}{compute:>10}"
                     f"{used:>11}"
                     f"{mem.get('start', float('nan')):>14}{mem.get('end', float('nan')):>12}")
    if cores.get('probe') is not None:
        lines.append(f"  the benchmark's own subscriber: {cores['probe']} cores")
    return '\n'.join(lines)
