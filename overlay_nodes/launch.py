"""``overlay-launch``: the whole node graph, headless, on one recorded surgery.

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
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import yaml

from . import bagio
from .bag_segments import has_segments, join_segments
from .case import MIN_PNP_POINTS, cast_cue_points, load_case
from .errors import BagError, CaseError, ConfigError, OverlayError
from .geometry import CameraModel
from .registration.methods import METHODS
from .resources import config_dir
from .participants import ParticipantIds
from .prefork import NodeProcess, node_module, start_fork_server
from .restarts import INCOMPLETE_EXIT_CODE, RestartPolicy, describe_exit

__all__ = ['main', 'GraphPlan', 'plan_graph']

NODES = ('recorder', 'registration', 'compositor', 'tracker', 'ingest')
# Subscriptions that must be matched before the replay starts: topic -> nodes. The nodes
# that take the frames take them as the bag holds them (``image_transport``): a compressed
# bag's JPEGs cost them less to receive and decode than raw frames cost to receive.
IMAGE_CONSUMERS = ('tracker', 'compositor')
EDGES = {
    '/endoscope/camera_info': ('registration', 'compositor'),
    '/tracking/keypoints': ('registration',),
    '/registration/status': ('compositor',),
}


class LaunchError(OverlayError):
    """The graph failed while running (a node died, or the replay never finished)."""


@dataclass(frozen=True)
class GraphPlan:
    """Everything decided before any process starts."""

    bag: Path
    case: Path
    method: str
    record: Path
    rate: float
    params_files: tuple[Path, ...]
    image_topic: str
    images: int
    keyframe_stamp_ns: int
    last_stamp_ns: int
    duration_s: float
    record_topics: tuple[str, ...]
    stop_topic: str
    sim_time: bool = False
    restart: str = 'on-failure'
    max_restarts: int = 3
    prefork: bool = True

    @property
    def image_transport(self) -> str:
        """How the tracker and compositor take the frames: as the bag holds them."""
        return 'compressed' if self.image_topic == bagio.COMPRESSED_TOPIC else 'raw'

    def edges(self) -> dict[str, tuple[str, ...]]:
        """Every subscription of the graph that must match before the replay."""
        return {self.image_topic: IMAGE_CONSUMERS, **EDGES}


def _section_params(files, node: str) -> dict:
    """The parameters a node named ``node`` would get from these files, in order."""
    merged = {}
    for f in files:
        doc = yaml.safe_load(Path(f).read_text()) or {}
        for key in ('/**', node, f'/{node}'):
            merged.update((doc.get(key) or {}).get('ros__parameters', {}) or {})
    return merged


def plan_graph(bag, case, *, method='pnp', record=None, rate=1.0, params=None,
               sim_time=False) -> GraphPlan:
    """Validate the inputs and decide the run; raises the project's errors on bad input."""
    if method not in METHODS:
        raise ConfigError(f'unknown --method {method!r} (available: {", ".join(METHODS)})')
    if not 0 < rate <= 100:
        raise ConfigError(f'--rate must be in (0, 100], got {rate}')
    bag, case = Path(bag), Path(case)
    info = bagio.inspect_bag(bag)
    case_obj = load_case(case)
    if case_obj.num_points < MIN_PNP_POINTS:
        raise CaseError(f'the cues have {case_obj.num_points} key points; PnP needs '
                        f'at least {MIN_PNP_POINTS}')
    stamps, camera = [], None
    for topic, msgtype, _, raw in bagio.iter_messages(bag, [info.image_topic,
                                                            bagio.CAMERA_INFO_TOPIC]):
        msg = bagio.deserialize(raw, msgtype)
        if topic == bagio.CAMERA_INFO_TOPIC:
            if camera is None:
                camera = CameraModel.from_fields(msg.k, msg.d, msg.width, msg.height)
        else:
            stamps.append(bagio.stamp_ns(msg.header.stamp))
    if case_obj.keyframe_index >= len(stamps):
        raise CaseError(f'keyframe.index {case_obj.keyframe_index} but the bag holds '
                        f'{len(stamps)} images')
    cast_cue_points(case_obj, camera)      # every cue ray must hit the model
    if record is None:
        record = Path('runs') / datetime.now().strftime('overlay_%Y%m%d_%H%M%S')
    record = Path(record)
    if record.exists():
        raise ConfigError(f'--record {record} exists already; choose a new path')
    files = (config_dir() / 'graph.yaml',) + ((Path(params),) if params else ())
    for f in files:
        if not f.is_file():
            raise ConfigError(f'parameter file {f} does not exist')
        try:
            yaml.safe_load(f.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(f'parameter file {f} is not valid YAML ({exc})') from None
    rec = _section_params(files, 'recorder')
    launcher = _section_params(files, 'overlay_launch')
    policy = RestartPolicy(launcher.get('restart', 'on-failure'),
                           launcher.get('max_restarts', 3))
    prefork = launcher.get('prefork', True)
    if not isinstance(prefork, bool):
        raise ConfigError(f'overlay_launch prefork must be true or false, got {prefork!r}')
    topics = [info.image_topic] + [t for t in rec.get('topics', []) if t != info.image_topic]
    stop_topic = rec.get('stop_topic', '/overlay/image/compressed')
    if stop_topic not in topics:
        topics.append(stop_topic)
    return GraphPlan(bag, case, method, record, float(rate), files, info.image_topic,
                     len(stamps), stamps[case_obj.keyframe_index], max(stamps),
                     info.duration_s, tuple(topics), stop_topic, bool(sim_time),
                     policy.mode, policy.max_restarts, prefork)


def _ingest_subscribers(plan: GraphPlan) -> dict[str, int]:
    """How many subscriptions each topic the ingest publishes will have in this graph."""
    counts = {topic: len(nodes) for topic, nodes in plan.edges().items()
              if topic.startswith('/endoscope/')}
    for topic in plan.record_topics:
        if topic.startswith('/endoscope/') or topic == bagio.GROUND_TRUTH_TOPIC:
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def _node_args(plan: GraphPlan, name: str, extra: dict | None = None) -> list[str]:
    args = ['--ros-args', '-r', f'__node:={name}']
    for f in plan.params_files:
        args += ['--params-file', str(f)]
    values = {
        'ingest': {'bag': str(plan.bag), 'rate': plan.rate, 'autostart': False,
                   'publish_clock': plan.sim_time,
                   'expected_subscribers': '[' + ','.join(
                       f'{t}={n}' for t, n in _ingest_subscribers(plan).items()) + ']'},
        'tracker': {'case': str(plan.case), 'keyframe_stamp_ns': plan.keyframe_stamp_ns,
                    'image_transport': plan.image_transport},
        'registration': {'case': str(plan.case), 'method': plan.method},
        'compositor': {'case': str(plan.case), 'image_transport': plan.image_transport},
        'recorder': {'output': str(plan.record), 'stop_topic': plan.stop_topic,
                     'stop_after_stamp_ns': plan.last_stamp_ns,
                     'topics': '[' + ','.join(plan.record_topics) + ']'},
    }[name]
    values.update(extra or {})
    if plan.sim_time and name != 'ingest':
        values['use_sim_time'] = True      # the nodes' clocks follow the bag's /clock
    for key, value in values.items():
        if isinstance(value, bool):
            value = str(value).lower()
        args += ['-p', f'{key}:={value}']
    return args


THREAD_VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')


def graph_environment(base=None) -> dict:
    """Environment for the graph's processes: the Fast DDS profile and localhost discovery,
    unless the caller configured them."""
    env = dict(os.environ if base is None else base)
    env.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(config_dir() / 'fastdds.xml'))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SYSTEM_DEFAULT')
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    # One BLAS/OpenMP thread per node: the nodes already share the cores, and idle BLAS
    # worker threads spin (measured: a compositor burnt 2x its wall time in CPU).
    for var in THREAD_VARS:
        env.setdefault(var, '1')
    env['PYTHONUNBUFFERED'] = '1'
    return env


