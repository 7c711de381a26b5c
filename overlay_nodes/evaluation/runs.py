"""Reads a recorded graph run back: per-frame stamps, log times, poses and status."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import graph
from ..io import bagio
from ..errors import OverlayError
from ..geometry import pose_from_msg
from .metrics import tre_mm

__all__ = ['FrameRecord', 'RecordedRun', 'read_run', 'read_diagnostics', 'INPUT_TOPICS',
           'recorded_namespace']

INPUT_TOPICS = (graph.IMAGE.path, graph.COMPRESSED.path)
OVERLAY_TOPICS = (graph.OVERLAY.path, graph.OVERLAY_COMPRESSED.path)


@dataclass
class FrameRecord:
    """What the recorder saw of one source image (log times in wall-clock ns)."""

    stamp_ns: int
    log_ns: dict = field(default_factory=dict)   # topic -> log time of its message
    T_est: np.ndarray | None = None
    T_true: np.ndarray | None = None
    status: object | None = None                 # rosbags RegistrationStatus
    keypoints: object | None = None              # rosbags TrackedKeypoints


@dataclass
class RecordedRun:
    path: Path
    frames: list[FrameRecord]                    # in stamp order, one per input image
    topics: dict                                 # topic -> message count
    skipped: list = field(default_factory=list)  # poses that are not poses, each named

    def log_times(self, topic: str) -> np.ndarray:
        """(N,) log time of ``topic`` per frame, NaN where it is missing."""
        return np.array([f.log_ns.get(topic, np.nan) for f in self.frames], dtype=np.float64)

    def tre_mm(self, targets: np.ndarray) -> list[float]:
        """The TRE (mm, over ``targets`` in the model frame) of every frame that has both
        an estimate and a true pose, in stamp order."""
        return [tre_mm(f.T_est, f.T_true, targets) for f in self.frames
                if f.T_est is not None and f.T_true is not None]


def recorded_namespace(topics) -> str:
    """The camera namespace a run was recorded under (``overlay-launch --camera-ns``), by
    where its poses are; '' for the root."""
    for topic in topics:
        if topic.endswith('/' + graph.POSE.name) and topic != graph.POSE.path:
            return topic[:-len(graph.POSE.name) - 1]
    return ''


def read_run(path) -> RecordedRun:
    """Group a recorded bag by image stamp. The last pose of a stamp counts (contract).
    A run recorded under a camera namespace is read by the interface's names."""
    path = Path(path)
    info = bagio.inspect_bag(path, require_camera=False)
    ns = recorded_namespace(info.topics)
    counts: dict[str, int] = {}
    for topic, (_, count) in info.topics.items():
        name = graph.interface_path(topic, ns)
        counts[name] = counts.get(name, 0) + count
    image_topic = next((t for t in INPUT_TOPICS if counts.get(t)), '')
    by_stamp: dict[int, FrameRecord] = {}
    images: list[int] = []
    skipped: list[str] = []
    for topic, msgtype, log_ns, raw in bagio.iter_messages(path):
        topic = graph.interface_path(topic, ns)
        if topic == graph.CAMERA_INFO.path:
            continue
        msg = bagio.deserialize(raw, msgtype)
        stamp = bagio.stamp_ns(msg.header.stamp) if hasattr(msg, 'header') else None
        if stamp is None:
            continue
        rec = by_stamp.setdefault(stamp, FrameRecord(stamp))
        rec.log_ns.setdefault(topic, log_ns)
        if topic == image_topic:
            images.append(stamp)
        elif topic in (graph.POSE.path, graph.GROUND_TRUTH.path):
            try:
                T = pose_from_msg(msg.pose)
            except OverlayError as exc:     # counted and named, the rest still read
                skipped.append(f'{topic} at {stamp} ns: {exc}')
                continue
            if topic == graph.POSE.path:
                rec.T_est = T
            else:
                rec.T_true = T
        elif topic == graph.STATUS.path:
            rec.status = msg
        elif topic == graph.KEYPOINTS.path:
            rec.keypoints = msg
    frames = [by_stamp[s] for s in sorted(set(images))]
    return RecordedRun(path, frames, counts, skipped)


def read_diagnostics(path) -> list[tuple[int, str, dict]]:
    """``(log time ns, status name, {key: value})`` of every recorded ``/diagnostics``
    status, in log order."""
    out = []
    for _, msgtype, log_ns, raw in bagio.iter_messages(path, [graph.DIAGNOSTICS.path]):
        # /diagnostics is global, under a camera namespace too
        for status in bagio.deserialize(raw, msgtype).status:
            out.append((log_ns, status.name, {kv.key: kv.value for kv in status.values}))
    return out
