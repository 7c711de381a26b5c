"""Image message <-> array conversion, including padded rows and rosbags messages."""
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from overlay_nodes.io import bagio
from overlay_nodes.errors import ImageError
from overlay_nodes.imaging import (decode_compressed, encode_jpeg, frame_size, frame_to_gray,
                                   frame_to_rgb, image_to_gray, image_to_rgb,
                                   rgb_to_image_fields)


def _msg(arr, encoding, pad=0):
    h, w = arr.shape[:2]
    c = 1 if arr.ndim == 2 else arr.shape[2]
    rows = np.zeros((h, w * c + pad), np.uint8)
    rows[:, :w * c] = arr.reshape(h, w * c)
    rows[:, w * c:] = 77   # padding garbage must not leak into the image
    return SimpleNamespace(height=h, width=w, encoding=encoding, step=w * c + pad,
                           is_bigendian=0, data=rows.tobytes())


@pytest.fixture
def rgb():
    return np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)


@pytest.mark.parametrize('pad', [0, 3, 13])
def test_padded_step_is_honoured(rgb, pad):
    assert np.array_equal(image_to_rgb(_msg(rgb, 'rgb8', pad)), rgb)
    assert np.array_equal(image_to_rgb(_msg(rgb[..., ::-1].copy(), 'bgr8', pad)), rgb)


def test_mono_and_alpha_encodings(rgb):
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    assert np.array_equal(image_to_gray(_msg(rgb, 'rgb8', 2)), gray)
    assert np.array_equal(image_to_gray(_msg(gray, 'mono8', 5)), gray)
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 9, np.uint8)])
    assert np.array_equal(image_to_rgb(_msg(rgba, 'rgba8', 4)), rgb)
    assert np.array_equal(image_to_rgb(_msg(gray, 'mono8'))[..., 1], gray)


def test_bad_images_raise_one_clear_error(rgb):
    with pytest.raises(ImageError, match='unsupported image encoding'):
        image_to_rgb(_msg(rgb, 'yuv422'))
    short = _msg(rgb, 'rgb8')
    short.data = short.data[:-10]
    with pytest.raises(ImageError, match='holds'):
        image_to_rgb(short)
    with pytest.raises(ImageError, match='step'):
        image_to_rgb(SimpleNamespace(height=5, width=7, encoding='rgb8', step=10,
                                     is_bigendian=0, data=bytes(100)))


def test_rosbags_message_round_trip(rgb):
    """The same functions serve rosbags-deserialised messages (duck typing)."""
    fields = rgb_to_image_fields(rgb)
    types = bagio.typestore().types
    msg = types['sensor_msgs/msg/Image'](
        header=bagio.make_header(5, 'cam'), height=fields.height, width=fields.width,
        encoding=fields.encoding, is_bigendian=0, step=fields.step,
        data=np.frombuffer(fields.data, np.uint8))
    back = bagio.deserialize(bagio.serialize(msg, 'sensor_msgs/msg/Image'),
                             'sensor_msgs/msg/Image')
    assert np.array_equal(image_to_rgb(back), rgb)


def test_jpeg_round_trip_and_bad_data(rgb):
    big = cv2.resize(rgb, (64, 48), interpolation=cv2.INTER_NEAREST)
    decoded = decode_compressed(SimpleNamespace(format='jpeg', data=encode_jpeg(big, 95)))
    assert decoded.shape == big.shape
    assert np.abs(decoded.astype(int) - big).mean() < 12
    with pytest.raises(ImageError, match='cannot be decoded'):
        decode_compressed(SimpleNamespace(format='jpeg', data=b'not a jpeg'))
    with pytest.raises(ImageError, match='cannot be decoded'):   # a JPEG cut short
        decode_compressed(SimpleNamespace(format='jpeg', data=encode_jpeg(big, 95)[:40]))


