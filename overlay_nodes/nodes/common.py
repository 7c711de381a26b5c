"""Helpers shared by the node shells: settings from parameters, messages, spinning."""
from __future__ import annotations

import contextlib
import dataclasses
import importlib
import os
import signal
import threading
import typing

import cv2
import numpy as np
import rclpy
import rclpy.executors
import rclpy.utilities
from geometry_msgs.msg import Pose
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from ..io import bagio
from ..errors import OverlayError
from ..geometry import quaternion_from_pose
from ..imaging import encode_jpeg, frame_to_gray, frame_to_rgb, rgb_to_image_fields
from ..settings import NODE_PARAMETERS
from . import qos

__all__ = ['declare_settings', 'declare_node_settings', 'spin_node', 'pose_to_msg',
           'stamp_ns', 'raw_image', 'warm_up', 'warm_up_serializers',
           'msg_class', 'steady_clock', 'when_spinning', 'ImageOutputs', 'image_msg',
           'ros_header', 'signals_held']


def declare_settings(node, cls, prefix: str = ''):
    """Declare one parameter per dataclass field (default = field default) and build ``cls``.

    The dataclass validates itself in ``__post_init__``; its errors name the parameter.
    """
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        name = f'{prefix}{f.name}'
        default = f.default
        if isinstance(default, tuple):
            default = list(default)
        node.declare_parameter(name, default, ParameterDescriptor(
            description=f'{cls.__name__}.{f.name} ({hints[f.name]})'))
        value = node.get_parameter(name).value
        if hints[f.name] is float and isinstance(value, int):
            value = float(value)
        values[f.name] = tuple(value) if isinstance(f.default, tuple) else value
    return cls(**values)


def declare_node_settings(node, name: str | None = None) -> tuple:
    """Declare every parameter group of the node (:data:`overlay_nodes.settings.
    NODE_PARAMETERS`, by the node's name unless given) and build them, in that order."""
    return tuple(declare_settings(node, cls, prefix)
                 for cls, prefix in NODE_PARAMETERS[name or node.get_name()])


def make_executor(kind: str = 'events'):
    """``'events'``: rclpy's C++ events executor (``rclpy.experimental``, in Jazzy's
    rclpy 7), far less overhead per message than the Python executors; ``'single'``: the
    classic ``SingleThreadedExecutor`` (``OVERLAY_EXECUTOR=single`` forces it everywhere)."""
    if kind == 'single' or os.environ.get('OVERLAY_EXECUTOR') == 'single':
        return rclpy.executors.SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor
    return EventsExecutor()


def spin_node(node_cls, args=None, *, executor: str = 'events') -> int:
    """The Jazzy main-loop idiom; a bad start-up configuration is one error line.

    Spins with ``spin_once`` until shutdown: the events executor's ``spin()`` did not
    return on SIGINT here. OpenCV runs single-threaded in every node: the graph's
    processes already share the cores, and per-call thread pools only add contention.

    Returns the node's ``exit_code`` attribute (0 if it has none), for ``sys.exit``. It
    finalises the default rclpy context on the way out: one call per process."""
    cv2.setNumThreads(1)
    rclpy.init(args=args)
    node = spinner = None
    code = 0
    try:
        node = node_cls()
        spinner = make_executor(executor)
        spinner.add_node(node)
        while rclpy.ok():
            spinner.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except OverlayError as exc:
        name = node.get_name() if node is not None else node_cls.__name__
        print(f'[{name}] error: {exc}', flush=True)
        raise SystemExit(2) from None
    finally:
        if spinner is not None:
            spinner.shutdown()
        if node is not None:
            code = int(getattr(node, 'exit_code', 0))
            node.destroy_node()
        rclpy.try_shutdown()
        # Finalise the context now, not at interpreter exit: that deletes the DDS
        # participant and its shared-memory segment in /dev/shm, which a
        # process forked from the fork server (it ends with os._exit) would leave behind.
        rclpy.utilities.get_default_context().destroy()
    return code


@contextlib.contextmanager
def signals_held():
    """SIGINT and SIGTERM ignored inside (from the main thread; elsewhere a no-op): for
    work that a second signal must not cut short, such as the recorder closing its bag
    (a process group signalled while the launcher forwards the signal too sends two)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in held.items():
            signal.signal(sig, handler)


def stamp_ns(stamp) -> int:
    return bagio.stamp_ns(stamp)


def pose_to_msg(T: np.ndarray) -> Pose:
    q = quaternion_from_pose(T)
    msg = Pose()
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in T[:3, 3])
    (msg.orientation.x, msg.orientation.y, msg.orientation.z,
     msg.orientation.w) = (float(v) for v in q)
    return msg


def raw_image(raw: bytes, msgtype: str = 'sensor_msgs/msg/Image'):
    """Deserialize image bytes from a raw subscription with rosbags: the pixel data stays
    a zero-copy numpy view, cheaper per frame than rclpy's copies."""
    return bagio.deserialize(raw, msgtype)


