"""Tracking suite: generated recordings in two splits through the whole graph, judged.

Split A (seeds 1-32) is for tuning, split B (seeds 101-124) for reporting (other seeds:
other anatomy, texture, cue, camera path, occluder, cut and key-frame error; see
overlay_nodes/evaluation/suite.py).
Every recording is rendered once into OUT/recordings/, replayed with overlay-launch as a
user would (the default parameters: the surface features on), and judged against its
ground truth; with --compare-without-features each is also replayed with the features
off (tracker surface.features: 0, "cue only"). Prints a table, writes
OUT/suite_<split>.json and a plot. Beside each recording's TRE it prints what exact
tracks would give (of the cue's points, of points over the organ: what the recording's
breathing and key-frame error leave a rigid pose; overlay_nodes/evaluation/bound.py),
and of the frames shown REGISTERED with a TRE above 5 mm the share where exact tracks of
the cue and of the organ would be above 5 mm too ("beyond exact").
With --cores the recordings are tracked and registered by the cores in this process,
every frame in turn: the method's figures, whatever the machine's speed (through the
graph a busy tracker skips frames). --seeds runs other seeds instead (a part of split
A, or seeds of neither split; never split B's). --size renders the same recordings at
another frame size (a scope's resolution is one more thing that varies), and with
--cores, --work-height tracks them at another working height than the tracker's.
--method registers with another graph method than pnp (with --cores, async_hybrid's
refinement is waited for after every frame: its best case). --every N (with --cores)
tracks every N-th frame only, as a tracker behind its stream does, but the same frames on
every machine: the shares are then of the frames tracked, and the frames until the pose
is back are counted in the stream's frames.
--trace (with --cores) plots each recording's TRE frame by frame into OUT/traces/: the
pose shown, by its state, against what exact tracks of the cue and of the organ give.

Rendering takes about a minute a recording, once; then a recording takes about 15 s
through the graph and 5-10 s on the cores.

    python bench/tracking_suite.py --split B --out out/suite
    python bench/tracking_suite.py --split B --out out/suite --cores
    python bench/tracking_suite.py --seeds 17 18 19 20 --out out/suite --cores
    python bench/tracking_suite.py --seeds 1 2 3 4 5 6 --size 1280x720 --cores
    python bench/tracking_suite.py --split B --out out/suite --method async_hybrid
    python bench/tracking_suite.py --split B --out out/suite --cores --every 2
    python bench/tracking_suite.py --seeds 23 --out out/suite --cores --trace
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from overlay_nodes.evaluation.suite import (REGISTERED, SPLITS, Trace, judge_run,
                                            replay_trace, suite_spec)
from overlay_nodes.registration.methods import GRAPH_METHODS
from overlay_nodes.synthetic.surgery import make_surgery
from overlay_nodes.tracking.tracker import TrackerSettings

CUE_ONLY = 'tracker:\n  ros__parameters:\n    surface:\n      features: 0\n'


def _replay(bag, case, out: Path, params: Path | None, method: str) -> None:
    cmd = [sys.executable, '-m', 'overlay_nodes.launcher.cli', '--bag', str(bag), '--case',
           str(case), '--record', str(out / 'run'), '--log-dir', str(out / 'logs'),
           '--method', method]
    if params is not None:
        cmd += ['--params', str(params)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _fmt(v, digits=2) -> str:
    return '-' if v is None else f'{v:.{digits}f}'


def _over(excess: list[float]) -> str:
    """The median excess over the key frame's TRE and how many are within 0.3 mm."""
    if not excess:
        return '-'
    return f'{np.median(excess):+.2f} mm, {sum(e <= 0.3 for e in excess)} within 0.3'


