"""rosbag2 (mcap) reading and writing with rosbags, including the project's own types.

No ROS runtime is needed: the standard Jazzy types come with rosbags and the project's
``overlay_msgs`` are registered from the same ``.msg`` files the interface package builds.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from .. import graph
from ..errors import BagError
from ..resources import msg_dir

__all__ = ['typestore', 'serialize', 'deserialize', 'BagInfo', 'inspect_bag', 'iter_messages',
           'BagWriter', 'stamp_ns', 'make_header']

OWN_PACKAGE = 'overlay_msgs'


@functools.lru_cache(maxsize=1)
def typestore():
    """The Jazzy typestore with ``overlay_msgs`` registered."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(msg_dir().glob('*.msg')):
        types.update(get_types_from_msg(path.read_text(), f'{OWN_PACKAGE}/msg/{path.stem}'))
    store.register(types)
    return store


def serialize(msg, msgtype: str) -> bytes:
    """CDR bytes of a rosbags message (what rclpy publishes for a raw publisher)."""
    return bytes(typestore().serialize_cdr(msg, msgtype))


def deserialize(raw, msgtype: str):
    """A rosbags message from CDR bytes (array fields are zero-copy numpy views)."""
    return typestore().deserialize_cdr(raw, msgtype)


def stamp_ns(stamp) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``-like object."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def make_header(t_ns: int, frame_id: str):
    """A rosbags ``std_msgs/Header``."""
    types = typestore().types
    stamp = types['builtin_interfaces/msg/Time'](sec=int(t_ns // 1_000_000_000),
                                                  nanosec=int(t_ns % 1_000_000_000))
    return types['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)


@dataclass(frozen=True)
class BagInfo:
    """What a bag holds, as far as the graph cares."""

    path: Path
    topics: dict            # topic -> (msgtype, count)
    image_topic: str        # the image topic replayed (raw preferred)
    image_count: int
    duration_s: float


def _open(path: Path) -> AnyReader:
    if not path.exists():
        raise BagError(f'bag {path} does not exist')
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as exc:  # rosbags raises many kinds on damaged files
        raise BagError(f'bag {path} cannot be opened ({type(exc).__name__}: {exc})') from None
    return reader


def inspect_bag(path, *, require_camera: bool = True) -> BagInfo:
    """Check that a bag can drive the graph.

    Args:
        path: a rosbag2 directory or a single ``.mcap`` file.
        require_camera: insist on an image topic and camera_info.

    Returns:
        What the bag holds.

    Raises:
        BagError: the bag is unreadable or lacks images or camera_info.
    """
    path = Path(path)
    reader = _open(path)
    try:
        topics = {}
        for conn in reader.connections:
            msgtype, count = topics.get(conn.topic, (conn.msgtype, 0))
            if msgtype != conn.msgtype and conn.msgcount and count:
                raise BagError(f'bag {path}: topic {conn.topic} holds two message types, '
                               f'{msgtype} and {conn.msgtype}')
            topics[conn.topic] = (msgtype if count else conn.msgtype, count + conn.msgcount)
        duration = (reader.end_time - reader.start_time) / 1e9 if topics else 0.0
    finally:
        reader.close()
    image_topic = next((t for t in (graph.IMAGE.path, graph.COMPRESSED.path)
                        if topics.get(t, (0, 0))[1]),
                       '')
    if require_camera:
        if not image_topic:
            raise BagError(f'bag {path} has no images on {graph.IMAGE.path} or '
                           f'{graph.COMPRESSED.path}')
        if not topics.get(graph.CAMERA_INFO.path, (0, 0))[1]:
            raise BagError(f'bag {path} has no {graph.CAMERA_INFO.path} message')
    count = topics[image_topic][1] if image_topic else 0
    return BagInfo(path, topics, image_topic, count, duration)


def iter_messages(path, topics=None) -> Iterator[tuple[str, str, int, bytes]]:
    """Yield ``(topic, msgtype, log_time_ns, rawdata)`` in log-time order.

    Raises:
        BagError: when the bag cannot be read to its end (truncated or corrupt).
    """
    path = Path(path)
    reader = _open(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        try:
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, t_ns, raw
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f'bag {path} cannot be read to its end '
                           f'({type(exc).__name__}: {exc})') from None
    finally:
        reader.close()


class BagWriter:
    """A rosbag2 mcap bag being written; topics are added on first use."""

    def __init__(self, path, *, types: dict | None = None):
        path = Path(path)
        if path.exists():
            raise BagError(f'output bag {path} exists already; choose a new path')
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._writer = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {}
        for topic, msgtype in (types or {}).items():
            self.add_topic(topic, msgtype)

    def add_topic(self, topic: str, msgtype: str) -> None:
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=typestore())

    def write_raw(self, topic: str, t_ns: int, raw: bytes) -> None:
        self._writer.write(self._connections[topic], int(t_ns), raw)

    def write(self, topic: str, t_ns: int, msg, msgtype: str) -> None:
        self.add_topic(topic, msgtype)
        self.write_raw(topic, t_ns, typestore().serialize_cdr(msg, msgtype))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()
