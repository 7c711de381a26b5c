"""Synthetic recorded surgeries: a camera path over the anatomy written as a rosbag2 bag
plus the case file (meshes, key-frame pose, cue) that the graph needs."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from .. import graph
from ..io import bagio
from ..case import Cue, cast_cue_points, cast_rays, load_case, write_case
from ..geometry import CameraModel, invert_pose, make_pose, project_points, quaternion_from_pose
from ..imaging import encode_jpeg
from ..render.lens import ideal_canvas, lens_map, to_canvas
from .anatomy import make_anatomy, make_instrument
from .conditions import Breathing, Smoke, exposure_gain, motion_blur, smoke_opacity
from .endoscope import EndoscopeOptics, SceneObject, render_frame
from .texture import make_tissues

__all__ = ['SurgerySpec', 'camera_path', 'instrument_pose', 'make_surgery', 'occluder_disc',
           'STRUCTURE_COLORS']

STRUCTURE_COLORS = {
    'prostate': [0.95, 0.55, 0.25],
    'nvb_left': [1.0, 0.9, 0.1],
    'nvb_right': [1.0, 0.9, 0.1],
    'seminal_vesicles': [0.4, 0.8, 1.0],
    'tumour': [0.9, 0.1, 0.6],
}
START_NS = 1_700_000_000 * 1_000_000_000
RIGHT_EYE_NS = '/right'     # the second eye's topics: a driver's names under it
CUE_SHAPES = ('loop', 'stroke', 'two')
PAN_SPAN = 0.25             # a pan moves the view by this share of the image width
ZOOM_PERIOD_S = 8.3


@dataclass(frozen=True)
class SurgerySpec:
    """What to generate."""

    width: int = 1280
    height: int = 720
    fps: float = 30.0
    seconds: float = 10.0
    seed: int = 0
    focal_px: float | None = None      # default: 0.82 * width
    distance_m: float = 0.092          # mean endoscope-to-prostate distance
    motion: float = 1.0                # scales the camera path amplitudes
    instrument: bool = True            # an instrument sweeps over the organ mid-way
    compressed: bool = True            # JPEG on .../compressed, else raw rgb8
    jpeg_quality: int = 70
    cue_points: int = 8
    frame_id: str = 'endoscope_optical_frame'
    # Variation a real surgery has (all off by default):
    cover_cue_s: tuple[float, ...] = ()     # (start, end) s: an occluder over the whole cue
    drop_frames: tuple[int, ...] = ()       # (first, end) frame index: not in the bag (a cut)
    keyframe_error: tuple[float, float] = (0.0, 0.0)   # (mm, deg) of the case's key pose
    # The lens: plumb_bob k1, k2, p1, p2, k3 of the raw images. ``rectified``: the images
    # are rendered without it (a driver's image_rect) while camera_info still gives it.
    distortion: tuple[float, ...] = ()
    rectified: bool = False
    # A second eye this far (mm) to the right of the first, on RIGHT_EYE_NS (0: none): a
    # rectified stereo pair (R = I), the right camera_info's P[0, 3] = -fx * baseline.
    stereo_baseline_mm: float = 0.0
    # What a real surgery does beside the camera's tour (:mod:`.conditions`; all off):
    zoom: float = 0.0                  # log-amplitude of the distance's swing (ln 2: 0.5-2x)
    pan: tuple[float, ...] = ()        # (start s, peak px a frame, direction deg): a fast pan
    haze: tuple[float, ...] = ()       # (start s, end s, opacity): smoke over the view
    motion_blur: float = 0.0           # the shutter is open for this share of a frame
    exposure: float = 0.0              # amplitude of the gain's slow swing
    texture_detail: float = 1.0        # contrast of the tissue's fine texture (1: default)
    breathing_mm: float = 0.0          # non-rigid deformation of the tissue, at most
    auto_exposure: bool = False        # the light follows the distance, as a scope's AE
    cue_shape: str = 'loop'            # 'loop', 'stroke' (open) or 'two' (two loops)

    def __post_init__(self):
        if self.cue_shape not in CUE_SHAPES:
            raise ValueError(f'cue_shape must be one of {", ".join(CUE_SHAPES)}')

    @property
    def num_frames(self) -> int:
        return int(round(self.seconds * self.fps))

    def cue_covered(self, t: float) -> bool:
        """Whether the occluder is over the cue at ``t`` seconds (``cover_cue_s``)."""
        cover = self.cover_cue_s
        return len(cover) == 2 and cover[0] <= t < cover[1]

    def camera(self) -> CameraModel:
        """The camera of the images as they are written (distorted unless rectified)."""
        f = self.focal_px or 0.82 * self.width
        K = np.array([[f, 0, (self.width - 1) / 2], [0, f, (self.height - 1) / 2], [0, 0, 1]])
        dist = np.zeros(5) if self.rectified or not any(self.distortion) \
            else np.asarray(self.distortion, np.float64)
        return CameraModel(K, dist, self.width, self.height)

    def right_from_left(self) -> np.ndarray:
        """``T_right_left`` of the stereo pair."""
        return make_pose(np.eye(3), [-self.stereo_baseline_mm * 1e-3, 0.0, 0.0])

    def lens(self) -> np.ndarray:
        """camera_info's ``d``: the lens, also of rectified images."""
        return np.asarray(self.distortion, np.float64) if any(self.distortion) \
            else np.zeros(5)


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return invert_pose(make_pose(np.column_stack([x, y, z]), eye))


