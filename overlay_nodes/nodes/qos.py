"""The graph's QoS profiles as rclpy objects, built from their names in :mod:`..graph`.

Images are RELIABLE (Fast DDS drops large BEST_EFFORT samples) with a short history: a
slow subscriber keeps only the newest frames, so latest frame wins and nothing queues.
"""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import graph

__all__ = ['profile', 'IMAGE_PUB', 'IMAGE_SUB', 'IMAGE_SUB_DISPLAY', 'STATE', 'CLOCK',
           'LATCHED', 'record_profile']


def _reliable(depth: int, durability=DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


def profile(name: str) -> QoSProfile:
    """The profile of a QoS name of :data:`overlay_nodes.graph.QOS`."""
    spec = graph.QOS[name]
    return _reliable(spec.depth, DurabilityPolicy.TRANSIENT_LOCAL if spec.latched
                     else DurabilityPolicy.VOLATILE)


IMAGE_PUB = profile('image_pub')
IMAGE_SUB = profile('image_sub')
IMAGE_SUB_DISPLAY = profile('image_sub_display')
STATE = profile('state')
CLOCK = profile('clock')
LATCHED = profile('latched')


def record_profile(publisher_durabilities) -> QoSProfile:
    """The recorder's profile for a topic: deep and reliable, transient local only when
    every publisher offers it (a transient-local request does not match a volatile
    publisher), as ``ros2 bag record`` adapts to what is offered."""
    durabilities = list(publisher_durabilities)
    latched = bool(durabilities) and all(d == DurabilityPolicy.TRANSIENT_LOCAL
                                         for d in durabilities)
    return _reliable(graph.QOS['record'].depth, DurabilityPolicy.TRANSIENT_LOCAL if latched
                     else DurabilityPolicy.VOLATILE)
