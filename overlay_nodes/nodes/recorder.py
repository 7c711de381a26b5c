"""Recorder node: writes chosen topics to a rosbag2 mcap bag, as ``ros2 bag record`` would.

Messages are stored as received (serialized, never decoded); a message's log time is the
wall-clock time at which the recorder received it. With ``stop_topic`` and
``stop_after_stamp_ns`` set, the recorder closes the bag and exits once that topic has
delivered that stamp (the launcher's "the last frame went through every stage").
"""
from __future__ import annotations

import time

import rclpy
from rclpy.node import Node

from .. import bagio
from . import qos
from .common import msg_class, spin_node, steady_clock, warm_up


class RecorderNode(Node):
    def __init__(self, **kwargs):
        super().__init__('recorder', **kwargs)
        output = self.declare_parameter('output', '').value
        self.topics = list(self.declare_parameter('topics', ['/registration/pose']).value)
        self.stop_topic = self.declare_parameter('stop_topic', '').value
        self.stop_stamp = int(self.declare_parameter('stop_after_stamp_ns', 0).value)
        if not output:
            raise bagio.BagError('parameter "output" (the bag to write) is empty')
        self.writer = bagio.BagWriter(output)
        warm_up()
        self.counts = {t: 0 for t in self.topics}
        self.subscribed: set[str] = set()
        self.done = False
        self._discover()
        self.create_timer(0.1, self._discover, clock=steady_clock())
        self.get_logger().info(f'recording {len(self.topics)} topics to {output}')

    def _discover(self) -> None:
        """Subscribe to each wanted topic once a publisher shows its type."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self.topics and topic not in self.subscribed and types:
                msgtype = types[0]
                self.writer.add_topic(topic, msgtype)
                self.create_subscription(msg_class(msgtype), topic,
                                         lambda raw, t=topic, m=msgtype: self._on_msg(t, m, raw),
                                         qos.RECORD, raw=True)
                self.subscribed.add(topic)

    def _on_msg(self, topic: str, msgtype: str, raw: bytes) -> None:
        if self.done:
            return
        self.writer.write_raw(topic, time.time_ns(), raw)
        self.counts[topic] += 1
        if topic == self.stop_topic and self.stop_stamp:
            stamp = bagio.stamp_ns(bagio.deserialize(raw, msgtype).header.stamp)
            if stamp >= self.stop_stamp:
                self.done = True
                self.close()
                self.get_logger().info(f'last frame recorded: {self.counts}')
                rclpy.try_shutdown()

    def close(self) -> None:
        self.writer.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None):
    spin_node(RecorderNode, args)


if __name__ == '__main__':
    main()