def camera_path(spec: SurgerySpec, t: float) -> np.ndarray:
    """Ground-truth ``T_cam_model`` at time ``t`` seconds: a smooth tour of the organ."""
    m = spec.motion
    yaw = np.radians(14 * m) * np.sin(2 * np.pi * t / 9.0 + 0.3)
    pitch = np.radians(9 * m) * np.sin(2 * np.pi * t / 6.5 + 1.1)
    roll = np.radians(6 * m) * np.sin(2 * np.pi * t / 7.3 + 2.0)
    dist = spec.distance_m * (1 + 0.12 * m * np.sin(2 * np.pi * t / 7.7 + 0.7))
    dist *= np.exp(spec.zoom * np.sin(2 * np.pi * t / ZOOM_PERIOD_S))
    target = 0.003 * m * np.array([np.sin(2 * np.pi * t / 5.1), np.cos(2 * np.pi * t / 6.1), 0])
    target = target + _pan_offset(spec, t)
    u = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), -np.cos(yaw) * np.cos(pitch)])
    return _look_at(target + dist * u, target, roll)


def _pan_offset(spec: SurgerySpec, t: float) -> np.ndarray:
    """The look-at point's shift (model frame, metres) of the fast pan at ``t``: the view
    moves by :data:`PAN_SPAN` of the width and back, at ``pan[1]`` pixels a frame at most."""
    if len(spec.pan) != 3 or spec.pan[1] <= 0:
        return np.zeros(3)
    start, peak, direction = spec.pan
    span_px = PAN_SPAN * spec.width
    duration = np.pi * span_px / (peak * spec.fps)     # peak speed of a sin^2 profile
    if not start <= t <= start + duration:
        return np.zeros(3)
    reach = span_px * spec.distance_m / spec.camera().K[0, 0]
    a = np.radians(direction)
    return reach * np.sin(np.pi * (t - start) / duration) ** 2 * np.array([np.cos(a),
                                                                           np.sin(a), 0])


def instrument_pose(spec: SurgerySpec, t: float) -> np.ndarray | None:
    """``T_cam_instrument`` while the instrument is in view (40 % to 62 % of the clip)."""
    if not spec.instrument:
        return None
    t0, t1 = 0.40 * spec.seconds, 0.62 * spec.seconds
    if not t0 <= t <= t1:
        return None
    phase = np.sin(np.pi * (t - t0) / (t1 - t0))           # 0 -> 1 -> 0
    depth = 0.6 * spec.distance_m
    half_width = depth * spec.width / 2 / spec.camera().K[0, 0]
    tip = np.array([half_width * (1.25 - 1.15 * phase), 0.1 * half_width, depth])
    axis = np.array([1.0, 0.35, 0.12])
    axis /= np.linalg.norm(axis)
    y = np.cross([0.0, 0.0, 1.0], axis)
    y /= np.linalg.norm(y)
    return make_pose(np.column_stack([axis, y, np.cross(axis, y)]), tip)