def join_graph() -> dict:
    """:func:`graph_environment`, with this process's own DDS settings made the same, so
    that its node (the launcher's, a benchmark's probe) meets the graph, and its thread
    counts, which the fork server (:mod:`overlay_nodes.prefork`) inherits and numpy reads
    on import; call before ``rclpy.init``."""
    env = graph_environment()
    os.environ.update({k: env[k] for k in ('FASTRTPS_DEFAULT_PROFILES_FILE',
                                           'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                           'RMW_IMPLEMENTATION') + THREAD_VARS})
    return env


class Graph:
    """The node processes of one run."""

    def __init__(self, plan: GraphPlan, log_dir: Path, env: dict, nodes=NODES):
        self.plan, self.log_dir, self.env, self.nodes = plan, log_dir, env, tuple(nodes)
        self.procs: dict[str, subprocess.Popen] = {}
        self.cpu_s: dict[str, float] = {}     # last seen CPU time (user + system) per node
        self.cpu_before: dict[str, float] = {}   # CPU time of the processes replaced
        # Per-run state a restarted node resumes from.
        self.state_dir = log_dir / 'state'
        self.ids = ParticipantIds(env['FASTRTPS_DEFAULT_PROFILES_FILE'], log_dir / 'dds',
                                  int(env.get('ROS_DOMAIN_ID') or 0))
        self.extra = {'tracker': {'state_dir': str(self.state_dir)}}

    def sample_cpu(self) -> None:
        """Read each live node's CPU time from /proc (Linux; silently skipped elsewhere)."""
        tick = os.sysconf('SC_CLK_TCK') if hasattr(os, 'sysconf') else 100
        for name, proc in self.procs.items():
            try:
                fields = Path(f'/proc/{proc.pid}/stat').read_text().rsplit(')', 1)[1].split()
            except (OSError, IndexError):
                continue
            self.cpu_s[name] = (int(fields[11]) + int(fields[12])) / tick

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.state_dir, ignore_errors=True)   # a former run's is not ours
        if self.plan.prefork:
            self.fork_server = start_fork_server(self.preload())
        for name in self.nodes:
            self.start_node(name)

    def preload(self) -> list[str]:
        """What the fork server imports: the nodes' modules, torch for a method that
        renders silhouettes, and last the start-up work they share
        (:mod:`overlay_nodes.nodes.preload`)."""
        modules = [node_module(name) for name in self.nodes]
        if self.plan.method != 'pnp':
            modules.append('overlay_nodes.registration.silhouette')
        return modules + ['overlay_nodes.nodes.preload']

    def start_node(self, name: str, extra: dict | None = None) -> None:
        """Start (or restart) one node; a restart appends to its log."""
        restart = name in self.procs
        log = self.log_dir / f'{name}.log'
        if restart:
            self.cpu_before[name] = self.cpu_s.pop(name, 0.0) + self.cpu_before.get(name, 0.0)
            with open(log, 'a') as f:
                f.write(f'--- restarted by overlay-launch at {time.time_ns()} ns ---\n')
        else:
            log.write_text('')
        args = _node_args(self.plan, name, {**self.extra.get(name, {}), **(extra or {})})
        env = {**self.env, 'FASTRTPS_DEFAULT_PROFILES_FILE': str(self.ids.profile_for(name))}
        if self.plan.prefork:
            self.procs[name] = NodeProcess(self.fork_server, name, args, log, env)
            return
        with open(log, 'a') as f:
            self.procs[name] = subprocess.Popen(
                [sys.executable, '-m', node_module(name), *args], stdout=f,
                stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def cpu_total(self) -> dict[str, float]:
        """CPU seconds per node over the run, restarted processes included."""
        return {k: self.cpu_s.get(k, 0.0) + self.cpu_before.get(k, 0.0)
                for k in set(self.cpu_s) | set(self.cpu_before)}

    def check_alive(self, *, except_: tuple[str, ...] = ()) -> None:
        for name, proc in self.procs.items():
            if name not in except_ and proc.poll() is not None:
                raise LaunchError(f'node {name} exited with code {proc.returncode}: '
                                  f'{_last_line(self.log_dir / f"{name}.log")}')

    def stop(self, timeout_s: float = 5.0) -> None:
        self.sample_cpu()
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        for proc in self.procs.values():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors='replace').splitlines() if ln.strip()]
    except OSError:
        return '(no log)'
    errors = [ln for ln in lines if 'error' in ln.lower()]
    return (errors or lines or ['(empty log)'])[-1]


def wait_ready(node, graph: Graph, timeout_s: float) -> None:
    """Until every edge of the graph and every recorded topic is subscribed by its node."""
    import rclpy
    from std_srvs.srv import Trigger
    deadline = time.monotonic() + timeout_s
    client = node.create_client(Trigger, '/ingest/start')
    while True:
        graph.check_alive()
        rclpy.spin_once(node, timeout_sec=0.1)
        missing = []
        for topic, subscribers in graph.plan.edges().items():
            have = {i.node_name for i in node.get_subscriptions_info_by_topic(topic)}
            missing += [f'{n} on {topic}' for n in subscribers if n not in have]
        published = {t for t, _ in node.get_topic_names_and_types()}
        for topic in graph.plan.record_topics:
            if topic in published:
                have = {i.node_name for i in node.get_subscriptions_info_by_topic(topic)}
                if 'recorder' not in have:
                    missing.append(f'recorder on {topic}')
        if not missing and client.service_is_ready():
            break
        if time.monotonic() > deadline:
            raise LaunchError('the graph did not connect in time; still missing: '
                              + ', '.join(missing or ['the ingest start service']))
    time.sleep(0.5)   # let the last matches settle on the publisher side
    future = client.call_async(Trigger.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=5.0)
    if not future.done() or not future.result().success:
        raise LaunchError('the ingest node did not start the replay')


class Supervisor:
    """Restarts the nodes that die during the replay, as the plan's policy says.

    Each restart is announced on stderr, in ``restarts.json`` of the log folder and on
    ``/diagnostics`` (``overlay/launcher``, recorded with the run): at once, then every
    second with the restarts so far, so that a restarted recorder records it too. A
    restarted ingest resumes after the last image its predecessor published
    (``ingest/replay_status``); a restarted recorder writes the next segment of the bag.
    """

    def __init__(self, node, graph: Graph, progress):
        from diagnostic_msgs.msg import DiagnosticArray
        from overlay_msgs.msg import ReplayStatus

        from .nodes import qos
        self.node, self.graph, self.progress = node, graph, progress
        self.policy = RestartPolicy(graph.plan.restart, graph.plan.max_restarts)
        self.events: list[dict] = []
        self.last_stamp_ns = 0
        self.diag_pub = node.create_publisher(DiagnosticArray, '/diagnostics', qos.STATE)
        node.create_subscription(ReplayStatus, 'ingest/replay_status', self._on_replay,
                                 qos.LATCHED)
        node.create_timer(1.0, self._repeat_last)

    def _on_replay(self, msg) -> None:
        self.last_stamp_ns = max(self.last_stamp_ns, bagio.stamp_ns(msg.header.stamp))

    def check(self) -> None:
        """Restart each node that died (a recorder that finished is the run's end, not
        here); raises LaunchError when the policy says the run cannot go on."""
        for name, proc in list(self.graph.procs.items()):
            if proc.poll() is None:
                continue
            code = proc.returncode
            if name == 'recorder' and code in (0, INCOMPLETE_EXIT_CODE):
                continue
            why = self.policy.decide(name, code)
            if why is not None:
                raise LaunchError(f'{why}: {_last_line(self.graph.log_dir / f"{name}.log")}')
            extra = {}
            if name == 'ingest':
                extra = {'autostart': True, 'resume_after_stamp_ns': self.last_stamp_ns}
            elif name == 'recorder':       # a new segment of the bag, joined at the end
                extra = {'segment': self.policy.counts[name]}
            started_ns = time.time_ns()
            self.graph.start_node(name, extra)
            event = {'node': name, 'exit': describe_exit(code), 'exit_code': code,
                     'restart': self.policy.counts[name], 'time_ns': started_ns,
                     'pid': self.graph.procs[name].pid}
            self.events.append(event)
            self.progress(f'node {name} {event["exit"]}; restarted it '
                          f'({event["restart"]} of {self.policy.max_restarts})')
            self._announce(event)
            (self.graph.log_dir / 'restarts.json').write_text(json.dumps(self.events, indent=2))

    def _repeat_last(self) -> None:
        if self.events:
            self._announce(self.events[-1])

    def _announce(self, event: dict) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN, name='overlay/launcher', hardware_id='overlay_nodes',
            message=f'restarted {event["node"]} ({event["exit"]})',
            values=[KeyValue(key=k, value=str(event[k])) for k in
                    ('node', 'exit_code', 'restart', 'time_ns', 'pid')] +
            [KeyValue(key='restarts total', value=str(len(self.events)))])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.diag_pub.publish(msg)


