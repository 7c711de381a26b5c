"""The node graph, described once: nodes, topics, message types, QoS and edges.

Every node shell, the launcher, the recorder's defaults, the benchmarks and the tests
read names from here, so renaming a topic is one edit. Pure: QoS is named here
(:class:`QosSpec`) and turned into rclpy profiles by :mod:`overlay_nodes.nodes.qos`.

Convention: topic names are relative (``endoscope/image_raw``), so a node resolves them
in its namespace; under the root namespace they are the interface's names
(``/endoscope/image_raw``), which :attr:`Topic.path` gives, as bags record them. The
ROS-wide ``/diagnostics`` and ``/clock`` are global by convention and stay absolute.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ['QosSpec', 'QOS', 'Topic', 'Edge', 'NODES', 'IMAGE', 'COMPRESSED', 'CAMERA_INFO',
           'GROUND_TRUTH', 'KEYPOINTS', 'CUE_MASK', 'POSE', 'STATUS', 'CONFIDENT_POSE',
           'REPLAY_STATUS', 'OVERLAY', 'OVERLAY_COMPRESSED', 'OVERLAY_LAYER', 'DIAGNOSTICS',
           'CLOCK', 'START_SERVICE', 'IMAGE_TRANSPORTS', 'RECORDED', 'STOP_TOPIC', 'subscriptions',
           'edges_before_replay', 'image_topic', 'DIAG', 'status_name', 'total_key',
           'rate_key', 'node_of', 'totals', 'CAMERA_NAMES', 'check_namespace', 'resolve',
           'interface_path', 'remap_arguments', 'SECOND_EYE', 'node_kind']


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile by its intent: always KEEP_LAST and RELIABLE here (Fast DDS drops
    large BEST_EFFORT samples), ``depth`` deep, transient local when ``latched``."""

    depth: int
    latched: bool = False


QOS = {
    # Image publishers keep a few frames so a reliable recorder can still catch up.
    'image_pub': QosSpec(8),
    # Processing stages keep the newest two frames only: latest frame wins.
    'image_sub': QosSpec(2),
    # The compositor must show every frame; it holds images until their result arrives
    # anyway, so it may absorb a short burst, never more.
    'image_sub_display': QosSpec(5),
    # Small per-frame results (key points, poses, status, camera_info). Volatile, so that
    # any publisher matches (a transient-local request refuses volatile camera drivers).
    'state': QosSpec(30),
    'clock': QosSpec(10),
    # Progress that a late joiner must still see.
    'latched': QosSpec(1, latched=True),
    # The recorder: deep; its durability follows what the publishers offer.
    'record': QosSpec(200),
}


@dataclass(frozen=True)
class Topic:
    """One topic of the graph: its name, type, the publisher's QoS and the node that
    publishes it (``bag`` for what only a recording holds)."""

    name: str
    msgtype: str
    qos: str
    publisher: str

    @property
    def path(self) -> str:
        """The absolute name under the root namespace, as recorded in bags."""
        return self.name if self.name.startswith('/') else '/' + self.name


# Start order: the sinks first, so that they are subscribed when frames begin.
NODES = ('recorder', 'registration', 'compositor', 'tracker', 'ingest')
# The compositor of a stereo scope's second eye (``overlay-launch --stereo NS``): the
# compositor's code, under the second eye's namespace.
SECOND_EYE = 'compositor_right'


def node_kind(name: str) -> str:
    """The node (module) a process of the graph runs: ``compositor`` for the second eye's."""
    return 'compositor' if name == SECOND_EYE else name

IMAGE = Topic('endoscope/image_raw', 'sensor_msgs/msg/Image', 'image_pub', 'ingest')
COMPRESSED = Topic('endoscope/image_raw/compressed', 'sensor_msgs/msg/CompressedImage',
                   'image_pub', 'ingest')
CAMERA_INFO = Topic('endoscope/camera_info', 'sensor_msgs/msg/CameraInfo', 'state', 'ingest')
GROUND_TRUTH = Topic('ground_truth/pose', 'geometry_msgs/msg/PoseStamped', 'state', 'bag')
KEYPOINTS = Topic('tracking/keypoints', 'overlay_msgs/msg/TrackedKeypoints', 'state',
                  'tracker')