def _count(results: list[dict], key: str) -> int:
    """How many recordings have any of the share ``key``."""
    return sum(r[key] > 0 for r in results)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--split', choices=sorted(SPLITS), default='B')
    p.add_argument('--out', default='out/suite')
    p.add_argument('--limit', type=int, default=0, help='first N recordings only (0: all)')
    p.add_argument('--seeds', type=int, nargs='+', default=None,
                   help="these seeds instead of the split's (e.g. more to tune on; "
                   "never split B's)")
    p.add_argument('--compare-without-features', action='store_true')
    p.add_argument('--cores', action='store_true',
                   help='track and register in this process, every frame (no graph)')
    p.add_argument('--size', default='640x360',
                   help='the recordings\' frame size, WIDTHxHEIGHT (another than the '
                   'default: rendered into OUT/recordings_WIDTHxHEIGHT)')
    p.add_argument('--work-height', type=int, default=None,
                   help="with --cores: the tracker's work_height_px (default: its own)")
    p.add_argument('--method', choices=GRAPH_METHODS, default='pnp',
                   help='the registration method (default pnp)')
    p.add_argument('--every', type=int, default=1,
                   help='with --cores: track every N-th frame only (a tracker behind its '
                   'stream; default 1)')
    p.add_argument('--trace', action='store_true',
                   help='with --cores: plot each recording\'s TRE frame by frame, with '
                   'what exact tracks give, into OUT/traces/')
    a = p.parse_args(argv)
    try:
        width, height = (int(v) for v in a.size.lower().split('x'))
    except ValueError:
        p.error(f'--size {a.size!r} is not WIDTHxHEIGHT')
    if a.work_height is not None and not a.cores:
        p.error('--work-height needs --cores (through the graph: a --params file)')
    if a.every < 1:
        p.error(f'--every must be at least 1, got {a.every}')
    if a.every != 1 and not a.cores:
        p.error('--every needs --cores (through the graph the tracker skips what it must)')
    if a.trace and not a.cores:
        p.error('--trace needs --cores')
    tracking = TrackerSettings() if a.work_height is None else \
        TrackerSettings(work_height_px=a.work_height)
    folder = 'recordings' if (width, height) == (640, 360) else f'recordings_{width}x{height}'
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    variants: dict[str, Path | None] = {'features': None}
    if a.compare_without_features:
        variants['cue only'] = out / 'cue_only.yaml'
        variants['cue only'].write_text(CUE_ONLY)
    if a.seeds and set(a.seeds) & set(SPLITS['B']):
        p.error("--seeds: split B's seeds are reported, not tuned on: use --split B")
    seeds = (a.seeds or list(SPLITS[a.split]))[:a.limit or None]
    results = []
    for k, seed in enumerate(seeds):
        spec = suite_spec(seed, width=width, height=height)
        rec = out / folder / f'seed_{seed}'
        if not (rec / 'case' / 'case.yaml').exists():
            print(f'[{k + 1}/{len(seeds)}] rendering seed {seed}', file=sys.stderr, flush=True)
            # Rendered aside and moved in whole: an interrupted rendering leaves nothing
            # that a later run would take for a recording.
            part = rec.with_name(rec.name + '.rendering')
            shutil.rmtree(part, ignore_errors=True)
            shutil.rmtree(rec, ignore_errors=True)
            make_surgery(part, spec)
            part.rename(rec)
        for name, params in variants.items():
            run_dir = out / 'runs' / (f'seed_{seed}_{name.replace(" ", "_")}'
                                      + ('' if a.method == 'pnp' else f'_{a.method}')
                                      + ('' if a.every == 1 else f'_every{a.every}'))
            print(f'[{k + 1}/{len(seeds)}] replaying seed {seed} ({name})', file=sys.stderr,
                  flush=True)
            if a.cores:
                trace = replay_trace(rec, spec, tracking=tracking, method=a.method,
                                     every=a.every,
                                     **({} if params is None else {'features': 0}))
                figures = trace.figures(spec)
                if a.trace:
                    (out / 'traces').mkdir(exist_ok=True)
                    _plot_trace(trace, spec, out / 'traces' / f'{run_dir.name}.png',
                                f'seed {seed} ({name})')
            else:
                shutil.rmtree(run_dir, ignore_errors=True)
                _replay(rec / 'bag', rec / 'case' / 'case.yaml', run_dir, params, a.method)
                figures = judge_run(run_dir / 'run', rec / 'case' / 'case.yaml', spec)
            results.append({'seed': seed, 'variant': name, 'method': a.method,
                            'every': a.every,
                            'motion': spec.motion,
                            'cover_s': spec.cover_cue_s, 'cut': spec.drop_frames,
                            'keyframe_error': spec.keyframe_error,
                            'cue_points': spec.cue_points, 'cue_shape': spec.cue_shape,
                            'zoom': spec.zoom, 'pan': spec.pan, 'haze': spec.haze,
                            'motion_blur': spec.motion_blur, 'exposure': spec.exposure,
                            'texture_detail': spec.texture_detail,
                            'breathing_mm': spec.breathing_mm, **figures})
    header = (f"{'seed':>5} {'variant':<9} {'posed':>6} {'of seen':>8} {'TRE p50':>8} "
              f"{'p90':>6} {'key TRE':>8} {'exact cue':>10} {'exact organ':>12} "
              f"{'back in':>8} {'wrong REG':>10} {'of which beyond exact':>22} "
              f"{'far drawn':>10}")
    print(header)
    for r in results:
        print(f"{r['seed']:>5} {r['variant']:<9} {100 * r['posed']:>5.1f}% "
              f"{100 * r['posed_trackable']:>7.1f}% "
              f"{_fmt(r['tre_p50']):>8} {_fmt(r['tre_p90']):>6} {_fmt(r['keyframe_tre']):>8} "
              f"{_fmt(r['bound_cue_p50']):>10} {_fmt(r['bound_surface_p50']):>12} "
              f"{r['recovery_frames']:>8} {100 * r['wrong_registered']:>9.1f}% "
              f"{100 * r['wrong_registered_exact']:>21.1f}% {100 * r['drawn_far']:>9.1f}%")
    for name in variants:
        rs = [r for r in results if r['variant'] == name]
        back = np.array([r['recovery_frames'] for r in rs])
        excess = [r['tre_p50'] - r['keyframe_tre'] for r in rs if r['tre_p50'] is not None]
        exact = {k: [r[f'bound_{k}_p50'] - r['keyframe_tre'] for r in rs
                     if r[f'bound_{k}_p50'] is not None] for k in ('cue', 'surface')}
        print(f"{name}: posed {100 * np.mean([r['posed'] for r in rs]):.1f}% on average, "
              f"min {100 * min(r['posed'] for r in rs):.1f}%; of the trackable frames "
              f"{100 * np.mean([r['posed_trackable'] for r in rs]):.1f}%, min "
              f"{100 * min(r['posed_trackable'] for r in rs):.1f}%; back within 3 frames "
              f"{int((back <= 3).sum())}/{len(rs)}, p95 {np.percentile(back, 95):.0f}; "
              f"median TRE over the key frame's {np.median(excess):+.2f} mm, within "
              f"0.3 mm on {sum(e <= 0.3 for e in excess)}/{len(rs)} (exact tracks of the "
              f"organ {_over(exact['surface'])}, of the cue {_over(exact['cue'])}); "
              f"wrong REGISTERED on {_count(rs, 'wrong_registered')}/{len(rs)}, "
              f"{100 * max(r['wrong_registered'] for r in rs):.1f}% at most (beyond what "
              f"exact tracks give on {_count(rs, 'wrong_registered_exact')}, "
              f"{100 * max(r['wrong_registered_exact'] for r in rs):.1f}% at most)")
    stem = (('suite_seeds' if a.seeds else f'suite_{a.split}') + ('_cores' if a.cores else '')
            + ('' if folder == 'recordings' else f'_{width}x{height}')
            + ('' if a.work_height is None else f'_work{a.work_height}')
            + ('' if a.method == 'pnp' else f'_{a.method}')
            + ('' if a.every == 1 else f'_every{a.every}'))
    (out / f'{stem}.json').write_text(json.dumps(results, indent=2))
    _plot(results, out / f'{stem}.png', 'of --seeds' if a.seeds else a.split)
    print(f'results: {out / f"{stem}.json"}, plot: {out / f"{stem}.png"}')
    return 0


