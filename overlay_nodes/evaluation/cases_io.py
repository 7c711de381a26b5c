"""Reading the contract's ``cases.jsonl`` and its results, and the dataset's ground truth.

Convention: everything in metres; paths in a case are relative to its ``cases.jsonl``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from ..case import load_mesh
from ..errors import OverlayError
from ..geometry import CameraModel, check_rigid
from ..registration.single import FrameInput

__all__ = ['CaseLine', 'read_cases', 'load_frame', 'read_results', 'read_truth']


@dataclass(frozen=True)
class CaseLine:
    """One line of ``cases.jsonl``: its id and raw fields (checked when loaded)."""

    id: str
    fields: dict
    root: Path


def read_cases(path) -> list[CaseLine]:
    """All cases of a ``cases.jsonl``; a line that is not a JSON object is an error."""
    path = Path(path)
    if not path.is_file():
        raise OverlayError(f'cases file {path} does not exist')
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            raw = json.loads(line)
        except json.JSONDecodeError as exc:
            raise OverlayError(f'{path}:{n} is not JSON ({exc.msg})') from None
        if not isinstance(raw, dict) or not isinstance(raw.get('id'), str):
            raise OverlayError(f'{path}:{n} is not a case object with a string "id"')
        out.append(CaseLine(raw['id'], raw, path.parent))
    if not out:
        raise OverlayError(f'cases file {path} holds no case')
    return out


def _array(fields, key, shape, cid) -> np.ndarray:
    try:
        a = np.asarray(fields[key], dtype=np.float64)
    except KeyError:
        raise OverlayError(f'case {cid}: missing "{key}"') from None
    except (TypeError, ValueError):
        raise OverlayError(f'case {cid}: "{key}" is not numeric') from None
    if a.ndim != len(shape) or any(s not in (-1, d) for s, d in zip(shape, a.shape)):
        raise OverlayError(f'case {cid}: "{key}" has shape {a.shape}, expected {shape}')
    if not np.all(np.isfinite(a)):
        raise OverlayError(f'case {cid}: "{key}" holds NaN or inf')
    return a


class _Meshes:
    """Cue meshes loaded once per file (many cases share a scene)."""

    def __init__(self):
        self.cache: dict[Path, trimesh.Trimesh] = {}

    def get(self, path: Path, cid: str) -> trimesh.Trimesh:
        if path not in self.cache:
            self.cache[path] = load_mesh(path, where=f'case {cid}', process=False)
        return self.cache[path]


MESHES = _Meshes()


def load_frame(case: CaseLine, *, need_mask: bool = True) -> FrameInput:
    """The registration input of one case, checked."""
    f, cid = case.fields, case.id
    K = _array(f, 'K', (3, 3), cid)
    try:
        width, height = int(f['width']), int(f['height'])
    except (KeyError, TypeError, ValueError):
        raise OverlayError(f'case {cid}: "width" and "height" must be integers') from None
    k3 = _array(f, 'keypoints_3d', (-1, 3), cid) if f.get('keypoints_3d') else np.zeros((0, 3))
    k2 = _array(f, 'keypoints_2d', (-1, 2), cid) if f.get('keypoints_2d') else np.zeros((0, 2))
    if len(k3) != len(k2):
        raise OverlayError(f'case {cid}: {len(k3)} 3D but {len(k2)} 2D key points')
    T_init = check_rigid(_array(f, 'T_init', (4, 4), cid), f'case {cid}: T_init')
    cue = MESHES.get(case.root / str(f.get('cue_mesh', '')), cid)
    organ = MESHES.get(case.root / str(f['organ_mesh']), cid) if f.get('organ_mesh') else None
    mask = None
    if need_mask:
        mpath = case.root / str(f.get('mask', ''))
        mask = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE) if mpath.is_file() else None
        if mask is None:
            raise OverlayError(f'case {cid}: mask {mpath} is missing or not an image')
        if mask.shape != (height, width):
            raise OverlayError(f'case {cid}: mask is {mask.shape[1]}x{mask.shape[0]}, '
                               f'the case says {width}x{height}')
    return FrameInput(CameraModel(K, np.zeros(5), width, height), cue.vertices, cue.faces,
                      mask, k3, k2, T_init,
                      occluder=None if organ is None else (organ.vertices, organ.faces))


def read_results(path) -> dict[str, np.ndarray | None]:
    """``{id: T_est or None}`` of a results file; a non-rigid ``T_est`` counts as None."""
    path = Path(path)
    if not path.is_file():
        raise OverlayError(f'results file {path} does not exist')
    out = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        raw = json.loads(line)
        if not isinstance(raw, dict) or 'id' not in raw or 'T_est' not in raw:
            raise OverlayError(f'results file {path}: line {number} has no "id" and "T_est" '
                               '(not a result of overlay-register-cases)')
        T = raw['T_est']
        try:
            out[raw['id']] = None if T is None else check_rigid(np.asarray(T, float), 'T_est')
        except (OverlayError, ValueError, TypeError):
            out[raw['id']] = None
    return out


def read_truth(cases_path) -> tuple[dict[str, tuple[str, np.ndarray]], dict[str, np.ndarray]]:
    """``({id: (scene, T_true)}, {scene: target points (100, 3)})`` beside a cases file."""
    root = Path(cases_path).parent
    gt_path, tg_path = root / 'ground_truth.jsonl', root / 'targets.json'
    if not gt_path.is_file() or not tg_path.is_file():
        raise OverlayError(f'no ground truth beside {cases_path} (ground_truth.jsonl, '
                           'targets.json)')
    truth = {}
    for line in gt_path.read_text().splitlines():
        if line.strip():
            raw = json.loads(line)
            truth[raw['id']] = (raw['scene'], np.asarray(raw['T_cam_model'], float))
    targets = {k: np.asarray(v, float) for k, v in json.loads(tg_path.read_text()).items()}
    return truth, targets