def run(plan: GraphPlan, *, log_dir: Path, connect_timeout_s: float = 60.0,
        progress=print) -> int:
    """Run the graph to the end of the bag; returns the number of recorded images.

    Writes ``cpu.json`` (CPU seconds per node over the replay) into ``log_dir``.
    """
    env = join_graph()
    import rclpy
    rclpy.init(args=[])
    node = rclpy.create_node('overlay_launch')
    graph = Graph(plan, log_dir, env)
    supervisor = Supervisor(node, graph, progress)
    cpu_at_start, started = {}, None
    try:
        graph.start()
        wait_ready(node, graph, connect_timeout_s)
        progress(f'replaying {plan.images} images from {plan.bag} (logs: {log_dir})')
        graph.sample_cpu()
        cpu_at_start, started = dict(graph.cpu_s), time.monotonic()
        deadline = started + plan.duration_s / plan.rate + 60.0
        while True:
            graph.sample_cpu()
            supervisor.check()
            if graph.procs['recorder'].poll() is not None:
                break
            if time.monotonic() > deadline + 10.0 * len(supervisor.events):
                raise LaunchError('the last frame did not reach the recorder in time '
                                  f'(see {log_dir})')
            rclpy.spin_once(node, timeout_sec=0.1)
        recorder = graph.procs['recorder']
        if recorder.returncode == INCOMPLETE_EXIT_CODE:
            raise LaunchError(f'the replay ended but the last frame never reached '
                              f'{plan.stop_topic} (see {log_dir}); {plan.record} holds the rest')
        if recorder.returncode != 0:
            raise LaunchError(f'recorder {describe_exit(recorder.returncode)}: '
                              f'{_last_line(log_dir / "recorder.log")}')
    finally:
        graph.stop()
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
    return plan.images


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
    p.add_argument('--bag', required=True, help='rosbag2 folder or .mcap file to replay')
    p.add_argument('--case', required=True, help='case file (YAML)')
    p.add_argument('--method', default='pnp', help=f'registration method ({", ".join(METHODS)})')
    p.add_argument('--record', help='output bag (rosbag2 mcap); default runs/overlay_<time>')
    p.add_argument('--rate', type=float, default=1.0, help='replay rate (1 = recorded speed)')
    p.add_argument('--params', help='extra ROS parameter file, applied after config/graph.yaml')
    p.add_argument('--clock', action='store_true',
                   help='publish /clock from the bag and run every node with use_sim_time')
    p.add_argument('--log-dir', help='node logs (default ~/.ros/log/overlay_<time>)')
    a = p.parse_args(argv)
    stamp = datetime.now().strftime('overlay_%Y%m%d_%H%M%S')
    log_dir = Path(a.log_dir) if a.log_dir else \
        Path(os.environ.get('ROS_LOG_DIR', Path.home() / '.ros' / 'log')) / stamp
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        plan = plan_graph(a.bag, a.case, method=a.method, record=a.record, rate=a.rate,
                          params=a.params, sim_time=a.clock)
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
    print(f'overlay-launch: {images} images replayed; recorded to {plan.record}',
          file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
