"""Every node's parameters, declared once as validated settings dataclasses.

A node declares one ROS parameter per field of its groups (:data:`NODE_PARAMETERS`,
``prefix`` + field name), with the field's default, and builds the dataclasses, which
validate themselves. ``config/graph.yaml`` and a user's ``--params`` file hold only
overrides; :func:`check_parameter_file` refuses a key that no node declares, so a
mistyped key is an error instead of a silently ignored line. Pure: no ROS.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from pathlib import Path

import yaml

from . import graph
from .errors import ConfigError
from .io.replay import ReplaySettings
from .registration.methods import GRAPH_METHODS
from .registration.pnp import PnPSettings
from .render.overlay import OverlayStyle
from .tracking.surface import SurfaceSettings
from .tracking.tracker import TrackerSettings

__all__ = ['IngestSettings', 'TrackerNodeSettings', 'RegistrationSettings',
           'SilhouetteSettings', 'CameraSettings', 'CompositorSettings', 'RecorderSettings',
           'LauncherSettings',
           'NODE_PARAMETERS', 'ROS_PARAMETERS', 'parameter_names', 'check_parameter_file',
           'section_overrides']


def _check_transport(transport: str) -> None:
    if transport not in graph.IMAGE_TRANSPORTS:
        raise ConfigError(f'image_transport must be one of {", ".join(graph.IMAGE_TRANSPORTS)}'
                          f', got {transport!r}')


@dataclass(frozen=True)
class IngestSettings:
    """The ingest's source and start (the replay's own options: ``ReplaySettings``)."""

    bag: str = ''                   # a rosbag2 folder or .mcap file ...
    video: str = ''                 # ... or a video file or V4L2 device: exactly one
    camera_info_url: str = ''       # a video source's calibration: path, file:// or
    #                                 package:// URL; YAML, or INI by its extension
    autostart: bool = True          # false: wait for the ``~/start`` service
    # 'topic=count' entries: before the first message, wait (up to wait_timeout_s) until
    # each of these publishers has matched that many subscriptions, so that no subscriber
    # misses the key frame to discovery still in progress.
    expected_subscribers: tuple[str, ...] = ('',)
    wait_timeout_s: float = 10.0
    frame_id: str = 'endoscope_optical_frame'

    def __post_init__(self):
        if bool(self.bag) == bool(self.video):
            raise ConfigError('set exactly one of the parameters "bag" and "video"')
        if not self.wait_timeout_s >= 0:
            raise ConfigError(f'wait_timeout_s must be >= 0, got {self.wait_timeout_s}')
        self.expected()       # refuse a malformed entry now

    def expected(self) -> dict[str, int]:
        """``expected_subscribers`` as topic -> count."""
        out = {}
        for entry in self.expected_subscribers:
            if not entry:
                continue
            topic, sep, count = str(entry).rpartition('=')
            if not sep or not count.isdigit():
                raise ConfigError(f'expected_subscribers entry {entry!r} is not "topic=count"')
            out[topic] = int(count)
        return out


@dataclass(frozen=True)
class TrackerNodeSettings:
    """The tracker node's inputs (the tracking itself: ``TrackerSettings``)."""

    case: str = ''
    # The launcher resolves the key frame to its stamp; 0: the case's key-frame index,
    # counted in images received (a live source).
    keyframe_stamp_ns: int = 0
    min_points: int = 4             # fewer tracked points: the state is LOST
    image_transport: str = 'raw'    # raw or compressed: the frames as the source has them
    state_dir: str = ''             # where a restarted tracker finds what it resumes from

    def __post_init__(self):
        _check_transport(self.image_transport)
        if self.min_points < 3:
            raise ConfigError(f'min_points must be >= 3, got {self.min_points}')
        if self.keyframe_stamp_ns < 0:
            raise ConfigError('keyframe_stamp_ns must be >= 0')


@dataclass(frozen=True)
class RegistrationSettings:
    """The registration node: method and the doubtful-pose thresholds."""

    case: str = ''
    method: str = 'pnp'
    frame_id: str = 'endoscope_optical_frame'
    degraded_rms_px: float = 1.5    # PnP: above this RMS (or < half the points inliers)
    degraded_iou: float = 0.6       # silhouette methods: below this IoU
    max_jump_m: float = 0.01        # a pose that moved more than this from the previous
    reject_jump_m: float = 0.03     # ... more than this: not shown until a frame confirms it
    reject_iou: float = 0.2         # silhouette methods: below this IoU, not shown
    refine_period_s: float = 0.5    # async_hybrid: a frame refined at most this often

    def __post_init__(self):
        if self.method not in GRAPH_METHODS:
            raise ConfigError(f'unknown registration method {self.method!r} '
                              f'(available: {", ".join(GRAPH_METHODS)})')
        if not self.degraded_rms_px > 0 or not 0 <= self.degraded_iou <= 1 or \
                not self.max_jump_m > 0:
            raise ConfigError('degraded_rms_px > 0, degraded_iou in 0..1 and max_jump_m > 0 '
                              'are required')
        if not self.reject_jump_m >= self.max_jump_m or \
                not 0 <= self.reject_iou <= self.degraded_iou:
            raise ConfigError('reject_jump_m >= max_jump_m and 0 <= reject_iou <= '
                              'degraded_iou are required')
        if not self.refine_period_s >= 0:
            raise ConfigError('refine_period_s >= 0 is required')


