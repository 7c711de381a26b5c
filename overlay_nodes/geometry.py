"""Rigid poses, pinhole cameras and projection: the project's one place for conventions.

Convention:
    ``T_cam_model`` is a 4x4 rigid transform mapping model-frame points into the camera
    optical frame (x right, y down, z forward): ``p_cam = R @ p_model + t``, exactly what
    ``cv2.solvePnP`` returns as ``rvec``/``tvec``. Lengths are metres. Pixels are
    ``(u, v)``, u right, v down, pixel centres at integer coordinates. ``K`` is the
    row-major 3x3 intrinsic matrix; ``dist`` are OpenCV's coefficients of the raw image
    (``plumb_bob``: 5, ``rational_polynomial``: 8, in ``sensor_msgs/CameraInfo`` order).
    "Ideal" pixels are where a point would appear through the same ``K`` without
    distortion: rendering happens there, and :mod:`.render.lens` maps it to raw pixels.
    Quaternions are ``(x, y, z, w)`` as in ``geometry_msgs/Quaternion``.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .errors import OverlayError

__all__ = [
    'CameraModel', 'DISTORTION_MODELS', 'make_pose', 'invert_pose',
    'transform_points', 'is_rigid', 'check_rigid',
    'pose_from_rvec_tvec', 'rvec_tvec_from_pose', 'pose_from_quaternion', 'pose_from_msg',
    'quaternion_from_pose', 'rotation_angle_deg', 'pose_distance', 'facing', 'project_points',
    'reprojection_rms_px', 'pose_spread_m', 'stereo_transform',
    'polyline_arc',
]


# Inverting the distortion is iterative; OpenCV's default of 5 steps leaves pixels of
# error near the corners of a strongly distorted endoscope image.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)

# sensor_msgs/CameraInfo distortion models OpenCV projects with, and their lengths.
DISTORTION_MODELS = {'plumb_bob': (0, 4, 5), 'rational_polynomial': (8,)}


# The tangents of the rays (angle from the optical axis) along which each border pixel's
# ray is looked for, out to about 87 degrees; and how far the lens may move the border's
# rays from where K alone puts them (a real lens bends them by a fraction of that).
_RAY_TANGENTS = np.concatenate([[0.0], np.geomspace(1e-4, 20.0, 500)])
_MAX_BEND = 10.0


@functools.lru_cache(maxsize=16)     # camera_info comes with every frame
def _check_lens(k: tuple, d: tuple, width: int, height: int) -> None:
    """OverlayError unless the distortion ``d`` (with ``k``, K row-major) gives every pixel
    on the image's border (16 a side) exactly one ray: moving outward from the axis
    toward it, the projection moves outward until it reaches it (a model that turns back
    first folds the image over), at an angle within :data:`_MAX_BEND` times K's own."""
    K, dist = np.reshape(k, (3, 3)), np.asarray(d)
    u, v = np.linspace(0, width - 1, 16), np.linspace(0, height - 1, 16)
    border = np.vstack([np.column_stack([u, np.zeros(16)]),
                        np.column_stack([u, np.full(16, height - 1.0)]),
                        np.column_stack([np.zeros(16), v]),
                        np.column_stack([np.full(16, width - 1.0), v])])
    centre = K[:2, 2]
    reach = np.linalg.norm(border - centre, axis=1)          # pixels from the centre
    pinhole = np.linalg.solve(K, np.column_stack([border, np.ones(len(border))]).T).T[:, :2]
    keep = reach >= 1.0
    border, reach, pinhole = border[keep], reach[keep], pinhole[keep]
    tangent = np.linalg.norm(pinhole, axis=1)
    heading = pinhole / tangent[:, None]
    xy = heading[:, None, :] * _RAY_TANGENTS[None, :, None]    # (border, ray, 2)
    rays = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=2).reshape(-1, 3)
    with np.errstate(all='ignore'):
        uv = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)[0]
        out = np.linalg.norm(uv.reshape(len(border), -1, 2) - centre, axis=2)
    where = f'camera_info d={dist.tolist()} is not a lens over the {width}x{height} image'
    for j in range(len(border)):
        pixel = f'({border[j][0]:.0f}, {border[j][1]:.0f})'
        reached = np.flatnonzero(out[j] >= reach[j])
        last = reached[0] if len(reached) else len(_RAY_TANGENTS) - 1
        if not np.all(np.isfinite(out[j][:last + 1])):
            raise OverlayError(f'{where}: toward the border pixel {pixel} it projects rays '
                               'to no finite pixel')
        back = np.flatnonzero(np.diff(out[j][:last + 1]) <= 0)
        if len(back):
            at = np.degrees(np.arctan(_RAY_TANGENTS[back[0]]))
            raise OverlayError(f'{where}: toward the border pixel {pixel} its projection '
                               f'turns back at {at:.1f} deg from the axis before reaching '
                               'it (the model folds the image over)')
        if not len(reached):
            raise OverlayError(f'{where}: no ray within '
                               f'{np.degrees(np.arctan(_RAY_TANGENTS[-1])):.0f} deg of the '
                               f'axis reaches the border pixel {pixel}')
        ratio = _RAY_TANGENTS[last] / tangent[j]
        if not 1 / _MAX_BEND <= ratio <= _MAX_BEND:
            raise OverlayError(f'{where}: it sees the border pixel {pixel} at '
                               f'{np.degrees(np.arctan(_RAY_TANGENTS[last])):.3g} deg from '
                               f'the axis, K alone at '
                               f'{np.degrees(np.arctan(tangent[j])):.1f} deg')


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: pinhole ``K`` and the lens distortion of the raw image."""

    K: np.ndarray          # (3, 3)
    dist: np.ndarray       # (N,), N in {0, 4, 5, 8, ...}
    width: int
    height: int

    @staticmethod
    def from_fields(k, d, width: int, height: int, *, distortion_model: str = '',
                    p=None, rectified: bool = False) -> 'CameraModel':
        """Build from CameraInfo fields (``k`` row-major 9 values, ``d`` coefficients).

        ``distortion_model`` names ``d`` (empty, as older drivers leave it: by its
        length); another model than those OpenCV projects with is refused. ``rectified``: the
        image is already rectified (``image_rect``), so the camera is ``p``'s left 3x3
        with no distortion, as camera_info's semantics have it.
        """
        if rectified:
            P = np.asarray(p if p is not None else [], dtype=np.float64).ravel()
            if len(P) != 12 or not P[0] > 0:
                raise OverlayError('a rectified image needs camera_info.p (3x4); it has '
                                   f'{len(P)} values')
            k, d = P.reshape(3, 4)[:, :3], ()
        K = np.asarray(k, dtype=np.float64).reshape(3, 3)
        # A pinhole K: positive focal lengths and the bottom row [0, 0, 1] (a K scaled as
        # a whole, or with a zero corner, projects nothing sensible).
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or \
                not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
            raise OverlayError(f'camera_info has no valid intrinsics: K={K.tolist()}')
        if int(width) <= 0 or int(height) <= 0:
            raise OverlayError(f'camera_info has no image size: {width}x{height}')
        dist = np.asarray(d, dtype=np.float64).ravel()
        model = distortion_model or ('rational_polynomial' if len(dist) == 8 else 'plumb_bob')
        if not rectified and np.any(dist):
            if model not in DISTORTION_MODELS:
                raise OverlayError(f'camera_info distortion_model {model!r} is not supported '
                                   f'(supported: {", ".join(DISTORTION_MODELS)}; or give '
                                   'rectified images)')
            if len(dist) not in DISTORTION_MODELS[model]:
                raise OverlayError(f'camera_info {model} needs '
                                   f'{" or ".join(map(str, DISTORTION_MODELS[model]))} '
                                   f'coefficients, d has {len(dist)}')
            if not np.all(np.isfinite(dist)):
                raise OverlayError(f'camera_info d is not finite: {dist.tolist()}')
            _check_lens(tuple(K.ravel()), tuple(dist), int(width), int(height))
        return CameraModel(K, dist if np.any(dist) else np.zeros(5), int(width), int(height))

    @staticmethod
    def from_info(info, *, rectified: bool = False) -> 'CameraModel':
        """Build from a ``sensor_msgs/CameraInfo`` (an rclpy or a rosbags message)."""
        return CameraModel.from_fields(info.k, info.d, info.width, info.height,
                                       distortion_model=info.distortion_model, p=info.p,
                                       rectified=rectified)

    @property
    def distorted(self) -> bool:
        """Whether the raw image has lens distortion."""
        return bool(np.any(self.dist))

    def change_from(self, first: 'CameraModel') -> str:
        """What differs from ``first`` (size, ``K``, distortion), in words; '' when
        nothing does."""
        changes = []
        if (self.width, self.height) != (first.width, first.height):
            changes.append(f'size {first.width}x{first.height} -> {self.width}x{self.height}')
        if not np.allclose(self.K, first.K, rtol=1e-9, atol=1e-9):
            changes.append(f'K {np.round(first.K[:2], 3).tolist()} -> '
                           f'{np.round(self.K[:2], 3).tolist()}')
        a, b = np.zeros(8), np.zeros(8)
        a[:len(first.dist)], b[:len(self.dist)] = first.dist, self.dist
        if not np.allclose(a, b, rtol=1e-9, atol=1e-12):
            changes.append(f'd {first.dist.tolist()} -> {self.dist.tolist()}')
        return ', '.join(changes)

    def pinhole(self) -> 'CameraModel':
        """The same ``K`` and size without distortion: the camera of ideal pixels."""
        return CameraModel(self.K, np.zeros(5), self.width, self.height)

    def ideal_pixels(self, points_px: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) as ideal pixels (N, 2): where they appear without distortion."""
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        if not self.distorted or not len(pts):
            return pts.copy()
        return cv2.undistortPointsIter(pts.reshape(-1, 1, 2), self.K, self.dist, None,
                                       self.K, _UNDISTORT_CRITERIA).reshape(-1, 2)

    def scaled(self, factor: float) -> 'CameraModel':
        """The same camera for an image resized by ``factor`` (pixel-centre convention)."""
        K = self.K.copy()
        K[:2, :2] *= factor
        K[:2, 2] = (K[:2, 2] + 0.5) * factor - 0.5
        return CameraModel(K, self.dist, round(self.width * factor), round(self.height * factor))

    def in_view(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Which projected points (:func:`project_points`' ``uv, depth``) lie in front of
        the camera and inside the image."""
        return (depth > 0) & np.all((uv >= 0) & (uv <= [self.width - 1, self.height - 1]),
                                    axis=1)

    def pixel_rays(self, points_px: np.ndarray) -> np.ndarray:
        """Unit ray directions (N, 3) in the camera frame through pixels (N, 2)."""
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
        normalized = cv2.undistortPointsIter(pts, self.K, self.dist, None, None,
                                             _UNDISTORT_CRITERIA).reshape(-1, 2)
        rays = np.column_stack([normalized, np.ones(len(normalized))])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 pose from a rotation matrix (3, 3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).ravel()
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 pose."""
    R = T[:3, :3]
    return make_pose(R.T, -R.T @ T[:3, 3])


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to points (N, 3)."""
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def is_rigid(T, *, tol: float = 1e-6) -> bool:
    """True when ``T`` is a finite 4x4 matrix with an orthonormal, right-handed rotation."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
            and np.allclose(T[3], [0, 0, 0, 1], atol=tol))


def check_rigid(T, what: str, *, tol: float = 1e-4) -> np.ndarray:
    """Return ``T`` as a 4x4 float array or raise naming ``what`` when it is not rigid."""
    try:
        arr = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise OverlayError(f'{what} is not a 4x4 matrix of numbers') from None
    if arr.shape != (4, 4):
        raise OverlayError(f'{what} must be 4x4, got shape {arr.shape}')
    if not is_rigid(arr, tol=tol):
        raise OverlayError(f'{what} is not a rigid transform (rotation not orthonormal, '
                           'determinant not 1, non-finite, or last row not [0, 0, 0, 1])')
    return arr


def pose_from_rvec_tvec(rvec, tvec) -> np.ndarray:
    """4x4 pose from OpenCV's Rodrigues vector and translation."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return make_pose(R, tvec)


def rvec_tvec_from_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV ``(rvec, tvec)``, each (3, 1), of a 4x4 pose."""
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))
    return rvec.reshape(3, 1), T[:3, 3].reshape(3, 1).copy()


