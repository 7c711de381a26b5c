"""The graph's QoS profiles, named once.

Images are RELIABLE (Fast DDS drops large BEST_EFFORT samples) with a short history: a
slow subscriber keeps only the newest frames, so latest frame wins and nothing queues.
"""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ['IMAGE_PUB', 'IMAGE_SUB', 'IMAGE_SUB_DISPLAY', 'STATE', 'CLOCK', 'LATCHED',
           'record_profile']


def _reliable(depth: int, durability=DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


# Publishers keep a few frames so a reliable recorder can still catch up.
IMAGE_PUB = _reliable(8)
# Processing stages keep the newest two frames only.
IMAGE_SUB = _reliable(2)
# The compositor must show every frame; it holds images until their registration result
# arrives anyway, so it may absorb a short burst (about 150 ms at 30 fps), never more.
IMAGE_SUB_DISPLAY = _reliable(5)
# Small per-frame results (key points, poses, status, camera_info). Volatile, so that any
# publisher matches (a transient-local request would refuse volatile camera drivers).
STATE = _reliable(30)
CLOCK = _reliable(10)
# Progress that a late joiner must still see.
LATCHED = _reliable(1, DurabilityPolicy.TRANSIENT_LOCAL)


def record_profile(publisher_durabilities) -> QoSProfile:
    """The recorder's profile for a topic: deep and reliable, transient local only when
    every publisher offers it (a transient-local request does not match a volatile
    publisher), as ``ros2 bag record`` adapts to what is offered."""
    durabilities = list(publisher_durabilities)
    latched = bool(durabilities) and all(d == DurabilityPolicy.TRANSIENT_LOCAL
                                         for d in durabilities)
    return _reliable(200, DurabilityPolicy.TRANSIENT_LOCAL if latched
                     else DurabilityPolicy.VOLATILE)
