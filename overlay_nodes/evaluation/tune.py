"""``overlay-tune``: Optuna search of a silhouette method's parameters on the param split.

Cost as in the paper: the loss reached, averaged over the cases. So that a blur cannot buy
itself a low loss, every pose is scored by one fixed reference loss (soft-silhouette MSE on
a 128-px grid at sigma 0.5) rather than by the loss of its own settings.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import optuna
import torch

from ..errors import OverlayError
from ..registration.silhouette import SilhouetteProblem
from ..registration.single import MethodSettings, register_frame
from .cases_io import load_frame, read_cases

__all__ = ['reference_loss', 'main']

TUNABLE = ('silhouette', 'lm', 'hybrid')


def reference_loss(frame, T: np.ndarray) -> float:
    """Soft-silhouette MSE of pose ``T`` on a fixed grid (128 px) and blur (0.5 px^2)."""
    problem = SilhouetteProblem(frame.cue_vertices, frame.cue_faces, frame.camera.K,
                                frame.mask)
    grid = problem.grid(T, 128, 0.3)
    return float(torch.mean((problem.render_at(T, grid, 0.5) - problem.target(grid)) ** 2))


def _settings(method: str, trial: optuna.Trial) -> MethodSettings:
    base = MethodSettings()
    if method == 'silhouette':
        return dataclasses.replace(base, adam=dataclasses.replace(
            base.adam,
            lr_translation=trial.suggest_float('lr_translation', 1e-5, 5e-3, log=True),
            lr_rotation=trial.suggest_float('lr_rotation', 1e-4, 5e-2, log=True),
            sigma=trial.suggest_float('sigma', 0.3, 10.0, log=True)))
    which = 'lm' if method == 'lm' else 'hybrid'
    lm = getattr(base, which)
    levels = tuple((g, s * trial.suggest_float('sigma_scale', 0.25, 4.0, log=True), i)
                   for g, s, i in lm.levels)
    lm = dataclasses.replace(
        lm, levels=levels,
        keypoint_weight=trial.suggest_float('keypoint_weight', 0.1, 10.0, log=True)
        if method == 'hybrid' else lm.keypoint_weight,
        prior_weight=trial.suggest_float('prior_weight', 0.05, 5.0, log=True)
        if method == 'lm' else lm.prior_weight)
    return dataclasses.replace(base, **{which: lm})


def _defaults(method: str) -> dict:
    """The search parameters' values in the current defaults."""
    base = MethodSettings()
    if method == 'silhouette':
        return {'lr_translation': base.adam.lr_translation,
                'lr_rotation': base.adam.lr_rotation, 'sigma': base.adam.sigma}
    if method == 'lm':
        return {'sigma_scale': 1.0, 'prior_weight': base.lm.prior_weight}
    return {'sigma_scale': 1.0, 'keypoint_weight': base.hybrid.keypoint_weight}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description='Tune a silhouette method with Optuna on the '
                                'parameterisation split (cost: mean reference loss).')
    p.add_argument('--cases', required=True, help='cases.jsonl of the param split')
    p.add_argument('--method', required=True, choices=TUNABLE)
    p.add_argument('--trials', type=int, default=20)
    p.add_argument('--limit', type=int, default=0, help='first N cases only (0: all)')
    p.add_argument('--out', required=True, help='folder for trials.csv, best.json, plot')
    p.add_argument('--seed', type=int, default=0)
    a = p.parse_args(argv)
    try:
        cases = read_cases(a.cases)[:a.limit or None]
        frames = [load_frame(c) for c in cases]
    except OverlayError as exc:
        print(f'overlay-tune: {exc}', file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)

    def cost(trial: optuna.Trial) -> float:
        settings = _settings(a.method, trial)
        losses = []
        for frame in frames:
            try:
                T = register_frame(a.method, frame, settings).T_cam_model
                losses.append(reference_loss(frame, T))
            except OverlayError:
                losses.append(reference_loss(frame, frame.T_init))
        return float(np.mean(losses))

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction='minimize',
                                sampler=optuna.samplers.TPESampler(seed=a.seed))
    study.enqueue_trial(_defaults(a.method))   # the current defaults first: the reference
    study.optimize(cost, n_trials=a.trials, show_progress_bar=sys.stderr.isatty())
    names = sorted({k for t in study.trials for k in t.params})
    with open(out / 'trials.csv', 'w', newline='') as f:
        writer = csv.writer(f)
        writer.writerow(['trial', 'cost'] + names)
        for t in study.trials:
            writer.writerow([t.number, t.value] + [t.params.get(k, '') for k in names])
    best = {'method': a.method, 'cost': study.best_value, 'params': study.best_params,
            'default_cost': study.trials[0].value, 'cases': len(frames)}
    (out / 'best.json').write_text(json.dumps(best, indent=2))
    _plot(study, out / 'history.png', a.method)
    print(json.dumps(best))
    return 0


def _plot(study: optuna.Study, path: Path, method: str) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    values = [t.value for t in study.trials if t.value is not None]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(values, 'o', label='trial')
    ax.plot(np.minimum.accumulate(values), '-', label='best so far')
    ax.set_xlabel('trial (0: defaults)')
    ax.set_ylabel('mean reference loss')
    ax.set_title(f'Optuna search: {method}')
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == '__main__':
    sys.exit(main())
