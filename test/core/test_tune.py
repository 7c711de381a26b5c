"""overlay-tune's study in an RDB storage: joined by several workers, nothing lost on a kill."""
import dataclasses
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import optuna
import pytest

from overlay_nodes.synthetic.cases import SPLITS, make_cases


@pytest.fixture(scope='module')
def cases(tmp_path_factory):
    return make_cases(tmp_path_factory.mktemp('cases'),
                      dataclasses.replace(SPLITS['param'], scenes=1, repeats=1))


def _tune(cases, out, trials, *extra, wait=True):
    cmd = [sys.executable, '-m', 'overlay_nodes.evaluation.tune', '--cases', str(cases),
           '--method', 'lm', '--limit', '2', '--trials', str(trials), '--out', str(out),
           *extra]
    if not wait:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.splitlines()[-1])


def _complete(storage, name='lm'):
    study = optuna.load_study(study_name=name, storage=storage)
    return study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))


def test_a_study_is_kept_joined_again_and_survives_a_killed_worker(cases, tmp_path):
    out = tmp_path / 'tune'
    first = _tune(cases, out, 2)
    assert first['trials'] == 2 and first['default_cost'] is not None
    storage = f'sqlite:///{out / "study.db"}'
    # A worker killed in the middle of its trials keeps the ones it finished.
    worker = _tune(cases, out, 50, wait=False)
    deadline = time.monotonic() + 300
    while len(_complete(storage)) < 4 and time.monotonic() < deadline:
        time.sleep(0.5)
    worker.send_signal(signal.SIGKILL)
    worker.wait()
    kept = {t.number for t in _complete(storage)}
    assert len(kept) >= 4
    again = _tune(cases, out, 1)
    assert {t.number for t in _complete(storage)} >= kept
    assert again['trials'] >= len(kept) + 1
    # The defaults were queued once, not once per worker.
    defaults = [t for t in _complete(storage) if t.params == {'sigma_scale': 1.0,
                                                               'prior_weight': 1.0}]
    assert len(defaults) == 1


def _initdb() -> str | None:
    found = shutil.which('initdb') or sorted(glob.glob('/usr/lib/postgresql/*/bin/initdb'))
    return found if isinstance(found, str) else (found[-1] if found else None)


@pytest.fixture()
def postgres():
    """A PostgreSQL server of its own on a Unix socket, run as the postgres user."""
    initdb = _initdb()
    if initdb is None or os.geteuid() != 0 or shutil.which('runuser') is None:
        pytest.skip('needs PostgreSQL (Debian postgresql), root and runuser')
    bindir = Path(initdb).parent
    root = Path(tempfile.mkdtemp(prefix='pg-'))
    os.chmod(root, 0o755)
    shutil.chown(root, 'postgres')
    data, port = root / 'data', str(40000 + os.getpid() % 20000)

    def as_postgres(*cmd):
        return subprocess.run(['runuser', '-u', 'postgres', '--', *cmd], capture_output=True,
                              text=True, timeout=120)
    run = as_postgres(str(bindir / 'initdb'), '-D', str(data), '-A', 'trust', '-U', 'postgres')
    assert run.returncode == 0, run.stderr
    run = as_postgres(str(bindir / 'pg_ctl'), '-D', str(data), '-w', '-l', str(root / 'log'),
                      '-o', f"-k {root} -p {port} -c listen_addresses=''", 'start')
    assert run.returncode == 0, run.stderr + (root / 'log').read_text()
    try:
        yield f'postgresql+psycopg2://postgres@/postgres?host={root}&port={port}'
    finally:
        as_postgres(str(bindir / 'pg_ctl'), '-D', str(data), '-m', 'immediate', 'stop')
        shutil.rmtree(root, ignore_errors=True)


def test_two_workers_finish_one_study_in_postgresql(cases, tmp_path, postgres):
    workers = [_tune(cases, tmp_path / f'w{i}', 3, '--storage', postgres, '--study', 'shared',
                     '--seed', str(i), wait=False) for i in range(2)]
    for w in workers:
        _, err = w.communicate(timeout=600)
        assert w.returncode == 0, err.decode()
    done = _complete(postgres, 'shared')
    assert len(done) == 6 and len({t.number for t in done}) == 6
    best = [json.loads((tmp_path / f'w{i}' / 'best.json').read_text()) for i in range(2)]
    assert max(b['trials'] for b in best) == 6
    assert min(t.value for t in done) == pytest.approx(min(b['cost'] for b in best))
