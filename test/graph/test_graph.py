"""The whole graph as separate processes on a generated bag, judged from what it recorded."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from overlay_nodes import graph
from overlay_nodes.case import load_case
from overlay_nodes.evaluation.metrics import target_points
from overlay_nodes.evaluation.runs import read_run
from overlay_nodes.graph import DIAG

pytestmark = pytest.mark.graph


def _launch(*args, timeout=240):
    return subprocess.run([sys.executable, '-m', 'overlay_nodes.launcher.cli', *args],
                          capture_output=True, text=True, timeout=timeout)


def _shm_segments() -> set[str]:
    """Fast DDS's shared-memory segments (one per participant that sent through one)."""
    return {p.name for p in Path('/dev/shm').glob('fastrtps_*')
            if re.fullmatch(r'fastrtps_[0-9a-f]{16}', p.name)}


_run_left_in_shm: list[str] = []     # segments the graph_run left behind
_run_stderr: list[str] = []          # and what its launcher said


def _without_overlay(run) -> list[int]:
    """Indices of the recorded run's frames that got no compressed overlay."""
    return [i for i, f in enumerate(run.frames) if graph.OVERLAY_COMPRESSED.path not in f.log_ns]


def _compositor_totals(log_dir: Path) -> dict[str, int]:
    """The compositor's counters over the run, as it logs them when it stops."""
    lines = [line for line in (log_dir / 'compositor.log').read_text().splitlines()
             if ']: frames: {' in line]
    assert lines, 'the compositor logged no totals'
    return ast.literal_eval(lines[-1].split(']: frames: ', 1)[1])


def assert_drawn_or_counted(run, log_dir: Path, *, half_rate: bool = True) -> None:
    """Every frame reached the compositor and was drawn, or dropped and counted as such
    (superseded by a newer posed frame, or past the age bound: latest frame wins, as the
    contract's overload policy says). How many a busy machine drops is the load
    benchmarks' question; a graph that loses a third of the frames of a half-rate replay
    is broken, not slow. A replay faster than that (``half_rate`` False) is judged on the
    counting alone: how much a shared machine keeps up with at full speed varies."""
    totals = _compositor_totals(log_dir)
    missing = _without_overlay(run)
    dropped = totals.get(DIAG.dropped_superseded, 0) + totals.get(DIAG.dropped_late, 0)
    assert totals.get(DIAG.images_in) == len(run.frames), totals
    assert len(missing) == dropped, (missing, totals)
    assert len(missing) < len(run.frames), (missing, totals)
    if half_rate:
        assert len(missing) <= len(run.frames) // 3, (missing, totals)


@pytest.fixture(scope='module')
def graph_run(small_surgery, tmp_path_factory):
    bag, case, spec = small_surgery
    out = tmp_path_factory.mktemp('run') / 'recorded'
    before = _shm_segments()
    # At half speed: that every frame is tracked, posed and drawn is the graph's logic;
    # how many frames a busy machine keeps up with is the load benchmarks' question.
    proc = _launch('--bag', str(bag), '--case', str(case), '--record', str(out),
                   '--log-dir', str(out.parent / 'logs'), '--rate', '0.5')
    assert proc.returncode == 0, proc.stderr
    _run_left_in_shm[:] = sorted(_shm_segments() - before)
    _run_stderr[:] = [proc.stderr]
    return read_run(out), load_case(case), spec


def test_a_run_leaves_nothing_in_shared_memory(graph_run):
    """Every node finalises its DDS participant: a forked node ends with os._exit, which
    left each one's 70 MB segment in /dev/shm until spin_node destroyed the context."""
    if not Path('/dev/shm').is_dir():
        pytest.skip('no /dev/shm here')
    assert _run_left_in_shm == [], _run_stderr


def test_every_frame_is_drawn_or_counted_as_dropped(graph_run):
    run, _, spec = graph_run
    assert len(run.frames) == spec.num_frames
    assert_drawn_or_counted(run, run.path.parent / 'logs')


