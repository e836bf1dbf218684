"""sensor_msgs/Image <-> numpy, as cv_bridge does it (ROS 2's cv_bridge is not on PyPI;
docs/ARCHITECTURE.md, "What is still written by hand").

Only 8-bit encodings are used by the stack (rgb8 camera frames; mono8/bgr8 accepted on input).
``msg.data`` is always assigned ``bytes``: assigning a numpy array costs milliseconds per message
(NOTES.md section 3).
"""
from __future__ import annotations

import numpy as np

CHANNELS = {'rgb8': 3, 'bgr8': 3, 'mono8': 1, 'rgba8': 4, 'bgra8': 4}


class ImageFormatError(ValueError):
    """An Image message that cannot be read as the expected frame."""


def numpy_to_image(frame: np.ndarray, encoding: str = 'rgb8', header=None):
    """Build a sensor_msgs/Image from an (H, W, C) or (H, W) uint8 array."""
    from sensor_msgs.msg import Image

    if frame.dtype != np.uint8:
        raise ImageFormatError(f'expected a uint8 array, got {frame.dtype}')
    channels = CHANNELS.get(encoding)
    if channels is None:
        raise ImageFormatError(f'unsupported encoding {encoding!r}; known: {sorted(CHANNELS)}')
    if frame.ndim == 2:
        frame = frame[:, :, None]
    if frame.ndim != 3 or frame.shape[2] != channels:
        raise ImageFormatError(f'{encoding} needs shape (H, W, {channels}), got {frame.shape}')
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(frame.shape[0]), int(frame.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = msg.width * channels
    msg.data = np.ascontiguousarray(frame).tobytes()
    return msg


def image_to_numpy(msg, expect_encoding: str | None = 'rgb8',
                   expect_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an Image message into an (H, W, C) uint8 array (a copy).

    Raises ImageFormatError with the reason if the encoding, size or buffer is not as expected.
    ``expect_size`` is (height, width). bgr8 input is converted when rgb8 is expected.
    """
    enc = msg.encoding
    channels = CHANNELS.get(enc)
    if channels is None:
        raise ImageFormatError(f'unsupported encoding {enc!r}; known: {sorted(CHANNELS)}')
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ImageFormatError(f'empty image {w}x{h}')
    if expect_size is not None and (h, w) != tuple(expect_size):
        raise ImageFormatError(f'expected {expect_size[1]}x{expect_size[0]} image, got {w}x{h}')
    if step < w * channels:
        raise ImageFormatError(f'step {step} is smaller than width*channels = {w * channels}')
    data = msg.data
    if len(data) != step * h:
        raise ImageFormatError(f'data has {len(data)} bytes, expected step*height = {step * h}')
    buf = np.frombuffer(bytes(data) if not isinstance(data, (bytes, bytearray)) else data,
                        dtype=np.uint8)
    frame = buf.reshape(h, step)[:, :w * channels].reshape(h, w, channels).copy()
    if expect_encoding is not None and enc != expect_encoding:
        if expect_encoding == 'rgb8' and enc == 'bgr8':
            frame = frame[:, :, ::-1].copy()
        else:
            raise ImageFormatError(f'expected encoding {expect_encoding!r}, got {enc!r}')
    return frame
