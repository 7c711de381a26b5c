"""The graph's QoS profiles, named once.

Images are RELIABLE (Fast DDS drops large BEST_EFFORT samples) with a short history: a
slow subscriber keeps only the newest frames, so latest frame wins and nothing queues.
"""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ['IMAGE_PUB', 'IMAGE_SUB', 'IMAGE_SUB_DISPLAY', 'STATE', 'LATCHED', 'RECORD']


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
# Small per-frame results (key points, poses, status, camera_info).
STATE = _reliable(30)
# Progress that a late joiner must still see.
LATCHED = _reliable(1, DurabilityPolicy.TRANSIENT_LOCAL)
# The recorder must not lose anything it can get.
RECORD = _reliable(200)