def test_median_tre_below_2mm(graph_run):
    run, case, _ = graph_run
    targets = target_points(case.targets[0].mesh, 500)
    errors = run.tre_mm(targets)
    assert len(errors) >= 0.9 * len(run.frames)
    assert np.median(errors) < 2.0
    assert run.frames[0].T_est is not None          # the key frame gets a pose too


def test_pose_stamps_are_image_stamps(graph_run):
    run, _, _ = graph_run
    for f in run.frames:
        if f.T_est is not None:
            assert f.status is not None and f.status.pose_valid


def test_a_raw_bag_runs_through_the_raw_transport(tmp_path_factory):
    """A bag of raw frames (no compressed sibling): the tracker and compositor take
    ``/endoscope/image_raw`` as the ingest replays it; (nearly) every frame gets an
    overlay, posed within the TRE target. (The compressed bags of the other tests go
    compressed.)"""
    from overlay_nodes.synthetic.surgery import SurgerySpec, make_surgery
    spec = SurgerySpec(width=640, height=360, seconds=1.5, fps=30.0, seed=2,
                       compressed=False, instrument=False)
    root = tmp_path_factory.mktemp('raw_surgery')
    bag, case = make_surgery(root, spec)
    proc = _launch('--bag', str(bag), '--case', str(case), '--record', str(root / 'rec'),
                   '--log-dir', str(root / 'logs'), '--rate', '0.5')   # graph_run's reason
    assert proc.returncode == 0, proc.stderr
    run = read_run(root / 'rec')
    assert graph.IMAGE.path in run.topics
    assert graph.COMPRESSED.path not in run.topics
    assert len(run.frames) == spec.num_frames
    assert_drawn_or_counted(run, root / 'logs')
    targets = target_points(load_case(case).targets[0].mesh, 500)
    errors = run.tre_mm(targets)
    assert len(errors) >= 0.9 * len(run.frames) and np.median(errors) < 2.0