def warm_up_serializers() -> None:
    """Build the rosbags typestore and its generated image (de)serializers now, not on the
    first frame: it takes long enough for a latest-frame-wins subscription to drop
    frames meanwhile. Pure Python: the fork server does it too
    (:mod:`overlay_nodes.nodes.preload`)."""
    types = bagio.typestore().types
    header = bagio.make_header(0, '')
    for msgtype, msg in (
            ('sensor_msgs/msg/Image', types['sensor_msgs/msg/Image'](
                header=header, height=1, width=1, encoding='mono8', is_bigendian=0, step=1,
                data=np.zeros(1, np.uint8))),
            ('sensor_msgs/msg/CompressedImage', types['sensor_msgs/msg/CompressedImage'](
                header=header, format='jpeg', data=np.zeros(1, np.uint8)))):
        bagio.deserialize(bagio.serialize(msg, msgtype), msgtype)


def warm_up() -> None:
    """The serializers (:func:`warm_up_serializers`, at once if already built) and one JPEG
    encoded and decoded each way the nodes do it."""
    warm_up_serializers()
    header = bagio.make_header(0, '')
    jpeg = bagio.typestore().types['sensor_msgs/msg/CompressedImage'](
        header=header, format='jpeg',
        data=np.frombuffer(encode_jpeg(np.zeros((16, 16, 3), np.uint8)), np.uint8))
    frame_to_rgb(jpeg), frame_to_gray(jpeg)


def msg_class(msgtype: str):
    """The rclpy message class of a type name such as ``sensor_msgs/msg/Image``."""
    pkg, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def steady_clock():
    """A steady clock for the nodes' own housekeeping timers, which must run whether or not
    the graph follows a bag's ``/clock`` (``use_sim_time``)."""
    from rclpy.clock import Clock, ClockType
    return Clock(clock_type=ClockType.STEADY_TIME)


def when_spinning(node, start) -> None:
    """Call ``start()`` from the executor's first turn. Subscriptions created there become
    visible to the graph only once the node is really spinning, so a replay started on
    seeing them cannot send frames into a node still busy starting up."""
    timer = None

    def once():
        timer.cancel()
        start()

    timer = node.create_timer(0.0, once, clock=steady_clock())


def ros_header(source) -> Header:
    """An rclpy ``std_msgs/Header`` with the stamp and frame of ``source`` (any header: a
    rosbags message's, deserialized raw)."""
    header = Header(frame_id=str(source.frame_id))
    header.stamp.sec, header.stamp.nanosec = int(source.stamp.sec), int(source.stamp.nanosec)
    return header


def image_msg(header, fields) -> Image:
    """A ``sensor_msgs/Image`` of ``header`` and the fields of :mod:`..imaging`'s
    ``*_to_image_fields``."""
    msg = Image(header=header, height=fields.height, width=fields.width,
                encoding=fields.encoding, is_bigendian=fields.is_bigendian, step=fields.step)
    msg.data = fields.data
    return msg


class ImageOutputs:
    """An RGB image published raw (``rgb8``) and as JPEG, each only while subscribed, as
    image_transport does.

    Args:
        node: the publishing node.
        raw, jpeg: the two topics (:mod:`overlay_nodes.graph` ``Topic``).
        quality: JPEG quality.
        pool: a thread pool that encodes half of each JPEG (:func:`..imaging.encode_jpeg`).
    """

    def __init__(self, node, raw, jpeg, quality: int, pool=None):
        self.raw = node.create_publisher(Image, raw.name, qos.profile(raw.qos))
        self.jpeg = node.create_publisher(CompressedImage, jpeg.name, qos.profile(jpeg.qos))
        self.quality, self.pool = quality, pool

    def wanted(self) -> bool:
        """Whether anyone subscribes to either topic (else there is nothing to draw)."""
        return self.raw.get_subscription_count() > 0 or self.jpeg.get_subscription_count() > 0

    def publish(self, source_header, rgb: np.ndarray) -> None:
        """Publish ``rgb`` with the stamp and frame of ``source_header`` (any header)."""
        header = ros_header(source_header)
        if self.raw.get_subscription_count() > 0:
            self.raw.publish(image_msg(header, rgb_to_image_fields(rgb)))
        if self.jpeg.get_subscription_count() > 0:
            out = CompressedImage(header=header, format='jpeg')
            out.data = encode_jpeg(rgb, self.quality, pool=self.pool)
            self.jpeg.publish(out)
