"""``/diagnostics`` for every node: rates, stage time, drops and state, once a second.

One ``diagnostic_msgs/DiagnosticStatus`` per node (name ``overlay/<node>``), as the ROS
diagnostics tools expect: counters become ``<name> total`` and ``<name> /s`` values, the
stage time its p50/p95 over the period, and the level follows :meth:`set_state`. The
``pid`` and ``ready time ns`` values (wall clock of the node's first executor turn; absent
before it) tell a restarted process from the one it replaced.
"""
from __future__ import annotations

import collections
import os
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from .. import graph
from . import qos
from .common import steady_clock, when_spinning

__all__ = ['NodeDiagnostics', 'OK', 'WARN', 'ERROR']

DIAG = graph.DIAG
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


class NodeDiagnostics:
    """Counters, stage times and a state for one node, published on ``/diagnostics``.

    Thread-safe: nodes count from worker threads too.
    """

    def __init__(self, node, *, period_s: float = 1.0):
        self.node = node
        self.pub = node.create_publisher(DiagnosticArray, graph.DIAGNOSTICS.name, qos.STATE)
        self.lock = threading.Lock()
        self.totals: collections.Counter = collections.Counter()
        self.last_totals: collections.Counter = collections.Counter()
        self.times_ms: list[float] = []
        self.level, self.message = OK, 'starting'
        self.last = time.monotonic()
        self.ready_ns = 0
        node.create_timer(period_s, self.publish, clock=steady_clock())
        when_spinning(node, self._ready)

    def _ready(self) -> None:
        self.ready_ns = time.time_ns()

    def count(self, key: str, n: int = 1) -> None:
        with self.lock:
            self.totals[key] += n

    def stage_time(self, ms: float) -> None:
        with self.lock:
            self.times_ms.append(float(ms))

    def set_state(self, level: int, message: str) -> None:
        with self.lock:
            self.level, self.message = level, message

    def publish(self) -> None:
        now = time.monotonic()
        with self.lock:
            dt = max(now - self.last, 1e-9)
            totals, times = dict(self.totals), np.asarray(self.times_ms)
            rates = {k: (v - self.last_totals.get(k, 0)) / dt for k, v in totals.items()}
            self.last_totals, self.times_ms, self.last = collections.Counter(totals), [], now
            level, message = self.level, self.message
        values = [KeyValue(key=DIAG.pid, value=str(os.getpid()))]
        if self.ready_ns:
            values.append(KeyValue(key=DIAG.ready_ns, value=str(self.ready_ns)))
        for k in sorted(totals):
            values += [KeyValue(key=graph.total_key(k), value=str(totals[k])),
                       KeyValue(key=graph.rate_key(k), value=f'{rates[k]:.2f}')]
        if times.size:
            values += [KeyValue(key=DIAG.stage_p50_ms, value=f'{np.median(times):.2f}'),
                       KeyValue(key=DIAG.stage_p95_ms,
                                value=f'{np.percentile(times, 95):.2f}')]
        status = DiagnosticStatus(level=level, name=graph.status_name(self.node.get_name()),
                                  message=message, hardware_id='overlay_nodes',
                                  values=values)
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub.publish(msg)