CUE_MASK = Topic('tracking/cue_mask', 'sensor_msgs/msg/Image', 'image_pub', 'tracker')
POSE = Topic('registration/pose', 'geometry_msgs/msg/PoseStamped', 'state', 'registration')
STATUS = Topic('registration/status', 'overlay_msgs/msg/RegistrationStatus', 'state',
               'registration')
CONFIDENT_POSE = Topic('registration/confident_pose', 'geometry_msgs/msg/PoseStamped',
                       'latched', 'registration')
REPLAY_STATUS = Topic('ingest/replay_status', 'overlay_msgs/msg/ReplayStatus', 'latched',
                      'ingest')
OVERLAY = Topic('overlay/image', 'sensor_msgs/msg/Image', 'image_pub', 'compositor')
OVERLAY_COMPRESSED = Topic('overlay/image/compressed', 'sensor_msgs/msg/CompressedImage',
                           'image_pub', 'compositor')
# The overlay apart from the frame, for a display that lays it over the camera's image.
OVERLAY_LAYER = Topic('overlay/layer', 'overlay_msgs/msg/OverlayLayer', 'image_pub',
                      'compositor')
DIAGNOSTICS = Topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', 'state', 'every node')
CLOCK = Topic('/clock', 'rosgraph_msgs/msg/Clock', 'clock', 'ingest')

# The ingest's service that starts the replay (``std_srvs/srv/Trigger``), private to the
# node (``~/start``, so ``/ingest/start``); the launcher calls it once the graph is connected.
START_SERVICE = 'start'

# How a node takes the endoscope frames (``image_transport``, as ROS's image_transport
# names it): raw images, or the compressed ones decoded by the node itself.
IMAGE_TRANSPORTS = {'raw': IMAGE, 'compressed': COMPRESSED}

# What ``overlay-launch --record`` records besides the input frames, and the topic whose
# last frame ends the recording.
RECORDED = (CAMERA_INFO, GROUND_TRUTH, KEYPOINTS, POSE, STATUS, OVERLAY_COMPRESSED,
            DIAGNOSTICS)
STOP_TOPIC = OVERLAY_COMPRESSED


@dataclass(frozen=True)
class Edge:
    """A subscription of the graph; ``before_replay``: the launcher waits until it has
    matched before it starts the replay."""

    topic: Topic
    node: str
    qos: str
    before_replay: bool = False


def image_topic(transport: str) -> Topic:
    """The frames' topic for an ``image_transport`` name; KeyError if unknown."""
    return IMAGE_TRANSPORTS[transport]


def subscriptions(transport: str = 'raw') -> tuple[Edge, ...]:
    """Every subscription of the processing graph, the frames taken as ``transport``."""
    frames = image_topic(transport)
    return (
        Edge(frames, 'tracker', 'image_sub', before_replay=True),
        Edge(CAMERA_INFO, 'tracker', 'state'),
        Edge(CONFIDENT_POSE, 'tracker', 'latched'),
        Edge(CAMERA_INFO, 'registration', 'state', before_replay=True),
        Edge(KEYPOINTS, 'registration', 'state', before_replay=True),
        Edge(frames, 'compositor', 'image_sub_display', before_replay=True),
        Edge(CAMERA_INFO, 'compositor', 'state', before_replay=True),
        Edge(STATUS, 'compositor', 'state', before_replay=True),
        Edge(REPLAY_STATUS, 'recorder', 'latched'),
        Edge(OVERLAY_COMPRESSED, 'console', 'image_sub'),
        Edge(OVERLAY_LAYER, 'console', 'image_sub'),
        Edge(COMPRESSED, 'console', 'image_sub'),
        Edge(STATUS, 'console', 'state'),
        Edge(CAMERA_INFO, 'console', 'state'),
    )


def edges_before_replay(transport: str = 'raw', namespace: str = ''
                        ) -> dict[str, tuple[str, ...]]:
    """Topic (fully qualified under ``namespace``) -> the nodes whose subscription must
    match before the replay."""
    out: dict[str, tuple[str, ...]] = {}
    for edge in subscriptions(transport):
        if edge.before_replay:
            name = resolve(edge.topic.path, namespace)
            out[name] = out.get(name, ()) + (edge.node,)
    return out


