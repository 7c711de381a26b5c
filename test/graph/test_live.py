"""A live camera: a driver-like publisher (sensor-data QoS, best effort) sends a recording on
``/left/image_raw/compressed`` and ``/left/camera_info``; ``overlay-launch --live
--camera-ns /left`` poses it, records it under ``/left`` and stops after ``--seconds`` or
on SIGINT with exit 0, and refuses a lens it cannot draw through. A namespaced replay
keeps the interface's names under the namespace."""
import contextlib
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from overlay_nodes import graph
from overlay_nodes.case import load_case
from overlay_nodes.evaluation.metrics import target_points
from overlay_nodes.evaluation.runs import read_run
from overlay_nodes.io import bagio

pytestmark = pytest.mark.graph

BAGS = Path(__file__).resolve().parents[2] / 'bags'

# The camera: the bag's frames at their rate, best effort, once the graph's camera
# subscriptions (tracker, compositor and recorder; camera_info also the registration)
# have matched, so that the key frame is the first image the tracker receives.
CAMERA = textwrap.dedent('''
    import sys, time
    from overlay_nodes.launcher.processes import join_graph
    join_graph()
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, CompressedImage
    from overlay_nodes.io import bagio
    bag, ns, skip, lens = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    pace = float(sys.argv[5])       # of the recorded rate
    rclpy.init()
    node = rclpy.create_node('camera_driver', namespace=ns)
    pubs = {'/endoscope/image_raw/compressed': node.create_publisher(
                CompressedImage, 'image_raw/compressed', qos_profile_sensor_data),
            '/endoscope/camera_info': node.create_publisher(
                CameraInfo, 'camera_info', qos_profile_sensor_data),
            '/ground_truth/pose': node.create_publisher(PoseStamped, 'ground_truth/pose', 30)}
    types = {'/endoscope/image_raw/compressed': CompressedImage,
             '/endoscope/camera_info': CameraInfo, '/ground_truth/pose': PoseStamped}
    deadline = time.monotonic() + 90
    while (pubs['/endoscope/image_raw/compressed'].get_subscription_count() < 3 or
           pubs['/endoscope/camera_info'].get_subscription_count() < 4):
        rclpy.spin_once(node, timeout_sec=0.1)
        if time.monotonic() > deadline:
            sys.exit('the graph never subscribed')
    time.sleep(1.0)
    start, first, images = time.monotonic(), None, 0
    for topic, _, t_ns, raw in bagio.iter_messages(bag, list(pubs)):
        if topic == '/endoscope/image_raw/compressed':
            images += 1
        if images <= skip:         # frames before the camera is switched on
            continue
        first = t_ns if first is None else first
        msg = deserialize_message(raw, types[topic])
        if topic == '/endoscope/camera_info' and lens != 'as-recorded':
            msg.distortion_model, msg.d = lens, [0.1, 0.01, 0.0, 0.0]
        wait = start + (t_ns - first) / 1e9 / pace - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        elif wait < -0.01:     # behind (the first publish sets up): a camera never bursts
            start -= wait
        pubs[topic].publish(msg)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()
''')


