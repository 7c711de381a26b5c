"""The launcher's supervision: a node that dies is restarted, as the plan's policy says."""
from __future__ import annotations

import json
import time

from ..graph import DIAG, DIAGNOSTICS, REPLAY_STATUS, status_name, total_key
from ..errors import LaunchError
from ..io import bagio
from .processes import Graph, last_line
from .restarts import INCOMPLETE_EXIT_CODE, RestartPolicy, describe_exit

__all__ = ['Supervisor']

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

        from ..nodes import qos
        self.node, self.graph, self.progress = node, graph, progress
        self.policy = RestartPolicy(graph.plan.restart, graph.plan.max_restarts)
        self.events: list[dict] = []
        self.last_stamp_ns = 0
        self.diag_pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS.name, qos.STATE)
        node.create_subscription(ReplayStatus, REPLAY_STATUS.name, self._on_replay,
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
                raise LaunchError(f'{why}: {last_line(self.graph.log_dir / f"{name}.log")}')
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
            level=DiagnosticStatus.WARN, name=status_name('launcher'),
            hardware_id='overlay_nodes',
            message=f'restarted {event["node"]} ({event["exit"]})',
            values=[KeyValue(key=k, value=str(event[k])) for k in
                    ('node', 'exit_code', 'restart', 'time_ns', 'pid')] +
            [KeyValue(key=total_key(DIAG.restarts),
                      value=str(len(self.events)))])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.diag_pub.publish(msg)
