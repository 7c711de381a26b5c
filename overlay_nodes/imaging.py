"""The one boundary between image messages and numpy arrays.

Works on anything shaped like ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``
(rclpy messages and rosbags-deserialised ones alike: duck typing). Honours ``step``
(padded rows), ``encoding`` and ``is_bigendian``.

Convention: arrays are (H, W, 3) RGB ``uint8`` for colour and (H, W) ``uint8`` for mono.
"""
from __future__ import annotations

import struct
from concurrent.futures import Executor
from dataclasses import dataclass

import cv2
import numpy as np
import simplejpeg

from .errors import ImageError

__all__ = ['ImageFields', 'image_to_rgb', 'image_to_gray', 'read_gray_image',
           'rgb_to_image_fields',
           'mono_to_image_fields', 'decode_compressed', 'frame_to_rgb', 'frame_to_gray',
           'frame_size', 'encode_jpeg', 'SUPPORTED_ENCODINGS']

# encoding -> (channels, conversion to RGB or None for mono)
_ENCODINGS = {
    'rgb8': (3, None),
    'bgr8': (3, cv2.COLOR_BGR2RGB),
    'rgba8': (4, cv2.COLOR_RGBA2RGB),
    'bgra8': (4, cv2.COLOR_BGRA2RGB),
    'mono8': (1, None),
    '8uc1': (1, None),
    '8uc3': (3, cv2.COLOR_BGR2RGB),   # OpenCV's default channel order
}
SUPPORTED_ENCODINGS = tuple(_ENCODINGS)
_JPEG_MAGIC = b'\xff\xd8'
_PNG_MAGIC = b'\x89PNG\r\n\x1a\n'


@dataclass(frozen=True)
class ImageFields:
    """The fields of a ``sensor_msgs/Image`` built from an array (header left to the caller)."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: bytes


def _pixels(msg) -> tuple[np.ndarray, int]:
    """View the message's pixels as (H, W, C) uint8 without padding; returns (array, C)."""
    encoding = str(msg.encoding).lower()
    if encoding not in _ENCODINGS:
        raise ImageError(f'unsupported image encoding {msg.encoding!r} '
                         f'(supported: {", ".join(SUPPORTED_ENCODINGS)})')
    channels = _ENCODINGS[encoding][0]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ImageError(f'image has no pixels ({width}x{height})')
    if step < width * channels:
        raise ImageError(f'image step {step} is shorter than a row ({width} px x {channels} B)')
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size < step * (height - 1) + width * channels:
        raise ImageError(f'image data holds {buf.size} bytes, {width}x{height} '
                         f'{encoding} with step {step} needs {step * height}')
    rows = np.lib.stride_tricks.as_strided(buf, shape=(height, width * channels),
                                           strides=(step, 1), writeable=False)
    return rows.reshape(height, width, channels), channels


def image_to_rgb(msg) -> np.ndarray:
    """(H, W, 3) RGB uint8 from an Image message of any supported encoding."""
    pixels, channels = _pixels(msg)
    code = _ENCODINGS[str(msg.encoding).lower()][1]
    if channels == 1:
        return cv2.cvtColor(np.ascontiguousarray(pixels[:, :, 0]), cv2.COLOR_GRAY2RGB)
    if code is None:
        return np.ascontiguousarray(pixels)
    return cv2.cvtColor(np.ascontiguousarray(pixels), code)


def image_to_gray(msg) -> np.ndarray:
    """(H, W) uint8 grey levels from an Image message of any supported encoding."""
    pixels, channels = _pixels(msg)
    encoding = str(msg.encoding).lower()
    if channels == 1:
        return np.ascontiguousarray(pixels[:, :, 0])
    if encoding == 'rgb8':
        return cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_RGB2GRAY)
    if encoding == 'rgba8':
        return cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_RGBA2GRAY)
    if encoding == 'bgra8':
        return cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_BGR2GRAY)