@dataclass(frozen=True)
class CameraSettings:
    """How a node reads ``camera_info`` (every node that projects into the image)."""

    # The images are already rectified (a driver's ``image_rect``): the camera is
    # camera_info's ``P`` and ``d`` is not applied again (camera_info's semantics).
    rectified: bool = False


@dataclass(frozen=True)
class SilhouetteSettings:
    """Per-frame options of the silhouette methods (silhouette, lm, hybrid)."""

    grid_px: int = 64               # render grid, long side, around the cue
    sigma: float = 0.7              # blur, squared grid pixels (every silhouette method)
    iterations: int = 2             # LM iterations per frame (lm, hybrid)
    adam_steps: int = 20            # Adam steps per frame (silhouette)
    keypoint_weight: float = 30.0   # hybrid: a key point's residual against a mask pixel's

    def __post_init__(self):
        if self.grid_px < 16 or not self.sigma > 0 or self.iterations < 1 or \
                self.adam_steps < 1 or not self.keypoint_weight >= 0:
            raise ConfigError('silhouette.grid_px >= 16, sigma > 0, iterations and '
                              'adam_steps >= 1, keypoint_weight >= 0 are required')


@dataclass(frozen=True)
class CompositorSettings:
    """The compositor: what it shows, and how long it waits for it."""

    case: str = ''
    image_transport: str = 'raw'
    jpeg_quality: int = 80
    result_timeout_s: float = 0.5   # frames without a result are shown, marked, only after
                                    # this long without a posed frame drawn
    max_pending_frames: int = 30    # frames held for their result at most
    min_confidence: float = 0.3     # below it (or DEGRADED) the model is faded, marked
    doubtful_alpha: float = 0.35    # fade of a doubtful pose (1: as a confident one)
    max_frame_age_s: float = 0.0    # no frame older than this is drawn (from its arrival);
                                    # 0: automatic (render/sync.py, DisplayQueue)
    # A second eye's compositor: the namespace of the eye that registers ('/' for the
    # root); its poses are carried to this eye through both eyes' camera_info. Empty:
    # this compositor's own eye registers.
    stereo_of: str = ''

    def __post_init__(self):
        _check_transport(self.image_transport)
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f'jpeg_quality must be in 1..100, got {self.jpeg_quality}')
        if not self.result_timeout_s > 0 or not self.max_frame_age_s >= 0 or \
                self.max_pending_frames < 1:
            raise ConfigError('result_timeout_s > 0, max_frame_age_s >= 0 and '
                              'max_pending_frames >= 1 are required')
        if not 0 <= self.min_confidence <= 1 or not 0 <= self.doubtful_alpha <= 1:
            raise ConfigError('min_confidence and doubtful_alpha must be in 0..1')
        if self.stereo_of:
            try:
                graph.check_namespace(self.stereo_of)
            except ValueError as exc:
                raise ConfigError(f'stereo_of: {exc}') from None


@dataclass(frozen=True)
class RecorderSettings:
    """What the recorder writes, and when it stops."""

    output: str = ''
    topics: tuple[str, ...] = tuple(t.path for t in graph.RECORDED)
    stop_topic: str = ''            # with stop_after_stamp_ns: the run's last frame
    stop_after_stamp_ns: int = 0
    finish_idle_s: float = 3.0      # the replay over and stop_topic silent this long: stop
    segment: int = 0                # k > 0: a restarted recorder writes segment k

    def __post_init__(self):
        if not self.output:
            raise ConfigError('parameter "output" (the bag to write) is empty')
        if not self.finish_idle_s > 0 or self.segment < 0:
            raise ConfigError('finish_idle_s > 0 and segment >= 0 are required')


@dataclass(frozen=True)
class LauncherSettings:
    """``overlay-launch`` itself (section ``overlay_launch``)."""

    restart: str = 'on-failure'     # restart a node that crashes or is killed (or: never)
    max_restarts: int = 3           # per node and run; then the run ends with an error
    # Fork every node from a server that imported their code once (false: start each with
    # python -m, paying its imports).
    prefork: bool = True
    camera_wait_s: float = 30.0     # --live: how long to wait for the camera's first topic

    def __post_init__(self):
        if not self.camera_wait_s > 0:
            raise ConfigError(f'camera_wait_s must be > 0, got {self.camera_wait_s}')


