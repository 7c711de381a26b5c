"""A recording set up for the cores to replay frame by frame, in one process: the tracking
session and the registration as the nodes make them, and each frame's true pose. The
tracking suite (:func:`.suite.replay_cores`), the benchmarks that judge the method
whatever the machine's speed, and the tests replay recordings this way; the graph's own
run is ``overlay-launch``.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..case import Case, load_case
from ..geometry import CameraModel, pose_from_msg
from ..imaging import frame_to_gray
from ..io import bagio
from ..registration import FrameResult, RegistrationState
from ..registration.async_hybrid import AsyncHybridRegistrar
from ..registration.pnp import PnPSettings
from ..registration.session import RegistrationSession
from ..settings import RegistrationSettings, SilhouetteSettings
from ..tracking.session import FrameOutcome, TrackingSession
from ..tracking.surface import SurfaceSettings
from ..tracking.tracker import TrackerSettings
from .load import read_stream

__all__ = ['Replay', 'open_replay']

REFINE_WAIT_S = 60.0           # the longest one background refinement is waited for


@dataclass
class Replay:
    """A recording, its camera and truth, and the cores that replay it."""

    case: Case
    camera: CameraModel
    images: list               # the bag's image messages, in order
    stamps: list[int]          # their stamps, ns
    truth: dict[int, np.ndarray]   # stamp ns -> the true T_cam_model
    session: TrackingSession   # key frame: the first image; camera set
    registration: RegistrationSession   # the registration node's; camera set

    @property
    def registrar(self):
        """The registration's registrar (:class:`..registration.PnPRegistrar` for pnp)."""
        return self.registration.registrar

    def frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """``(stamp ns, grey image)`` of every frame in turn, decoded as it is reached."""
        for stamp, msg in zip(self.stamps, self.images):
            yield stamp, frame_to_gray(msg)

    def run(self, every: int = 1) -> Iterator[tuple[int, FrameOutcome, FrameResult]]:
        """``(stamp ns, tracking outcome, registration result)`` of every ``every``-th
        frame in turn (the others skipped, as by a tracker behind its stream): tracked,
        its features' helper work settled, and registered (:meth:`register`)."""
        for stamp, msg in itertools.islice(zip(self.stamps, self.images), 0, None, every):
            outcome = self.session.process(frame_to_gray(msg), stamp)
            self.session.settle()
            yield stamp, outcome, self.register(stamp, outcome)

    def register(self, stamp: int, outcome: FrameOutcome) -> FrameResult:
        """The frame stamped ``stamp``, tracked (``outcome``), registered on the cue and
        the surface features as the registration node does it; a REGISTERED pose is the
        tracking session's confident pose from then on. ``async_hybrid``'s refinement of
        the frame is waited for (each refinement finished before the next frame: the
        graph's best case, whatever the machine's speed)."""
        surface = outcome.surface
        result = self.registration.register(outcome.result.points, outcome.result.visible,
                                            None if surface is None else
                                            (surface.pixels, surface.points), stamp / 1e9)
        if isinstance(self.registrar, AsyncHybridRegistrar) and \
                not self.registrar.wait_idle(REFINE_WAIT_S):
            raise TimeoutError(f'no refinement within {REFINE_WAIT_S:g} s')
        if result.state == RegistrationState.REGISTERED:
            self.session.set_confident_pose(result.T_cam_model, stamp / 1e9)
        return result


def open_replay(bag, case_path, *, surface: SurfaceSettings = SurfaceSettings(),
                tracking: TrackerSettings = TrackerSettings(),
                frames: int | None = None, method: str = 'pnp',
                pnp: PnPSettings = PnPSettings()) -> Replay:
    """The first ``frames`` images (all when None) of ``bag`` with the case at
    ``case_path``, tracked with ``tracking`` and ``surface``, registered by ``method``
    with ``pnp`` (the graph's default settings).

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
    registration = RegistrationSession(case, RegistrationSettings(method=method),
                                       pnp, SilhouetteSettings())
    registration.set_camera(camera)
    poses = {stamp: pose_from_msg(msg.pose) for stamp, msg in truth.items()}
    return Replay(case, camera, images, stamps, poses, session, registration)
