"""A video file with a calibration YAML as a live-like source."""
import cv2
import numpy as np
import pytest

from overlay_nodes.io import bagio
from overlay_nodes.io.calibration import camera_yaml_text, load_camera_yaml
from overlay_nodes.errors import OverlayError
from overlay_nodes.geometry import CameraModel
from overlay_nodes.imaging import image_to_rgb
from overlay_nodes.io.replay import ReplaySettings, VideoReplay

CAM = CameraModel(np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]),
                  np.array([-0.1, 0.01, 0, 0, 0]), 320, 240)


@pytest.fixture
def video(tmp_path):
    path = tmp_path / 'clip.avi'
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'MJPG'), 25.0, (320, 240))
    for i in range(10):
        frame = np.full((240, 320, 3), 20 * i, np.uint8)
        writer.write(frame)
    writer.release()
    (tmp_path / 'camera.yaml').write_text(camera_yaml_text(CAM))
    return path, tmp_path / 'camera.yaml'


def test_frames_come_with_camera_info_at_the_file_rate(video):
    path, calib = video
    assert np.allclose(load_camera_yaml(calib).K, CAM.K)
    replay = VideoReplay(path, calib, settings=ReplaySettings(rate=1.0))
    batches = list(replay.batches(start_wall_ns=10**18))
    assert len(batches) == 10
    assert np.allclose(np.diff([b.due_s for b in batches]), 1 / 25)
    image, info = (bagio.deserialize(m.raw, m.msgtype) for m in batches[3].messages)
    assert bagio.stamp_ns(image.header.stamp) == bagio.stamp_ns(info.header.stamp) \
        == batches[3].image_stamp_ns
    assert abs(int(image_to_rgb(image).mean()) - 60) <= 3
    assert np.allclose(np.asarray(info.k).reshape(3, 3), CAM.K)


def test_size_mismatch_and_missing_files(video, tmp_path):
    path, _ = video
    wrong = tmp_path / 'wrong.yaml'
    wrong.write_text(camera_yaml_text(CameraModel(CAM.K, CAM.dist, 640, 480)))
    with pytest.raises(OverlayError, match='the calibration says 640x480'):
        list(VideoReplay(path, wrong).batches(start_wall_ns=0))
    with pytest.raises(OverlayError, match='does not exist'):
        VideoReplay(tmp_path / 'none.avi', wrong)


def test_a_video_device_that_cannot_be_opened_is_named(video):
    """V4L2 devices go through OpenCV's V4L2 backend; none exists on a CI machine, so only
    the refusal is testable here."""
    _, calib = video
    with pytest.raises(OverlayError, match='video device /dev/video97 cannot be opened'):
        VideoReplay('/dev/video97', calib)


INI = """# oST version 5.0 parameters

[image]

width
320

height
240

[narrow_stereo]

camera matrix
300.0 0.0 159.5
0.0 300.0 119.5
0.0 0.0 1.0

distortion
-0.1 0.01 0.0 0.0 0.0

rectification
1 0 0
0 1 0
0 0 1

projection
300.0 0.0 159.5 0.0
0.0 300.0 119.5 0.0
0.0 0.0 1.0 0.0
"""


def test_camera_info_urls_take_file_and_package_urls_and_the_ini_format(tmp_path,
                                                                       monkeypatch):
    from overlay_nodes.io.calibration import load_camera_info_url
    (tmp_path / 'cam.ini').write_text(INI)
    (tmp_path / 'cam.yaml').write_text(camera_yaml_text(CAM))
    for url in (str(tmp_path / 'cam.ini'), f'file://{tmp_path}/cam.yaml'):
        cam = load_camera_info_url(url)
        assert np.allclose(cam.K, CAM.K) and np.allclose(cam.dist, CAM.dist)
        assert (cam.width, cam.height) == (320, 240)
    # package://: the package's share directory, found through the ament index.
    prefix = tmp_path / 'install'
    (prefix / 'share/ament_index/resource_index/packages').mkdir(parents=True)
    (prefix / 'share/ament_index/resource_index/packages/endoscope_calib').write_text('')
    (prefix / 'share/endoscope_calib/calib').mkdir(parents=True)
    (prefix / 'share/endoscope_calib/calib/left.ini').write_text(INI)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    assert np.allclose(load_camera_info_url('package://endoscope_calib/calib/left.ini').K,
                       CAM.K)
    with pytest.raises(OverlayError, match="no package 'nowhere'"):
        load_camera_info_url('package://nowhere/left.ini')
    with pytest.raises(OverlayError, match='unsupported URL scheme'):
        load_camera_info_url('http://example.org/left.yaml')
    (tmp_path / 'bad.ini').write_text('[image]\nwidth\n320\n')
    with pytest.raises(OverlayError, match='malformed'):
        load_camera_info_url(str(tmp_path / 'bad.ini'))
