"""What the ingest node publishes and when: bag replay (as ``ros2 bag play``) and video files.

Produces batches of serialized messages with their due time; the node shell only sleeps
and publishes. Compressed bag images are also decoded and published raw while someone
subscribes to the raw topic (as image_transport publishes only what is listened to);
camera_info is re-published with every image, carrying that image's header (contract).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from .. import graph
from . import bagio
from .calibration import load_camera_info_url
from ..errors import BagError, ConfigError, OverlayError
from ..imaging import decode_compressed

__all__ = ['ReplaySettings', 'Outgoing', 'Batch', 'BagReplay', 'VideoReplay', 'RATES',
           'check_rate']

CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
IMAGE = 'sensor_msgs/msg/Image'
COMPRESSED = 'sensor_msgs/msg/CompressedImage'

# What the graph's nodes publish: a bag recorded by a run holds these, and they are not
# replayed into a new one (under a camera namespace too).
_OUTPUTS = (graph.KEYPOINTS, graph.CUE_MASK, graph.POSE, graph.STATUS, graph.CONFIDENT_POSE,
            graph.REPLAY_STATUS, graph.OVERLAY, graph.OVERLAY_COMPRESSED, graph.OVERLAY_LAYER,
            graph.DIAGNOSTICS, graph.CLOCK)


def _graph_output(topic: str) -> bool:
    return any(topic == t.path or topic.endswith('/' + t.name.lstrip('/')) for t in _OUTPUTS)


# Replay speeds: from a thousand times slower than recorded (slower would not end in
# any sensible time) to a hundred times faster.
RATES = (1e-3, 100.0)


def check_rate(rate: float, what: str = 'rate') -> None:
    """ConfigError naming ``what`` unless ``rate`` lies in :data:`RATES`."""
    if not RATES[0] <= rate <= RATES[1]:
        raise ConfigError(f'{what} must be in [{RATES[0]:g}, {RATES[1]:g}], got {rate}')


@dataclass(frozen=True)
class ReplaySettings:
    """Replay options (``ros2 bag play`` names where they exist)."""

    rate: float = 1.0
    loop: bool = False
    start_offset_s: float = 0.0
    publish_clock: bool = False
    decode_compressed: bool = True
    # A restarted ingest resumes after the last image its predecessor published: messages
    # stamped up to this (ns) are skipped, on the first lap (0: from the start).
    resume_after_stamp_ns: int = 0

    def __post_init__(self):
        check_rate(self.rate)
        if self.start_offset_s < 0:
            raise ConfigError(f'start_offset_s must be >= 0, got {self.start_offset_s}')


@dataclass(frozen=True)
class Outgoing:
    topic: str
    msgtype: str
    raw: bytes


@dataclass
class Batch:
    """Messages due together, ``due_s`` seconds (wall, after the rate) from replay start."""

    due_s: float
    time_ns: int                       # bag (or acquisition) time of the batch
    messages: list[Outgoing] = field(default_factory=list)
    image_stamp_ns: int | None = None  # set when the batch carries an image


def _camera_info_for(info, header) -> bytes:
    info.header = header
    return bagio.serialize(info, CAMERA_INFO)


def _stamp_or_none(raw, msgtype: str) -> int | None:
    """The header stamp (ns) of a serialized message, None for one without a header."""
    header = getattr(bagio.deserialize(raw, msgtype), 'header', None)
    return None if header is None else bagio.stamp_ns(header.stamp)


class BagReplay:
    """Replays a rosbag2 bag: every topic as recorded, plus decoded images and camera_info.

    ``want_raw`` is asked for each compressed image, just before its decoding (a frame or
    two ahead of its due time): False skips the decoding and the raw image.
    """

    def __init__(self, path, settings: ReplaySettings = ReplaySettings(), *,
                 want_raw: Callable[[], bool] = lambda: True):
        self.path = Path(path)
        self.settings = settings
        self.want_raw = want_raw
        self.info = bagio.inspect_bag(self.path)
        self._camera_info = self._first_camera_info()

    @property
    def images_total(self) -> int:
        return self.info.image_count

    def _first_camera_info(self):
        for _, msgtype, _, raw in bagio.iter_messages(self.path, [graph.CAMERA_INFO.path]):
            return bagio.deserialize(raw, msgtype)
        raise BagError(f'bag {self.path} has no {graph.CAMERA_INFO.path} message')

    def skipped(self) -> dict[str, str]:
        """The bag's topics this replay leaves out, each with why: the graph's own
        outputs (a bag recorded by a run holds them; replayed, they would mix with the new
        run's)."""
        return {t: 'the graph publishes it itself' for t, (_, c) in self.info.topics.items()
                if c and _graph_output(t)}

    def topics(self) -> dict[str, str]:
        """Every topic this replay publishes, with its type."""
        skipped = self.skipped()
        out = {t: m for t, (m, c) in self.info.topics.items() if c and t not in skipped}
        out[graph.CAMERA_INFO.path] = CAMERA_INFO
        if self.info.image_topic == graph.COMPRESSED.path and self.settings.decode_compressed:
            out[graph.IMAGE.path] = IMAGE
        return out

    def batches(self) -> Iterator[Batch]:
        """Every message from the start offset on, lap after lap with ``loop``."""
        s = self.settings
        first, lap_start = None, 0.0
        resume = s.resume_after_stamp_ns
        wanted = list(self.topics())
        while True:
            last_due = None
            for topic, msgtype, t_ns, raw in bagio.iter_messages(self.path, wanted):
                if resume and first is None:
                    stamp = _stamp_or_none(raw, msgtype)
                    if stamp is not None and stamp <= resume:
                        if topic == graph.CAMERA_INFO.path:
                            self._camera_info = bagio.deserialize(raw, msgtype)
                        continue
                if first is None:
                    first = t_ns + int(s.start_offset_s * 1e9)
                if t_ns < first:
                    continue
                last_due = lap_start + (t_ns - first) / 1e9 / s.rate
                if topic == graph.CAMERA_INFO.path:
                    self._camera_info = bagio.deserialize(raw, msgtype)
                    continue     # re-published with each image instead
                batch = Batch(last_due, t_ns, [Outgoing(topic, msgtype, bytes(raw))])
                if topic == self.info.image_topic:
                    self._add_image(batch, topic, msgtype, raw)
                yield batch
            if not s.loop or last_due is None:
                return
            lap_start = last_due + 1.0 / 30 / s.rate   # the next lap one frame later

    def _add_image(self, batch: Batch, topic: str, msgtype: str, raw) -> None:
        msg = bagio.deserialize(raw, msgtype)
        batch.image_stamp_ns = bagio.stamp_ns(msg.header.stamp)
        if topic == graph.COMPRESSED.path and self.settings.decode_compressed and \
                self.want_raw():
            try:
                rgb = decode_compressed(msg)
            except OverlayError as exc:
                raise BagError(f'bag {self.path}: image at {batch.image_stamp_ns} ns: {exc}') \
                    from None
            image = bagio.typestore().types[IMAGE](
                header=msg.header, height=rgb.shape[0], width=rgb.shape[1], encoding='rgb8',
                is_bigendian=0, step=rgb.shape[1] * 3, data=rgb.reshape(-1))
            batch.messages.append(Outgoing(graph.IMAGE.path, IMAGE,
                                           bagio.serialize(image, IMAGE)))
        batch.messages.append(Outgoing(graph.CAMERA_INFO.path, CAMERA_INFO,
                                       _camera_info_for(self._camera_info, msg.header)))


class VideoReplay:
    """A video file as a live-like source: frames at the file's rate, stamped on publish."""

    def __init__(self, path, camera_info_url, *, settings: ReplaySettings = ReplaySettings(),
                 frame_id: str = 'endoscope_optical_frame', fps: float = 0.0):
        self.path = Path(path)
        # A V4L2 device (/dev/videoN, or its number) is read live: every frame is
        # published as it comes, stamped with the time it was read; a file is paced.
        self.device = str(path).startswith('/dev/video') or str(path).isdigit()
        if not self.device and not self.path.is_file():
            raise OverlayError(f'video file {self.path} does not exist')
        self.camera = load_camera_info_url(str(camera_info_url))
        self.settings = settings
        self.frame_id = frame_id
        cap = self._open()
        self.fps = fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
        self.images_total = 0 if self.device else int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()

    def _open(self) -> cv2.VideoCapture:
        if self.device:
            source = int(str(self.path)) if str(self.path).isdigit() else str(self.path)
            cap = cv2.VideoCapture(source, cv2.CAP_V4L2)
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.camera.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.camera.height)
        else:
            cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise OverlayError(f'video {"device" if self.device else "file"} {self.path} '
                               'cannot be opened')
        return cap

    def topics(self) -> dict[str, str]:
        return {graph.IMAGE.path: IMAGE, graph.CAMERA_INFO.path: CAMERA_INFO}

    def batches(self, start_wall_ns: int) -> Iterator[Batch]:
        types = bagio.typestore().types
        cam = self.camera
        info = types[CAMERA_INFO](
            header=bagio.make_header(0, self.frame_id), height=cam.height, width=cam.width,
            distortion_model='plumb_bob', d=cam.dist.copy(), k=cam.K.ravel().copy(),
            r=np.eye(3).ravel(), p=np.column_stack([cam.K, np.zeros(3)]).ravel(),
            binning_x=0, binning_y=0,
            roi=types['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0,
                                                           width=0, do_rectify=False))
        index, lap_due = 0, 0.0
        start = time.monotonic()
        while True:
            cap = self._open()
            frame = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                if bgr.shape[1] != cam.width or bgr.shape[0] != cam.height:
                    raise OverlayError(f'video frame {frame} is {bgr.shape[1]}x{bgr.shape[0]}, '
                                       f'the calibration says {cam.width}x{cam.height}')
                due = (time.monotonic() - start if self.device
                       else lap_due + frame / self.fps / self.settings.rate)
                t_ns = start_wall_ns + int(due * 1e9)
                header = bagio.make_header(t_ns, self.frame_id)
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                image = types[IMAGE](header=header, height=cam.height, width=cam.width,
                                     encoding='rgb8', is_bigendian=0, step=cam.width * 3,
                                     data=rgb.reshape(-1))
                yield Batch(due, t_ns, [Outgoing(graph.IMAGE.path, IMAGE,
                                                 bagio.serialize(image, IMAGE)),
                                        Outgoing(graph.CAMERA_INFO.path, CAMERA_INFO,
                                                 _camera_info_for(info, header))], t_ns)
                frame += 1
                index += 1
            cap.release()
            if self.device or not self.settings.loop or frame == 0:
                return
            lap_due += frame / self.fps / self.settings.rate
