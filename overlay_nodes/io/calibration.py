"""ROS camera calibration files, as ``camera_info_manager`` reads them.

A ``camera_info_url`` is a path, ``file:///abs/path`` or ``package://pkg/rel/path`` (the
package's share directory, from the ament index); the file is the calibration YAML, or,
by its ``.ini`` extension, the INI format that ``camera_calibration`` also writes
(``camera_calibration_parsers``, which is C++ and not on PyPI: read here).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from ..errors import OverlayError
from ..geometry import CameraModel

__all__ = ['load_camera_yaml', 'load_camera_ini', 'load_camera_info_url', 'resolve_url',
           'camera_yaml_text']


def resolve_url(url: str) -> Path:
    """The file a ``camera_info_url`` names; OverlayError for a scheme or package that
    cannot be resolved."""
    if url.startswith('file://'):
        return Path(url[len('file://'):])
    if url.startswith('package://'):
        package, _, rest = url[len('package://'):].partition('/')
        try:
            from ament_index_python.packages import (PackageNotFoundError,
                                                     get_package_share_directory)
        except ImportError:
            raise OverlayError(f'{url}: package:// needs ament_index_python') from None
        try:
            return Path(get_package_share_directory(package)) / rest
        except PackageNotFoundError:
            raise OverlayError(f'{url}: no package {package!r} in the ament index') from None
    if '://' in url:
        raise OverlayError(f'{url}: unsupported URL scheme (file:// or package://)')
    return Path(url)


def load_camera_info_url(url: str) -> CameraModel:
    """The camera of a ``camera_info_url`` (YAML, or INI by its extension)."""
    path = resolve_url(url)
    return load_camera_ini(path) if path.suffix.lower() == '.ini' else load_camera_yaml(path)


def load_camera_ini(path) -> CameraModel:
    """Read camera_calibration's INI: ``[image]`` width and height, then a camera section
    with ``camera matrix`` (3 rows) and ``distortion`` (one row)."""
    path = Path(path)
    if not path.is_file():
        raise OverlayError(f'camera calibration file {path} does not exist')
    lines = [ln.split('#')[0].strip() for ln in path.read_text(errors='replace').splitlines()]
    lines = [ln for ln in lines if ln]
    try:
        def after(key: str, rows: int = 1) -> list[float]:
            i = next(j for j, ln in enumerate(lines) if ln.lower() == key)
            return [float(v) for ln in lines[i + 1:i + 1 + rows] for v in ln.split()]
        width, height = int(after('width')[0]), int(after('height')[0])
        K = np.asarray(after('camera matrix', 3), np.float64).reshape(3, 3)
        d = np.asarray(after('distortion'), np.float64)
    except (StopIteration, ValueError, IndexError) as exc:
        raise OverlayError(f'camera calibration file {path} is malformed '
                           f'(INI: {exc!r})') from None
    return CameraModel.from_fields(K.ravel(), d, width, height)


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
    try:
        return CameraModel.from_fields(K.ravel(), d, width, height, distortion_model=model)
    except OverlayError as exc:
        raise OverlayError(f'camera calibration {path}: {exc}') from None


def camera_yaml_text(camera: CameraModel, name: str = 'endoscope') -> str:
    """The calibration YAML of a camera (inverse of :func:`load_camera_yaml`)."""
    P = np.column_stack([camera.K, np.zeros(3)])
    doc = {
        'image_width': camera.width, 'image_height': camera.height, 'camera_name': name,
        'camera_matrix': {'rows': 3, 'cols': 3, 'data': camera.K.ravel().tolist()},
        'distortion_model': 'rational_polynomial' if len(camera.dist) == 8 else 'plumb_bob',
        'distortion_coefficients': {'rows': 1, 'cols': len(camera.dist),
                                    'data': camera.dist.tolist()},
        'rectification_matrix': {'rows': 3, 'cols': 3, 'data': np.eye(3).ravel().tolist()},
        'projection_matrix': {'rows': 3, 'cols': 4, 'data': P.ravel().tolist()},
    }
    return yaml.safe_dump(doc, sort_keys=False)
