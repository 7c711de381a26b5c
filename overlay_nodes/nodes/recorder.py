"""Recorder node: writes chosen topics to a rosbag2 mcap bag, as ``ros2 bag record`` would.

Messages are stored as received (serialized, never decoded); a message's log time is the
wall-clock time at which the recorder received it. With ``stop_topic`` and
``stop_after_stamp_ns`` set, the recorder closes the bag and exits once that topic has
delivered that stamp (the launcher's "the last frame went through every stage"), or, should
that frame never come, once the ingest has finished and ``stop_topic`` stayed silent for
``finish_idle_s``.

A recorder restarted after a crash (``segment`` k > 0, set by the launcher) writes the
segment ``<output>/segment_<k>/``; the launcher joins the segments into one bag at the
end of the run (:mod:`overlay_nodes.io.bag_segments`).
"""
from __future__ import annotations

import sys
import time

import rclpy
from overlay_msgs.msg import ReplayStatus
from rclpy.node import Node

from .. import graph
from ..io import bagio
from ..io.bag_segments import segment_path
from ..launcher.restarts import INCOMPLETE_EXIT_CODE
from . import qos
from .common import (declare_node_settings, msg_class, signals_held, spin_node, steady_clock,
                     warm_up)
from .diagnostics import OK, NodeDiagnostics


class RecorderNode(Node):
    def __init__(self, **kwargs):
        super().__init__('recorder', **kwargs)
        s, = declare_node_settings(self, 'recorder')
        output, segment = s.output, s.segment
        self.topics = list(s.topics)
        self.stop_topic, self.stop_stamp = s.stop_topic, s.stop_after_stamp_ns
        self.finish_idle_s = s.finish_idle_s
        if segment:
            self.get_logger().warning(f'restarted: recording segment {segment} of {output}')
        output = segment_path(output, segment)
        self.writer = bagio.BagWriter(output)
        warm_up()
        self.counts = {t: 0 for t in self.topics}
        self.diag = NodeDiagnostics(self)
        self.diag.set_state(OK, f'recording to {output}')
        self.subscribed: set[str] = set()
        self.done = False
        self.exit_code = 0
        self.finished_at = None                # when the ingest said the replay is over
        self.last_stop_msg = time.monotonic()
        self._discover()
        self.create_timer(0.1, self._tick, clock=steady_clock())
        self.create_subscription(ReplayStatus, graph.REPLAY_STATUS.name, self._on_replay,
                                 qos.LATCHED)
        self.get_logger().info(f'recording {len(self.topics)} topics to {output}')

    def _on_replay(self, msg: ReplayStatus) -> None:
        if msg.finished and self.finished_at is None:
            self.finished_at = time.monotonic()

    def _tick(self) -> None:
        """Stop when the replay is over and the last frame is not coming; else discover."""
        if (self.stop_stamp and self.finished_at is not None and not self.done and
                time.monotonic() - max(self.last_stop_msg, self.finished_at) > self.finish_idle_s):
            self._finish(f'the last frame never reached {self.stop_topic}')
        else:
            self._discover()

    def _discover(self) -> None:
        """Subscribe to each wanted topic once a publisher shows its type and QoS (a
        topic is also seen through the graph's own subscriptions to it, before any
        publisher: a camera's, best effort, would then not match)."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self.topics and topic not in self.subscribed and types:
                publishers = self.get_publishers_info_by_topic(topic)
                if not publishers:
                    continue
                msgtype = types[0]
                self.writer.add_topic(topic, msgtype)
                profile = qos.record_profile(i.qos_profile for i in publishers)
                self.create_subscription(msg_class(msgtype), topic,
                                         lambda raw, t=topic, m=msgtype: self._on_msg(t, m, raw),
                                         profile, raw=True)
                self.subscribed.add(topic)

    def _on_msg(self, topic: str, msgtype: str, raw: bytes) -> None:
        if self.done:
            return
        self.writer.write_raw(topic, time.time_ns(), raw)
        self.counts[topic] += 1
        self.diag.count(graph.DIAG.messages_written)
        if topic == self.stop_topic and self.stop_stamp:
            self.last_stop_msg = time.monotonic()
            stamp = bagio.stamp_ns(bagio.deserialize(raw, msgtype).header.stamp)
            if stamp >= self.stop_stamp:
                self._finish('')

    def _finish(self, problem: str) -> None:
        self.done = True
        self.close()
        if problem:
            self.exit_code = INCOMPLETE_EXIT_CODE
            self.get_logger().error(f'{problem}; stopped after the replay: {self.counts}')
        else:
            self.get_logger().info(f'last frame recorded: {self.counts}')
        rclpy.try_shutdown()

    def close(self) -> None:
        with signals_held():      # a bag cut short here has no footer nor metadata.yaml
            self.writer.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None):
    sys.exit(spin_node(RecorderNode, args))


if __name__ == '__main__':
    main()
