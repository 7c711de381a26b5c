"""The plan of one run: every input checked and every decision taken before a process starts.

Pure: no ROS. :func:`plan_graph` raises the project's errors on bad input, so that
``overlay-launch`` refuses it with one line before starting any node.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from .. import graph
from ..case import MIN_PNP_POINTS, cast_cue_points, load_case
from ..errors import BagError, CaseError, ConfigError, ImageError, OverlayError
from ..geometry import CameraModel
from ..imaging import frame_to_gray, read_gray_image
from ..io import bagio
from ..io.replay import check_rate
from ..registration.methods import GRAPH_METHODS
from ..resources import config_dir
from ..settings import (NODE_PARAMETERS, LauncherSettings, RecorderSettings, build,
                        check_parameter_file, section_overrides)
from .restarts import RestartPolicy

__all__ = ['GraphPlan', 'plan_graph', 'plan_live', 'node_values', 'node_arguments']

@dataclass(frozen=True)
class GraphPlan:
    """Everything decided before any process starts."""

    bag: Path | None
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
    namespace: str = ''           # the camera namespace ('' for the root)
    live: bool = False            # a camera, not a bag: no ingest; duration_s 0: no end
    camera_wait_s: float = 30.0
    stereo: str = ''              # the second eye's namespace, drawn too ('': none)

    @property
    def nodes(self) -> tuple[str, ...]:
        """The nodes this run starts, in start order."""
        nodes = []
        for n in graph.NODES:
            if not (self.live and n == 'ingest'):
                nodes.append(n)
            if n == 'compositor' and self.stereo:
                nodes.append(graph.SECOND_EYE)
        return tuple(nodes)

    def second_eye(self, topic: graph.Topic) -> str:
        """A topic of the second eye's compositor, fully qualified."""
        return graph.resolve(topic.path, self.stereo)

    @property
    def image_transport(self) -> str:
        """How the tracker and compositor take the frames: as the bag holds them. A
        compressed bag's JPEGs cost them less to receive and decode than raw frames."""
        return 'compressed' if self.image_topic == graph.COMPRESSED.path else 'raw'

    def edges(self) -> dict[str, tuple[str, ...]]:
        """Every subscription of the graph that must match before the replay, by fully
        qualified topic."""
        edges = graph.edges_before_replay(self.image_transport, self.namespace)
        if self.stereo:
            for name in (self.second_eye(graph.image_topic(self.image_transport)),
                         self.second_eye(graph.CAMERA_INFO),
                         graph.resolve(graph.STATUS.path, self.namespace),
                         graph.resolve(graph.CAMERA_INFO.path, self.namespace)):
                edges[name] = edges.get(name, ()) + (graph.SECOND_EYE,)
        return edges


def plan_graph(bag, case, *, method='pnp', record=None, rate=1.0, params=None,
               sim_time=False, rectified=False, camera_ns='', stereo='') -> GraphPlan:
    """Validate the inputs and decide the run; raises the project's errors on bad input.

    ``image_topic``, ``record_topics`` and ``stop_topic`` of the plan are the bag's names
    (the interface's); under ``camera_ns`` the nodes see them by :func:`graph.resolve`."""
    namespace = _namespace(camera_ns)
    _check_method(method)
    check_rate(rate, '--rate')
    bag, case = Path(bag), Path(case)
    info = bagio.inspect_bag(bag)
    _check_topic_types(bag, info)
    case_obj = _case(case)
    stamps, camera, key_size = [], None, None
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
            if len(stamps) == case_obj.keyframe_index:
                key_size = _key_frame_size(bag, msg, len(stamps))
            stamps.append(bagio.stamp_ns(msg.header.stamp))
    if case_obj.keyframe_index >= len(stamps):
        raise CaseError(f'keyframe.index {case_obj.keyframe_index} but the bag holds '
                        f'{len(stamps)} images')
    if len(set(stamps)) < len(stamps):
        raise BagError(f'{bag}: {len(stamps) - len(set(stamps))} of its {len(stamps)} images '
                       'repeat an earlier stamp (a frame is known by its stamp)')
    back = next((i for i in range(1, len(stamps)) if stamps[i] < stamps[i - 1]), None)
    if back is not None:   # the stages take the newest stamp for the newest frame
        raise BagError(f'{bag}: image {back} is stamped '
                       f'{(stamps[back - 1] - stamps[back]) / 1e9:.3f} s before image '
                       f'{back - 1} (frames are ordered by their stamps, which must increase)')
    _check_sizes(bag, case_obj, camera, key_size)
    cast_cue_points(case_obj, camera)      # every cue ray must hit the model
    second = _second_eye(stereo, namespace)
    if second:
        wanted = [graph.resolve(t, second) for t in (info.image_topic, graph.CAMERA_INFO.path)]
        missing = [t for t in wanted if not info.topics.get(t, (0, 0))[1]]
        if missing:
            raise BagError(f'--stereo {second}: bag {bag} has no {" or ".join(missing)}')
        for _, msgtype, _, raw in bagio.iter_messages(bag, [wanted[1]]):
            try:      # the second eye's lens is drawn through as well
                CameraModel.from_info(bagio.deserialize(raw, msgtype), rectified=rectified)
            except OverlayError as exc:
                raise BagError(f'{bag}: {wanted[1]}: {exc}') from None
            break
    return _planned(GraphPlan(bag, case, method, _record(record), float(rate), (),
                              info.image_topic, len(stamps), stamps[case_obj.keyframe_index],
                              max(stamps), info.duration_s, (), '', bool(sim_time),
                              rectified=bool(rectified), namespace=namespace,
                              stereo=second), params)


