"""i2d_common: image conversion, stamp pairing, DDS environment, parameter specs."""
import numpy as np
import pytest

from i2d_common.dds import PROFILE_PATH, check_domain_id, free_domain_id, ros_environment
from i2d_common.geometry import quaternion_to_yaw, yaw_to_quaternion
from i2d_common.image import ImageFormatError, image_to_numpy, numpy_to_image
from i2d_common.stamps import StampPairer, ns_to_stamp, stamp_to_ns


def test_image_round_trip_and_fields():
    frame = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    msg = numpy_to_image(frame, 'rgb8')
    assert (msg.height, msg.width, msg.step, msg.encoding) == (48, 64, 64 * 3, 'rgb8')
    assert isinstance(msg.data, (bytes, bytearray)) or len(msg.data) == 48 * 64 * 3
    np.testing.assert_array_equal(image_to_numpy(msg), frame)


def test_image_padded_step_and_bgr():
    frame = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = numpy_to_image(frame, 'bgr8')
    padded = b''.join(bytes(frame[r].tobytes()) + b'\x00\x00\x00' for r in range(2))
    msg.step, msg.data = 12, padded
    out = image_to_numpy(msg, expect_encoding='rgb8')
    np.testing.assert_array_equal(out, frame[:, :, ::-1])


@pytest.mark.parametrize('mutate, reason', [
    (lambda m: setattr(m, 'encoding', '16UC1'), 'unsupported encoding'),
    (lambda m: setattr(m, 'data', bytes(10)), 'bytes, expected step'),
    (lambda m: setattr(m, 'step', 3), 'smaller than width'),
    (lambda m: setattr(m, 'height', 0), 'empty image'),
])
def test_image_bad_messages_are_explained(mutate, reason):
    msg = numpy_to_image(np.zeros((4, 4, 3), np.uint8))
    mutate(msg)
    with pytest.raises(ImageFormatError, match=reason):
        image_to_numpy(msg)


def test_image_size_check():
    msg = numpy_to_image(np.zeros((4, 6, 3), np.uint8))
    with pytest.raises(ImageFormatError, match='expected 8x8'):
        image_to_numpy(msg, expect_size=(8, 8))


def test_stamps_round_trip():
    for ns in (0, 1, 50_000_000, 1_234_567_890_123):
        assert stamp_to_ns(ns_to_stamp(ns)) == ns


def test_stamp_pairer_completes_in_any_order_and_drops_older():
    done = []
    pairer = StampPairer(('a', 'b'), lambda s, m: done.append((s, m['a'], m['b'])))
    pairer.add('a', 10, 'a10')
    pairer.add('b', 20, 'b20')
    pairer.add('a', 20, 'a20')
    assert done == [(20, 'a20', 'b20')]
    assert not pairer.add('b', 10, 'b10')  # older than a completed stamp: dropped
    assert len(done) == 1
    with pytest.raises(KeyError):
        pairer.add('c', 30, None)


def test_ros_environment_is_loopback_only():
    env = ros_environment(7, base={'ROS_STATIC_PEERS': 'x', 'HOME': '/root'})
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(PROFILE_PATH)
    assert env['ROS_DOMAIN_ID'] == '7'
    assert 'ROS_STATIC_PEERS' not in env and env['HOME'] == '/root'
    text = PROFILE_PATH.read_text()
    assert '<address>127.0.0.1</address>' in text
    assert '<useBuiltinTransports>false</useBuiltinTransports>' in text
    with pytest.raises(ValueError):
        check_domain_id(300)
    assert 1 <= free_domain_id() <= 232


def test_quaternion_yaw_round_trip():
    class Q:
        pass
    for yaw in (-3.0, -0.5, 0.0, 0.7, 3.1):
        q = Q()
        q.x, q.y, q.z, q.w = yaw_to_quaternion(yaw)
        assert quaternion_to_yaw(q) == pytest.approx(yaw)


def test_resolve_device_auto_cpu_and_clear_errors():
    import pytest
    import torch

    from i2d_common.device import resolve_device

    class SetupError(Exception):
        pass

    assert resolve_device('auto').type == ('cuda' if torch.cuda.is_available() else 'cpu')
    assert resolve_device('').type == resolve_device('auto').type
    assert resolve_device(' cpu ') == torch.device('cpu')
    with pytest.raises(SetupError, match='not a torch device'):
        resolve_device('gpu0', SetupError)
    with pytest.raises(SetupError, match="only 'cpu' and 'cuda'"):
        resolve_device('meta', SetupError)
    if not torch.cuda.is_available():
        with pytest.raises(SetupError, match='CUDA is not available'):
            resolve_device('cuda', SetupError)
