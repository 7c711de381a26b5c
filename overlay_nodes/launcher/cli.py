"""``overlay-launch``: the whole node graph, headless, on one recorded surgery or a live camera.

launch_ros is not on PyPI, so this is a small launcher of its own: it checks the inputs,
starts each node as its own process with its parameters from ``config/``, waits until
every edge of the graph is connected, starts the replay, restarts a node that dies (the
``overlay_launch`` section of the parameters: ``restart``, ``max_restarts``), waits until
the last frame has been recorded after the compositor, and stops every node.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from datetime import datetime
from pathlib import Path

from ..errors import BagError, CaseError, ConfigError, LaunchError, OverlayError
from ..io.bag_segments import has_segments, join_segments
from ..registration.methods import GRAPH_METHODS
from .live import CalibrationCheck, camera_topic, recorded_images, with_camera_transport
from .plan import GraphPlan, plan_graph, plan_live
from .processes import (STOP_TIMEOUT_S, Graph, join_graph, last_line, last_warning,
                        wait_ready)
from .restarts import INCOMPLETE_EXIT_CODE, describe_exit
from .supervisor import Supervisor

__all__ = ['main', 'run']


def run(plan: GraphPlan, *, log_dir: Path, connect_timeout_s: float = 60.0,
        progress=print) -> int:
    """Run the graph to the end of the bag (live: until stopped); returns the number of
    recorded images.

    Writes ``cpu.json`` (CPU seconds per node over the replay) into ``log_dir``.
    """
    env = join_graph()
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    # SIGINT and SIGTERM raise KeyboardInterrupt here (see main), wherever they land: with
    # rclpy's own handler, one landing in spin_once shut the context down instead, and the
    # launcher ended with an uncaught ExternalShutdownException, not as interrupted.
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    # In the graph's namespace: the supervisor's relative names are the graph's.
    node = rclpy.create_node('overlay_launch', namespace=plan.namespace or '/')
    if plan.live:
        try:
            plan = with_camera_transport(node, plan, plan.camera_wait_s, progress)
        except BaseException:
            node.destroy_node()
            rclpy.try_shutdown()
            raise
    graph = Graph(plan, log_dir, env)
    supervisor = Supervisor(node, graph, progress)
    cpu_at_start, started = {}, None
    try:
        graph.start()
        wait_ready(node, graph, connect_timeout_s)
        graph.sample_cpu()
        cpu_at_start, started = dict(graph.cpu_s), time.monotonic()
        if plan.live:
            _run_live(plan, node, graph, supervisor, log_dir, progress)
        else:
            _run_replay(plan, node, graph, supervisor, started, log_dir, progress)
    finally:
        for name in graph.stop():
            progress(f'node {name} did not stop within {STOP_TIMEOUT_S:g} s of SIGINT: '
                     'killed')
        node.destroy_node()
        rclpy.try_shutdown()
        if started is not None:
            used = {k: round(v - cpu_at_start.get(k, 0.0), 3)
                    for k, v in graph.cpu_total().items()}
            (log_dir / 'cpu.json').write_text(json.dumps(
                {'replay_wall_s': round(time.monotonic() - started, 3), 'cpu_s': used},
                indent=2))
        if has_segments(plan.record):       # the recorder was restarted (on SIGINT too)
            _join_recording(plan.record, progress)
    return recorded_images(plan) if plan.live else plan.images


def _run_replay(plan, node, graph, supervisor, started, log_dir, progress) -> None:
    """Until the recorder has the last frame (it then exits); LaunchError when it does
    not come."""
    import rclpy
    progress(f'replaying {plan.images} images from {plan.bag} (logs: {log_dir})')
    deadline = started + plan.duration_s / plan.rate + 60.0
    while True:
        graph.sample_cpu()
        supervisor.check()
        if graph.procs['recorder'].poll() is not None:
            break
        if time.monotonic() > deadline + 10.0 * len(supervisor.events):
            raise LaunchError(f'the last frame did not reach the recorder in time '
                              f'(see {log_dir}){_why(log_dir)}')
        rclpy.spin_once(node, timeout_sec=0.1)
    recorder = graph.procs['recorder']
    if recorder.returncode == INCOMPLETE_EXIT_CODE:
        raise LaunchError(f'the replay ended but the last frame never reached '
                          f'{plan.stop_topic} (see {log_dir}); {plan.record} holds the rest'
                          f'{_why(log_dir)}')
    if recorder.returncode != 0:
        raise LaunchError(f'recorder {describe_exit(recorder.returncode)}: '
                          f'{last_line(log_dir / "recorder.log")}')


def _why(log_dir: Path) -> str:
    warning = last_warning(log_dir)
    return f'; last warning: {warning}' if warning else ''


def _run_live(plan, node, graph, supervisor, log_dir, progress) -> None:
    """Until SIGINT / SIGTERM or ``plan.duration_s`` (0: no end), or a ConfigError when the
    camera's camera_info describes a camera the graph refuses; the graph is then stopped
    by the caller, which ends the recording."""
    import rclpy
    end = time.monotonic() + plan.duration_s if plan.duration_s else float('inf')
    progress(f'live on {camera_topic(plan)} (logs: {log_dir}); '
             + (f'for {plan.duration_s:g} s' if plan.duration_s else 'until interrupted'))
    check_calibration = CalibrationCheck(node, plan)
    try:
        while time.monotonic() < end:
            graph.sample_cpu()
            supervisor.check()
            rclpy.spin_once(node, timeout_sec=0.1)
            check_calibration()
    except KeyboardInterrupt:       # the normal end of a live run
        progress('stopping: interrupted')


def _join_recording(record: Path, progress) -> None:
    try:
        report = join_segments(record)
    except BagError as exc:
        raise LaunchError(f'{exc}; the segments stay in {record}') from None
    cut = f'; cut short by a kill: {", ".join(report.cut_short)}' if report.cut_short else ''
    progress(f'joined {report.segments} recorder segments into {record} '
             f'({report.messages} messages{cut})')


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog='overlay-launch', description=__doc__.splitlines()[0])
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument('--bag', help='rosbag2 folder or .mcap file to replay')
    source.add_argument('--live', action='store_true',
                        help="no bag: run on a camera driver's topics (see --camera-ns) "
                             'until SIGINT / SIGTERM or --seconds')
    p.add_argument('--case', required=True, help='case file (YAML)')
    p.add_argument('--method', default='pnp',
                   help=f'registration method ({", ".join(GRAPH_METHODS)})')
    p.add_argument('--record', help='output bag (rosbag2 mcap); default runs/overlay_<time>')
    p.add_argument('--rate', type=float, default=1.0, help='replay rate (1 = recorded speed)')
    p.add_argument('--params', help='extra ROS parameter file, applied after config/graph.yaml')
    p.add_argument('--clock', action='store_true',
                   help='publish /clock from the bag and run every node with use_sim_time')
    p.add_argument('--image-rect', action='store_true',
                   help="the images are already rectified: use camera_info's P and do not "
                        'apply its distortion d again')
    p.add_argument('--camera-ns', default='',
                   help='run the graph under this namespace, on a camera driver\'s '
                        'NS/image_raw[/compressed] and NS/camera_info (default: the root, '
                        'with the interface\'s names)')
    p.add_argument('--stereo', default='', metavar='NS',
                   help="a stereo scope's second eye: also draw it, on NS/image_raw"
                        '[/compressed] and NS/camera_info, from the first eye\'s pose')
    p.add_argument('--seconds', type=float, default=0.0,
                   help='with --live: stop after this many seconds (0: until interrupted)')
    p.add_argument('--log-dir', help='node logs (default ~/.ros/log/overlay_<time>)')
    a = p.parse_args(argv)
    stamp = datetime.now().strftime('overlay_%Y%m%d_%H%M%S')
    log_dir = Path(a.log_dir) if a.log_dir else \
        Path(os.environ.get('ROS_LOG_DIR', Path.home() / '.ros' / 'log')) / stamp
    # Also SIGINT: a launcher started in the background of a script inherits it ignored,
    # and would then run on after Ctrl-C or a supervisor's SIGINT.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        if log_dir.exists() and not log_dir.is_dir():
            raise ConfigError(f'--log-dir {log_dir} is a file, not a folder')
        if a.live:
            if a.clock or a.rate != 1.0:
                raise ConfigError('--clock and --rate are for a replay, not --live')
            plan = plan_live(a.case, method=a.method, record=a.record, params=a.params,
                             rectified=a.image_rect, camera_ns=a.camera_ns,
                             seconds=a.seconds, stereo=a.stereo)
        else:
            if a.seconds:
                raise ConfigError('--seconds is for --live; a replay ends with its bag')
            plan = plan_graph(a.bag, a.case, method=a.method, record=a.record, rate=a.rate,
                              params=a.params, sim_time=a.clock, rectified=a.image_rect,
                              camera_ns=a.camera_ns, stereo=a.stereo)
        images = run(plan, log_dir=log_dir, progress=lambda m: print(m, file=sys.stderr))
    except (BagError, CaseError, ConfigError) as exc:
        print(f'overlay-launch: {exc}', file=sys.stderr)
        return 2
    except OverlayError as exc:
        print(f'overlay-launch: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('overlay-launch: interrupted; nodes stopped, the bag holds what was recorded',
              file=sys.stderr)
        return 130
    print(f'overlay-launch: {images} images {"recorded" if a.live else "replayed"}; '
          f'recorded to {plan.record}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