def rgb_to_image_fields(rgb: np.ndarray) -> ImageFields:
    """Image fields (``rgb8``, unpadded) of an (H, W, 3) uint8 array."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ImageError(f'expected an (H, W, 3) uint8 array, got {rgb.shape} {rgb.dtype}')
    h, w = rgb.shape[:2]
    return ImageFields(h, w, 'rgb8', 0, w * 3, np.ascontiguousarray(rgb).tobytes())


def mono_to_image_fields(mono: np.ndarray) -> ImageFields:
    """Image fields (``mono8``, unpadded) of an (H, W) uint8 array."""
    if mono.dtype != np.uint8 or mono.ndim != 2:
        raise ImageError(f'expected an (H, W) uint8 array, got {mono.shape} {mono.dtype}')
    h, w = mono.shape
    return ImageFields(h, w, 'mono8', 0, w, np.ascontiguousarray(mono).tobytes())


def decode_compressed(msg, *, gray: bool = False) -> np.ndarray:
    """(H, W, 3) RGB uint8 from a CompressedImage (``jpeg``/``png``, image_transport style);
    with ``gray``, (H, W) grey levels.

    JPEG goes through simplejpeg (libjpeg-turbo straight into RGB: half the time of
    OpenCV's decoder, the same pixels; grey is the decoded luma, a third less time again),
    PNG through OpenCV."""
    fmt = str(msg.format).lower()
    if fmt and not any(name in fmt for name in ('jpeg', 'jpg', 'png')):
        raise ImageError(f'unsupported compressed image format {msg.format!r} (jpeg or png)')
    data = np.frombuffer(msg.data, dtype=np.uint8)
    out = None
    if data[:2].tobytes() == _JPEG_MAGIC:
        try:
            out = simplejpeg.decode_jpeg(data, 'GRAY' if gray else 'RGB')
        except ValueError:
            pass
        else:
            out = out[:, :, 0] if gray else out
    elif data.size:
        out = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
        if out is not None and not gray:
            out = cv2.cvtColor(out, cv2.COLOR_BGR2RGB)
    if out is None:
        raise ImageError(f'compressed image ({fmt or "no format"}, {data.size} bytes) '
                         'cannot be decoded')
    return out


def _is_compressed(msg) -> bool:
    return hasattr(msg, 'format') and not hasattr(msg, 'encoding')


def frame_to_rgb(msg) -> np.ndarray:
    """(H, W, 3) RGB uint8 from an Image or a CompressedImage message."""
    return decode_compressed(msg) if _is_compressed(msg) else image_to_rgb(msg)


def frame_size(msg) -> tuple[int, int]:
    """(width, height) of an Image or a CompressedImage message, without decoding its
    pixels where the format says it (a JPEG's header, a PNG's IHDR).

    Raises:
        ImageError: a compressed image whose size cannot be read.
    """
    if not _is_compressed(msg):
        return int(msg.width), int(msg.height)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data[:2].tobytes() == _JPEG_MAGIC:
        try:
            height, width, _, _ = simplejpeg.decode_jpeg_header(data)
            return int(width), int(height)
        except ValueError:
            pass
    elif data[:8].tobytes() == _PNG_MAGIC and data.size >= 24:
        width, height = (int.from_bytes(data[i:i + 4].tobytes(), 'big') for i in (16, 20))
        return width, height
    raise ImageError(f'compressed image ({msg.format or "no format"}, {data.size} bytes) '
                     'has no readable size')


def frame_to_gray(msg) -> np.ndarray:
    """(H, W) uint8 grey levels from an Image or a CompressedImage message."""
    return decode_compressed(msg, gray=True) if _is_compressed(msg) else image_to_gray(msg)


def read_gray_image(path, what: str = 'image file') -> np.ndarray:
    """(H, W) uint8 grey levels of an image file (the case's ``keyframe.image``).

    Raises:
        ImageError: the file cannot be read as an image (named ``what``).
    """
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise ImageError(f'{what} {path} cannot be read as an image')
    return gray


def encode_jpeg(rgb: np.ndarray, quality: int = 85, *, pool: Executor | None = None) -> bytes:
    """JPEG bytes (4:2:0, as OpenCV writes them) of an (H, W, 3) RGB uint8 array.

    With ``pool`` (a thread pool), a frame of at least 256 rows is encoded as two halves at
    once, the lower one in the pool, and the two are joined into one JPEG (see
    :func:`_encode_halves`): a 720p frame in about two thirds of the time."""
    rgb = np.ascontiguousarray(rgb)
    try:
        if pool is not None and rgb.ndim == 3 and rgb.shape[0] >= 2 * _HALF_ALIGN:
            return _encode_halves(rgb, int(quality), pool)
        return simplejpeg.encode_jpeg(rgb, int(quality), 'RGB', '420')
    except (ValueError, cv2.error) as exc:
        raise ImageError(f'JPEG encoding failed: {exc}') from None


_MCU = 16                 # pixels per 4:2:0 MCU, in each direction
# Restart markers count modulo 8, so the halves split on a multiple of 8 MCU rows.
_HALF_ALIGN = 8 * _MCU


def _encode_with_restarts(rgb: np.ndarray, quality: int) -> bytes:
    """A 4:2:0 JPEG with a restart marker after every MCU row (libjpeg-turbo via OpenCV)."""
    interval = -(-rgb.shape[1] // _MCU)
    ok, data = cv2.imencode('.jpg', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [
        cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_RST_INTERVAL, interval,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
    if not ok:
        raise ImageError('JPEG encoding failed')
    return data.tobytes()


def _scan_start(jpeg: bytes) -> tuple[int, int]:
    """(offset of the SOF0 segment, offset of the entropy-coded data after SOS)."""
    i, sof = 2, -1
    while i + 4 <= len(jpeg) and jpeg[i] == 0xFF:
        marker, length = jpeg[i + 1], struct.unpack_from('>H', jpeg, i + 2)[0]
        if marker == 0xC0:
            sof = i
        if marker == 0xDA:
            return sof, i + 2 + length
        i += 2 + length
    raise ImageError('JPEG without a baseline frame and scan header')


def _encode_halves(rgb: np.ndarray, quality: int, pool: Executor) -> bytes:
    """Encode the upper and lower halves at once (OpenCV releases the GIL) and join them.

    With a restart marker after every MCU row, each row's entropy-coded data stands alone
    (byte-aligned, DC predictions reset), and both halves use the same standard tables.
    The halves split on a multiple of 8 MCU rows, so the lower half's markers (RST0..7 in
    turn) already carry the numbers they have in the whole frame; the upper half's header,
    with the full height, then its data, the marker between the halves and the lower
    half's data make the JPEG that one pass would have written, byte for byte."""
    h = rgb.shape[0]
    cut = max(1, round(h / 2 / _HALF_ALIGN)) * _HALF_ALIGN
    lower = pool.submit(_encode_with_restarts, rgb[cut:], quality)
    top = _encode_with_restarts(rgb[:cut], quality)
    bottom = lower.result()
    sof, start = _scan_start(top)
    _, bottom_start = _scan_start(bottom)
    if sof < 0 or top[-2:] != b'\xff\xd9' or bottom[-2:] != b'\xff\xd9':
        raise ImageError('unexpected JPEG layout from the encoder')
    head = bytearray(top[:start])
    struct.pack_into('>H', head, sof + 5, h)         # SOF0: precision, then the height
    marker = bytes([0xFF, 0xD0 + (cut // _MCU - 1) % 8])
    return bytes(head) + top[start:-2] + marker + bottom[bottom_start:]
