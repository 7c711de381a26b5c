"""The load benchmark's run: the graph streamed in a loop, watched by a probe node.

The stream and the summary are pure (:mod:`overlay_nodes.evaluation.load`); this part
runs the graph and subscribes to it.
"""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

from ..evaluation.load import STAGES, cpu_s, rss_mb, stage_counts, summarise
from .. import graph
from ..io import bagio

__all__ = ['run_load']


class _Probe:
    """The benchmark's own subscriber: arrival times by stamp and the nodes' counters.

    Latency is taken between the middleware's reception times (``MessageInfo``), not the
    callbacks' clocks, and matched after the run (each overlay with the newest camera_info
    of its stamp received before it), with camera_info in a recorder-deep history: a
    probe starved of CPU by the loaded graph would otherwise add its own delay, or,
    behind on camera_info, measure a looped stamp against the lap before.
    """

    def __init__(self, node, output: graph.Topic = graph.OVERLAY_COMPRESSED):
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import CameraInfo

        from ..nodes.common import msg_class

        from ..nodes import qos
        self.info_at: dict[int, list[int]] = {}     # stamp -> reception times (ns)
        self.overlays: list[tuple[float, int, int]] = []   # (arrival s, stamp, received ns)
        self.totals: dict[str, dict[str, float]] = {}
        self.stage_ms: dict[str, list[float]] = {}   # each second's median compute time
        node.create_subscription(CameraInfo, graph.CAMERA_INFO.path, self._on_info,
                                 qos.record_profile(()))
        self.output = output
        node.create_subscription(msg_class(output.msgtype), output.path, self._on_overlay,
                                 qos.IMAGE_SUB_DISPLAY, raw=True)
        node.create_subscription(DiagnosticArray, graph.DIAGNOSTICS.path, self._on_diag,
                                 qos.STATE)

    def _on_info(self, msg, info) -> None:
        self.info_at.setdefault(bagio.stamp_ns(msg.header.stamp), []).append(
            info['received_timestamp'])

    def _on_overlay(self, raw: bytes, info) -> None:
        msg = bagio.deserialize(raw, self.output.msgtype)
        self.overlays.append((time.monotonic(), bagio.stamp_ns(msg.header.stamp),
                              info['received_timestamp']))

    def latency_ms(self) -> list[tuple[float, float]]:
        """(arrival s, latency ms) of every overlay whose camera_info was received first;
        a looped stamp is measured from its newest lap's camera_info before the overlay."""
        out = []
        for arrival, stamp, received in self.overlays:
            sent = [t for t in self.info_at.get(stamp, ()) if t <= received]
            if sent:
                out.append((arrival, (received - max(sent)) / 1e6))
        return out

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            node = graph.node_of(status.name)
            if graph.DIAG.stage_p50_ms in values:
                self.stage_ms.setdefault(node, []).append(float(values[graph.DIAG.stage_p50_ms]))
            self.totals[node] = graph.totals(values)


def run_load(bag, case, *, method: str = 'pnp', seconds: float = 60.0, log_dir,
             output: graph.Topic = graph.OVERLAY_COMPRESSED, progress=print) -> dict:
    """Replay ``bag`` in a loop through the graph for ``seconds``, watching ``output``
    (the composited overlay, or the layer a display lays over the camera's image); the
    measurements."""
    import rclpy

    from ..errors import LaunchError
    from .plan import plan_graph
    from .processes import Graph, join_graph, wait_ready
    log_dir = Path(log_dir)
    plan = plan_graph(bag, case, method=method, record=log_dir / 'not-recorded')
    plan = dataclasses.replace(plan, record_topics=())
    env = join_graph()
    rclpy.init(args=[])
    node = rclpy.create_node('overlay_load')
    probe = _Probe(node, output)
    running = Graph(plan, log_dir, env, nodes=STAGES)
    running.extra['ingest'] = {'loop': True}
    rss: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    outs: dict[str, list[int]] = {}
    try:
        running.start()
        wait_ready(node, running, 90.0)
        progress(f'{method}: streaming {bag} in a loop for {seconds:.0f} s')
        start = time.monotonic()
        next_sample = start
        while time.monotonic() - start < seconds:
            rclpy.spin_once(node, timeout_sec=0.02)
            running.check_alive()
            if time.monotonic() >= next_sample:
                counts = stage_counts(probe.totals)
                for name, proc in running.procs.items():
                    rss.setdefault(name, []).append(rss_mb(proc.pid))
                    cpu.setdefault(name, []).append(cpu_s(proc.pid))
                    outs.setdefault(name, []).append(counts[name][1])
                cpu.setdefault('probe', []).append(cpu_s(os.getpid()))
                next_sample += 1.0
        running.procs['ingest'].send_signal(2)         # stop the source, let the rest drain
        drain = time.monotonic() + 2.5
        while time.monotonic() < drain:
            rclpy.spin_once(node, timeout_sec=0.02)
        if running.procs['ingest'].poll() is None:
            raise LaunchError('the ingest did not stop')
    finally:
        running.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    return summarise(method, seconds, probe, rss, start, outs,
                     output='layer' if output == graph.OVERLAY_LAYER else 'compressed overlay',
                     cpu=cpu)
