"""One key-frame initialisation: the frame, the model at a hand-set pose, the drawn cues.

Convention: the pose is ``T_cam_model`` (metres, OpenCV optical frame); pixels ``(u, v)``.
Every operation is a method, so the page and a test drive the same code. Rotations and
moves act about the model's centre in the camera frame, as a user expects of a model on
the screen: drag turns it about the image axes, the arrows slide it in the image plane,
depth moves it along its viewing ray (it shrinks or grows on the screen).
"""
from __future__ import annotations

import dataclasses
import itertools
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import yaml

from .. import graph
from ..io import bagio
from ..case import Case, Cue, cast_rays, load_case
from ..cue_quality import cue_warnings
from ..errors import CaseError, OverlayError
from ..geometry import CameraModel, make_pose
from ..imaging import frame_to_rgb
from ..render.overlay import OverlayModel, render_overlay

__all__ = ['InitSession', 'load_keyframe']

ROTATE_DEG_PER_PX = 0.25
CUE_COLORS = [(40, 255, 80), (80, 200, 255), (255, 120, 255), (255, 220, 60)]


def load_keyframe(bag, index: int, *, rectified: bool = False
                  ) -> tuple[np.ndarray, CameraModel]:
    """Image message ``index`` of a bag (RGB) and the camera_info nearest before it
    (``rectified``: the images are ``image_rect``, the camera is camera_info's ``P``)."""
    info = bagio.inspect_bag(bag)
    if not 0 <= index < info.image_count:
        raise OverlayError(f'--frame {index} is out of range: the bag has '
                           f'{info.image_count} images')
    camera, n = None, -1
    for topic, msgtype, _, raw in bagio.iter_messages(bag, [info.image_topic,
                                                             graph.CAMERA_INFO.path]):
        msg = bagio.deserialize(raw, msgtype)
        if topic == graph.CAMERA_INFO.path:
            camera = CameraModel.from_info(msg, rectified=rectified)
            continue
        n += 1
        if n == index:
            rgb = frame_to_rgb(msg)
            break
    if camera is None:   # camera_info recorded after the image: take the first one
        for _, msgtype, _, raw in bagio.iter_messages(bag, [graph.CAMERA_INFO.path]):
            msg = bagio.deserialize(raw, msgtype)
            camera = CameraModel.from_info(msg, rectified=rectified)
            break
    if rgb.shape[:2] != (camera.height, camera.width):
        raise OverlayError(f'image {index} is {rgb.shape[1]}x{rgb.shape[0]} but camera_info '
                           f'says {camera.width}x{camera.height}')
    return rgb, camera


# The key frame frozen from a live stream, beside the case (PNG: lossless).
KEYFRAME_IMAGE = 'keyframe.png'


