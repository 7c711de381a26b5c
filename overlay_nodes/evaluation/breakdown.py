"""Errors broken down by the factors a case generator recorded with its truth.

Convention: a factor is a value per case in ``ground_truth.jsonl``'s ``factors`` object;
text and booleans are grouped by value, numbers into three bins of equal counts.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import OverlayError

__all__ = ['read_factors', 'breakdown', 'format_breakdown']


def read_factors(cases_path) -> dict[str, dict]:
    """``{id: factors}`` of the cases whose truth records factors (empty if none do)."""
    gt = Path(cases_path).parent / 'ground_truth.jsonl'
    if not gt.is_file():
        raise OverlayError(f'no ground truth beside {cases_path} (ground_truth.jsonl)')
    out = {}
    for line in gt.read_text().splitlines():
        if line.strip():
            raw = json.loads(line)
            if isinstance(raw.get('factors'), dict):
                out[raw['id']] = raw['factors']
    return out


def _groups(values: list) -> list[tuple[str, np.ndarray]]:
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        x = np.asarray(values, float)
        edges = np.unique(np.percentile(x, [0, 100 / 3, 200 / 3, 100]))
        if len(edges) > 3:
            which = np.clip(np.searchsorted(edges, x, side='right') - 1, 0, len(edges) - 2)
            return [(f'{edges[i]:.3g}-{edges[i + 1]:.3g}', which == i)
                    for i in range(len(edges) - 1)]
        if len(edges) > 1:     # most cases at one end: that end and the rest
            top = x >= edges[-1]
            return [(f'< {edges[-1]:.3g}', ~top), (f'{edges[-1]:.3g}', top)]
    keys = [str(v) for v in values]
    return [(k, np.array([x == k for x in keys])) for k in sorted(set(keys))]


def breakdown(errors: dict[str, np.ndarray], factors: dict[str, dict], name: str,
              fail_mm: float) -> list[dict]:
    """Per group of factor ``name``: cases, median and p90 TRE, rotation, failure rate."""
    ids = [str(i) for i in errors['ids']]
    have = [i for i, cid in enumerate(ids) if name in factors.get(cid, {})]
    if not have:
        raise OverlayError(f'no case records the factor {name!r}')
    tre, rot = errors['est_tre_mm'][have], errors['est_rotation_deg'][have]
    rows = []
    for label, sel in _groups([factors[ids[i]][name] for i in have]):
        t, r = tre[sel], rot[sel]
        ok = np.isfinite(t)
        rows.append({'factor': name, 'group': label, 'cases': int(sel.sum()),
                     'tre_p50': float(np.median(t[ok])) if ok.any() else None,
                     'tre_p90': float(np.percentile(t[ok], 90)) if ok.any() else None,
                     'rotation_p50': float(np.median(r[ok])) if ok.any() else None,
                     'failure_rate': float(np.mean(~(t <= fail_mm)))})
    return rows


def format_breakdown(method: str, rows: list[dict]) -> str:
    """The rows as a plain table, one line per group."""
    def f(v):
        return f'{v:8.2f}' if v is not None else f'{"-":>8}'
    lines = [f'{method}: by {rows[0]["factor"]}',
             f'  {"group":<22}{"cases":>6}{"TRE":>8}{"p90":>8}{"rot":>8}{"fail":>7}']
    for r in rows:
        lines.append(f'  {r["group"]:<22}{r["cases"]:>6}{f(r["tre_p50"])}{f(r["tre_p90"])}'
                     f'{f(r["rotation_p50"])}{100 * r["failure_rate"]:>6.1f}%')
    return '\n'.join(lines)
