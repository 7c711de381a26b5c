"""What a restarted tracker resumes from, kept in a folder of the run.

Two files, both ``.npz`` without pickles, each replaced atomically so that a reader never
sees half of one:

- ``keyframe.npz``: the key frame (grey) and the cue key points drawn on it, written once
  when the key frame arrives;
- ``view.npz``: the camera and the newest confident pose, rewritten as poses come.

With both, a restarted tracker predicts the cue's view on its first image, without
waiting for the graph to send camera_info or the latched pose again.

Pure: no ROS. Any file that cannot be used is refused with an :class:`OverlayError`
naming it and why; the caller logs it and starts without it.
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from ..errors import OverlayError
from ..geometry import CameraModel, check_rigid

__all__ = ['ResumeState']

KEYFRAME_FILE = 'keyframe.npz'


class ResumeState:
    """The tracker's resume files in ``folder`` for the cue key points ``points_px``."""

    def __init__(self, folder: str | os.PathLike, points_px: np.ndarray):
        self.folder = Path(folder)
        self.points_px = np.asarray(points_px, dtype=np.float64)

    @staticmethod
    def has_keyframe(folder: str | os.PathLike) -> bool:
        """Whether ``folder`` holds a kept key frame (usable or not): a restart."""
        return (Path(folder) / KEYFRAME_FILE).is_file()

    @property
    def keyframe_path(self) -> Path:
        return self.folder / KEYFRAME_FILE

    @property
    def view_path(self) -> Path:
        return self.folder / 'view.npz'

    def save_keyframe(self, gray: np.ndarray) -> None:
        self._write(self.keyframe_path, gray=gray, points_px=self.points_px)

    def save_view(self, camera: CameraModel, T_cam_model: np.ndarray) -> None:
        self._write(self.view_path, K=camera.K, dist=camera.dist,
                    size=np.array([camera.width, camera.height]), T=T_cam_model)

    def load_keyframe(self) -> np.ndarray | None:
        """The key frame, or None when none was kept (a first start)."""
        data = self._read(self.keyframe_path, ('gray', 'points_px'))
        if data is None:
            return None
        gray, points = data['gray'], data['points_px']
        if points.shape != self.points_px.shape or not np.allclose(points, self.points_px):
            raise OverlayError(f'{self.keyframe_path} was made for other key points')
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise OverlayError(f'{self.keyframe_path} holds no grey image')
        return gray

    def load_view(self) -> tuple[CameraModel, np.ndarray] | None:
        """The camera and the newest confident pose, or None when none was kept."""
        data = self._read(self.view_path, ('K', 'dist', 'size', 'T'))
        if data is None:
            return None
        width, height = (int(v) for v in data['size'])
        camera = CameraModel.from_fields(data['K'].ravel(), data['dist'], width, height)
        T = np.asarray(data['T'], dtype=np.float64)
        check_rigid(T, f'the pose in {self.view_path}')
        return camera, T

    def _write(self, path: Path, **arrays) -> None:
        tmp = path.with_name(path.name + '.tmp.npz')
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(tmp, **arrays)
            os.replace(tmp, path)
        except OSError as exc:
            raise OverlayError(f'cannot write {path}: {exc.strerror or exc}') from None

    def _read(self, path: Path, keys: tuple[str, ...]) -> dict | None:
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in keys}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise OverlayError(f'{path} is unreadable: {exc}') from None