class InitSession:
    """The state of one initialisation.

    Args:
        rgb, camera: the key frame and its camera.
        frame_index: the key frame's index in the bag (saved as ``keyframe.index``).
        case_path: the case file to update, or to create when ``model_from`` is given.
        model_from: a case whose model (meshes, colours, targets) a new case starts from;
            its key-frame pose is the starting pose; its meshes are copied beside the new
            case when it is saved (a case keeps its meshes in its own folder).
        save_image: the frame was frozen from a live stream: save it beside the case
            (:data:`KEYFRAME_IMAGE`) as ``keyframe.image``, so that tracking starts from
            it.
    """

    def __init__(self, rgb: np.ndarray, camera: CameraModel, frame_index: int, case_path,
                 *, model_from=None, save_image: bool = False):
        self.rgb, self.camera, self.frame_index = rgb, camera, int(frame_index)
        self.save_image = save_image
        self.case_path = Path(case_path)
        source = self.case_path if model_from is None else Path(model_from)
        self.case: Case = load_case(source)
        self.raw = yaml.safe_load(source.read_text())
        # Meshes to copy beside a new case on save: (source, name in the case's folder).
        self.copies: list[tuple[Path, str]] = []
        if model_from is not None:
            model = []
            for m in self.raw['model']:
                src = source.parent / m['mesh']
                self.copies.append((src, src.name))
                model.append(dict(m, mesh=src.name))
            if len({name for _, name in self.copies}) < len(self.copies):
                raise CaseError(f'the meshes of {source} share file names; they cannot be '
                                'copied into one folder')
            self.raw['model'] = model
        self.units = 1e-3 if self.raw.get('units') == 'mm' else 1.0
        self.model = OverlayModel.from_structures(self.case.structures)
        self.model_centre = self.case.target_mesh().centroid
        self.T = np.asarray(self.case.keyframe_T_cam_model, dtype=np.float64).copy()
        self.cues: list[Cue] = [dataclasses.replace(c) for c in self.case.cues]
        self.message = ''
        self.version = 0

    # --- the pose -------------------------------------------------------------------
    def _centre(self) -> np.ndarray:
        """The registration targets' centroid in the camera frame."""
        return self.T[:3, :3] @ self.model_centre + self.T[:3, 3]

    def _about_centre(self, R: np.ndarray) -> None:
        c = self._centre()
        self.T = make_pose(R @ self.T[:3, :3], R @ (self.T[:3, 3] - c) + c)
        self._changed()

    def rotate(self, dx_px: float, dy_px: float) -> None:
        """Turn the model as if dragged by (dx, dy) pixels on the screen."""
        ry = cv2.Rodrigues(np.array([0.0, np.radians(dx_px * ROTATE_DEG_PER_PX), 0.0]))[0]
        rx = cv2.Rodrigues(np.array([np.radians(-dy_px * ROTATE_DEG_PER_PX), 0.0, 0.0]))[0]
        self._about_centre(rx @ ry)

    def roll(self, degrees: float) -> None:
        """Turn the model about the optical axis through its centre."""
        self._about_centre(cv2.Rodrigues(np.array([0.0, 0.0, np.radians(degrees)]))[0])

    def translate(self, du_px: float, dv_px: float) -> None:
        """Slide the model by (du, dv) pixels in the image plane, at its depth."""
        z = self._centre()[2]
        self.T[0, 3] += du_px * z / self.camera.K[0, 0]
        self.T[1, 3] += dv_px * z / self.camera.K[1, 1]
        self._changed()

    def depth(self, factor: float) -> None:
        """Move the model along its viewing ray to ``factor`` times its distance."""
        if not 0.2 <= factor <= 5.0:
            raise OverlayError(f'depth factor {factor} out of 0.2..5')
        self.T[:3, 3] += (factor - 1.0) * self._centre()
        self._changed()

    def _changed(self) -> None:
        self.version += 1

    def refuse(self, message: str) -> None:
        """Show why an operation was refused (the page re-reads the state)."""
        self.message = message
        self._changed()

    # --- the cues -------------------------------------------------------------------
    def new_cue(self, *, closed: bool = False, width_px: float = 10.0) -> None:
        """Start another cue; points are added to the last one."""
        taken = {c.name for c in self.cues}
        name = next(f'cue{k}' for k in itertools.count(len(self.cues)) if f'cue{k}' not in taken)
        self.cues.append(Cue(name, np.zeros((0, 2)), closed, width_px))
        self._changed()

    def clear_cues(self) -> None:
        self.cues = []
        self._changed()

    def add_point(self, u: float, v: float) -> bool:
        """Add (u, v) to the last cue if its ray hits a registration target; else refuse
        and say so in :attr:`message`."""
        if not self.cues:
            self.new_cue()
        if not (0 <= u < self.camera.width and 0 <= v < self.camera.height):
            self.refuse(f'({u:.0f}, {v:.0f}) is outside the image')
            return False
        hit = self._cast(np.array([[u, v]], float))[0]
        if not np.all(np.isfinite(hit)):
            self.refuse(f'the ray through ({u:.0f}, {v:.0f}) misses the organ at this pose: '
                        'point refused')
            return False
        cue = self.cues[-1]
        self.cues[-1] = dataclasses.replace(cue, points_px=np.vstack([cue.points_px, [u, v]]))
        self.message = ''
        self._changed()
        return True

    def undo_point(self) -> None:
        if self.cues and len(self.cues[-1].points_px):
            cue = self.cues[-1]
            self.cues[-1] = dataclasses.replace(cue, points_px=cue.points_px[:-1])
        elif self.cues:
            self.cues.pop()
        self._changed()

    def _cast(self, pixels: np.ndarray) -> np.ndarray:
        return cast_rays(self.case.target_intersector, self.T, self.camera, pixels)

    def landing(self) -> list[np.ndarray]:
        """Per cue, (N, 3) where each point's ray lands on the model (NaN on a miss)."""
        return [self._cast(c.points_px) for c in self.cues]

    def state(self) -> dict:
        """What the page shows: pose, cues with hits and warnings, the last message."""
        cues = []
        for cue, land in zip(self.cues, self.landing()):
            hits = np.all(np.isfinite(land), axis=1) if len(land) else np.zeros(0, bool)
            warnings = []
            if len(cue.points_px) >= 2 and hits.all():
                warnings = cue_warnings(cue.points_px, cue.closed, land, self.T)
            if 0 < len(cue.points_px) < 4:
                warnings.append(f'{len(cue.points_px)} points: PnP needs at least 4')
            cues.append({'name': cue.name, 'closed': cue.closed, 'width_px': cue.width_px,
                         'points_px': np.round(cue.points_px, 2).tolist(),
                         'hits': hits.tolist(), 'warnings': warnings})
        return {'T_cam_model': np.round(self.T, 9).tolist(), 'cues': cues,
                'message': self.message, 'version': self.version,
                'width': self.camera.width, 'height': self.camera.height,
                'frame': self.frame_index, 'case': str(self.case_path)}

    # --- the picture and the file ------------------------------------------------------
    def render(self) -> np.ndarray:
        """The key frame with the model at the current pose and the cues (RGB)."""
        out = render_overlay(self.rgb, self.camera, self.model, self.T)
        for i, (cue, land) in enumerate(zip(self.cues, self.landing())):
            color = CUE_COLORS[i % len(CUE_COLORS)]
            pts = np.round(cue.points_px).astype(np.int32)
            if len(pts) >= 2:
                cv2.polylines(out, [pts.reshape(-1, 1, 2)], cue.closed, color,
                              max(1, int(round(cue.width_px / 3))), cv2.LINE_AA)
            for p, ok in zip(pts, np.all(np.isfinite(land), axis=1)):
                cv2.circle(out, tuple(int(x) for x in p), 5, color if ok else (255, 40, 40),
                           -1 if ok else 2, cv2.LINE_AA)
        return out

    def save(self) -> Path:
        """Write the case: the key frame, the pose and the cues; the model is kept as is.

        Raises:
            CaseError: no cue with at least 4 points, or a point whose ray misses.
        """
        cues = [c for c in self.cues if len(c.points_px)]
        if not cues or max(len(c.points_px) for c in cues) < 4:
            raise CaseError('draw at least one cue of 4 or more points before saving')
        for cue, land in zip(cues, (self._cast(c.points_px) for c in cues)):
            if not np.all(np.isfinite(land)):
                raise CaseError(f'cue "{cue.name}" has a point whose ray misses the organ '
                                'at this pose; move the model or the point')
        T = self.T.copy()
        T[:3, 3] /= self.units
        doc = dict(self.raw)
        doc['keyframe'] = {'index': self.frame_index, 'T_cam_model': np.round(T, 9).tolist()}
        if self.save_image:
            doc['keyframe']['image'] = KEYFRAME_IMAGE
        doc['cues'] = [{'name': c.name, 'points_px': np.round(c.points_px, 3).tolist(),
                        'closed': c.closed, 'width_px': c.width_px} for c in cues]
        self.case_path.parent.mkdir(parents=True, exist_ok=True)
        for src, name in self.copies:
            dest = self.case_path.parent / name
            if not dest.exists():
                shutil.copy2(src, dest)
        if self.save_image:
            image = self.case_path.parent / KEYFRAME_IMAGE
            if not cv2.imwrite(str(image.with_suffix('.tmp.png')),
                               cv2.cvtColor(self.rgb, cv2.COLOR_RGB2BGR)):
                raise OverlayError(f'cannot write the key frame to {image}')
            os.replace(image.with_suffix('.tmp.png'), image)
        tmp = self.case_path.with_name(self.case_path.name + '.tmp')
        tmp.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
        os.replace(tmp, self.case_path)          # never a half-written case
        self.case = load_case(self.case_path)
        self.message = f'saved {self.case_path.name}'
        self._changed()
        return self.case_path