def _plot(results, path: Path, split: str) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    variants = sorted({r['variant'] for r in results})
    seeds = sorted({r['seed'] for r in results})
    fig, axes = plt.subplots(1, 2, figsize=(max(11.0, 0.5 * len(seeds)), 3.8))
    width = 0.8 / len(variants)
    for i, name in enumerate(variants):
        rs = {r['seed']: r for r in results if r['variant'] == name}
        x = np.arange(len(seeds)) + i * width
        axes[0].bar(x, [100 * rs[s]['posed'] for s in seeds], width, label=name)
        axes[1].bar(x, [rs[s]['tre_p50'] or 0 for s in seeds], width, label=name)
    # What the recording leaves a rigid pose: the key frame's own error, and what exact
    # tracks of the organ and of the cue would give (evaluation/bound.py).
    first = {r['seed']: r for r in results if r['variant'] == variants[0]}
    centre = np.arange(len(seeds)) + 0.4 - width / 2
    for key, marker, label in (('keyframe_tre', '_', 'key frame'),
                               ('bound_surface_p50', 'o', 'exact tracks, organ'),
                               ('bound_cue_p50', 'x', 'exact tracks, cue')):
        values = [first[s].get(key) for s in seeds]
        axes[1].plot(centre, [np.nan if v is None else v for v in values], marker,
                     color='k', markerfacecolor='none', markersize=6, linestyle='none',
                     label=label)
    for ax, title in zip(axes, ('frames posed (%)', 'median TRE where posed (mm)')):
        ax.set_xticks(np.arange(len(seeds)) + 0.4 - width / 2, [str(s) for s in seeds],
                      rotation=90, fontsize=8)
        ax.set_xlabel('recording (seed)')
        ax.set_title(f'split {split}: {title}')
        ax.set_ylim(0, 1.3 * ax.get_ylim()[1])     # room for the legend above the bars
        if ax is axes[0]:
            ax.set_yticks(range(0, 101, 20))
        ax.legend(fontsize=7, ncol=3, loc='upper left')
    fig.tight_layout()
    fig.savefig(path, dpi=110)