def pose_from_quaternion(position, quaternion_xyzw) -> np.ndarray:
    """4x4 pose from a position (3,) and a unit quaternion ``(x, y, z, w)``."""
    q = np.asarray(quaternion_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.all(np.isfinite(q)) or not np.isfinite(position).all() or abs(norm - 1) > 1e-3:
        raise OverlayError(f'pose has a non-unit or non-finite quaternion {q.tolist()}')
    return make_pose(Rotation.from_quat(q / norm).as_matrix(), position)


def pose_from_msg(pose) -> np.ndarray:
    """4x4 pose of a ``geometry_msgs/Pose`` (rclpy's or rosbags' message: anything with
    ``position`` and ``orientation``).

    Raises:
        OverlayError: a non-unit or non-finite quaternion, a non-finite position."""
    p, q = pose.position, pose.orientation
    return pose_from_quaternion([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])


def quaternion_from_pose(T: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` of a pose's rotation, with ``w >= 0``."""
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return -q if q[3] < 0 else q


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle in degrees of the relative rotation ``R_a^T R_b``."""
    cos = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def pose_distance(T_a: np.ndarray, T_b: np.ndarray, *, radius: float) -> float:
    """Distance between two poses in metres: mean displacement of points on a sphere.

    Approximated as ``sqrt(|dt|^2 + (radius * angle)^2)`` for the relative motion of points
    at ``radius`` around the model origin; a single number to compare candidate poses.
    """
    dt = np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])
    angle = np.radians(rotation_angle_deg(T_a[:3, :3], T_b[:3, :3]))
    return float(np.hypot(dt, radius * angle))


def facing(T_cam_model: np.ndarray, points_model: np.ndarray,
           normals_model: np.ndarray) -> np.ndarray:
    """Which surface points (N, 3), with their outward normals (N, 3), both in the
    model frame, face a camera at ``T_cam_model``."""
    return np.einsum('ij,ij->i', transform_points(T_cam_model, points_model),
                     normals_model @ T_cam_model[:3, :3].T) < 0


def project_points(camera: CameraModel, T_cam_model: np.ndarray,
                   points_model: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project model points into the image.

    Args:
        camera: the camera (its distortion included).
        T_cam_model: 4x4 pose.
        points_model: (N, 3) points in the model frame, metres.

    Returns:
        ``(uv, depth)``: (N, 2) pixels and (N,) camera-frame z in metres. With no
        distortion this is a plain pinhole projection; otherwise ``cv2.projectPoints``.
    """
    p_cam = transform_points(T_cam_model, points_model)
    depth = p_cam[:, 2]
    if not np.any(camera.dist):
        with np.errstate(divide='ignore', invalid='ignore'):
            xy = p_cam[:, :2] / depth[:, None]
        uv = xy @ camera.K[:2, :2].T + camera.K[:2, 2]
        return uv, depth
    if not len(depth):                # OpenCV returns no array for no points
        return np.zeros((0, 2)), depth
    rvec, tvec = rvec_tvec_from_pose(T_cam_model)
    uv, _ = cv2.projectPoints(np.asarray(points_model, dtype=np.float64).reshape(-1, 1, 3),
                              rvec, tvec, camera.K, camera.dist)
    return uv.reshape(-1, 2), depth



def stereo_transform(left_r, right_r, right_p) -> np.ndarray:
    """``T_right_left`` of a calibrated stereo pair: left camera frame to right camera frame,
    from camera_info's ``R`` of both eyes (raw to rectified) and the right eye's ``P``,
    whose ``P[0, 3] = -fx * baseline`` (and ``P[1, 3]`` for a vertical pair) place it in
    the left's rectified frame, as ROS's stereo convention has it."""
    R_l = np.asarray(left_r, np.float64).reshape(3, 3)
    R_r = np.asarray(right_r, np.float64).reshape(3, 3)
    P = np.asarray(right_p, np.float64).reshape(3, 4)
    if not P[0, 0] > 0 or not P[1, 1] > 0:
        raise OverlayError(f'the right camera_info has no projection P: {P.tolist()}')
    if not (np.allclose(R_l @ R_l.T, np.eye(3), atol=1e-6) and
            np.allclose(R_r @ R_r.T, np.eye(3), atol=1e-6)):
        raise OverlayError('a camera_info R is not a rotation (all zeros: not a stereo '
                           'calibration)')
    offset = np.array([P[0, 3] / P[0, 0], P[1, 3] / P[1, 1], 0.0])
    return make_pose(R_r.T, np.zeros(3)) @ make_pose(np.eye(3), offset) @ \
        make_pose(R_l, np.zeros(3))


def reprojection_rms_px(camera: CameraModel, T_cam_model: np.ndarray, points_model: np.ndarray,
                        pixels: np.ndarray) -> float:
    """RMS distance in pixels between ``points_model`` (N, 3) projected at ``T_cam_model``
    and ``pixels`` (N, 2)."""
    uv, _ = project_points(camera, T_cam_model, points_model)
    return float(np.sqrt(np.mean(np.sum((uv - np.reshape(pixels, (-1, 2))) ** 2, axis=1))))


def pose_spread_m(camera: CameraModel, T_cam_model: np.ndarray, points_model: np.ndarray, *,
                  sigma_px: float = 1.0, radius: float = 0.03) -> float:
    """How well ``points_model`` (N, 3) pin down the pose that PnP estimates from them:
    the RMS displacement (metres, one standard deviation) of points at ``radius`` around
    their centroid, when each of their pixels is off by ``sigma_px`` (independent, both
    axes). First order: the Gauss-Newton covariance of ``(rvec, tvec)`` at ``T_cam_model``
    carried onto those points. A small cue, or one that lies nearly on a line, gives a
    pose that fits it well and is still far off elsewhere on the organ; this measures
    that. ``inf`` when the points do not determine a pose at all.
    """
    obj = np.asarray(points_model, np.float64).reshape(-1, 3)
    if len(obj) < 3:
        return float('inf')
    rvec, tvec = rvec_tvec_from_pose(T_cam_model)
    _, J = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, camera.K, camera.dist)
    J = J[:, :6]                                   # d(pixels) / d(rvec, tvec)
    info = J.T @ J
    eig = np.linalg.eigvalsh(info) if np.all(np.isfinite(info)) else np.zeros(6)
    if not eig[0] > 1e-12 * eig[-1]:
        return float('inf')
    cov = sigma_px ** 2 * np.linalg.inv(info)
    probes = obj.mean(0) + radius * np.vstack([np.eye(3), -np.eye(3)])
    R = T_cam_model[:3, :3]
    G = np.empty((len(probes), 3, 6))              # d(probe in camera) / d(rvec, tvec)
    G[:, :, 3:] = np.eye(3)                        # a shift moves every point alike
    step = 1e-6
    for i in range(3):
        r = rvec.ravel().copy()
        r[i] += step
        G[:, :, i] = probes @ (cv2.Rodrigues(r)[0] - R).T / step
    var = np.einsum('kij,jl,kil->k', G, cov, G)
    return float(np.sqrt(np.mean(var)))


def polyline_arc(points: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """A polyline's path and the arc length at each of its vertices.

    Args:
        points: (N, D) vertices in order.
        closed: the last vertex joins the first (the path then ends with a copy of it).

    Returns:
        ``(path, arc)``: (N or N + 1, D) vertices and their cumulative length from the first.
    """
    points = np.asarray(points, dtype=np.float64)
    path = np.vstack([points, points[:1]]) if closed else points
    return path, np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
