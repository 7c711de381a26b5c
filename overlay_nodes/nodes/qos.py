"""The graph's QoS profiles, named once.

Images are RELIABLE (Fast DDS drops large BEST_EFFORT samples) with a short history: a
slow subscriber keeps only the newest frames, so latest frame wins and nothing queues.
"""
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)

__all__ = ['IMAGE_PUB', 'IMAGE_SUB', 'IMAGE_SUB_DISPLAY', 'STATE', 'LATCHED', 'RECORD']

# Publishers keep a few frames so a reliable recorder can still catch up.
IMAGE_PUB = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=8,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
# Processing stages keep the newest two frames only.
IMAGE_SUB = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
# The compositor must show every frame; it holds images until their registration result
# arrives anyway, so it may absorb a short burst (about 150 ms at 30 fps), never more.
IMAGE_SUB_DISPLAY = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                               reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.VOLATILE)
# Small per-frame results (key points, poses, status, camera_info).
STATE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=30,
                   reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.VOLATILE)
# Progress that a late joiner must still see.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The recorder must not lose anything it can get.
RECORD = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                    reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
