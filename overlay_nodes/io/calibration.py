"""ROS camera calibration files (the ``camera_info_manager`` / camera_calibration YAML)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from ..errors import OverlayError
from ..geometry import CameraModel

__all__ = ['load_camera_yaml', 'camera_yaml_text']


def load_camera_yaml(path) -> CameraModel:
    """Read ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_coefficients``.

    Raises:
        OverlayError: the file is missing or malformed (names the field).
    """
    path = Path(path)
    if not path.is_file():
        raise OverlayError(f'camera calibration file {path} does not exist')
    try:
        doc = yaml.safe_load(path.read_text())
        K = np.asarray(doc['camera_matrix']['data'], dtype=np.float64).reshape(3, 3)
        d = np.asarray(doc.get('distortion_coefficients', {}).get('data', []), np.float64)
        model = doc.get('distortion_model', 'plumb_bob')
        width, height = int(doc['image_width']), int(doc['image_height'])
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise OverlayError(f'camera calibration file {path} is malformed ({exc!r})') from None
    if model not in ('plumb_bob', 'rational_polynomial'):
        raise OverlayError(f'camera calibration {path}: unsupported distortion model {model!r}')
    return CameraModel.from_fields(K.ravel(), d, width, height)


def camera_yaml_text(camera: CameraModel, name: str = 'endoscope') -> str:
    """The calibration YAML of a camera (inverse of :func:`load_camera_yaml`)."""
    P = np.column_stack([camera.K, np.zeros(3)])
    doc = {
        'image_width': camera.width, 'image_height': camera.height, 'camera_name': name,
        'camera_matrix': {'rows': 3, 'cols': 3, 'data': camera.K.ravel().tolist()},
        'distortion_model': 'plumb_bob',
        'distortion_coefficients': {'rows': 1, 'cols': len(camera.dist),
                                    'data': camera.dist.tolist()},
        'rectification_matrix': {'rows': 3, 'cols': 3, 'data': np.eye(3).ravel().tolist()},
        'projection_matrix': {'rows': 3, 'cols': 4, 'data': P.ravel().tolist()},
    }
    return yaml.safe_dump(doc, sort_keys=False)
