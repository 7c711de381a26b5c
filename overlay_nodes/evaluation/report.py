"""``overlay-report``: accuracy, coverage and latency of a recorded graph run.

Reads the bag written by ``overlay-launch --record`` (and the case, for the target points
of the TRE), prints a short summary and writes ``summary.json``, ``summary.png`` (TRE and
latency over the run) and, on request, ``overlay.mp4`` from the recorded overlay frames.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from .. import graph
from ..io import bagio
from ..case import load_case
from ..errors import OverlayError
from ..imaging import decode_compressed
from .metrics import camera_errors, percentiles, target_points, tre_mm
from .runs import OVERLAY_TOPICS, RecordedRun, read_run

__all__ = ['summarise', 'main']


def _stats(values) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    out = {'count': int(v.size)}
    out.update({k: round(x, 3) for k, x in percentiles(v).items()})
    out['max'] = round(float(v.max()), 3) if v.size else float('nan')
    return out


def summarise(run: RecordedRun, targets: np.ndarray) -> dict:
    """Per-run figures: coverage, TRE against ground truth, latencies and stage times."""
    n = len(run.frames)
    input_topic = next(t for t in (graph.IMAGE.path, graph.COMPRESSED.path)
                       if t in run.topics)
    t_in = run.log_times(input_topic)
    tre, trans, rot = [], [], []
    for f in run.frames:
        if f.T_est is not None and f.T_true is not None:
            tre.append(tre_mm(f.T_est, f.T_true, targets))
            dt, dr = camera_errors(f.T_est, f.T_true)
            trans.append(dt)
            rot.append(dr)
    states = {}
    for f in run.frames:
        name = ('NO STATUS' if f.status is None else
                ('INITIALISING', 'REGISTERED', 'DEGRADED', 'LOST')[f.status.state])
        states[name] = states.get(name, 0) + 1
    latency = {}
    for topic in (graph.KEYPOINTS.path, graph.STATUS.path) + OVERLAY_TOPICS:
        if topic in run.topics:
            latency[topic] = _stats((run.log_times(topic) - t_in) / 1e6)
    status = [f.status for f in run.frames if f.status is not None]
    overlay_topic = next((t for t in OVERLAY_TOPICS if t in run.topics), None)
    overlays = int(np.isfinite(run.log_times(overlay_topic)).sum()) if overlay_topic else 0
    return {
        'run': str(run.path),
        'frames': n,
        'overlays': overlays,
        'poses': sum(f.T_est is not None for f in run.frames),
        'pose_fraction': round(sum(f.T_est is not None for f in run.frames) / max(n, 1), 4),
        'states': states,
        'ground_truth_frames': sum(f.T_true is not None for f in run.frames),
        'tre_mm': _stats(tre),
        'camera_translation_error_mm': _stats(trans),
        'camera_rotation_error_deg': _stats(rot),
        'latency_ms_from_input': latency,
        'stage_time_ms': {
            'tracking': _stats([s.tracking_time_ms for s in status]),
            # Frames a busy silhouette method skipped were not registered: no time spent.
            'registration': _stats([s.registration_time_ms for s in status
                                    if not s.message.startswith('skipped')]),
        },
        'reprojection_error_px': _stats([s.reprojection_error_px for s in status]),
        'skipped_poses': run.skipped,
    }


def format_summary(s: dict) -> str:
    lines = [f"run {s['run']}: {s['frames']} frames, {s['overlays']} overlays, "
             f"{s['poses']} poses ({100 * s['pose_fraction']:.1f} %)",
             '  states: ' + ', '.join(f'{k} {v}' for k, v in s['states'].items())]
    t = s['tre_mm']
    if t['count']:
        lines.append(f"  TRE mm: median {t['p50']:.2f}, p95 {t['p95']:.2f}, max {t['max']:.2f}"
                     f" ({t['count']} frames with ground truth)")
        r, c = s['camera_rotation_error_deg'], s['camera_translation_error_mm']
        lines.append(f"  camera error: {c['p50']:.2f} mm, {r['p50']:.3f} deg (median)")
    for topic, lat in s['latency_ms_from_input'].items():
        lines.append(f"  latency input -> {topic}: p50 {lat['p50']:.1f} ms, "
                     f"p95 {lat['p95']:.1f} ms, p99 {lat['p99']:.1f} ms")
    for stage, st in s['stage_time_ms'].items():
        lines.append(f"  {stage} compute: p50 {st['p50']:.2f} ms, p95 {st['p95']:.2f} ms")
    if s['skipped_poses']:
        lines.append(f"  {len(s['skipped_poses'])} poses skipped, not poses (first: "
                     f"{s['skipped_poses'][0]})")
    return '\n'.join(lines)


def plot_summary(run: RecordedRun, targets: np.ndarray, path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    t0 = run.frames[0].stamp_ns
    t = np.array([(f.stamp_ns - t0) / 1e9 for f in run.frames])
    tre = np.array([tre_mm(f.T_est, f.T_true, targets)
                    if f.T_est is not None and f.T_true is not None else np.nan
                    for f in run.frames])
    input_topic = next(x for x in (graph.IMAGE.path, graph.COMPRESSED.path) if x in run.topics)
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a.plot(t, tre, '.-', ms=3, lw=0.8)
    missing = np.array([f.T_est is None for f in run.frames])
    if missing.any():
        a.plot(t[missing], np.zeros(missing.sum()), 'rx', ms=4, label='no pose')
        a.legend(loc='upper right')
    a.set_ylabel('TRE (mm)')
    a.set_title(f'{run.path.name}: registration error and latency per frame')
    a.grid(alpha=0.3)
    for topic in (graph.KEYPOINTS.path, graph.STATUS.path) + OVERLAY_TOPICS:
        if topic in run.topics:
            b.plot(t, (run.log_times(topic) - run.log_times(input_topic)) / 1e6, '.', ms=3,
                   label=topic)
    b.set_ylabel('latency from input (ms)')
    b.set_xlabel('time in the recording (s)')
    b.grid(alpha=0.3)
    b.legend(loc='upper right', fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_video(run_path: Path, out: Path, fps: float = 30.0) -> int:
    """``overlay.mp4`` from the recorded ``/overlay/image/compressed`` frames."""
    writer, count = None, 0
    for _, msgtype, _, raw in bagio.iter_messages(run_path, [graph.OVERLAY_COMPRESSED.path]):
        rgb = decode_compressed(bagio.deserialize(raw, msgtype))
        if writer is None:
            writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*'mp4v'), fps,
                                     (rgb.shape[1], rgb.shape[0]))
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        count += 1
    if writer is not None:
        writer.release()
    return count


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog='overlay-report', description=__doc__.splitlines()[0])
    p.add_argument('--run', required=True, help='bag recorded by overlay-launch --record')
    p.add_argument('--case', required=True, help='the case file of the run')
    p.add_argument('--out', help='folder for summary.json/png (default: beside the run)')
    p.add_argument('--video', action='store_true', help='also write overlay.mp4')
    a = p.parse_args(argv)
    try:
        run = read_run(a.run)
        if not run.frames:
            raise OverlayError(f'{a.run} holds no input images')
        if not any(run.topics.get(t.path) for t in (graph.POSE, graph.STATUS)):
            raise OverlayError(f'{a.run} holds no {graph.POSE.path} or '
                               f'{graph.STATUS.path}: an input bag, not a run recorded '
                               'by overlay-launch --record')
        case = load_case(a.case)
        targets = target_points(case.targets[0].mesh, 1000)
        summary = summarise(run, targets)
        out = Path(a.out) if a.out else Path(a.run).parent / f'{Path(a.run).name}_report'
        out.mkdir(parents=True, exist_ok=True)
        (out / 'summary.json').write_text(json.dumps(summary, indent=2))
        plot_summary(run, targets, out / 'summary.png')
        text = format_summary(summary)
        if a.video:
            frames = write_video(Path(a.run), out / 'overlay.mp4')
            text += f'\n  video: {out / "overlay.mp4"} ({frames} frames)'
    except OverlayError as exc:
        print(f'overlay-report: {exc}', file=sys.stderr)
        return 2
    print(text)
    print(f'  written: {out}/summary.json, summary.png')
    return 0


if __name__ == '__main__':
    sys.exit(main())
