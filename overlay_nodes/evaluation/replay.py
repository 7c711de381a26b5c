"""A recording set up for the cores to replay frame by frame, in one process: the tracking
session and the PnP registrar as the nodes make them, and each frame's true pose. The
tracking suite (:func:`.suite.replay_cores`), the benchmarks that judge the method
whatever the machine's speed, and the tests replay recordings this way; the graph's own
run is ``overlay-launch``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..case import Case, cast_cue_points, load_case
from ..geometry import CameraModel, pose_from_msg
from ..imaging import frame_to_gray
from ..io import bagio
from ..registration import FrameResult, PnPRegistrar, RegistrationState
from ..tracking.session import FrameOutcome, TrackingSession
from ..tracking.surface import SurfaceSettings
from ..tracking.tracker import TrackerSettings
from .load import read_stream

__all__ = ['Replay', 'open_replay']


@dataclass
class Replay:
    """A recording, its camera and truth, and the cores that replay it."""

    case: Case
    camera: CameraModel
    images: list               # the bag's image messages, in order
    stamps: list[int]          # their stamps, ns
    truth: dict[int, np.ndarray]   # stamp ns -> the true T_cam_model
    session: TrackingSession   # key frame: the first image; camera set
    registrar: PnPRegistrar    # the case's cue, cast at the case's key-frame pose

    def frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """``(stamp ns, grey image)`` of every frame in turn, decoded as it is reached."""
        for stamp, msg in zip(self.stamps, self.images):
            yield stamp, frame_to_gray(msg)

    def register(self, stamp: int, outcome: FrameOutcome) -> FrameResult:
        """The frame stamped ``stamp``, tracked (``outcome``), registered by PnP on the cue
        and the surface features as the registration node does it; a REGISTERED pose is
        the tracking session's confident pose from then on."""
        surface = outcome.surface
        result = self.registrar.register(outcome.result.points, outcome.result.visible,
                                         self.camera, None if surface is None else
                                         (surface.pixels, surface.points))
        if result.state == RegistrationState.REGISTERED:
            self.session.set_confident_pose(result.T_cam_model, stamp / 1e9)
        return result


def open_replay(bag, case_path, *, surface: SurfaceSettings = SurfaceSettings(),
                tracking: TrackerSettings = TrackerSettings(),
                frames: int | None = None) -> Replay:
    """The first ``frames`` images (all when None) of ``bag`` with the case at
    ``case_path``, tracked with ``tracking`` and ``surface``.

    Raises:
        BagError: the bag has no camera_info or no images.
        CaseError: the case does not load.
    """
    case = load_case(Path(case_path))
    images, info, truth = read_stream(bag, frames)
    camera = CameraModel.from_info(info)
    stamps = [bagio.stamp_ns(m.header.stamp) for m in images]
    session = TrackingSession(case, tracking, keyframe_stamp_ns=stamps[0],
                              surface=surface)
    session.set_camera(camera)
    registrar = PnPRegistrar(np.concatenate(cast_cue_points(case, camera)),
                             case.keyframe_T_cam_model)
    poses = {stamp: pose_from_msg(msg.pose) for stamp, msg in truth.items()}
    return Replay(case, camera, images, stamps, poses, session, registrar)