def _choose_cues(spec: SurgerySpec, camera: CameraModel, T_key: np.ndarray, prostate,
                 rng: np.random.Generator) -> list[Cue]:
    """Free-shape cues on the prostate's visible face, as ``spec.cue_shape`` says: one
    wobbly closed loop, an open stroke (an arc), or two small loops side by side."""
    uv, _ = project_points(camera, T_key, prostate.vertices)
    center = project_points(camera, T_key, prostate.centroid[None])[0][0]
    radius = 0.5 * (np.percentile(uv, 95, axis=0) - np.percentile(uv, 5, axis=0)) / 2
    n = spec.cue_points
    width = max(4.0, round(spec.width / 128))

    def arc(name, n, centre, radius, span, closed):
        angles = np.linspace(0, span, n, endpoint=False if closed else True) + \
            rng.uniform(0, 2 * np.pi)
        scale = rng.uniform(0.75, 1.15, n)
        pts = centre + np.column_stack([np.cos(angles), np.sin(angles)]) * radius * \
            scale[:, None]
        return Cue(name, pts, closed=closed, width_px=width)
    if spec.cue_shape == 'stroke':
        return [arc('stroke', n, center, radius, rng.uniform(0.6, 1.2) * np.pi, False)]
    if spec.cue_shape == 'two':
        a = rng.uniform(0, 2 * np.pi)
        side = 0.5 * radius * np.array([np.cos(a), np.sin(a)])
        return [arc('loop_a', max(3, n // 2), center + side, 0.45 * radius, 2 * np.pi, True),
                arc('loop_b', max(3, n - n // 2), center - side, 0.45 * radius, 2 * np.pi,
                    True)]
    return [arc('loop', n, center, radius, 2 * np.pi, True)]


def make_surgery(out_dir, spec: SurgerySpec = SurgerySpec(),
                 progress: Callable[[int, int], None] | None = None) -> tuple[Path, Path]:
    """Write ``OUT/bag`` (rosbag2 mcap) and ``OUT/case/case.yaml`` (+ PLY meshes).

    Returns:
        ``(bag_path, case_path)``.
    """
    out_dir = Path(out_dir)
    bag_path, case_dir = out_dir / 'bag', out_dir / 'case'
    case_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(spec.seed)
    anatomy = make_anatomy(spec.seed)
    tissues = make_tissues(rng)
    for tissue in tissues.values():
        tissue.detail *= spec.texture_detail
    camera = spec.camera()

    entries = []
    for name, mesh in anatomy.structures.items():
        mesh.export(case_dir / f'{name}.ply')
        entries.append({'name': name, 'mesh': f'{name}.ply', 'color': STRUCTURE_COLORS[name],
                        'registration_target': name == 'prostate'})
    T_key = camera_path(spec, 0.0)
    cues = _choose_cues(spec, camera, T_key, anatomy.structures['prostate'], rng)
    case_path = case_dir / 'case.yaml'
    write_case(case_path, structures=entries, keyframe_index=0,
               T_cam_model=_misaligned(T_key, spec.keyframe_error, rng), cues=cues)
    cast_cue_points(load_case(case_path), camera)   # every ray must hit the prostate

    s = anatomy.structures
    objects = [SceneObject(anatomy.bed, tissues['bed']),
               SceneObject(s['prostate'], tissues['prostate']),
               SceneObject(s['nvb_left'], tissues['nvb']),
               SceneObject(s['nvb_right'], tissues['nvb']),
               SceneObject(s['seminal_vesicles'], tissues['vesicle']),
               SceneObject(make_instrument(), tissues['instrument'], in_camera_frame=True)]
    info = _camera_info(spec, camera, 0.0)
    right_info = _camera_info(spec, camera, -camera.K[0, 0] * spec.stereo_baseline_mm * 1e-3)
    draw = _drawing(camera, objects, rng)
    effects = _effects(spec, camera, anatomy.structures['prostate'].centroid)
    breathing = Breathing(spec.breathing_mm * 1e-3, spec.seed + 11)
    stereo = spec.stereo_baseline_mm > 0
    right_names = {t: graph.resolve(t.path, RIGHT_EYE_NS)
                   for t in (graph.CAMERA_INFO, graph.COMPRESSED, graph.IMAGE)}
    with bagio.BagWriter(bag_path) as bag:
        cover = _cover(spec, camera, T_key, load_case(case_path)) \
            if spec.cover_cue_s else None
        for i in range(spec.num_frames):
            if len(spec.drop_frames) == 2 and spec.drop_frames[0] <= i < spec.drop_frames[1]:
                continue
            t = i / spec.fps
            t_ns = START_NS + int(round(t * 1e9))
            T = camera_path(spec, t)
            header = bagio.make_header(t_ns, spec.frame_id)
            tool = instrument_pose(spec, t)
            eyes = [(T, tool, header, info, {x: x.path for x in right_names})]
            if stereo:     # the same instant through the right eye
                T_rl = spec.right_from_left()
                eyes.append((T_rl @ T, None if tool is None else T_rl @ tool,
                             bagio.make_header(t_ns, f'{spec.frame_id}_right'), right_info,
                             right_names))
            for T_eye, tool_eye, eye_header, eye_info, names in eyes:
                rgb = draw(T_eye, tool_eye, lambda v: breathing(v, t), _optics(spec, T_eye))
                if spec.cue_covered(t):
                    cover(rgb, T_eye)
                rgb = effects(rgb, t)
                _write_frame(bag, spec, t_ns, eye_header, rgb, eye_info, names)
            bag.write(graph.GROUND_TRUTH.path, t_ns, pose_msg(header, T),
                      'geometry_msgs/msg/PoseStamped')
            if progress:
                progress(i + 1, spec.num_frames)
    return bag_path, case_path


def _camera_info(spec: SurgerySpec, camera: CameraModel, tx: float):
    """The camera_info of an eye; ``tx``: its ``P[0, 3]`` (0 for the first eye)."""
    types = bagio.typestore().types
    P = np.column_stack([camera.K, [tx, 0.0, 0.0]])
    return types['sensor_msgs/msg/CameraInfo'](
        header=bagio.make_header(START_NS, spec.frame_id), height=spec.height, width=spec.width,
        distortion_model='plumb_bob', d=spec.lens(), k=camera.K.ravel().copy(),
        r=np.eye(3).ravel(), p=P.ravel(), binning_x=0, binning_y=0,
        roi=types['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0,
                                                       width=0, do_rectify=False))


def _write_frame(bag, spec: SurgerySpec, t_ns: int, header, rgb, info, names) -> None:
    """One eye's camera_info and image at ``t_ns``, on ``names`` (interface topic to the
    name it is written under)."""
    types = bagio.typestore().types
    info.header = header
    bag.write(names[graph.CAMERA_INFO], t_ns, info, 'sensor_msgs/msg/CameraInfo')
    if spec.compressed:
        msg = types['sensor_msgs/msg/CompressedImage'](
            header=header, format='jpeg',
            data=np.frombuffer(encode_jpeg(rgb, spec.jpeg_quality), np.uint8))
        bag.write(names[graph.COMPRESSED], t_ns, msg, 'sensor_msgs/msg/CompressedImage')
    else:
        msg = types['sensor_msgs/msg/Image'](
            header=header, height=spec.height, width=spec.width, encoding='rgb8',
            is_bigendian=0, step=spec.width * 3, data=rgb.reshape(-1))
        bag.write(names[graph.IMAGE], t_ns, msg, 'sensor_msgs/msg/Image')


def _drawing(camera: CameraModel, objects, rng):
    """A function that renders the frame at ``T`` through ``camera``: on a distorted
    camera, the ideal region its image shows is rendered and resampled through the lens
    (bilinear), as the optics would bend the scene."""
    if not camera.distorted:
        return lambda T, T_instrument, deform, optics: render_frame(
            camera, T, objects, rng, optics, T_cam_instrument=T_instrument, deform=deform)
    lens = lens_map(camera)
    canvas = ideal_canvas(camera, lens.box)
    mx, my = to_canvas(lens.ideal_x, lens.ideal_y, lens.box, 1.0)

    def draw(T, T_instrument, deform, optics):
        ideal = render_frame(canvas, T, objects, rng, optics, T_cam_instrument=T_instrument,
                             deform=deform)
        return cv2.remap(ideal, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return draw


def _optics(spec: SurgerySpec, T_cam_model: np.ndarray) -> EndoscopeOptics:
    """The light of a frame: fixed, or with auto exposure the headlight's unit distance
    moves with the camera's distance to the organ, so that the organ stays as bright as
    at the default distance when the camera zooms in or out."""
    optics = EndoscopeOptics()
    if not spec.auto_exposure:
        return optics
    scale = np.linalg.norm(T_cam_model[:3, 3]) / spec.distance_m
    return dataclasses.replace(optics, light_distance_m=optics.light_distance_m * scale)


def _effects(spec: SurgerySpec, camera: CameraModel, organ_centre: np.ndarray):
    """A function that puts the frame at ``t`` through the spec's smoke, motion blur and
    exposure (the identity when all are off). The blur follows the organ's image motion
    while the shutter is open."""
    smoke = Smoke(spec.width, spec.height, spec.seed + 13) if spec.haze else None
    open_s = spec.motion_blur / spec.fps

    def apply(rgb: np.ndarray, t: float) -> np.ndarray:
        if smoke is not None:
            rgb = smoke.apply(rgb, smoke_opacity(spec.haze, t), t)
        if open_s > 0:
            ends = [project_points(camera, camera_path(spec, t + dt), organ_centre[None])[0][0]
                    for dt in (-open_s / 2, open_s / 2)]
            rgb = motion_blur(rgb, ends[1] - ends[0])
        gain = exposure_gain(spec.exposure, t)
        if gain != 1.0:
            rgb = np.clip(rgb.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        return rgb
    return apply


def _misaligned(T: np.ndarray, error: tuple[float, float], rng) -> np.ndarray:
    """``T`` moved by ``error[0]`` mm and turned by ``error[1]`` degrees, in random
    directions: a key frame aligned by hand is never exact."""
    mm, deg = error
    if not mm and not deg:
        return T
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    rvec = axis / np.linalg.norm(axis) * np.radians(deg)
    R, _ = cv2.Rodrigues(rvec)
    return make_pose(R @ T[:3, :3], T[:3, 3] + shift / np.linalg.norm(shift) * mm * 1e-3)


def occluder_disc(spec: SurgerySpec, cue_uv: np.ndarray) -> tuple[np.ndarray, float]:
    """The occluder's disc over a cue whose points are seen at ``cue_uv`` (N, 2): its
    centre and radius in pixels."""
    centre = cue_uv.mean(0)
    return centre, float(1.35 * np.max(np.linalg.norm(cue_uv - centre, axis=1))
                         + 0.02 * spec.width)


def _cover(spec: SurgerySpec, camera: CameraModel, T_key: np.ndarray, case):
    """A function that paints an occluder (a dull grey, textured instrument-like disc)
    over every cue of a frame at its true pose ``T``."""
    points = np.vstack([cast_rays(case.target_intersector, T_key, camera, cue.points_px)
                        for cue in case.cues])
    texture = np.random.default_rng(spec.seed + 7).integers(60, 90, (spec.height, spec.width))

    def paint(rgb: np.ndarray, T: np.ndarray) -> None:
        uv, _ = project_points(camera, T, points)
        centre, radius = occluder_disc(spec, uv)
        yy, xx = np.ogrid[:spec.height, :spec.width]
        inside = (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= radius ** 2
        rgb[inside] = texture[inside, None].astype(np.uint8)
    return paint


def pose_msg(header, T: np.ndarray):
    """A rosbags ``geometry_msgs/PoseStamped`` of a 4x4 pose."""
    types = bagio.typestore().types
    q = quaternion_from_pose(T)
    pose = types['geometry_msgs/msg/Pose'](
        position=types['geometry_msgs/msg/Point'](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
        orientation=types['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]))
    return types['geometry_msgs/msg/PoseStamped'](header=header, pose=pose)
