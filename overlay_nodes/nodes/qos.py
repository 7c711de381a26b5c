"""The graph's QoS profiles as rclpy objects, built from their names in :mod:`..graph`.

Images are RELIABLE (Fast DDS drops large BEST_EFFORT samples) with a short history: a
slow subscriber keeps only the newest frames, so latest frame wins and nothing queues.

The camera's topics (image, camera_info) come from a driver in a live graph, which often
publishes best effort (``qos_profile_sensor_data``): their subscriptions take ROS's QoS
overrides (``qos_overrides.<topic>.subscription.reliability``, ``.depth``, ``.history``,
topic fully resolved) and say once, in one line, when a publisher's QoS cannot match.
"""
import copy

from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions

from .. import graph

__all__ = ['profile', 'IMAGE_PUB', 'IMAGE_SUB', 'IMAGE_SUB_DISPLAY', 'STATE', 'CLOCK',
           'LATCHED', 'record_profile', 'camera_subscription']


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


def record_profile(publisher_profiles) -> QoSProfile:
    """The recorder's profile for a topic, given its publishers' profiles: deep; transient
    local only when every publisher offers it (a transient-local request does not match a
    volatile publisher) and best effort when any publisher is (a camera driver's sensor
    data), as ``ros2 bag record`` adapts to what is offered."""
    profiles = list(publisher_profiles)
    latched = bool(profiles) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                     for p in profiles)
    profile = _reliable(graph.QOS['record'].depth, DurabilityPolicy.TRANSIENT_LOCAL if latched
                        else DurabilityPolicy.VOLATILE)
    if any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in profiles):
        profile.reliability = ReliabilityPolicy.BEST_EFFORT
    return profile


def camera_subscription(node, msg_type, topic: str, callback, qos_profile: QoSProfile,
                        **options):
    """A subscription to one of the camera's topics, with QoS overrides declared and an
    incompatible publisher reported once (rclpy's default repeats a warning per
    publisher without saying what to do); the node's ``qos_problems`` maps the topic to
    the policy at fault."""
    problems = node.__dict__.setdefault('qos_problems', {})

    def incompatible(event) -> None:
        name = sub.topic_name
        if name in problems:
            return
        policy = event.last_policy_kind.name.lower().removeprefix('rmw_qos_policy_')
        problems[name] = policy
        hint = ' (best_effort for a sensor-data camera)' if policy == 'reliability' else ''
        node.get_logger().error(
            f'{name}: a publisher offers QoS that this subscription cannot match '
            f'({policy}); no message will arrive. Set the parameter '
            f'qos_overrides.{name}.subscription.{policy}{hint}')
    # A copy: rclpy writes the overrides into the profile it is given, and the module's
    # profiles are shared by every endpoint of the process.
    sub = node.create_subscription(
        msg_type, topic, callback, copy.copy(qos_profile),
        qos_overriding_options=QoSOverridingOptions.with_default_policies(),
        event_callbacks=SubscriptionEventCallbacks(incompatible_qos=incompatible), **options)
    return sub