def plan_live(case, *, transport='compressed', method='pnp', record=None, params=None,
              rectified=False, camera_ns='', seconds=0.0, stereo='') -> GraphPlan:
    """The plan of a run on a live camera (no bag, no ingest): until stopped, or
    ``seconds``. The key frame is the case's ``keyframe.index``-th image received; the
    cue's rays are cast when camera_info arrives."""
    namespace = _namespace(camera_ns)
    _check_method(method)
    if not seconds >= 0:
        raise ConfigError(f'--seconds must be >= 0, got {seconds}')
    case = Path(case)
    _case(case)
    return _planned(GraphPlan(None, case, method, _record(record), 1.0, (),
                              graph.image_topic(transport).path, 0, 0, 0, float(seconds),
                              (), '', rectified=bool(rectified), namespace=namespace,
                              live=True, stereo=_second_eye(stereo, namespace)), params)


def _check_topic_types(bag: Path, info: bagio.BagInfo) -> None:
    """The images, camera_info and ground truth are of the interface's types."""
    image = next(t for t in graph.IMAGE_TRANSPORTS.values() if t.path == info.image_topic)
    for topic in (image, graph.CAMERA_INFO, graph.GROUND_TRUTH):
        found = info.topics.get(topic.path, (topic.msgtype, 0))[0]
        if found != topic.msgtype:
            raise BagError(f'{bag}: {topic.path} holds {found} messages, not '
                           f'{topic.msgtype}')


def _key_frame_size(bag: Path, msg, index: int) -> tuple[int, int]:
    """``(width, height)`` of the key frame's image, decoded as the tracker will."""
    try:
        gray = frame_to_gray(msg)
    except Exception as exc:      # the decoders raise many kinds on a damaged frame
        raise BagError(f'{bag}: the key frame (image {index}) cannot be decoded: {exc}') \
            from None
    return gray.shape[1], gray.shape[0]


def _check_sizes(bag: Path, case, camera: CameraModel, key_size) -> None:
    """The key frame, in the bag and in the case's ``keyframe.image``, has the size that
    camera_info gives: the cue's pixels and the model's projection are in its pixels."""
    size = (camera.width, camera.height)
    if key_size != size:
        raise BagError(f'{bag}: the key frame is {key_size[0]}x{key_size[1]} but camera_info '
                       f'says {size[0]}x{size[1]}')
    if case.keyframe_image is not None:
        try:
            image = read_gray_image(case.keyframe_image)     # as the tracker reads it
        except ImageError:
            raise CaseError(f'keyframe.image {case.keyframe_image} is not an image') \
                from None
        if (image.shape[1], image.shape[0]) != size:
            raise CaseError(f'keyframe.image {case.keyframe_image} is '
                            f'{image.shape[1]}x{image.shape[0]} but camera_info says '
                            f'{size[0]}x{size[1]}')


def _namespace(camera_ns: str) -> str:
    try:
        return graph.check_namespace(camera_ns)
    except ValueError as exc:
        raise ConfigError(f'--camera-ns: {exc}') from None


def _second_eye(stereo: str, namespace: str) -> str:
    if not stereo:
        return ''
    try:
        second = graph.check_namespace(stereo)
    except ValueError as exc:
        raise ConfigError(f'--stereo: {exc}') from None
    if second == namespace:
        raise ConfigError(f'--stereo {stereo}: the second eye needs its own namespace')
    return second


def _check_method(method: str) -> None:
    if method not in GRAPH_METHODS:
        raise ConfigError(f'unknown --method {method!r} '
                          f'(available: {", ".join(GRAPH_METHODS)})')


