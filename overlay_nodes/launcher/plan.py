"""The plan of one run: every input checked and every decision taken before a process starts.

Pure: no ROS. :func:`plan_graph` raises the project's errors on bad input, so that
``overlay-launch`` refuses it with one line before starting any node.
"""
from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import yaml

from ..case import MIN_PNP_POINTS, cast_cue_points, load_case
from ..errors import CaseError, ConfigError
from ..geometry import CameraModel
from ..io import bagio
from ..registration.methods import METHODS
from ..resources import config_dir
from .restarts import RestartPolicy

__all__ = ['GraphPlan', 'plan_graph', 'node_arguments', 'NODES']

NODES = ('recorder', 'registration', 'compositor', 'tracker', 'ingest')
# Subscriptions that must be matched before the replay starts: topic -> nodes. The nodes
# that take the frames take them as the bag holds them (``image_transport``): a compressed
# bag's JPEGs cost them less to receive and decode than raw frames cost to receive.
IMAGE_CONSUMERS = ('tracker', 'compositor')
EDGES = {
    '/endoscope/camera_info': ('registration', 'compositor'),
    '/tracking/keypoints': ('registration',),
    '/registration/status': ('compositor',),
}



@dataclass(frozen=True)
class GraphPlan:
    """Everything decided before any process starts."""

    bag: Path
    case: Path
    method: str
    record: Path
    rate: float
    params_files: tuple[Path, ...]
    image_topic: str
    images: int
    keyframe_stamp_ns: int
    last_stamp_ns: int
    duration_s: float
    record_topics: tuple[str, ...]
    stop_topic: str
    sim_time: bool = False
    restart: str = 'on-failure'
    max_restarts: int = 3
    prefork: bool = True

    @property
    def image_transport(self) -> str:
        """How the tracker and compositor take the frames: as the bag holds them."""
        return 'compressed' if self.image_topic == bagio.COMPRESSED_TOPIC else 'raw'

    def edges(self) -> dict[str, tuple[str, ...]]:
        """Every subscription of the graph that must match before the replay."""
        return {self.image_topic: IMAGE_CONSUMERS, **EDGES}


def _section_params(files, node: str) -> dict:
    """The parameters a node named ``node`` would get from these files, in order."""
    merged = {}
    for f in files:
        doc = yaml.safe_load(Path(f).read_text()) or {}
        for key in ('/**', node, f'/{node}'):
            merged.update((doc.get(key) or {}).get('ros__parameters', {}) or {})
    return merged


def plan_graph(bag, case, *, method='pnp', record=None, rate=1.0, params=None,
               sim_time=False) -> GraphPlan:
    """Validate the inputs and decide the run; raises the project's errors on bad input."""
    if method not in METHODS:
        raise ConfigError(f'unknown --method {method!r} (available: {", ".join(METHODS)})')
    if not 0 < rate <= 100:
        raise ConfigError(f'--rate must be in (0, 100], got {rate}')
    bag, case = Path(bag), Path(case)
    info = bagio.inspect_bag(bag)
    case_obj = load_case(case)
    if case_obj.num_points < MIN_PNP_POINTS:
        raise CaseError(f'the cues have {case_obj.num_points} key points; PnP needs '
                        f'at least {MIN_PNP_POINTS}')
    stamps, camera = [], None
    for topic, msgtype, _, raw in bagio.iter_messages(bag, [info.image_topic,
                                                            bagio.CAMERA_INFO_TOPIC]):
        msg = bagio.deserialize(raw, msgtype)
        if topic == bagio.CAMERA_INFO_TOPIC:
            if camera is None:
                camera = CameraModel.from_fields(msg.k, msg.d, msg.width, msg.height)
        else:
            stamps.append(bagio.stamp_ns(msg.header.stamp))
    if case_obj.keyframe_index >= len(stamps):
        raise CaseError(f'keyframe.index {case_obj.keyframe_index} but the bag holds '
                        f'{len(stamps)} images')
    cast_cue_points(case_obj, camera)      # every cue ray must hit the model
    if record is None:
        record = Path('runs') / datetime.now().strftime('overlay_%Y%m%d_%H%M%S')
    record = Path(record)
    if record.exists():
        raise ConfigError(f'--record {record} exists already; choose a new path')
    files = (config_dir() / 'graph.yaml',) + ((Path(params),) if params else ())
    for f in files:
        if not f.is_file():
            raise ConfigError(f'parameter file {f} does not exist')
        try:
            yaml.safe_load(f.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(f'parameter file {f} is not valid YAML ({exc})') from None
    rec = _section_params(files, 'recorder')
    launcher = _section_params(files, 'overlay_launch')
    policy = RestartPolicy(launcher.get('restart', 'on-failure'),
                           launcher.get('max_restarts', 3))
    prefork = launcher.get('prefork', True)
    if not isinstance(prefork, bool):
        raise ConfigError(f'overlay_launch prefork must be true or false, got {prefork!r}')
    topics = [info.image_topic] + [t for t in rec.get('topics', []) if t != info.image_topic]
    stop_topic = rec.get('stop_topic', '/overlay/image/compressed')
    if stop_topic not in topics:
        topics.append(stop_topic)
    return GraphPlan(bag, case, method, record, float(rate), files, info.image_topic,
                     len(stamps), stamps[case_obj.keyframe_index], max(stamps),
                     info.duration_s, tuple(topics), stop_topic, bool(sim_time),
                     policy.mode, policy.max_restarts, prefork)


def _ingest_subscribers(plan: GraphPlan) -> dict[str, int]:
    """How many subscriptions each topic the ingest publishes will have in this graph."""
    counts = {topic: len(nodes) for topic, nodes in plan.edges().items()
              if topic.startswith('/endoscope/')}
    for topic in plan.record_topics:
        if topic.startswith('/endoscope/') or topic == bagio.GROUND_TRUTH_TOPIC:
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def node_arguments(plan: GraphPlan, name: str, extra: dict | None = None) -> list[str]:
    args = ['--ros-args', '-r', f'__node:={name}']
    for f in plan.params_files:
        args += ['--params-file', str(f)]
    values = {
        'ingest': {'bag': str(plan.bag), 'rate': plan.rate, 'autostart': False,
                   'publish_clock': plan.sim_time,
                   'expected_subscribers': '[' + ','.join(
                       f'{t}={n}' for t, n in _ingest_subscribers(plan).items()) + ']'},
        'tracker': {'case': str(plan.case), 'keyframe_stamp_ns': plan.keyframe_stamp_ns,
                    'image_transport': plan.image_transport},
        'registration': {'case': str(plan.case), 'method': plan.method},
        'compositor': {'case': str(plan.case), 'image_transport': plan.image_transport},
        'recorder': {'output': str(plan.record), 'stop_topic': plan.stop_topic,
                     'stop_after_stamp_ns': plan.last_stamp_ns,
                     'topics': '[' + ','.join(plan.record_topics) + ']'},
    }[name]
    values.update(extra or {})
    if plan.sim_time and name != 'ingest':
        values['use_sim_time'] = True      # the nodes' clocks follow the bag's /clock
    for key, value in values.items():
        if isinstance(value, bool):
            value = str(value).lower()
        args += ['-p', f'{key}:={value}']
    return args
