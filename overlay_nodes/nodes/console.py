"""Console node: serves the live overlay, the registration state, fps and latency on a page.

Subscribes ``/overlay/image/compressed`` (newest frame wins), or with ``--layer`` the
camera's ``/endoscope/image_raw/compressed`` and ``/overlay/layer``, which the page lays
over the frame itself (the graph then encodes no composited video for the console);
``registration/status`` and ``/endoscope/camera_info`` (the moment a frame enters the graph,
for the latency); with ``--stereo NS`` the same for a stereo scope's second eye under NS,
shown beside the first. Serves ``http://HOST:PORT/`` with aiohttp. Runs until
SIGINT/SIGTERM.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time

import rclpy
from aiohttp import web
from overlay_msgs.msg import OverlayLayer, RegistrationStatus
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage

from .. import graph
from ..console import ConsoleState, make_app
from ..console.state import LayerPairs
from ..errors import OverlayError
from ..render.compose import state_name
from ..render.layer import layer_json
from . import qos
from .common import make_executor, stamp_ns


class ConsoleNode(Node):
    """Feeds ``state`` (and ``second``, a stereo scope's second eye under the namespace
    ``second_ns``: its overlay, or camera frames and layers, and camera_info there)."""

    def __init__(self, state: ConsoleState, *, layer: bool = False,
                 second: ConsoleState | None = None, second_ns: str = '', **kwargs):
        super().__init__('console', **kwargs)
        self.state = state
        self._eye(state, layer, lambda topic: topic.name)
        if second is not None:
            self._eye(second, layer, lambda topic: graph.resolve(topic.path, second_ns))
        self.create_subscription(RegistrationStatus, graph.STATUS.name, self._on_status,
                                 qos.STATE)

    def _eye(self, state: ConsoleState, layer: bool, name) -> None:
        """The subscriptions that show one eye; ``name(topic)``: its name for that eye."""
        if layer:
            pairs = LayerPairs()
            self.create_subscription(
                CompressedImage, name(graph.COMPRESSED),
                lambda m: _show(state, pairs.add_image(stamp_ns(m.header.stamp),
                                                       bytes(m.data))), qos.IMAGE_SUB)
            self.create_subscription(OverlayLayer, name(graph.OVERLAY_LAYER),
                                     lambda m: self._on_layer(state, pairs, m), qos.IMAGE_SUB)
        else:
            self.create_subscription(
                CompressedImage, name(graph.OVERLAY_COMPRESSED),
                lambda m: state.on_frame(stamp_ns(m.header.stamp), bytes(m.data), time.time()),
                qos.IMAGE_SUB)
        self.create_subscription(
            CameraInfo, name(graph.CAMERA_INFO),
            lambda m: state.on_input(stamp_ns(m.header.stamp), time.time()), qos.STATE)

    def _on_layer(self, state: ConsoleState, pairs: LayerPairs, msg: OverlayLayer) -> None:
        received = time.time()
        try:
            layer, fill = layer_json(msg)
        except OverlayError as exc:
            self.get_logger().warning(f'layer skipped: {exc}', throttle_duration_sec=5.0)
            return
        _show(state, pairs.add_layer(stamp_ns(msg.header.stamp), layer, fill, received))

    def _on_status(self, msg: RegistrationStatus) -> None:
        self.state.on_status(stamp_ns(msg.header.stamp),
                             state=state_name(msg.state),
                             method=msg.method, message=msg.message,
                             registered=bool(msg.pose_valid))


def _show(state: ConsoleState, pair) -> None:
    """A camera frame paired with its layer, to ``state``."""
    if pair is not None:
        stamp, jpeg, layer, fill, received = pair
        state.on_frame(stamp, jpeg, received, layer=layer, fill=fill)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog='overlay-console',
                                description='Serve the live overlay on a local web page.')
    p.add_argument('--host', default='127.0.0.1')
    p.add_argument('--port', type=int, default=8080)
    p.add_argument('--camera-ns', default='',
                   help='the namespace of a graph started with overlay-launch --camera-ns')
    p.add_argument('--stereo', default='', metavar='NS',
                   help="also show a stereo scope's second eye, drawn under NS (as "
                        'overlay-launch --stereo NS), beside the first')
    p.add_argument('--layer', action='store_true',
                   help="lay the overlay layer over the camera's compressed frames in the "
                        'page, so that the graph encodes no composited video for the console')
    args, ros_args = p.parse_known_args(sys.argv[1:] if argv is None else argv)
    if not 0 < args.port < 65536:
        p.error('--port must be in 1..65535')
    try:
        namespace = graph.check_namespace(args.camera_ns)
    except ValueError as exc:
        p.error(f'--camera-ns: {exc}')
    try:
        second_ns = graph.check_namespace(args.stereo) if args.stereo else ''
    except ValueError as exc:
        p.error(f'--stereo: {exc}')
    if args.stereo and not second_ns:
        p.error('--stereo: the second eye needs a namespace of its own')
    if namespace:
        ros_args = [*ros_args, *(['--ros-args'] if '--ros-args' not in ros_args else []),
                    *graph.remap_arguments(namespace)]
    rclpy.init(args=['overlay-console', *ros_args])
    state = ConsoleState()
    second = ConsoleState() if second_ns else None
    node = ConsoleNode(state, layer=args.layer, second=second, second_ns=second_ns)
    executor = make_executor('events')
    executor.add_node(node)

    stop = threading.Event()

    def spin():
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()

    async def app():
        return make_app(state, host=args.host, layer=args.layer, second=second)
    code = 0
    try:
        web.run_app(app(), host=args.host, port=args.port, print=lambda *_: node.get_logger()
                    .info(f'serving http://{args.host}:{args.port}/'))
    except OSError as exc:
        print(f'overlay-console: cannot serve on {args.host}:{args.port} ({exc.strerror})',
              file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()            # the executor stops before the node goes (else it aborts)
        spinner.join(timeout=5)
        executor.remove_node(node)
        node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
