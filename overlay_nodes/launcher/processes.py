"""The node processes of a run: their environment, start, restart, CPU time and stop."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from ..graph import START_SERVICE, resolve
from ..errors import LaunchError
from ..resources import config_dir
from .participants import ParticipantIds
from .plan import GraphPlan, node_arguments
from .prefork import (PACKAGE_PARENT, NodeProcess, die_with_parent, node_module,
                      start_fork_server)

__all__ = ['Graph', 'graph_environment', 'join_graph', 'wait_ready', 'last_line',
           'last_warning', 'STOP_TIMEOUT_S']

THREAD_VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')
# A node still running this long after SIGINT at the end of a run is killed.
STOP_TIMEOUT_S = 5.0


def graph_environment(base=None) -> dict:
    """Environment for the graph's processes: the Fast DDS profile and localhost discovery,
    unless the caller configured them."""
    env = dict(os.environ if base is None else base)
    env.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(config_dir() / 'fastdds.xml'))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SYSTEM_DEFAULT')
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    # One BLAS/OpenMP thread per node: the nodes already share the cores, and idle BLAS
    # worker threads spin, burning CPU that the nodes need.
    for var in THREAD_VARS:
        env.setdefault(var, '1')
    env['PYTHONUNBUFFERED'] = '1'
    return env


def join_graph() -> dict:
    """:func:`graph_environment`, with this process's own DDS settings made the same, so
    that its node (the launcher's, a benchmark's probe) meets the graph, and its thread
    counts, which the fork server (:mod:`overlay_nodes.launcher.prefork`) inherits and numpy reads
    on import; call before ``rclpy.init``."""
    env = graph_environment()
    os.environ.update({k: env[k] for k in ('FASTRTPS_DEFAULT_PROFILES_FILE',
                                           'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                           'RMW_IMPLEMENTATION') + THREAD_VARS})
    return env


class Graph:
    """The node processes of one run."""

    def __init__(self, plan: GraphPlan, log_dir: Path, env: dict, nodes=None):
        self.plan, self.log_dir, self.env = plan, log_dir, env
        self.nodes = tuple(plan.nodes if nodes is None else nodes)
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
        args = node_arguments(self.plan, name, {**self.extra.get(name, {}), **(extra or {})})
        env = {**self.env, 'FASTRTPS_DEFAULT_PROFILES_FILE': str(self.ids.profile_for(name))}
        if self.plan.prefork:
            self.procs[name] = NodeProcess(self.fork_server, name, args, log, env)
            return
        # -P: not the working folder first on the path (another checkout there would be
        # the node's code), the folder of the launcher's own overlay_nodes instead.
        env['PYTHONPATH'] = os.pathsep.join([str(PACKAGE_PARENT)] + (
            [env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
        with open(log, 'a') as f:
            self.procs[name] = subprocess.Popen(
                [sys.executable, '-P', '-m', node_module(name), *args], stdout=f,
                stderr=subprocess.STDOUT, env=env, start_new_session=True,
                preexec_fn=die_with_parent)

    def cpu_total(self) -> dict[str, float]:
        """CPU seconds per node over the run, restarted processes included."""
        return {k: self.cpu_s.get(k, 0.0) + self.cpu_before.get(k, 0.0)
                for k in set(self.cpu_s) | set(self.cpu_before)}

    def check_alive(self, *, except_: tuple[str, ...] = ()) -> None:
        for name, proc in self.procs.items():
            if name not in except_ and proc.poll() is not None:
                raise LaunchError(f'node {name} exited with code {proc.returncode}: '
                                  f'{last_line(self.log_dir / f"{name}.log")}')

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> list[str]:
        """SIGINT to every node, SIGKILL to one still running ``timeout_s`` later; the
        names of those killed (a killed node leaves its DDS segment in /dev/shm)."""
        self.sample_cpu()
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        killed = []
        for name, proc in self.procs.items():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                killed.append(name)
        return killed


def last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors='replace').splitlines() if ln.strip()]
    except OSError:
        return '(no log)'
    errors = [ln for ln in lines if 'error' in ln.lower()]
    return (errors or lines or ['(empty log)'])[-1]


# The stages that warn about a frame they skip, in the order a frame goes through them.
_FRAME_STAGES = ('ingest', 'tracker', 'registration', 'compositor')


def last_warning(log_dir: Path) -> str:
    """The newest warning or error of the first stage, in a frame's order, that logged
    one (``'tracker: image skipped: ...'``), or '' when none did: why frames went missing,
    in the launcher's one line."""
    for name in _FRAME_STAGES:
        try:
            lines = (log_dir / f'{name}.log').read_text(errors='replace').splitlines()
        except OSError:
            continue
        warned = [ln for ln in lines if ln.startswith(('[WARN]', '[ERROR]'))]
        if warned:
            # '[WARN] [stamp] [node]: message' -> 'node: message'
            head, _, message = warned[-1].partition(']: ')
            return f'{name}: {message.strip() or head}'
    return ''


def wait_ready(node, graph: Graph, timeout_s: float) -> None:
    """Until every edge of the graph and every recorded topic is subscribed by its node."""
    import rclpy
    from std_srvs.srv import Trigger
    deadline = time.monotonic() + timeout_s
    ns = graph.plan.namespace
    client = node.create_client(Trigger, f'{ns}/ingest/{START_SERVICE}')
    while True:
        graph.check_alive()
        rclpy.spin_once(node, timeout_sec=0.1)
        missing = []
        for topic, subscribers in graph.plan.edges().items():
            have = {i.node_name for i in node.get_subscriptions_info_by_topic(topic)}
            missing += [f'{n} on {topic}' for n in subscribers if n not in have]
        published = {t for t, _ in node.get_topic_names_and_types()}
        for topic in (resolve(t, ns) for t in graph.plan.record_topics):
            if topic in published:
                have = {i.node_name for i in node.get_subscriptions_info_by_topic(topic)}
                if 'recorder' not in have:
                    missing.append(f'recorder on {topic}')
        if not missing and (graph.plan.live or client.service_is_ready()):
            break
        if time.monotonic() > deadline:
            raise LaunchError('the graph did not connect in time; still missing: '
                              + ', '.join(missing or ['the ingest start service']))
    time.sleep(0.5)   # let the last matches settle on the publisher side
    if graph.plan.live:
        return
    future = client.call_async(Trigger.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=5.0)
    if not future.done() or not future.result().success:
        raise LaunchError('the ingest node did not start the replay')
