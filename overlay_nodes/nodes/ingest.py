"""Ingest node: replays a recorded surgery (bag) or a video file onto the graph's topics.

Publishes with the recorded stamps, like ``ros2 bag play``: every recorded topic, raw
images decoded from a compressed bag (while ``/endoscope/image_raw`` has a subscriber),
camera_info stamped like its image, optionally ``/clock``; and ``ingest/replay_status``
(latched) with its progress.
"""
from __future__ import annotations

import queue
import threading
import time

import rclpy
from overlay_msgs.msg import ReplayStatus
from rclpy.duration import Duration
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from .. import graph
from ..errors import BagError, OverlayError
from ..io.replay import BagReplay, VideoReplay
from . import qos
from .common import declare_node_settings, msg_class, spin_node
from .diagnostics import ERROR, OK, NodeDiagnostics

_IMAGE_TYPES = {'sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage'}


_INTERFACE = {t.path for t in (graph.IMAGE, graph.COMPRESSED, graph.CAMERA_INFO,
                               graph.GROUND_TRUTH)}


class IngestNode(Node):
    def __init__(self, **kwargs):
        super().__init__('ingest', **kwargs)
        self.source_settings, self.settings = declare_node_settings(self, 'ingest')
        src = self.source_settings
        self.expected = src.expected()
        bag, video = src.bag, src.video
        if bag:
            self.source = BagReplay(bag, self.settings, want_raw=self._raw_wanted)
        else:
            self.source = VideoReplay(video, src.camera_info_url,
                                      settings=self.settings, frame_id=src.frame_id)
        # Keyed by the bag's names. The interface's topics are published relative, so that
        # a camera namespace applies; others (a second eye's /right/...) as recorded.
        self.pubs = {}
        skipped = self.source.skipped() if isinstance(self.source, BagReplay) else {}
        for topic, msgtype in self.source.topics().items():
            try:
                kind = msg_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                skipped[topic] = f'its type {msgtype} is not installed here'
                continue
            self.pubs[topic] = self.create_publisher(
                kind, topic.lstrip('/') if topic in _INTERFACE else topic,
                qos.IMAGE_PUB if msgtype in _IMAGE_TYPES else qos.STATE)
        for topic, why in skipped.items():
            self.get_logger().warning(f'bag topic {topic} is not replayed: {why}')
        self.clock_pub = (self.create_publisher(Clock, graph.CLOCK.name, qos.CLOCK)
                          if self.settings.publish_clock else None)
        self.status_pub = self.create_publisher(ReplayStatus, graph.REPLAY_STATUS.name,
                                                qos.LATCHED)
        self.diag = NodeDiagnostics(self)
        self.diag.set_state(OK, 'waiting for the start')
        self._started = threading.Event()
        self.create_service(Trigger, '~/' + graph.START_SERVICE, self._on_start)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        if src.autostart:
            self._started.set()
        self.get_logger().info(f'ready: {self.source.images_total} images from '
                               f'{bag or video} at rate {self.settings.rate}')

    def _raw_wanted(self) -> bool:
        pub = self.pubs.get(graph.IMAGE.path)
        return pub is not None and pub.get_subscription_count() > 0

    def _on_start(self, request, response):
        response.success = not self._started.is_set()
        response.message = 'started' if response.success else 'already running'
        self._started.set()
        return response

    def _publish_status(self, published: int, stamp_ns: int, finished: bool) -> None:
        msg = ReplayStatus()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.images_published = published
        msg.images_total = self.source.images_total
        msg.finished = finished
        self.status_pub.publish(msg)

    def _produce(self, out: queue.Queue, start_wall_ns: int) -> None:
        try:
            batches = (self.source.batches() if isinstance(self.source, BagReplay)
                       else self.source.batches(start_wall_ns))
            for batch in batches:
                out.put(batch)
        except OverlayError as exc:
            out.put(exc)
        except Exception as exc:    # a message the bag's own type does not read: named
            out.put(BagError(f'a message cannot be read ({type(exc).__name__}: {exc})'))
        out.put(None)

    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.source_settings.wait_timeout_s
        while rclpy.ok():
            missing = {t: n for t, n in self.expected.items()
                       if t in self.pubs and self.pubs[t].get_subscription_count() < n}
            if not missing:
                return
            if time.monotonic() > deadline:
                self.get_logger().warning(f'starting although not every subscriber matched: '
                                          f'{missing}')
                return
            time.sleep(0.02)

    def _wait_acked(self, timeout_s: float = 1.0) -> None:
        """Until every subscriber (the tracker and compositor) has the first frame, raw or
        compressed (or a timeout)."""
        for topic in (graph.COMPRESSED.path, graph.IMAGE.path):
            pub = self.pubs.get(topic)
            if pub is not None and pub.get_subscription_count() > 0 and \
                    not pub.wait_for_all_acked(Duration(seconds=timeout_s)):
                self.get_logger().warning(f'the first frame on {topic} was not '
                                          f'acknowledged within {timeout_s} s')

    def _run(self) -> None:
        self._started.wait()
        self._wait_for_subscribers()
        self._publish_status(0, 0, False)
        batches: queue.Queue = queue.Queue(maxsize=2)   # decoded just ahead of their due time
        threading.Thread(target=self._produce, args=(batches, time.time_ns()),
                         daemon=True).start()
        published, last_stamp, start = 0, 0, None
        while rclpy.ok():
            batch = batches.get()
            if batch is None:
                break
            if isinstance(batch, OverlayError):
                self.get_logger().error(f'replay stopped: {batch}')
                self.diag.set_state(ERROR, f'replay stopped: {batch}')
                break
            if start is None:   # the clock starts with the first decoded batch: no burst
                start = time.monotonic() - batch.due_s
            delay = start + batch.due_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if self.clock_pub is not None:
                clock = Clock()
                clock.clock.sec, clock.clock.nanosec = divmod(batch.time_ns, 1_000_000_000)
                self.clock_pub.publish(clock)
            for out in batch.messages:
                if out.topic in self.pubs:
                    self.pubs[out.topic].publish(out.raw)
            if batch.image_stamp_ns is not None and published == 0:
                # The first frame is often the key frame: make sure every subscriber has it
                # (a newly matched reader can take a few hundred milliseconds to receive),
                # then go on at the recorded pace from here.
                self._wait_acked()
                start = time.monotonic() - batch.due_s
            if batch.image_stamp_ns is not None:
                published += 1
                self.diag.count(graph.DIAG.images_out)
                self.diag.set_state(OK, f'replaying: {published} images')
                last_stamp = batch.image_stamp_ns
                self._publish_status(published, last_stamp, False)   # a restart resumes here
        self._publish_status(published, last_stamp, True)
        if self.diag.level != ERROR:
            self.diag.set_state(OK, f'finished: {published} images')
        self.get_logger().info(f'replay finished: {published} images published')


def main(args=None):
    spin_node(IngestNode, args)


if __name__ == '__main__':
    main()
