"""Freezing one frame of a live camera, with its camera_info: ``overlay-init --live``.

A short-lived node in the camera's namespace takes the first image (compressed or raw,
whichever comes first) that arrives after a camera_info; best effort, so that it takes
any driver's QoS.
"""
from __future__ import annotations

import time

import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from .. import graph
from ..errors import OverlayError
from ..geometry import CameraModel
from ..imaging import frame_to_rgb

__all__ = ['capture_frame', 'check_camera_ns']


def check_camera_ns(namespace: str) -> str:
    """The namespace, checked (:func:`graph.check_namespace`); OverlayError if it is not
    a ROS namespace."""
    try:
        return graph.check_namespace(namespace)
    except ValueError as exc:
        raise OverlayError(f'--camera-ns: {exc}') from None


def capture_frame(namespace: str = '', *, timeout_s: float = 30.0,
                  rectified: bool = False) -> tuple[np.ndarray, CameraModel]:
    """The camera's next frame (RGB) and its camera; OverlayError when none comes within
    ``timeout_s`` or the frame disagrees with camera_info."""
    ns = check_camera_ns(namespace)
    names = {t: graph.resolve(t.path, ns) for t in (graph.COMPRESSED, graph.IMAGE,
                                                    graph.CAMERA_INFO)}
    got: dict[str, object] = {}
    context = rclpy.Context()
    rclpy.init(args=[], context=context)
    node = rclpy.create_node('overlay_init', context=context)
    try:
        node.create_subscription(CameraInfo, names[graph.CAMERA_INFO],
                                 lambda m: got.setdefault('info', m), qos_profile_sensor_data)
        for topic, cls in ((graph.COMPRESSED, CompressedImage), (graph.IMAGE, Image)):
            node.create_subscription(
                cls, names[topic],
                lambda m: got.setdefault('image', m) if 'info' in got else None,
                qos_profile_sensor_data)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + timeout_s
        while 'image' not in got and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        executor.shutdown()
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    if 'image' not in got:
        raise OverlayError(f'no frame with camera_info on {names[graph.COMPRESSED]}, '
                           f'{names[graph.IMAGE]} and {names[graph.CAMERA_INFO]} within '
                           f'{timeout_s:.0f} s; check --camera-ns')
    rgb = frame_to_rgb(got['image'])
    camera = CameraModel.from_info(got['info'], rectified=rectified)
    if rgb.shape[:2] != (camera.height, camera.width):
        raise OverlayError(f'the frame is {rgb.shape[1]}x{rgb.shape[0]} but camera_info '
                           f'says {camera.width}x{camera.height}')
    return rgb, camera
