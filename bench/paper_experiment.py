"""The paper's synthetic experiment: generate cases, register with every method, evaluate.

Prints the evaluator's table (medians of camera translation and rotation error and TRE,
p90, failure rate, seconds per case) next to the paper's figures and the targets; with
``--generator varied`` also the errors by each factor the generator varies.

    python bench/paper_experiment.py --out out/paper [--scenes 20] [--silhouette-limit 150]
    python bench/paper_experiment.py --generator varied --scenes 0 --out out/varied
"""
import argparse
import json
import subprocess
import sys
from pathlib import Path

TARGETS = {'tre_p50': 2.0, 'tre_p90': 5.0, 'rot_p50': 1.0, 'fail': 0.02, 'time_s': 0.150}
FACTORS = ['family', 'organ_faces', 'cue_shape', 'unshared_vertices', 'angle_deg',
           'distance_mm', 'visible', 'instrument', 'border_cut', 'image', 'noisy_keypoints']


def run(*cmd):
    print('$', ' '.join(map(str, cmd)), file=sys.stderr, flush=True)
    subprocess.run([str(c) for c in cmd], check=True)


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--out', default='out/paper')
    p.add_argument('--split', default='test')
    p.add_argument('--scenes', type=int, default=20, help='scenes of the split (0: all 500)')
    p.add_argument('--silhouette-limit', type=int, default=150,
                   help='cases for the paper\'s slow Adam method (0: all)')
    p.add_argument('--methods', nargs='+', default=['pnp', 'silhouette', 'lm', 'hybrid'])
    p.add_argument('--generator', choices=('paper', 'varied'), default='paper')
    p.add_argument('--jobs', type=int, default=1, help='processes per method')
    a = p.parse_args()
    out = Path(a.out)
    cases = out / 'cases' / 'cases.jsonl'
    if not cases.exists():
        run(sys.executable, '-m', 'overlay_nodes.synthetic.cases_cli', '--split', a.split,
            '--generator', a.generator, '--scenes', a.scenes, '--out', cases.parent)
    results = []
    for m in a.methods:
        res = out / f'results_{m}.jsonl'
        limit = a.silhouette_limit if m == 'silhouette' else 0
        run(sys.executable, '-m', 'overlay_nodes.evaluation.register_cases', '--cases', cases,
            '--method', m, '--out', res, '--limit', limit, '--jobs', a.jobs)
        results.append(f'{m}={res}')
    by = ['--by', *FACTORS] if a.generator == 'varied' else []
    run(sys.executable, '-m', 'overlay_nodes.evaluation.cases_eval', '--cases', cases,
        '--results', *results, '--out', out / 'eval', *by)
    summary = json.loads((out / 'eval' / 'summary.json').read_text())
    print('\ntargets for the best method: TRE p50 <= 2 mm, p90 <= 5 mm, rotation <= 1 deg, '
          'failures <= 2 %, <= 150 ms per case')
    for m in a.methods:
        s = summary[m]
        checks = {'tre_p50': s['est_tre_mm']['p50'], 'tre_p90': s['est_tre_mm']['p90'],
                  'rot_p50': s['est_rotation_deg']['p50'], 'fail': s['failure_rate'],
                  'time_s': s['time_s_p50']}
        missed = [k for k, v in checks.items() if v is None or v > TARGETS[k]]
        print(f'  {m:<11} ' + ('misses: ' + ', '.join(missed) if missed
                               else 'meets every target'))


if __name__ == '__main__':
    main()