def _with_key_image(bag, case, folder):
    """A copy of the case with its key frame (the bag's first image) saved beside it."""
    import shutil

    import cv2
    import yaml

    from overlay_nodes.imaging import frame_to_rgb
    shutil.copytree(case.parent, folder)
    for _, msgtype, _, raw in bagio.iter_messages(bag, [graph.COMPRESSED.path]):
        rgb = frame_to_rgb(bagio.deserialize(raw, msgtype))
        break
    cv2.imwrite(str(folder / 'keyframe.png'), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    doc = yaml.safe_load((folder / case.name).read_text())
    doc['keyframe']['image'] = 'keyframe.png'
    (folder / case.name).write_text(yaml.safe_dump(doc, sort_keys=False))
    return folder / case.name


@contextlib.contextmanager
def _ended(*procs):
    """Kills each of ``procs`` still running when the block is left."""
    try:
        yield
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()


def _camera(bag, skip=0, lens='as-recorded', pace=1.0):
    return subprocess.Popen([sys.executable, '-c', CAMERA, str(bag), '/left', str(skip), lens,
                             str(pace)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _launch_live(case, tmp_path, *extra):
    return subprocess.Popen(
        [sys.executable, '-m', 'overlay_nodes.launcher.cli', '--live', '--camera-ns',
         '/left', '--case', str(case), '--record', str(tmp_path / 'rec'), '--log-dir',
         str(tmp_path / 'logs'), *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)


def _posed_and_tre(run, case, published):
    """The share of the published frames posed, and the median TRE over them."""
    targets = target_points(load_case(case).targets[0].mesh, 500)
    errors = run.tre_mm(targets)
    return len(errors) / published, float(np.median(errors))


def _check_recording(tmp_path, case, published):
    topics = bagio.inspect_bag(tmp_path / 'rec', require_camera=False).topics
    assert '/left/registration/pose' in topics and '/left/overlay/image/compressed' in topics
    return _posed_and_tre(read_run(tmp_path / 'rec'), case, published)


def test_the_bundled_bag_from_a_live_best_effort_camera_is_posed(tmp_path):
    """The bundled surgery (720p, 300 frames) from a sensor-data camera under ``/left``;
    ``--seconds`` ends the run once the camera has sent it all. The camera sends at half
    the recorded rate: what is checked is the live path (QoS, names, posing), not how
    many 720p frames a busy two-core machine keeps up with (the load benchmarks')."""
    bag, case = BAGS / 'default' / 'bag', BAGS / 'default' / 'case' / 'case.yaml'
    published = bagio.inspect_bag(bag).topics[graph.COMPRESSED.path][1]
    camera, launch = _camera(bag, pace=0.5), _launch_live(case, tmp_path, '--seconds', '35')
    with _ended(camera, launch):
        _, camera_err = camera.communicate(timeout=180)
        assert camera.returncode == 0, camera_err
        assert launch.poll() is None, 'the run ended before the camera did'
        _, err = launch.communicate(timeout=60)
    assert launch.returncode == 0, err
    assert 'live on /left/image_raw/compressed' in err and 'for 35 s' in err
    posed, median = _check_recording(tmp_path, case, published)
    assert posed >= 0.95 and median <= 1.0, (posed, median)


def test_a_live_camera_from_its_key_frame_image_is_posed(small_surgery, tmp_path):
    """The key-frame image (``overlay-init --live`` saves it) beside the case; the camera
    starts 15 frames later, and tracking starts from the image. SIGINT ends the run. At
    half the recorded rate, as the bundled bag's test and for its reason."""
    bag, case, spec = small_surgery
    skip = 15
    case = _with_key_image(bag, case, tmp_path / 'case')
    camera, launch = _camera(bag, skip, pace=0.5), _launch_live(case, tmp_path)
    with _ended(camera, launch):
        _, camera_err = camera.communicate(timeout=180)
        assert camera.returncode == 0, camera_err
        time.sleep(2.0)
        launch.send_signal(signal.SIGINT)
        _, err = launch.communicate(timeout=60)
    assert launch.returncode == 0, err
    assert 'live on /left/image_raw/compressed' in err and 'until interrupted' in err
    posed, median = _check_recording(tmp_path, case, spec.num_frames - skip)
    # The first live frames go by while the cue is found again.
    assert posed >= 0.9 and median <= 1.0, (posed, median)


def test_a_live_fisheye_camera_is_refused_in_one_line(small_surgery, tmp_path):
    """An ``equidistant`` camera_info ends the live run with exit 2 and one line naming
    the topic and the model, and the recording of what came is kept."""
    bag, case, _ = small_surgery
    # --seconds: should the check miss the camera_info, the run ends and the test fails
    # on its exit code instead of hanging.
    camera, launch = _camera(bag, lens='equidistant'), _launch_live(case, tmp_path,
                                                                    '--seconds', '30')
    with _ended(camera, launch):
        _, err = launch.communicate(timeout=120)
    assert launch.returncode == 2, err
    last = err.strip().splitlines()[-1]
    assert last.startswith('overlay-launch: /left/camera_info:') and "'equidistant'" in last, err
    assert 'Traceback' not in err
    assert (tmp_path / 'rec').exists()


def test_a_live_run_without_a_camera_says_so(small_surgery, tmp_path):
    _, case, _ = small_surgery
    params = tmp_path / 'params.yaml'
    params.write_text('overlay_launch:\n  ros__parameters:\n    camera_wait_s: 3.0\n')
    proc = subprocess.run(
        [sys.executable, '-m', 'overlay_nodes.launcher.cli', '--live', '--camera-ns',
         '/nobody', '--case', str(case), '--record', str(tmp_path / 'rec'), '--log-dir',
         str(tmp_path / 'logs'), '--params', str(params)],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert 'no camera publishes on /nobody/image_raw/compressed or /nobody/image_raw' in \
        proc.stderr.strip().splitlines()[-1]


def test_bad_namespaces_and_options_are_one_line_and_exit_2(small_surgery, tmp_path):
    bag, case, _ = small_surgery
    for args, expected in ((['--bag', str(bag), '--camera-ns', '/9left'], 'not a ROS namespace'),
                           (['--live', '--rate', '2'], 'for a replay'),
                           (['--bag', str(bag), '--seconds', '3'], 'is for --live')):
        proc = subprocess.run([sys.executable, '-m', 'overlay_nodes.launcher.cli', *args,
                               '--case', str(case), '--record', str(tmp_path / 'r')],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and expected in proc.stderr, proc.stderr
        assert proc.stderr.strip().count('\n') == 0 and 'Traceback' not in proc.stderr
    assert graph.resolve(graph.POSE.path, '/left') == '/left/registration/pose'


def test_a_replayed_fisheye_bag_is_refused_in_one_line(small_surgery, tmp_path,
                                                        with_camera_info):
    """A bag whose camera_info is ``equidistant``: exit 2 before anything starts, one line
    naming the bag and the model, and no recording."""
    bag, case, _ = small_surgery

    def fisheye_lens(msg):
        msg.distortion_model, msg.d = 'equidistant', np.array([0.1, 0.01, 0.0, 0.0])
    fisheye = with_camera_info(bag, fisheye_lens, 'fisheye')
    proc = subprocess.run([sys.executable, '-m', 'overlay_nodes.launcher.cli', '--bag',
                           str(fisheye), '--case', str(case), '--record', str(tmp_path / 'r')],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count('\n') == 0 and 'Traceback' not in proc.stderr
    assert "'equidistant' is not supported" in proc.stderr and str(fisheye) in proc.stderr
    assert not (tmp_path / 'r').exists()
