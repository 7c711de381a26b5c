"""The plan of one run: every input checked and every decision taken before a process starts.

Pure: no ROS. :func:`plan_graph` raises the project's errors on bad input, so that
``overlay-launch`` refuses it with one line before starting any node.
"""
from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from .. import graph
from ..case import MIN_PNP_POINTS, cast_cue_points, load_case
from ..errors import BagError, CaseError, ConfigError, OverlayError
from ..geometry import CameraModel
from ..io import bagio
from ..registration.methods import GRAPH_METHODS
from ..resources import config_dir
from ..settings import (NODE_PARAMETERS, LauncherSettings, RecorderSettings, build,
                        check_parameter_file, section_overrides)
from .restarts import RestartPolicy

__all__ = ['GraphPlan', 'plan_graph', 'node_values', 'node_arguments']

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
    rectified: bool = False

    @property
    def image_transport(self) -> str:
        """How the tracker and compositor take the frames: as the bag holds them. A
        compressed bag's JPEGs cost them less to receive and decode than raw frames."""
        return 'compressed' if self.image_topic == graph.COMPRESSED.path else 'raw'

    def edges(self) -> dict[str, tuple[str, ...]]:
        """Every subscription of the graph that must match before the replay."""
        return graph.edges_before_replay(self.image_transport)


def plan_graph(bag, case, *, method='pnp', record=None, rate=1.0, params=None,
               sim_time=False, rectified=False) -> GraphPlan:
    """Validate the inputs and decide the run; raises the project's errors on bad input."""
    if method not in GRAPH_METHODS:
        raise ConfigError(f'unknown --method {method!r} '
                          f'(available: {", ".join(GRAPH_METHODS)})')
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
                                                            graph.CAMERA_INFO.path]):
        msg = bagio.deserialize(raw, msgtype)
        if topic == graph.CAMERA_INFO.path:
            if camera is None:
                try:
                    camera = CameraModel.from_info(msg, rectified=rectified)
                except OverlayError as exc:
                    raise BagError(f'{bag}: {exc}') from None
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
        check_parameter_file(f)
    rec = section_overrides(files, 'recorder')
    launcher = build(LauncherSettings, section_overrides(files, 'overlay_launch'))
    policy = RestartPolicy(launcher.restart, launcher.max_restarts)
    recorded = rec.get('topics', RecorderSettings.topics)
    topics = [info.image_topic] + [t for t in recorded if t != info.image_topic]
    stop_topic = rec.get('stop_topic') or graph.STOP_TOPIC.path
    if stop_topic not in topics:
        topics.append(stop_topic)
    plan = GraphPlan(bag, case, method, record, float(rate), files, info.image_topic,
                     len(stamps), stamps[case_obj.keyframe_index], max(stamps),
                     info.duration_s, tuple(topics), stop_topic, bool(sim_time),
                     policy.mode, policy.max_restarts, launcher.prefork, bool(rectified))
    for name in graph.NODES:      # every node's settings as it will build them
        values = {**section_overrides(files, name), **node_values(plan, name)}
        for cls, prefix in NODE_PARAMETERS[name]:
            try:
                build(cls, values, prefix)
            except ConfigError:
                raise
            except OverlayError as exc:     # a core dataclass's own range check
                raise ConfigError(f'{name}: {exc}') from None
    return plan


def _ingest_subscribers(plan: GraphPlan) -> dict[str, int]:
    """How many subscriptions each topic the ingest publishes will have in this graph."""
    published = {t.path for t in (graph.IMAGE, graph.COMPRESSED, graph.CAMERA_INFO,
                                  graph.GROUND_TRUTH)}
    counts = {topic: len(nodes) for topic, nodes in plan.edges().items()
              if topic in published}
    for topic in plan.record_topics:
        if topic in published:
            counts[topic] = counts.get(topic, 0) + 1
    return counts


def node_values(plan: GraphPlan, name: str) -> dict:
    """The per-run parameters the launcher gives node ``name``, after the files."""
    values = {
        'ingest': {'bag': str(plan.bag), 'rate': plan.rate, 'autostart': False,
                   'publish_clock': plan.sim_time,
                   'expected_subscribers': [f'{t}={n}' for t, n in
                                            _ingest_subscribers(plan).items()]},
        'tracker': {'case': str(plan.case), 'keyframe_stamp_ns': plan.keyframe_stamp_ns,
                    'image_transport': plan.image_transport,
                    'camera.rectified': plan.rectified},
        'registration': {'case': str(plan.case), 'method': plan.method,
                         'camera.rectified': plan.rectified},
        'compositor': {'case': str(plan.case), 'image_transport': plan.image_transport,
                       'camera.rectified': plan.rectified},
        'recorder': {'output': str(plan.record), 'stop_topic': plan.stop_topic,
                     'stop_after_stamp_ns': plan.last_stamp_ns,
                     'topics': list(plan.record_topics)},
    }[name]
    if plan.sim_time and name != 'ingest':
        values['use_sim_time'] = True      # the nodes' clocks follow the bag's /clock
    return values


def node_arguments(plan: GraphPlan, name: str, extra: dict | None = None) -> list[str]:
    """The ``--ros-args`` of node ``name``: the parameter files, then its per-run values
    and ``extra`` (a restart's)."""
    args = ['--ros-args', '-r', f'__node:={name}']
    for f in plan.params_files:
        args += ['--params-file', str(f)]
    for key, value in {**node_values(plan, name), **(extra or {})}.items():
        if isinstance(value, bool):
            value = str(value).lower()
        elif isinstance(value, (list, tuple)):
            value = '[' + ','.join(str(v) for v in value) + ']'
        args += ['-p', f'{key}:={value}']
    return args