def _plot_trace(trace: Trace, spec, path: Path, title: str) -> None:
    """One recording's TRE frame by frame: the pose shown (by its state), what exact tracks
    of the cue and of the organ give, the key frame's own TRE, the 5 mm that a REGISTERED
    pose must stay within, and the occluder's time."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    t0 = trace.rows[0][0]
    fig, ax = plt.subplots(figsize=(9.0, 3.6))
    if spec.cover_cue_s:
        ax.axvspan(*spec.cover_cue_s, color='0.85', label='occluder over the cue')
    for state, colour, label in ((REGISTERED, 'tab:green', 'shown REGISTERED'),
                                 (None, 'tab:orange', 'shown doubted (DEGRADED)')):
        pts = [((stamp - t0) / 1e9, tre) for stamp, tre, s, _ in trace.rows if tre is not None
               and (s == REGISTERED) == (state is not None)]
        if pts:
            ax.plot(*zip(*pts), '.', color=colour, markersize=4, label=label)
    for name, style, label in (('cue', 'k-', 'exact tracks, cue'),
                               ('surface', 'k--', 'exact tracks, organ')):
        tre = trace.exact.get(name, {})
        if tre:
            ax.plot([(s - t0) / 1e9 for s in sorted(tre)], [tre[s] for s in sorted(tre)],
                    style, linewidth=1, label=label)
    ax.axhline(trace.keyframe_tre, color='tab:blue', linestyle=':', label='key frame')
    ax.axhline(5.0, color='tab:red', linestyle=':', label='5 mm')
    ax.set_xlabel('time (s)')
    ax.set_ylabel('TRE (mm)')
    ax.set_ylim(bottom=0)
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=4, loc='upper left')
    ax.set_ylim(top=1.35 * ax.get_ylim()[1])      # room for the legend
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == '__main__':
    sys.exit(main())