# Node name -> its parameter groups: (dataclass, prefix of its parameter names).
NODE_PARAMETERS = {
    'ingest': ((IngestSettings, ''), (ReplaySettings, '')),
    'tracker': ((TrackerNodeSettings, ''), (TrackerSettings, ''), (SurfaceSettings, 'surface.'),
                (CameraSettings, 'camera.')),
    'registration': ((RegistrationSettings, ''), (PnPSettings, 'pnp.'),
                     (SilhouetteSettings, 'silhouette.'), (CameraSettings, 'camera.')),
    'compositor': ((CompositorSettings, ''), (OverlayStyle, 'style.'),
                   (CameraSettings, 'camera.')),
    graph.SECOND_EYE: ((CompositorSettings, ''), (OverlayStyle, 'style.'),
                       (CameraSettings, 'camera.')),
    'recorder': ((RecorderSettings, ''),),
    'overlay_launch': ((LauncherSettings, ''),),
}
# Parameters that rclpy itself declares (or reads) on every node.
ROS_PARAMETERS = ('use_sim_time', 'start_type_description_service')
ROS_PREFIXES = ('qos_overrides.',)


def parameter_names(node: str) -> tuple[str, ...]:
    """Every parameter name ``node`` declares."""
    return tuple(prefix + f.name for cls, prefix in NODE_PARAMETERS[node]
                 for f in dataclasses.fields(cls))


def field_types(cls) -> dict[str, type]:
    """Field name -> its annotated type (``int``, ``float``, ``tuple[str, ...]`` ...)."""
    return typing.get_type_hints(cls)


def _flatten(values: dict, prefix: str = '') -> dict:
    """``{'pnp': {'min_inliers': 5}}`` -> ``{'pnp.min_inliers': 5}``, as ROS reads it."""
    out = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f'{prefix}{key}.'))
        else:
            out[f'{prefix}{key}'] = value
    return out


def _load(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f'parameter file {path} does not exist')
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f'parameter file {path} is not valid YAML ({exc})') from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(f'parameter file {path} is not a mapping of node names')
    return doc


def check_parameter_file(path) -> None:
    """Refuse a parameter file with a key no node declares, or a node it does not know.

    A section names a node (``tracker``, ``/tracker``) or every node (``/**``: each key
    must be declared by at least one node).

    Raises:
        ConfigError: naming the file, the section and the key.
    """
    path = Path(path)
    for section, body in _load(path).items():
        node = str(section).lstrip('/')
        if node != '**' and node not in NODE_PARAMETERS:
            raise ConfigError(f'{path}: section {section!r} names no node of the graph '
                              f'({", ".join(NODE_PARAMETERS)})')
        params = (body or {}).get('ros__parameters') if isinstance(body, dict) else None
        if not isinstance(params, dict):
            raise ConfigError(f'{path}: section {section!r} needs a "ros__parameters" mapping')
        known = (set().union(*(parameter_names(n) for n in NODE_PARAMETERS))
                 if node == '**' else set(parameter_names(node)))
        for key in _flatten(params):
            if key not in known and key not in ROS_PARAMETERS and \
                    not key.startswith(ROS_PREFIXES):
                raise ConfigError(f'{path}: {section} has no parameter {key!r}')


def section_overrides(files, node: str) -> dict:
    """The flattened parameters ``node`` gets from these files, later files winning."""
    merged = {}
    for f in files:
        doc = _load(Path(f))
        for key in ('/**', node, f'/{node}'):
            body = doc.get(key) or {}
            merged.update(_flatten(body.get('ros__parameters') or {}))
    return merged


def build(cls, values: dict, prefix: str = ''):
    """``cls`` from the parameters in ``values`` (the rest at their defaults)."""
    hints = field_types(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if prefix + f.name in values:
            kwargs[f.name] = coerce(values[prefix + f.name], hints[f.name], prefix + f.name)
    return cls(**kwargs)


def coerce(value, kind, name: str):
    """A parameter value as its field's type (an int for a float field, a list for a
    tuple); ConfigError for a value of another type."""
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typing.get_origin(kind) is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'parameter {name} must be a list, got {value!r}')
        return tuple(value)
    if kind in (int, float, str, bool) and not (
            isinstance(value, kind) and (kind is bool or not isinstance(value, bool))):
        raise ConfigError(f'parameter {name} must be {kind.__name__}, got {value!r}')
    return value