# Under a camera namespace the camera's own topics take a camera driver's names
# (image_pipeline's convention: NS/image_raw, NS/camera_info); the graph's other topics
# are under NS as they are under the root, and the ROS-wide ones stay global.
CAMERA_NAMES = {'endoscope/image_raw': 'image_raw',
                'endoscope/image_raw/compressed': 'image_raw/compressed',
                'endoscope/camera_info': 'camera_info'}
_GLOBAL = ('/diagnostics', '/clock')


def check_namespace(namespace: str) -> str:
    """``namespace`` as an absolute ROS namespace without a trailing slash ('' for the
    root); ValueError naming the problem otherwise."""
    ns = namespace.strip()
    if ns in ('', '/'):
        return ''
    if not ns.startswith('/'):
        ns = '/' + ns
    ns = ns.rstrip('/')
    for token in ns[1:].split('/'):
        if not token or not (token[0].isalpha() or token[0] == '_') or \
                not all(c.isalnum() or c == '_' for c in token):
            raise ValueError(f'{namespace!r} is not a ROS namespace (tokens of letters, '
                             'digits and underscores, not starting with a digit)')
    return ns


def resolve(path: str, namespace: str = '') -> str:
    """The fully qualified name of an interface topic (its :attr:`Topic.path`, or a
    bag's topic) when the graph runs under ``namespace``."""
    if not namespace or path in _GLOBAL:
        return path
    name = path.lstrip('/')
    return f'{namespace}/{CAMERA_NAMES.get(name, name)}'


def interface_path(name: str, namespace: str = '') -> str:
    """:func:`resolve` undone: the interface's name of a topic seen under ``namespace``."""
    if not namespace or not name.startswith(namespace + '/'):
        return name
    rest = name[len(namespace) + 1:]
    camera = {v: k for k, v in CAMERA_NAMES.items()}
    return '/' + camera.get(rest, rest)


def remap_arguments(namespace: str) -> list[str]:
    """The ``--ros-args`` rules that place a node under ``namespace`` with the camera's
    topics renamed (none for the root namespace)."""
    if not namespace:
        return []
    args = ['-r', f'__ns:={namespace}']
    for interface, driver in CAMERA_NAMES.items():
        args += ['-r', f'{interface}:={driver}']
    return args


@dataclass(frozen=True)
class _Diagnostics:
    """The keys of ``/diagnostics``: one status per node (:func:`status_name`); each counter
    becomes ``<counter> total`` and ``<counter> /s`` (:func:`total_key`,
    :func:`rate_key`)."""

    pid: str = 'pid'
    ready_ns: str = 'ready time ns'
    stage_p50_ms: str = 'stage time p50 ms'
    stage_p95_ms: str = 'stage time p95 ms'
    # ingest
    images_out: str = 'images out'
    # tracker
    images_tracked: str = 'images'
    images_skipped: str = 'images skipped'
    # registration: 'frames <state>' per registration state (frames_in), and
    frames_skipped: str = 'frames skipped'
    # compositor
    images_in: str = 'images in'
    overlays_out: str = 'overlays out'
    doubtful_out: str = 'doubtful out'
    unregistered_out: str = 'unregistered out'
    dropped_late: str = 'frames dropped (late)'
    dropped_superseded: str = 'frames dropped (superseded)'
    results_too_late: str = 'results too late'
    bad_poses: str = 'bad poses'
    # recorder
    messages_written: str = 'messages written'
    # launcher
    restarts: str = 'restarts'

    @staticmethod
    def frames_in(state_name: str) -> str:
        """The registration's counter of frames in a state (``REGISTERED`` ...)."""
        return f'frames {state_name.lower()}'


DIAG = _Diagnostics()


def status_name(node: str) -> str:
    """The ``DiagnosticStatus.name`` of a node (``launcher`` for ``overlay-launch``)."""
    return f'overlay/{node}'


def node_of(status: str) -> str:
    """The node a ``DiagnosticStatus.name`` is about (:func:`status_name` undone)."""
    return status.removeprefix('overlay/')


def totals(values: dict) -> dict[str, float]:
    """Counter -> total of a status's ``{key: value}``."""
    return {k.removesuffix(' total'): float(v) for k, v in values.items()
            if k.endswith(' total')}


def total_key(counter: str) -> str:
    return f'{counter} total'


def rate_key(counter: str) -> str:
    return f'{counter} /s'