def _case(case: Path):
    case_obj = load_case(case)
    if case_obj.num_points < MIN_PNP_POINTS:
        raise CaseError(f'the cues have {case_obj.num_points} key points; PnP needs '
                        f'at least {MIN_PNP_POINTS}')
    return case_obj


def _record(record) -> Path:
    if record is None:
        record = Path('runs') / datetime.now().strftime('overlay_%Y%m%d_%H%M%S')
    record = Path(record)
    if record.exists():
        raise ConfigError(f'--record {record} exists already; choose a new path')
    try:      # where the recorder will write, made now rather than fail in the node
        record.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f'--record {record}: cannot make its folder ({exc.strerror or exc})'
                          ) from None
    return record


def _planned(plan: GraphPlan, params) -> GraphPlan:
    """The plan completed from the parameter files, every node's settings checked."""
    files = (config_dir() / 'graph.yaml',) + ((Path(params),) if params else ())
    for f in files:
        check_parameter_file(f)
    rec = section_overrides(files, 'recorder')
    launcher = build(LauncherSettings, section_overrides(files, 'overlay_launch'))
    policy = RestartPolicy(launcher.restart, launcher.max_restarts)
    recorded = rec.get('topics', RecorderSettings.topics)
    topics = [plan.image_topic] + [t for t in recorded if t != plan.image_topic]
    stop_topic = rec.get('stop_topic') or graph.STOP_TOPIC.path
    if stop_topic not in topics:
        topics.append(stop_topic)
    plan = dataclasses.replace(plan, params_files=files, record_topics=tuple(topics),
                               stop_topic=stop_topic, restart=policy.mode,
                               max_restarts=policy.max_restarts, prefork=launcher.prefork,
                               camera_wait_s=launcher.camera_wait_s)
    for name in plan.nodes:      # every node's settings as it will build them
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
    counts = {graph.interface_path(topic, plan.namespace): len(nodes)
              for topic, nodes in plan.edges().items()}
    counts = {topic: n for topic, n in counts.items() if topic in published}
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
        'recorder': {'output': str(plan.record),
                     'stop_topic': graph.resolve(plan.stop_topic, plan.namespace),
                     'stop_after_stamp_ns': plan.last_stamp_ns,
                     'topics': [graph.resolve(t, plan.namespace) for t in plan.record_topics]
                     + ([plan.second_eye(graph.OVERLAY_COMPRESSED),
                         plan.second_eye(graph.CAMERA_INFO)] if plan.stereo else [])},
        graph.SECOND_EYE: {'case': str(plan.case), 'image_transport': plan.image_transport,
                           'camera.rectified': plan.rectified,
                           'stereo_of': plan.namespace or '/'},
    }[name]
    if plan.sim_time and name != 'ingest':
        values['use_sim_time'] = True      # the nodes' clocks follow the bag's /clock
    if plan.live:
        # A camera driver often publishes best effort, which a reliable subscription
        # refuses; a best-effort one takes either. A parameter file's override wins.
        mine = section_overrides(plan.params_files, name)
        for topic in _camera_topics(plan, name):
            key = f'qos_overrides.{topic}.subscription.reliability'
            if key not in mine:
                values[key] = 'best_effort'
    return values


def _camera_topics(plan: GraphPlan, name: str) -> list[str]:
    """The camera topics node ``name`` subscribes to, fully qualified."""
    own = plan.stereo if name == graph.SECOND_EYE else plan.namespace
    frames = graph.resolve(plan.image_topic, own)
    info = graph.resolve(graph.CAMERA_INFO.path, own)
    return {'tracker': [frames, info], 'registration': [info], 'compositor': [frames, info],
            graph.SECOND_EYE: [frames, info, graph.resolve(graph.CAMERA_INFO.path,
                                                          plan.namespace)]}.get(name, [])


def node_arguments(plan: GraphPlan, name: str, extra: dict | None = None) -> list[str]:
    """The ``--ros-args`` of node ``name``: the parameter files, then its per-run values
    and ``extra`` (a restart's)."""
    namespace = plan.stereo if name == graph.SECOND_EYE else plan.namespace
    args = ['--ros-args', '-r', f'__node:={name}', *graph.remap_arguments(namespace)]
    for f in plan.params_files:
        args += ['--params-file', str(f)]
    for key, value in {**node_values(plan, name), **(extra or {})}.items():
        if isinstance(value, bool):
            value = str(value).lower()
        elif isinstance(value, (list, tuple)):
            value = '[' + ','.join(str(v) for v in value) + ']'
        args += ['-p', f'{key}:={value}']
    return args
