"""The recorder's ROS-free core: message definitions, BagWriter, ThreadedBagWriter (no rclpy.init)."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from i2d_sim_bridge.bag_writer import (BagExistsError, BagWriter, ThreadedBagWriter,
                                       partial_path)
from i2d_sim_bridge.msgdefs import (MessageDefinitions, hash_of_definition,
                                    installed_message_types)

TYPES = ('std_msgs/msg/String', 'sensor_msgs/msg/Image', 'sensor_msgs/msg/CameraInfo',
         'nav_msgs/msg/Odometry', 'nav_msgs/msg/Path', 'geometry_msgs/msg/TwistStamped',
         'rosgraph_msgs/msg/Clock', 'i2d_interfaces/msg/StepStatus')


def _read(path: Path):
    """{topic: [decoded, ...]} and {topic: [timestamp, ...]} read with no typestore given."""
    msgs: dict[str, list] = {}
    stamps: dict[str, list] = {}
    with AnyReader([path]) as reader:
        for conn, t_ns, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
            stamps.setdefault(conn.topic, []).append(t_ns)
    return msgs, stamps


@pytest.mark.parametrize('msgtype', TYPES)
def test_definition_has_nested_types_and_official_hash(msgtype):
    found = MessageDefinitions().get(msgtype)
    assert found.source == 'ament' and found.rosbags_compatible
    # The hash is the one rosidl generated (share/<pkg>/msg/<Name>.json) ...
    pkg, _, name = msgtype.split('/')
    json_files = [p / 'share' / pkg / 'msg' / f'{name}.json' for p in MessageDefinitions().prefixes]
    data = json.loads(next(p for p in json_files if p.is_file()).read_text())
    assert found.type_hash == data['type_hashes'][0]['hash_string']
    # ... and rosbags computes the same one from the stored text (AnyReader checks it).
    assert hash_of_definition(msgtype, found.text) == found.type_hash
    if msgtype != 'std_msgs/msg/String' and msgtype != 'rosgraph_msgs/msg/Clock':
        assert '\nMSG: ' in found.text  # nested definitions follow the type's own


def test_every_installed_type_is_readable_by_rosbags():
    defs = MessageDefinitions()
    types = installed_message_types()
    assert len(types) > 100
    bad = [t for t in types if hash_of_definition(t, defs.get(t).text) != defs.get(t).type_hash]
    assert bad == []
    # `char` (an alias of uint8 for rosidl) is spelled uint8 so that both hashes agree
    assert 'uint8 data' in defs.get('std_msgs/Char').text


def test_unknown_type_is_a_clear_error():
    with pytest.raises(LookupError, match='no definition for nope_msgs/msg/Nope'):
        MessageDefinitions().get('nope_msgs/msg/Nope')


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_bag_round_trip_without_typestore(tmp_path, storage):
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from i2d_interfaces.msg import StepStatus

    out = tmp_path / 'bag'
    strings = [String(data=f'm{i}') for i in range(20)]
    status = StepStatus(scenario='straight', episode=2, step=7, reward=0.25, collision=True)
    image = Image(height=2, width=3, encoding='rgb8', step=9, data=bytes(range(18)))
    with BagWriter(out, storage) as bag:
        assert partial_path(out).is_dir() and not out.exists()
        bag.add_topic('/chatter', 'std_msgs/String')
        bag.add_topic('/sim/status', 'i2d_interfaces/msg/StepStatus')
        bag.add_topic('/camera/image_raw', 'sensor_msgs/msg/Image')
        for i, m in enumerate(strings):
            bag.write('/chatter', 1000 + i, serialize_message(m))
        bag.write('/sim/status', 5000, serialize_message(status))
        bag.write('/camera/image_raw', 6000, serialize_message(image))
        with pytest.raises(KeyError, match='not added'):
            bag.write('/other', 1, b'')
        with pytest.raises(ValueError, match='in the bag already'):
            bag.add_topic('/chatter', 'std_msgs/msg/String')
    assert bag.counts == {'/chatter': 20, '/sim/status': 1, '/camera/image_raw': 1}
    assert out.is_dir() and not partial_path(out).exists()
    assert (out / f'bag.{"mcap" if storage == "mcap" else "db3"}').is_file()

    msgs, stamps = _read(out)
    assert [m.data for m in msgs['/chatter']] == [m.data for m in strings]
    assert stamps['/chatter'] == list(range(1000, 1020))
    got = msgs['/sim/status'][0]
    assert (got.scenario, got.episode, got.step, got.collision) == ('straight', 2, 7, True)
    assert got.reward == pytest.approx(0.25)
    assert bytes(msgs['/camera/image_raw'][0].data) == bytes(range(18))
    # the standard typestore agrees with the stored definitions
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert {c.topic: c.msgcount for c in reader.connections}['/chatter'] == 20


def test_existing_output_and_unfinished_partial_are_refused(tmp_path):
    out = tmp_path / 'taken'
    out.mkdir()
    (out / 'keep.txt').write_text('x')
    with pytest.raises(BagExistsError, match='exists already: not overwriting'):
        BagWriter().open(out)
    assert (out / 'keep.txt').read_text() == 'x'

    crashed = tmp_path / 'crashed'
    bag = BagWriter().open(crashed)
    bag.add_topic('/chatter', 'std_msgs/msg/String')
    bag.abort()  # as a killed process leaves it: only the .partial
    assert partial_path(crashed).is_dir() and not crashed.exists()
    with pytest.raises(BagExistsError, match='unfinished bag of an earlier recording'):
        BagWriter().open(crashed)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_threaded_writer_keeps_every_message_from_several_threads(tmp_path, storage):
    from std_msgs.msg import String

    out = tmp_path / 'threaded'
    with pytest.raises(RuntimeError, match='not open yet'):
        ThreadedBagWriter(BagWriter().open(tmp_path / 'opened'))
    bag = ThreadedBagWriter(BagWriter(out, storage))
    bag.add_topic('/a', 'std_msgs/msg/String')
    bag.add_topic('/b', 'std_msgs/msg/String')
    data = serialize_message(String(data='x' * 100))

    def produce(topic):
        for i in range(500):
            assert bag.write(topic, i, data)

    threads = [threading.Thread(target=produce, args=(t,)) for t in ('/a', '/b')]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert bag.close(timeout=10) == out.absolute()
    assert bag.closed and bag.errors == []
    assert bag.counts == {'/a': 500, '/b': 500}
    assert bag.write('/a', 1, data) is False  # closed: refused, not lost silently
    msgs, _ = _read(out)
    assert len(msgs['/a']) == len(msgs['/b']) == 500


def test_threaded_writer_reports_open_errors_in_the_caller(tmp_path):
    (tmp_path / 'taken').mkdir()
    with pytest.raises(BagExistsError):
        ThreadedBagWriter(BagWriter(tmp_path / 'taken'))


# -- the .mcap file as MCAP tools read it ----------------------------------------------------------
@pytest.mark.parametrize('chunk_compression', ['zstd', 'lz4', ''])
def test_mcap_file_opens_with_mcap_and_decodes_with_mcap_ros2_support(tmp_path, chunk_compression):
    from mcap_check import check_mcap
    from rosbags.rosbag2 import Reader
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from i2d_interfaces.msg import StepStatus

    out = tmp_path / 'bag'
    defs = MessageDefinitions()
    big = bytes(i % 251 for i in range(600_000))  # 3 images: more than one 1 MiB chunk
    with BagWriter(out, 'mcap', chunk_compression=chunk_compression) as bag:
        bag.add_topic('/chatter', 'std_msgs/msg/String')
        bag.add_topic('/sim/status', 'i2d_interfaces/msg/StepStatus')
        bag.add_topic('/camera/image_raw', 'sensor_msgs/msg/Image')
        for i in range(30):
            bag.write('/chatter', 1000 + i, serialize_message(String(data=f'm{i}')))
            bag.write('/sim/status', 1000 + i, serialize_message(StepStatus(step=i, reward=0.5)))
        for i in range(3):
            bag.write('/camera/image_raw', 2000 + i, serialize_message(Image(
                height=500, width=400, encoding='rgb8', step=1200, data=big)))
        bag.add_topic('/late', 'std_msgs/msg/String')  # appears after the last message
    decoded = check_mcap(out / 'bag.mcap', compression=chunk_compression)

    assert {t: len(m) for t, m in decoded.items()} == \
        {'/chatter': 30, '/sim/status': 30, '/camera/image_raw': 3, '/late': 0}
    assert [m.data for _, m in decoded['/chatter']] == [f'm{i}' for i in range(30)]
    assert [(t, m.step, m.reward) for t, m in decoded['/sim/status']] == \
        [(1000 + i, i, 0.5) for i in range(30)]
    assert all(bytes(m.data) == big and (m.height, m.width) == (500, 400)
               for _, m in decoded['/camera/image_raw'])
    # schemas and channel type hashes are the definitions the bag was written with
    from mcap.reader import make_reader
    with open(out / 'bag.mcap', 'rb') as f:
        summary = make_reader(f).get_summary()
    for schema in summary.schemas.values():
        assert schema.data.decode() == defs.get(schema.name).text
    with Reader(out) as reader:
        hashes = {c.topic: c.digest for c in reader.connections}
    assert {c.topic: c.metadata['topic_type_hash'] for c in summary.channels.values()} == hashes
    # rosbags reads the same bag, counts included
    msgs, _ = _read(out)
    assert {t: len(m) for t, m in msgs.items()} == {t: len(m) for t, m in decoded.items() if m}


def test_mcap_bag_without_messages_has_zero_times(tmp_path):
    from mcap_check import check_mcap

    with BagWriter(tmp_path / 'empty', 'mcap') as bag:
        bag.add_topic('/chatter', 'std_msgs/msg/String')
    assert check_mcap(tmp_path / 'empty' / 'empty.mcap') == {'/chatter': []}
    msgs, _ = _read(tmp_path / 'empty')
    assert msgs == {}


def test_unknown_chunk_compression_is_refused(tmp_path):
    with pytest.raises(ValueError, match='chunk_compression must be one of'):
        BagWriter(tmp_path / 'bag', 'mcap', chunk_compression='gzip')
