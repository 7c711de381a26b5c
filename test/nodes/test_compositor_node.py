"""The compositor in-process: a doubtful pose is drawn faded, a confident one is not; a
frame that disagrees with camera_info, a JPEG that cannot be decoded or a pose with NaN is
handled and the node goes on."""
import math

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')
from overlay_msgs.msg import OverlayLayer, RegistrationStatus  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image  # noqa: E402

from overlay_nodes import graph  # noqa: E402
from overlay_nodes.case import load_case  # noqa: E402
from overlay_nodes.errors import ConfigError  # noqa: E402
from overlay_nodes.imaging import decode_compressed, encode_jpeg  # noqa: E402
from overlay_nodes.nodes.common import pose_to_msg  # noqa: E402
from overlay_nodes.nodes.compositor import CompositorNode  # noqa: E402
from overlay_nodes.render.layer import layer_from_fields  # noqa: E402
from overlay_nodes.render.overlay import OverlayModel, apply_layer, render_overlay  # noqa: E402


@pytest.fixture
def compositor(request, ros, small_surgery, spinner, camera_info):
    """``(send, out, spin_until, node, camera, case)``: ``send(sec, rgb, state, confidence,
    pose)`` publishes an image and its status; ``out`` collects overlays by stamp second.
    The images go raw, or as JPEG with the fixture's parameter ``'compressed'``; with
    ``'layer'`` they go as JPEG and ``out`` collects the overlay layers instead (nobody
    subscribes to the composited overlay)."""
    _, case_path, spec = small_surgery
    param = getattr(request, 'param', 'raw')
    transport = 'compressed' if param == 'layer' else param
    cam = spec.camera()
    case = load_case(case_path)
    node = CompositorNode(parameter_overrides=[Parameter('case', value=str(case_path)),
                                               Parameter('image_transport', value=transport)])
    probe = rclpy.create_node('probe')
    out = {}
    output = (OverlayLayer, graph.OVERLAY_LAYER) if param == 'layer' else (Image, graph.OVERLAY)
    probe.create_subscription(output[0], output[1].path,
                              lambda m: out.__setitem__(m.header.stamp.sec, m), 10)
    info_pub = probe.create_publisher(CameraInfo, graph.CAMERA_INFO.path, 10)
    image_pub = (probe.create_publisher(Image, graph.IMAGE.path, 10)
                 if transport == 'raw' else
                 probe.create_publisher(CompressedImage, graph.COMPRESSED.path, 10))
    status_pub = probe.create_publisher(RegistrationStatus, graph.STATUS.name, 10)
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(probe)
    spin_until = spinner(executor, 15.0)
    spin_until(lambda: image_pub.get_subscription_count() > 0 and
               status_pub.get_subscription_count() > 0 and
               info_pub.get_subscription_count() > 0 and
               (node.layers if param == 'layer' else node.outputs.raw)
               .get_subscription_count() > 0)
    info_pub.publish(camera_info(cam))
    spin_until(lambda: node.camera is not None)

    def send(sec, rgb, state=RegistrationStatus.STATE_REGISTERED, confidence=0.9, pose=None,
             cut=False):
        if transport == 'raw':
            img = Image(height=rgb.shape[0], width=rgb.shape[1], encoding='rgb8',
                        step=rgb.shape[1] * 3)
            img.data = rgb.tobytes()
        else:
            jpeg = encode_jpeg(rgb, 95)
            img = CompressedImage(format='jpeg')
            img.data = jpeg[:len(jpeg) // 2] if cut else jpeg
        img.header.stamp.sec = sec
        image_pub.publish(img)
        status = RegistrationStatus(method='pnp', state=state, pose_valid=True,
                                    confidence=confidence)
        status.header.stamp.sec = sec
        status.pose = pose if pose is not None else pose_to_msg(case.keyframe_T_cam_model)
        status_pub.publish(status)

    yield send, out, spin_until, node, cam, case
    executor.shutdown()
    node.destroy_node()
    probe.destroy_node()


def _drawn(out, sec, plain):
    """How much the overlay changed the frame, below the status line."""
    h, w = plain.shape[:2]
    rgb = np.frombuffer(bytes(out[sec].data), np.uint8).reshape(h, w, 3)
    return np.abs(rgb[40:].astype(int) - plain[40:]).mean()


def test_doubtful_poses_are_faded(compositor):
    send, out, spin_until, _, cam, _ = compositor
    plain = np.full((cam.height, cam.width, 3), 90, np.uint8)
    send(1, plain)
    send(2, plain, state=RegistrationStatus.STATE_DEGRADED)
    send(3, plain, confidence=0.05)
    spin_until(lambda: len(out) == 3)
    assert _drawn(out, 1, plain) > 1.0
    assert _drawn(out, 2, plain) < 0.6 * _drawn(out, 1, plain)
    assert _drawn(out, 3, plain) < 0.6 * _drawn(out, 1, plain)


@pytest.mark.parametrize('compositor', ['compressed'], indirect=True)
def test_compressed_frames_are_drawn_and_a_broken_one_skipped(compositor):
    """With ``image_transport`` compressed the JPEG frames are decoded and drawn; one cut
    short is skipped (counted) and the next is drawn."""
    send, out, spin_until, node, cam, _ = compositor
    plain = np.full((cam.height, cam.width, 3), 90, np.uint8)
    send(1, plain)
    send(2, plain, cut=True)
    send(3, plain)
    spin_until(lambda: 3 in out)
    assert 2 not in out and node.diag.totals[graph.DIAG.frames_skipped] == 1
    assert _drawn(out, 1, plain) > 1.0 and _drawn(out, 3, plain) > 1.0
    assert node.diag.totals[graph.DIAG.overlays_out] == 2


def test_an_unknown_image_transport_is_refused(ros, small_surgery):
    _, case_path, _ = small_surgery
    with pytest.raises(ConfigError, match='image_transport must be one of raw, compressed'):
        CompositorNode(parameter_overrides=[Parameter('case', value=str(case_path)),
                                            Parameter('image_transport', value='theora')])


def test_bad_frames_are_skipped_or_marked_and_the_node_goes_on(compositor):
    """An image whose size disagrees with camera_info is skipped (counted); a pose with
    NaN shows the frame as not registered; the next good frame is drawn as usual."""
    send, out, spin_until, node, cam, case = compositor
    plain = np.full((cam.height, cam.width, 3), 90, np.uint8)
    send(4, np.full((cam.height // 2, cam.width // 2, 3), 90, np.uint8))
    nan_pose = pose_to_msg(case.keyframe_T_cam_model)
    nan_pose.position.x = math.nan
    send(5, plain, pose=nan_pose)
    send(6, plain)
    spin_until(lambda: 6 in out)
    assert 4 not in out and node.diag.totals[graph.DIAG.frames_skipped] == 1
    assert 5 in out and node.diag.totals[graph.DIAG.bad_poses] == 1
    assert node.diag.totals[graph.DIAG.unregistered_out] == 1
    assert node.diag.totals[graph.DIAG.overlays_out] == 1


def test_a_later_camera_info_that_differs_is_not_drawn_through(compositor, camera_info):
    """The poses come from the first camera (the registration keeps it): a camera_info
    with another K later (a zoom) leaves the drawing as it was, the node warned once."""
    import dataclasses
    send, out, spin_until, node, cam, case = compositor
    plain = np.full((cam.height, cam.width, 3), 90, np.uint8)
    send(1, plain)
    spin_until(lambda: 1 in out)
    node._on_info(camera_info(dataclasses.replace(cam, K=cam.K * [[1.25], [1.25], [1]])))
    send(2, plain)
    spin_until(lambda: 2 in out)
    assert node._camera_changed and np.allclose(node.camera.K, cam.K)
    first, later = (np.frombuffer(bytes(out[sec].data), np.uint8)
                    .reshape(cam.height, cam.width, 3)[40:] for sec in (1, 2))
    assert _drawn(out, 1, plain) > 1 and np.array_equal(first, later)   # below the status

@pytest.mark.parametrize('compositor', ['layer'], indirect=True)
def test_a_layer_alone_is_drawn_without_the_frame_and_lays_over_it_as_composited(compositor):
    """Subscribed only for its layer, the compositor never composites a frame; the layer
    laid over the frame gives the composited overlay's pixels; a frame whose JPEG is
    another size than camera_info is skipped, and a frame without a pose gets a layer
    that draws nothing and says why."""
    send, out, spin_until, node, cam, case = compositor
    rng = np.random.default_rng(3)
    plain = rng.integers(40, 200, (cam.height, cam.width, 3), dtype=np.uint8)
    send(1, plain)
    send(2, np.full((cam.height // 2, cam.width // 2, 3), 90, np.uint8))
    nan_pose = pose_to_msg(case.keyframe_T_cam_model)
    nan_pose.position.x = math.nan
    send(3, plain, pose=nan_pose)
    spin_until(lambda: 3 in out)
    assert not node.outputs.wanted()
    assert 2 not in out and node.diag.totals[graph.DIAG.frames_skipped] == 1
    layer = out[1]
    assert layer.drawn and layer.ok and not layer.doubtful and 'PNP' in layer.text
    assert (layer.width, layer.height) == (cam.width, cam.height)
    frame = decode_compressed(type('Jpeg', (), {'format': 'jpeg',
                                                'data': encode_jpeg(plain, 95)})())
    laid = frame.copy()
    apply_layer(laid, layer_from_fields(layer))
    model = OverlayModel.from_structures(case.structures)
    composited = render_overlay(frame, cam, model, case.keyframe_T_cam_model)
    assert np.abs(laid.astype(int) - frame).mean() > 1.0           # the model is there
    assert np.abs(laid.astype(int) - composited).max() <= 2
    lost = out[3]
    assert not lost.drawn and not lost.ok and lost.fill.width == 0
    assert lost.text.startswith('NOT REGISTERED')
