"""``overlay-evaluate-cases``: errors of registration results against the dataset's truth.

Per case, for the initial and the aligned pose: camera translation error (mm), rotation
error (deg) and the target registration error over the scene's 100 points inside the organ
(mm). Per method: medians, p75/p90, failure rate (TRE > 10 mm, or no pose), time per case,
and a box plot like the paper's Fig. 6.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import OverlayError
from .breakdown import breakdown, format_breakdown, read_factors
from .cases_io import read_cases, read_results, read_truth
from .metrics import camera_errors, tre_mm

__all__ = ['FAIL_TRE_MM', 'NEAR_START_MM', 'PAPER', 'evaluate', 'summary', 'main']

FAIL_TRE_MM = 10.0
# A start this near (TRE) should be improved on by any method worth running.
NEAR_START_MM = 6.0
# Bender et al. 2025, synthetic experiment (median): initial -> aligned.
PAPER = {'translation_mm': (4.86, 3.04), 'rotation_deg': (3.66, 1.43), 'tre_mm': (None, 6.11)}


def evaluate(cases_path, results: dict[str, np.ndarray | None]) -> dict[str, np.ndarray]:
    """Per-case errors (arrays over the cases that have a result line).

    Returns:
        ``init_*`` and ``est_*`` for ``translation_mm``, ``rotation_deg``, ``tre_mm`` (NaN
        where no pose), and ``ids``.
    """
    truth, targets = read_truth(cases_path)
    rows = []
    for case in read_cases(cases_path):
        if case.id not in results:
            continue
        if case.id not in truth:
            raise OverlayError(f'case {case.id} has no ground truth')
        scene, T_true = truth[case.id]
        pts = targets[scene]
        T_init = np.asarray(case.fields['T_init'], float)
        row = [case.id, *camera_errors(T_init, T_true), tre_mm(T_init, T_true, pts)]
        T = results[case.id]
        row += [*camera_errors(T, T_true), tre_mm(T, T_true, pts)] if T is not None \
            else [np.nan] * 3
        rows.append(row)
    if not rows:
        raise OverlayError('no result line matches a case')
    cols = list(zip(*rows))
    names = ['init_translation_mm', 'init_rotation_deg', 'init_tre_mm',
             'est_translation_mm', 'est_rotation_deg', 'est_tre_mm']
    out = {n: np.asarray(c, float) for n, c in zip(names, cols[1:])}
    out['ids'] = np.asarray(cols[0])
    return out


def summary(errors: dict[str, np.ndarray]) -> dict:
    """Medians, p75, p90 per error; the failure rate; the share of the cases starting
    within ``NEAR_START_MM`` TRE that the method brought nearer (None if there are none)."""
    out = {'cases': int(len(errors['ids']))}
    for key in ('translation_mm', 'rotation_deg', 'tre_mm'):
        for stage in ('init', 'est'):
            v = errors[f'{stage}_{key}']
            v = v[np.isfinite(v)]
            out[f'{stage}_{key}'] = {q: round(float(np.percentile(v, p)), 3) if v.size else None
                                     for q, p in (('p50', 50), ('p75', 75), ('p90', 90))}
    tre = errors['est_tre_mm']
    out['failure_rate'] = round(float(np.mean(~(tre <= FAIL_TRE_MM))), 4)
    near = errors['init_tre_mm'] < NEAR_START_MM
    out['improved_near_start'] = round(float(np.mean(tre[near] < errors['init_tre_mm'][near])),
                                       4) if near.any() else None
    return out


def _share(value: float | None) -> str:
    return '-' if value is None else f'{100 * value:.1f}%'


def _times(path) -> list[float]:
    return [json.loads(line).get('time_s', np.nan)
            for line in Path(path).read_text().splitlines() if line.strip()]


def _plot(per_method: dict[str, dict[str, np.ndarray]], out: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    labels = ['initial'] + list(per_method)
    first = next(iter(per_method.values()))
    for ax, (key, title) in zip(axes, (('translation_mm', 'camera translation error (mm)'),
                                       ('rotation_deg', 'rotation error (deg)'),
                                       ('tre_mm', 'target registration error (mm)'))):
        data = [first[f'init_{key}']] + [e[f'est_{key}'] for e in per_method.values()]
        data = [d[np.isfinite(d)] for d in data]
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20)
        ax.set_title(title)
        ax.grid(axis='y', alpha=0.3)
    fig.suptitle('Single-frame registration on the synthetic cases (whiskers 1.5 IQR, '
                 'outliers hidden)')
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description='Evaluate results of overlay-register-cases.')
    p.add_argument('--cases', required=True)
    p.add_argument('--results', required=True, nargs='+', metavar='METHOD=RESULTS.jsonl')
    p.add_argument('--out', required=True, help='folder for summary.json and boxplot.png')
    p.add_argument('--by', nargs='*', default=[], metavar='FACTOR',
                   help='also break the errors down by these factors of the truth '
                   '(generator varied: family, angle_deg, distance_mm, visible, ...)')
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    per_method, report = {}, {}
    try:
        for spec in a.results:
            name, _, path = spec.rpartition('=')
            name = name or Path(path).stem
            errors = evaluate(a.cases, read_results(path))
            per_method[name] = errors
            report[name] = summary(errors)
            t = np.asarray(_times(path), float)
            report[name]['time_s_p50'] = round(float(np.nanmedian(t)), 4)
        factors = read_factors(a.cases) if a.by else {}
        tables = {name: [breakdown(e, factors, f, FAIL_TRE_MM) for f in a.by]
                  for name, e in per_method.items()}
    except (OverlayError, json.JSONDecodeError, KeyError) as exc:
        print(f'overlay-evaluate-cases: {exc}', file=sys.stderr)
        return 2
    for name, rows in tables.items():
        report[name]['by'] = {r[0]['factor']: r for r in rows}
    report['paper'] = PAPER
    (out / 'summary.json').write_text(json.dumps(report, indent=2))
    _plot(per_method, out / 'boxplot.png')
    print(f'{"method":<12}{"cases":>7}{"t init":>8}{"t est":>8}{"r init":>8}{"r est":>8}'
          f'{"TRE in":>8}{"TRE":>8}{"TRE p90":>9}{"fail":>7}{"s/case":>8}{"better":>8}')
    for name, r in report.items():
        if name == 'paper':
            continue
        print(f'{name:<12}{r["cases"]:>7}{r["init_translation_mm"]["p50"]:>8.2f}'
              f'{r["est_translation_mm"]["p50"]:>8.2f}{r["init_rotation_deg"]["p50"]:>8.2f}'
              f'{r["est_rotation_deg"]["p50"]:>8.2f}{r["init_tre_mm"]["p50"]:>8.2f}'
              f'{r["est_tre_mm"]["p50"]:>8.2f}'
              f'{r["est_tre_mm"]["p90"]:>9.2f}{100 * r["failure_rate"]:>6.1f}%'
              f'{r["time_s_p50"]:>8.3f}{_share(r["improved_near_start"]):>8}')
    print(f'{"paper":<12}{"":>7}{4.86:>8.2f}{3.04:>8.2f}{3.66:>8.2f}{1.43:>8.2f}{"":>8}'
          f'{6.11:>8.2f}')
    print(f'better: the share of the cases starting within {NEAR_START_MM:g} mm TRE that '
          'ended nearer')
    for name, rows in tables.items():
        for r in rows:
            print(format_breakdown(name, r))
    print(f'written: {out / "summary.json"}, {out / "boxplot.png"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
