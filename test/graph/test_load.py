"""The load benchmark's short version: 1080p at 60 fps through the graph for a few seconds.
The numbers depend on the machine; what must hold anywhere is that the graph keeps up by
dropping, not by queueing, and that no node's memory grows with the frames."""
from pathlib import Path

import pytest

from overlay_nodes.evaluation.load import STAGES, format_load, make_load_bag
from overlay_nodes.launcher.load import run_load

pytestmark = pytest.mark.graph

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope='module')
def load_bag(tmp_path_factory):
    return make_load_bag(ROOT / 'bags/default/bag', ROOT / 'bags/default/case/case.yaml',
                         tmp_path_factory.mktemp('load'), width=1920, height=1080, fps=60.0,
                         frames=120)


@pytest.mark.parametrize('method', ['pnp', 'silhouette'])
def test_1080p60_stays_current_and_flat(load_bag, tmp_path, method):
    bag, case = load_bag
    result = run_load(bag, case, method=method, seconds=10.0, log_dir=tmp_path / 'logs')
    print(format_load(result))
    assert result['input_fps'] > 10
    for stage in STAGES:
        assert result['stages'][stage]['out'] > 0, stage
    assert result['overlays_received'] > 30
    latency = result['latency_ms']
    assert latency['p99'] < 2500, latency   # a queue would grow ~1 s per second here
    assert result['latency_p50_by_third_ms'][-1] < 1000
    # Memory over the second half of each stage's settled part (after its first frames
    # out: the silhouette registration's set-up can take most of this run on a loaded
    # machine): a leak grows through the run, a warm-up levels off. 100 MB in the window:
    # more than three 6 MB frames a second. The fast stages must settle in any run; the
    # silhouette registration's own memory per frame is tested in the core tier.
    steady = {name: mem['steady'] for name, mem in result['rss_mb'].items()}
    for name in ('ingest', 'tracker', 'compositor') + (('registration',) if method == 'pnp'
                                                        else ()):
        assert steady[name]['samples'] >= 2, (name, result['rss_mb'][name])
    for name, mem in steady.items():
        if mem['samples']:
            assert mem['growth'] < 100, (name, result['rss_mb'][name])
