"""Faults during a replay: a node killed mid-run is restarted and the graph recovers,
judged from the recorded bag."""
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from overlay_nodes import graph
from overlay_nodes.case import load_case
from overlay_nodes.evaluation.metrics import target_points, tre_mm
from overlay_nodes.evaluation.runs import INPUT_TOPICS, read_diagnostics, read_run

pytestmark = pytest.mark.graph

REGISTERED = 1


@pytest.fixture(scope='module')
def long_surgery(tmp_path_factory):
    """8 s at 640x360: long enough for a kill, a restart and the recovery inside the run."""
    from overlay_nodes.synthetic.surgery import SurgerySpec, make_surgery
    spec = SurgerySpec(width=640, height=360, seconds=8.0, fps=30.0, seed=4)
    bag, case = make_surgery(tmp_path_factory.mktemp('long'), spec)
    return bag, case, spec


def _pid_of(node: str, marker: str) -> int | None:
    """The process of the graph's ``node`` whose command line names ``marker`` (a forked
    node is titled as the ``python -m`` command it stands for: one string, no NULs)."""
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / 'cmdline').read_bytes().replace(b'\0', b' ')
        except OSError:
            continue
        if f' -m overlay_nodes.nodes.{node} '.encode() in cmd and marker.encode() in cmd:
            return int(entry.name)
    return None


def _input_times(run) -> np.ndarray:
    """When the recorder received each input image (ns, sorted)."""
    return np.sort([t for f in run.frames for topic, t in f.log_ns.items()
                    if topic in INPUT_TOPICS])


def _stalls(diagnostics, restart_ns: int, run=None) -> str:
    """What the ingest published each second around the restart, and the longest pauses
    between the input images that the recorder received, to tell a slow restart from the
    stall of every publisher that Fast DDS's shared memory can cause when a process is
    killed mid-transfer (Fast DDS issue #5469; seen twice in about 76 kills, and as pauses
    of about 0.35 s in about one kill in ten over some stretches of another evening)."""
    key = graph.total_key(graph.DIAG.images_out)
    seen = [(round((t - restart_ns) / 1e9, 1), v.get(key, '0'))
            for t, name, v in diagnostics
            if name == graph.status_name('ingest') and -2e9 < t - restart_ns < 4e9]
    text = f'ingest images out (s from the restart, total): {seen}'
    if run is not None:
        times = _input_times(run)
        gaps = np.diff(times)
        longest = sorted(np.argsort(gaps)[-3:])
        text += '; longest pauses between input images (s from the restart, s): ' + str(
            [(round(float(times[i] - restart_ns) / 1e9, 2), round(float(gaps[i]) / 1e9, 2))
             for i in longest])
    return text


# A pause of every input image this long, starting this near the kill, is the middleware's
# shared-memory stall (Fast DDS issue #5469), not the restarted node being slow.
STALL_S = 2.0
STALL_NEAR_S = 1.0


def _input_stall_end(run, restart_ns: int) -> int | None:
    """When the input images came again after a stall of the ingest's publishing that
    began around the kill (``STALL_S`` or longer, starting within ``STALL_NEAR_S`` of
    the restart), or None if there was none."""
    times = _input_times(run)
    gaps = np.diff(times)
    stalled = (gaps >= STALL_S * 1e9) & (np.abs(times[:-1] - restart_ns) <= STALL_NEAR_S * 1e9)
    return int(times[1:][stalled][-1]) if stalled.any() else None


@pytest.mark.parametrize('node', ['tracker', 'registration', 'compositor', 'ingest',
                                  'recorder'])
