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
import time
import warnings
from pathlib import Path

import numpy as np
import optuna
import sqlalchemy
import torch

from ..errors import OverlayError
from ..registration.silhouette import SilhouetteProblem
from ..registration.single import MethodSettings, register_frame
from .cases_io import load_frame, read_cases

__all__ = ['reference_loss', 'main']

TUNABLE = ('silhouette', 'lm', 'hybrid')
STORAGE_TRIES = 5       # opening the study, when workers start together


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
    p.add_argument('--storage', default='',
                   help='Optuna RDB storage URL shared by the workers of one study '
                   '(default: sqlite:///OUT/study.db; postgresql://... for many machines)')
    p.add_argument('--study', default='', help='study name (default: the method)')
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
    try:
        study = _study(a, out)
    except (ValueError, ImportError, sqlalchemy.exc.SQLAlchemyError) as exc:
        print(f'overlay-tune: cannot open the study at {a.storage or "the default storage"} '
              f'({str(exc).splitlines()[0]})', file=sys.stderr)
        return 2
    # The current defaults first (once per study, whichever worker comes first): the
    # reference every trial is compared with.
    study.enqueue_trial(_defaults(a.method), skip_if_exists=True)
    study.optimize(cost, n_trials=a.trials, show_progress_bar=sys.stderr.isatty(),
                   catch=(OverlayError,))
    done = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    names = sorted({k for t in done for k in t.params})
    with open(out / 'trials.csv', 'w', newline='') as f:
        writer = csv.writer(f)
        writer.writerow(['trial', 'cost'] + names)
        for t in done:
            writer.writerow([t.number, t.value] + [t.params.get(k, '') for k in names])
    defaults = next((t.value for t in done if t.params == _defaults(a.method)), None)
    best = {'method': a.method, 'study': study.study_name, 'trials': len(done),
            'cost': study.best_value, 'params': study.best_params,
            'default_cost': defaults, 'cases': len(frames)}
    (out / 'best.json').write_text(json.dumps(best, indent=2))
    _plot(study, out / 'history.png', a.method)
    print(json.dumps(best))
    return 0


def _study(a, out: Path) -> optuna.Study:
    """The study in its RDB storage, created by the first worker and joined by the others.

    Each finished trial is committed at once, so a killed worker loses only the trial it
    was running; its heartbeat stops, and another worker marks that trial failed and runs
    it again.
    """
    for attempt in range(STORAGE_TRIES):
        try:
            return _open_study(a, out)
        except sqlalchemy.exc.IntegrityError:
            # Workers started together race to create the storage's tables; the one that
            # loses finds them made on its next try.
            if attempt == STORAGE_TRIES - 1:
                raise
            time.sleep(0.5 * (attempt + 1))


def _open_study(a, out: Path) -> optuna.Study:
    url = a.storage or f'sqlite:///{(out / "study.db").resolve()}'
    with warnings.catch_warnings():     # the heartbeat is marked experimental: it is used
        warnings.simplefilter('ignore', optuna.exceptions.ExperimentalWarning)
        storage = optuna.storages.RDBStorage(
            url, heartbeat_interval=30, grace_period=120,
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                max_retry=2))
    return optuna.create_study(study_name=a.study or a.method, storage=storage,
                               direction='minimize', load_if_exists=True,
                               sampler=optuna.samplers.TPESampler(seed=a.seed))


def _plot(study: optuna.Study, path: Path, method: str) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    values = [t.value for t in study.get_trials(
        deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))]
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