@pytest.mark.parametrize('shape', [(720, 1280), (400, 333), (256, 200)])
def test_jpeg_encoded_in_two_halves_is_the_one_pass_jpeg(shape):
    """The halves encoded at once and joined give, byte for byte, what libjpeg writes in
    one pass with a restart marker after every MCU row (here through OpenCV directly)."""
    rgb = _texture(*shape)
    with ThreadPoolExecutor(1) as pool:
        joined = encode_jpeg(rgb, 80, pool=pool)
    ok, one_pass = cv2.imencode('.jpg', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [
        cv2.IMWRITE_JPEG_QUALITY, 80, cv2.IMWRITE_JPEG_RST_INTERVAL, -(-shape[1] // 16),
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
    assert ok and joined == one_pass.tobytes()
    decoded = decode_compressed(SimpleNamespace(format='jpeg', data=joined))
    assert decoded.shape == rgb.shape and np.abs(decoded.astype(int) - rgb).mean() < 6
    by_opencv = cv2.imdecode(np.frombuffer(joined, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(by_opencv, cv2.cvtColor(decoded, cv2.COLOR_RGB2BGR))


def test_png_decodes_losslessly(rgb):
    ok, png = cv2.imencode('.png', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    assert np.array_equal(decode_compressed(SimpleNamespace(format='png', data=png.tobytes())),
                          rgb)


def _texture(h=96, w=128):
    """Smooth colour texture, as JPEG sees tissue (not pixel noise)."""
    noise = np.random.default_rng(1).integers(0, 256, (h, w, 3), dtype=np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 2.0)


def test_grey_decoding_is_the_luma_of_the_colour_decoding():
    """The tracker decodes grey straight from the JPEG (its luma); it must match the grey
    of the RGB decoding, as the tracker saw it from raw frames; PNG too."""
    rgb = _texture()
    jpeg = SimpleNamespace(format='jpeg', data=encode_jpeg(rgb, 90))
    luma = frame_to_gray(jpeg)
    assert luma.shape == rgb.shape[:2] and luma.dtype == np.uint8
    assert luma.flags['C_CONTIGUOUS']
    of_rgb = cv2.cvtColor(frame_to_rgb(jpeg), cv2.COLOR_RGB2GRAY).astype(int)
    assert np.abs(luma - of_rgb).mean() < 0.5 and np.abs(luma - of_rgb).max() <= 8
    ok, png = cv2.imencode('.png', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    grey = frame_to_gray(SimpleNamespace(format='png', data=png.tobytes())).astype(int)
    assert np.abs(grey - cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)).max() <= 1
    with pytest.raises(ImageError, match='cannot be decoded'):
        frame_to_gray(SimpleNamespace(format='jpeg', data=encode_jpeg(rgb, 90)[:60]))


def test_frames_of_either_kind_convert(rgb):
    """``frame_to_*`` take an Image or a CompressedImage alike (rosbags messages here)."""
    types = bagio.typestore().types
    header = bagio.make_header(5, 'cam')
    raw = types['sensor_msgs/msg/Image'](
        header=header, height=rgb.shape[0], width=rgb.shape[1], encoding='rgb8',
        is_bigendian=0, step=rgb.shape[1] * 3, data=rgb.reshape(-1))
    ok, png = cv2.imencode('.png', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    packed = types['sensor_msgs/msg/CompressedImage'](header=header, format='png',
                                                       data=png.reshape(-1))
    for msg in (raw, packed):
        assert np.array_equal(frame_to_rgb(msg), rgb)
        assert np.abs(frame_to_gray(msg).astype(int)
                      - cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)).max() <= 1


def test_a_frames_size_is_read_without_decoding_it():
    rgb = _texture(90, 160)
    ok, png = cv2.imencode('.png', rgb)
    assert ok
    assert frame_size(SimpleNamespace(format='jpeg', data=encode_jpeg(rgb))) == (160, 90)
    assert frame_size(SimpleNamespace(format='png', data=png.tobytes())) == (160, 90)
    assert frame_size(_msg(rgb, 'rgb8')) == (160, 90)
    with pytest.raises(ImageError, match='no readable size'):
        frame_size(SimpleNamespace(format='jpeg', data=b'\xff\xd8garbage'))