def test_killed_node_is_restarted_and_the_graph_recovers(long_surgery, tmp_path, node):
    """SIGKILL one node 2.5 s into the replay. The launcher restarts it; within 1 s of the
    new process being ready (of the input's return, after the middleware's stall), frames
    are registered and overlaid again, and the poses after that are as accurate as the
    graph's target. (The new process's own start-up, a fork that builds its node, is
    printed, not bounded: how long it takes is the machine's speed.)"""
    bag, case, spec = long_surgery
    out, logs = tmp_path / 'rec', tmp_path / 'logs'
    proc = subprocess.Popen([sys.executable, '-m', 'overlay_nodes.launcher.cli', '--bag', str(bag),
                             '--case', str(case), '--record', str(out),
                             '--log-dir', str(logs)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()           # 'replaying ...' once the graph is up
        assert 'replaying' in first, first + proc.stderr.read()
        time.sleep(2.5)
        pid = _pid_of(node, {'ingest': str(bag), 'recorder': str(out)}.get(node, str(case)))
        assert pid is not None, f'no {node} process found'
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:       # stop the graph in order, so no node outlives the test
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
    assert proc.returncode == 0, err
    assert f'node {node} killed by SIGKILL; restarted it (1 of 3)' in err
    if node == 'recorder':        # its two segments became one bag
        assert 'joined 2 recorder segments' in err
        assert not list(out.glob('segment_*')) and (out / 'metadata.yaml').is_file()

    diagnostics = read_diagnostics(out)
    # Announced at once and then every second: one restart, seen again and again.
    events = list({v['time_ns']: v for _, name, v in diagnostics
                   if name == 'overlay/launcher'}.values())
    assert [e['node'] for e in events] == [node]
    new_pid = events[0]['pid']
    ready = [int(v['ready time ns']) for _, name, v in diagnostics
             if name == f'overlay/{node}' and v['pid'] == new_pid and 'ready time ns' in v]
    restart_ns = int(events[0]['time_ns'])
    assert ready and ready[0] > restart_ns

    run = read_run(out)
    overlaid = [f for f in run.frames if graph.OVERLAY_COMPRESSED.path in f.log_ns]
    after = [f for f in overlaid if f.log_ns[graph.OVERLAY_COMPRESSED.path] > ready[0]]
    recovered = [f for f in after if f.status is not None and f.status.state == REGISTERED
                 and f.T_est is not None]
    assert recovered, 'nothing was registered after the restart'
    # The recovery is timed from the new process's ready, or, where the middleware stalled
    # the input around the kill, from when the input came again (the stall is reported,
    # not hidden).
    since = ready[0]
    # (A restarted ingest pauses the input itself; a restarted recorder leaves a gap in
    # what was recorded: neither can tell a stall.)
    stall_end = _input_stall_end(run, restart_ns) if node not in ('ingest', 'recorder') \
        else None
    if stall_end is not None:
        since = max(since, stall_end)
        warnings.warn(f'input stalled around the kill of the {node} (Fast DDS #5469): '
                      + _stalls(diagnostics, restart_ns, run))
    gap_s = (recovered[0].log_ns[graph.OVERLAY_COMPRESSED.path] - since) / 1e9
    print(f'{node}: restart to ready {(ready[0] - restart_ns) / 1e9:.2f} s, '
          f'{"input back" if stall_end else "ready"} to first registered overlay '
          f'{gap_s:.2f} s')
    assert gap_s < 1.0, _stalls(diagnostics, restart_ns, run)
    # From the recovery on, nearly every frame that reached the registration is posed,
    # and accurately. (A frame the tracker skipped while it was busy, latest frame wins, is
    # the overload policy at work on a loaded machine, not a failed recovery. A restarted
    # recorder may have missed the ground truth of the frames around its restart,
    # published before it subscribed: those cannot be scored.)
    targets = target_points(load_case(case).targets[0].mesh, 500)
    later = [f for f in run.frames if f.stamp_ns >= recovered[0].stamp_ns
             and f.T_true is not None and f.status is not None]
    errors = [tre_mm(f.T_est, f.T_true, targets) for f in later if f.T_est is not None]
    assert len(later) >= 30
    assert len(errors) >= 0.95 * len(later), (f'{len(later) - len(errors)} of {len(later)} '
                                              'frames unposed after the recovery; '
                                              + _stalls(diagnostics, restart_ns, run))
    assert np.median(errors) < 2.0
