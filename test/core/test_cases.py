"""The paper-style and the varied datasets, overlay-register-cases and the evaluator."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from overlay_nodes.errors import OverlayError
from overlay_nodes.evaluation.breakdown import breakdown, read_factors
from overlay_nodes.evaluation.cases_eval import evaluate, summary
from overlay_nodes.evaluation.cases_io import load_frame, read_cases, read_results, read_truth
from overlay_nodes.geometry import project_points, transform_points
from overlay_nodes.render.raster import rasterize
from overlay_nodes.synthetic.cases import SPLITS, make_cases
from overlay_nodes.synthetic.cases_varied import FAMILIES, VARIED_SPLITS, make_varied_cases


@pytest.fixture(scope='module')
def cases(tmp_path_factory):
    out = tmp_path_factory.mktemp('cases')
    return make_cases(out, dataclasses.replace(SPLITS['param'], scenes=1, repeats=2))


def test_dataset_is_built_like_the_papers(cases):
    lines = read_cases(cases)
    truth, targets = read_truth(cases)
    assert len(lines) >= 4 and len(lines) % 2 == 0
    for case in lines:
        f = case.fields
        assert len(f['keypoints_3d']) == len(f['keypoints_2d']) >= 4
        scene, T = truth[case.id]
        assert targets[scene].shape == (100, 3)
        # The initial guess is within the perturbation: <= 5*sqrt(3) mm for the camera.
        from overlay_nodes.evaluation.metrics import camera_errors
        dt, dr = camera_errors(np.asarray(f['T_init']), T)
        assert 0 < dt <= 5 * np.sqrt(3) + 1e-6 and 0 < dr <= 9


def test_true_pose_has_zero_error_and_init_does_not(cases, tmp_path):
    truth, _ = read_truth(cases)
    results = tmp_path / 'truth.jsonl'
    results.write_text(''.join(json.dumps({'id': i, 'T_est': T.tolist(), 'time_s': 0}) + '\n'
                               for i, (_, T) in truth.items()))
    errors = evaluate(cases, read_results(results))
    for key in ('est_translation_mm', 'est_rotation_deg', 'est_tre_mm'):
        assert np.max(errors[key]) < 1e-4, key   # arccos near 1 limits the rotation
    assert np.min(errors['init_tre_mm']) > 0.1
    assert summary(errors)['failure_rate'] == 0
    assert summary(errors)['improved_near_start'] == 1.0


def test_register_cases_writes_a_line_per_case_and_names_bad_ones(cases, tmp_path):
    lines = cases.read_text().splitlines()
    broken = json.loads(lines[1])
    broken['mask'] = 'masks/none.png'
    src = tmp_path / 'cases.jsonl'
    for name in ('meshes', 'masks', 'ground_truth.jsonl', 'targets.json'):
        (tmp_path / name).symlink_to(cases.parent / name)
    src.write_text('\n'.join([lines[0], json.dumps(broken)] + lines[2:]) + '\n')
    out = tmp_path / 'out.jsonl'
    run = subprocess.run([sys.executable, '-m', 'overlay_nodes.evaluation.register_cases',
                          '--cases', str(src), '--method', 'hybrid', '--out', str(out)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r['id'] for r in rows] == [json.loads(x)['id'] for x in src.read_text().splitlines()]
    assert rows[1]['T_est'] is None and 'mask' in rows[1]['error']
    errors = evaluate(src, read_results(out))
    good = np.isfinite(errors['est_tre_mm'])
    assert good.sum() == len(rows) - 1
    assert np.median(errors['est_tre_mm'][good]) < np.median(errors['init_tre_mm'][good]) / 3


def test_register_cases_rejects_a_missing_file_in_one_line(tmp_path):
    run = subprocess.run([sys.executable, '-m', 'overlay_nodes.evaluation.register_cases',
                          '--cases', str(tmp_path / 'no.jsonl'), '--method', 'pnp',
                          '--out', str(tmp_path / 'o.jsonl')], capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.strip().count('\n') == 0 and 'does not exist' in run.stderr


def test_register_cases_names_an_output_it_cannot_write_in_one_line(cases, tmp_path):
    (tmp_path / 'taken').mkdir()
    run = subprocess.run([sys.executable, '-m', 'overlay_nodes.evaluation.register_cases',
                          '--cases', str(cases), '--method', 'pnp', '--limit', '1',
                          '--out', str(tmp_path / 'taken')], capture_output=True, text=True)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().count('\n') == 0 and 'cannot write --out' in run.stderr


def test_register_cases_will_not_write_over_its_cases(cases, tmp_path):
    import shutil
    src = tmp_path / 'cases.jsonl'
    shutil.copy(cases, src)
    before = src.read_text()
    run = subprocess.run([sys.executable, '-m', 'overlay_nodes.evaluation.register_cases',
                          '--cases', str(src), '--method', 'pnp', '--out', str(src)],
                         capture_output=True, text=True)
    assert run.returncode == 2 and 'is the cases file' in run.stderr, run.stderr
    assert src.read_text() == before


def test_evaluate_cases_names_a_file_that_is_not_results(cases, tmp_path):
    run = subprocess.run([sys.executable, '-m', 'overlay_nodes.evaluation.cases_eval',
                          '--cases', str(cases), '--results', f'pnp={cases}',
                          '--out', str(tmp_path / 'eval')], capture_output=True, text=True)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().count('\n') == 0 and 'not a result of' in run.stderr


@pytest.fixture(scope='module')
def varied(tmp_path_factory):
    out = tmp_path_factory.mktemp('varied')
    return make_varied_cases(out, dataclasses.replace(VARIED_SPLITS['param'], scenes=3,
                                                      repeats=2))


def test_the_varied_dataset_records_its_factors_and_masks_only_what_is_seen(varied):
    lines = read_cases(varied)
    truth, targets = read_truth(varied)
    factors = read_factors(varied)
    assert len(lines) >= 6 and set(factors) == {c.id for c in lines}
    for case in lines:
        frame = load_frame(case)
        _, T = truth[case.id]
        f = factors[case.id]
        assert f['family'] in FAMILIES and 40 <= f['distance_mm'] <= 120
        assert 0 <= f['angle_deg'] <= 80 and 0.5 <= f['visible'] <= 1
        # The mask lies inside the cue's silhouette at the truth and covers the share of it
        # the factors say (the rest is hidden or outside the image).
        whole = rasterize(frame.camera, transform_points(T, frame.cue_vertices),
                          frame.cue_faces, cull_backfaces=False).face_index[0] >= 0
        mask = frame.mask > 0
        assert (mask & ~whole).sum() <= 0.01 * mask.sum()
        assert mask.sum() <= whole.sum() + 1
        assert frame.occluder is not None and len(frame.keypoints_3d) >= 3
        if not f['noisy_keypoints']:
            uv = project_points(frame.camera, T, frame.keypoints_3d)[0]
            np.testing.assert_allclose(uv, frame.keypoints_2d, atol=0.01)


def test_errors_break_down_by_factor(varied, tmp_path):
    truth, _ = read_truth(varied)
    results = tmp_path / 'r.jsonl'
    results.write_text(''.join(json.dumps({'id': i, 'T_est': T.tolist() if n % 2 else None})
                               + '\n' for n, (i, (_, T)) in enumerate(truth.items())))
    errors = evaluate(varied, read_results(results))
    factors = read_factors(varied)
    rows = breakdown(errors, factors, 'noisy_keypoints', 10.0)
    assert [r['group'] for r in rows] == ['False', 'True']
    assert sum(r['cases'] for r in rows) == len(truth)
    numeric = breakdown(errors, factors, 'distance_mm', 10.0)
    assert sum(r['cases'] for r in numeric) == len(truth) and len(numeric) >= 2
    for table in (rows, numeric):
        # every second case has no pose (a failure); the others are exact
        failed = sum(round(r['failure_rate'] * r['cases']) for r in table)
        assert failed == len(truth) // 2
        assert all(r['tre_p50'] is None or r['tre_p50'] < 1e-3 for r in table)
    with pytest.raises(OverlayError, match='factor'):
        breakdown(errors, factors, 'no_such_factor', 10.0)


def test_register_cases_over_several_processes_gives_the_same_lines_in_order(cases, tmp_path):
    rows = {}
    for jobs in (1, 2):
        out = tmp_path / f'j{jobs}.jsonl'
        run = subprocess.run([sys.executable, '-m', 'overlay_nodes.evaluation.register_cases',
                              '--cases', str(cases), '--method', 'hybrid', '--limit', '10',
                              '--threads', '1', '--jobs', str(jobs), '--out', str(out)],
                             capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        rows[jobs] = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r['id'] for r in rows[1]] == [r['id'] for r in rows[2]] == \
        [c.id for c in read_cases(cases)[:10]]
    for a, b in zip(rows[1], rows[2]):
        np.testing.assert_allclose(a['T_est'], b['T_est'], atol=1e-9)
