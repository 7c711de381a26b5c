"""A run on a live camera: which of the camera's image topics to take, and when to stop.

The graph is the replay's without the ingest: the tracker and the compositor subscribe to
the camera driver's topics (under ``--camera-ns``), and the run lasts until SIGINT /
SIGTERM or ``--seconds``.
"""
from __future__ import annotations

import dataclasses
import time

from .. import graph
from ..errors import ConfigError, OverlayError
from ..geometry import CameraModel
from .plan import GraphPlan

__all__ = ['with_camera_transport', 'CalibrationCheck', 'camera_topic', 'recorded_images']


def with_camera_transport(node, plan: GraphPlan, timeout_s: float, progress) -> GraphPlan:
    """The plan with the image topic the camera publishes: compressed where it publishes
    both (it costs the nodes less to receive); ConfigError when none appears in time."""
    import rclpy
    names = {t: graph.resolve(t.path, plan.namespace) for t in (graph.COMPRESSED, graph.IMAGE)}
    progress(f'waiting for a camera on {" or ".join(names.values())}')
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
        for topic, name in names.items():
            if node.get_publishers_info_by_topic(name):
                image_topic = topic.path
                topics = (image_topic,) + tuple(t for t in plan.record_topics
                                                if t not in (graph.IMAGE.path,
                                                             graph.COMPRESSED.path))
                return dataclasses.replace(plan, image_topic=image_topic,
                                           record_topics=topics)
    raise ConfigError(f'no camera publishes on {" or ".join(names.values())} '
                      f'(waited {timeout_s:.0f} s); check --camera-ns')


class CalibrationCheck:
    """The live camera's first camera_info (each eye's, with ``--stereo``), checked as a
    replay checks its bag's: a lens the graph cannot draw through (``equidistant``) or no
    valid intrinsics end the run as a configuration error, where the nodes alone would
    skip every frame.

    Subscribed best effort (it matches reliable publishers too) once the graph runs, so
    that a driver waiting for the graph's subscribers is not waited for in turn; each
    subscription is closed once its first message is checked.
    """

    def __init__(self, node, plan: GraphPlan) -> None:
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo
        self._node, self._rectified = node, plan.rectified
        topics = [graph.resolve(graph.CAMERA_INFO.path, ns)
                  for ns in (plan.namespace, *((plan.stereo,) if plan.stereo else ()))]
        self._received: dict[str, object] = {}
        self._subs = {t: node.create_subscription(
            CameraInfo, t, lambda msg, t=t: self._received.setdefault(t, msg),
            qos_profile_sensor_data) for t in topics}

    def __call__(self) -> None:
        """ConfigError once a received camera_info describes a camera the graph refuses."""
        for topic in [t for t in self._subs if t in self._received]:
            self._node.destroy_subscription(self._subs.pop(topic))
            try:
                CameraModel.from_info(self._received[topic], rectified=self._rectified)
            except OverlayError as exc:
                raise ConfigError(f'{topic}: {exc}') from None


def camera_topic(plan: GraphPlan) -> str:
    """The image topic the graph takes, fully qualified."""
    return graph.resolve(plan.image_topic, plan.namespace)


def recorded_images(plan: GraphPlan) -> int:
    """How many input images the run's bag holds."""
    from ..io import bagio
    try:
        info = bagio.inspect_bag(plan.record, require_camera=False)
    except OverlayError:       # nothing recorded: the bag was never written
        return 0
    return info.topics.get(graph.resolve(plan.image_topic, plan.namespace), ('', 0))[1]