def test_bad_input_is_one_line_and_nonzero(small_surgery, tmp_path):
    _, case, _ = small_surgery
    proc = _launch('--bag', str(tmp_path / 'missing'), '--case', str(case), timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count('\n') == 0 and 'does not exist' in proc.stderr
    assert 'Traceback' not in proc.stderr
    proc = _launch('--bag', str(tmp_path / 'missing'), '--case', str(case), '--method', 'x')
    assert proc.returncode == 2 and 'unknown --method' in proc.stderr
    (tmp_path / 'afile').write_text('')
    proc = _launch('--bag', str(tmp_path / 'missing'), '--case', str(case), '--log-dir',
                   str(tmp_path / 'afile'))
    assert proc.returncode == 2 and 'is a file, not a folder' in proc.stderr, proc.stderr


def test_images_of_another_size_than_camera_info_are_refused(small_surgery, tmp_path,
                                                            with_camera_info):
    """The cue's pixels and the model's projection are camera_info's: a bag whose images
    are not of its size is refused before any node starts."""
    bag, case, _ = small_surgery

    def double(msg):
        msg.width, msg.height = 2 * msg.width, 2 * msg.height
    proc = _launch('--bag', str(with_camera_info(bag, double)), '--case', str(case),
                   '--record', str(tmp_path / 'r'), timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count('\n') == 0, proc.stderr
    assert 'the key frame is 640x360 but camera_info says 1280x720' in proc.stderr


def test_a_last_frame_that_never_arrives_is_explained_in_the_one_line(small_surgery,
                                                                      tmp_path):
    """The last image does not decode: every node skips it (and survives), so its overlay
    never comes; the launcher's line says why, from the first stage that warned."""
    from overlay_nodes.io import bagio
    bag, case, spec = small_surgery
    broken = tmp_path / 'broken'
    last = max(t for topic, _, t, _ in bagio.iter_messages(bag, [graph.COMPRESSED.path]))
    with bagio.BagWriter(broken) as out:
        for topic, msgtype, t_ns, raw in bagio.iter_messages(bag):
            if topic == graph.COMPRESSED.path and t_ns == last:
                msg = bagio.deserialize(raw, msgtype)
                msg.data = np.frombuffer(b'not a jpeg', np.uint8)
                out.write(topic, t_ns, msg, msgtype)
            else:
                out.add_topic(topic, msgtype)
                out.write_raw(topic, t_ns, raw)
    proc = _launch('--bag', str(broken), '--case', str(case), '--record', str(tmp_path / 'r'),
                   '--log-dir', str(tmp_path / 'logs'))
    assert proc.returncode == 1, proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert ('never reached' in line or 'did not reach' in line) and 'last warning: ' in line, \
        proc.stderr
    assert 'cannot be decoded' in line, line


def test_simulated_time_and_rate(tmp_path):
    """Under /clock at twice the speed the frames still come out, and the recorder's log
    times stay wall-clock (contract). The surgery is recorded at 10 fps, so that twice its
    speed is below the 30 fps a camera gives: the graph drops frames by design when a
    stage falls behind, and on a shared two-core machine it may (whether it keeps up is
    the load benchmark's question, not this test's): each drop is counted."""
    import time

    from overlay_nodes.synthetic.surgery import SurgerySpec, make_surgery
    spec = SurgerySpec(width=640, height=360, seconds=3.0, fps=10.0, seed=1)
    bag, case = make_surgery(tmp_path / 'surgery', spec)
    start = time.time_ns()
    proc = _launch('--bag', str(bag), '--case', str(case), '--record', str(tmp_path / 'rec'),
                   '--rate', '2', '--clock', '--log-dir', str(tmp_path / 'logs'))
    assert proc.returncode == 0, proc.stderr
    run = read_run(tmp_path / 'rec')
    overlay = run.log_times(graph.OVERLAY_COMPRESSED.path)
    assert len(overlay) == spec.num_frames
    assert_drawn_or_counted(run, tmp_path / 'logs', half_rate=False)
    overlay = overlay[np.isfinite(overlay)]
    assert start < overlay.min() and overlay.max() < time.time_ns()
    replayed = run.log_times(graph.COMPRESSED.path)
    span_s = (replayed.max() - replayed.min()) / 1e9
    assert 0.4 * spec.seconds < span_s < 0.6 * spec.seconds      # played at about 2x


def test_hybrid_silhouette_method_registers_the_run(small_surgery, tmp_path):
    """``--method hybrid`` (PnP, then the silhouette of the cue ribbon against the mask
    drawn from the tracked points) on every frame it is free for: each status is posed or
    marked as skipped while the registration was busy with an earlier frame (latest frame
    wins, as the tracker skips frames while busy: how many a busy machine skips is the
    load benchmarks' question); what is posed is within the TRE target."""
    from overlay_nodes.registration.worker import SKIPPED
    bag, case, spec = small_surgery
    proc = _launch('--bag', str(bag), '--case', str(case), '--record', str(tmp_path / 'rec'),
                   '--method', 'hybrid', '--rate', '0.3', '--log-dir', str(tmp_path / 'logs'))
    assert proc.returncode == 0, proc.stderr
    run = read_run(tmp_path / 'rec')
    assert len(run.frames) == spec.num_frames
    statuses = [f.status for f in run.frames if f.status is not None]
    assert statuses and all(s.method == 'hybrid' for s in statuses)
    unposed = [s.message for s in statuses if not s.pose_valid]
    assert set(unposed) <= {SKIPPED}, unposed
    targets = target_points(load_case(case).targets[0].mesh, 500)
    errors = run.tre_mm(targets)
    assert len(errors) >= 0.3 * len(run.frames)
    assert np.median(errors) < 3.0


def test_recorded_bag_passes_mcap_validation_and_reads_in_rosbags(graph_run, tmp_path):
    """What the recorder wrote is a valid mcap (CRCs checked by the ``mcap`` package's
    reader, every channel with its ros2msg schema) and rosbags reads the same messages."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from overlay_nodes.io import bagio
    run, _, _ = graph_run
    files = sorted(run.path.glob('*.mcap'))
    assert files
    counts = {}
    for f in files:
        with open(f, 'rb') as stream:
            reader = make_reader(stream, validate_crcs=True)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics.message_count > 0
            for schema, channel, _ in reader.iter_messages():
                assert schema is not None and schema.encoding == 'ros2msg' and schema.data
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
    with AnyReader([run.path], default_typestore=bagio.typestore()) as reader:
        theirs = {c.topic: c.msgcount for c in reader.connections}
    assert counts == theirs
    drawn = len(run.frames) - len(_without_overlay(run))
    assert counts[graph.COMPRESSED.path] == len(run.frames)
    assert counts[graph.OVERLAY_COMPRESSED.path] == drawn


def test_every_node_reports_on_diagnostics(graph_run):
    """Each node publishes its counters, stage time and state on /diagnostics."""
    from overlay_nodes.evaluation.runs import read_diagnostics
    run, _, spec = graph_run
    last = {graph.node_of(name): values for _, name, values in read_diagnostics(run.path)}
    assert set(graph.NODES) <= set(last)
    # Within a second of the end the counters have (nearly) caught up with the run.
    assert graph.totals(last['ingest'])[graph.DIAG.images_out] >= spec.num_frames - 31
    assert graph.totals(last['tracker'])[graph.DIAG.images_tracked] >= spec.num_frames - 31
    assert graph.DIAG.stage_p50_ms in last['registration']


def test_the_report_summarises_the_run_and_refuses_an_input_bag(graph_run, small_surgery,
                                                                tmp_path, capsys):
    """overlay-report on the recorded run writes its figures (what the run recorded);
    given the input bag instead, it says so and exits 2 rather than report no poses."""
    import json

    from overlay_nodes.evaluation import report
    run, _, spec = graph_run
    bag, case, _ = small_surgery
    assert report.main(['--run', str(run.path), '--case', str(case),
                        '--out', str(tmp_path / 'report')]) == 0
    summary = json.loads((tmp_path / 'report' / 'summary.json').read_text())
    assert summary['frames'] == spec.num_frames
    assert summary['poses'] == sum(f.T_est is not None for f in run.frames) > 0
    assert (tmp_path / 'report' / 'summary.png').stat().st_size > 0
    capsys.readouterr()
    assert report.main(['--run', str(bag), '--case', str(case),
                        '--out', str(tmp_path / 'input')]) == 2
    err = capsys.readouterr().err
    assert 'an input bag, not a run recorded by overlay-launch --record' in err, err
    assert not (tmp_path / 'input').exists()


def _slow_replay(small_surgery, tmp_path, *, copy=False):
    """The launcher replaying the small surgery at 0.3x into ``tmp_path/rec`` (the bag
    and the case copied into ``tmp_path`` first with ``copy``): (process, out, spec)."""
    import shutil
    bag, case, spec = small_surgery
    if copy:
        bag = Path(shutil.copytree(bag, tmp_path / 'bag'))
        case = Path(shutil.copytree(case.parent, tmp_path / 'case')) / case.name
    out = tmp_path / 'rec'
    proc = subprocess.Popen([sys.executable, '-m', 'overlay_nodes.launcher.cli', '--bag', str(bag),
                             '--case', str(case), '--record', str(out), '--rate', '0.3',
                             '--log-dir', str(tmp_path / 'logs')],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, out, spec


def test_sigint_mid_replay_leaves_a_readable_bag(small_surgery, tmp_path):
    """Stopping the graph half-way (SIGINT to the launcher) stops every node and leaves a
    bag that rosbags reads to its last message."""
    import signal
    import time

    from overlay_nodes.io import bagio
    proc, out, spec = _slow_replay(small_surgery, tmp_path)
    # The launcher says 'replaying' as it starts the replay (10 s at 0.3x); a node's own
    # 'ready' comes before the graph has connected, by a time that varies with the load.
    first = proc.stderr.readline()
    assert 'replaying' in first, first
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    err = first + err
    assert proc.returncode == 130, err
    assert 'interrupted' in err
    count = sum(1 for _ in bagio.iter_messages(out, [graph.OVERLAY_COMPRESSED.path]))
    assert 0 < count < spec.num_frames


def test_a_launcher_killed_outright_leaves_no_node_and_a_readable_bag(small_surgery,
                                                                    tmp_path):
    """SIGKILL gives the launcher no chance to stop its nodes: the kernel does (each node
    and the fork server asked to be sent SIGTERM when their parent dies), and the
    recorder still closes its bag."""
    import signal
    import time

    from overlay_nodes.io import bagio
    # Copies, so that every node's command line names this test's folder.
    proc, out, spec = _slow_replay(small_surgery, tmp_path, copy=True)
    try:
        assert 'replaying' in proc.stderr.readline()
        time.sleep(2.0)
        assert len(_running(str(tmp_path))) >= 5
    finally:
        proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and _running(str(tmp_path)):
        time.sleep(0.2)
    assert not _running(str(tmp_path)), 'nodes still run after their launcher was killed'
    count = sum(1 for _ in bagio.iter_messages(out, [graph.OVERLAY_COMPRESSED.path]))
    assert 0 < count < spec.num_frames


def _running(marker: str) -> list[str]:
    """The pids of live processes other than this one whose command line names
    ``marker``."""
    import os
    out = []
    for proc in Path('/proc').iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmd = (proc / 'cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace')
            state = (proc / 'stat').read_text().split(')')[-1].split()[0]
        except OSError:
            continue
        if marker in cmd and state != 'Z':
            out.append(proc.name)
    return out


@pytest.mark.parametrize('problem, expected', [
    ('missing mesh', 'does not exist'),
    ('non-manifold mesh', 'not manifold'),
    ('pose not rigid', 'not a rigid'),
    ('ray misses', 'misses every registration target'),
    ('three points', 'PnP needs at least 4'),
    ('mesh outside the folder', 'outside the case folder'),
    ('key frame beyond the bag', 'keyframe.index'),
    ('key image of another size', 'but camera_info says 640x360'),
    ('key image not an image', 'is not an image'),
    ('colour a word', 'color must be three numbers'),
])
def test_bad_case_is_one_line_and_exit_2(small_surgery, tmp_path, problem, expected):
    """overlay-launch refuses each bad case before starting a node: one line, exit 2."""
    import shutil

    import trimesh
    import yaml
    bag, case, _ = small_surgery
    folder = tmp_path / 'case'
    shutil.copytree(case.parent, folder)
    path = folder / case.name
    doc = yaml.safe_load(path.read_text())
    first = doc['model'][0]
    if problem == 'missing mesh':
        (folder / first['mesh']).unlink()
    elif problem == 'non-manifold mesh':
        mesh = trimesh.load_mesh(folder / first['mesh'])
        fin = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]],
                              [[0, 1, 2], [0, 1, 3], [0, 1, 4]], process=False)
        trimesh.util.concatenate([mesh, fin]).export(folder / first['mesh'])
    elif problem == 'pose not rigid':
        doc['keyframe']['T_cam_model'][0][0] = 2.0
    elif problem == 'ray misses':
        doc['cues'][0]['points_px'][0] = [1.0, 1.0]
    elif problem == 'three points':
        doc['cues'][0]['points_px'] = doc['cues'][0]['points_px'][:3]
    elif problem == 'mesh outside the folder':
        shutil.move(folder / first['mesh'], tmp_path / first['mesh'])
        first['mesh'] = f'../{first["mesh"]}'
    elif problem == 'key frame beyond the bag':
        doc['keyframe']['index'] = 10_000
    elif problem == 'key image of another size':
        import cv2
        import numpy as np
        cv2.imwrite(str(folder / 'key.png'), np.zeros((10, 10), np.uint8))
        doc['keyframe']['image'] = 'key.png'
    elif problem == 'key image not an image':
        (folder / 'key.png').write_text('not a picture')
        doc['keyframe']['image'] = 'key.png'
    elif problem == 'colour a word':
        first['color'] = 'red'
    path.write_text(yaml.safe_dump(doc))
    proc = _launch('--bag', str(bag), '--case', str(path), '--record', str(tmp_path / 'r'),
                   timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count('\n') == 0 and expected in proc.stderr, proc.stderr
    assert 'Traceback' not in proc.stderr and not (tmp_path / 'r').exists()
