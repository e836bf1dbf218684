"""What a killed recorder leaves, made a bag again (``bag_recovery.recover_bag``, ``topic bag recover``),
and the time bound on what it can lose (``BagWriter.flush``, ``ThreadedBagWriter(flush_interval=)``).

A kill is stood in for by ``BagWriter.abort`` (the file closed with no summary, the chunk being
filled never written) and by cutting or damaging the file by hand."""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import pytest
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader

from i2d_sim_bridge.bag_recovery import NotMcapError, default_output, format_report, recover_bag
from i2d_sim_bridge.bag_writer import BagExistsError, BagWriter, ThreadedBagWriter, partial_path

STATUS = '/sim/status'
IMAGE = '/camera/image_raw'


def _status(step: int) -> bytes:
    from i2d_interfaces.msg import StepStatus
    return serialize_message(StepStatus(scenario='straight', episode=1, step=step))


def _image(i: int) -> bytes:
    from sensor_msgs.msg import Image
    return serialize_message(Image(height=2, width=3, encoding='rgb8', step=9,
                                   data=bytes([i % 256] * 18)))


def _t(step: int) -> int:
    return 1_000_000_000 + step * 50_000_000


def killed_bag(tmp_path: Path, groups=((0, 5), (5, 10), (10, 14))) -> Path:
    """A recording of statuses (and an image each second tick) flushed after every group but the
    last, then given up as a kill leaves it -> its ``.partial`` directory."""
    bag = BagWriter(tmp_path / 'bag', 'mcap').open()
    bag.add_topic(STATUS, 'i2d_interfaces/msg/StepStatus')
    bag.add_topic(IMAGE, 'sensor_msgs/msg/Image')
    for n, (a, b) in enumerate(groups):
        for step in range(a, b):
            bag.write(STATUS, _t(step), _status(step))
            if step % 2 == 0:
                bag.write(IMAGE, _t(step) + 1, _image(step))
        if n < len(groups) - 1:
            bag.flush()
    bag.abort()
    return partial_path(tmp_path / 'bag')


def read(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with AnyReader([path]) as reader:   # definitions from the bag, no typestore
        for c, t_ns, raw in reader.messages():
            out.setdefault(c.topic, []).append((t_ns, reader.deserialize(raw, c.msgtype)))
    return out


def chunk_ends(mcap: Path) -> list[int]:
    """Byte offsets at which each chunk record of ``mcap`` ends."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    ends = []
    with mcap.open('rb') as f:
        try:
            for rec in StreamReader(f, emit_chunks=True).records:
                if isinstance(rec, Chunk):
                    ends.append(f.tell())
        except Exception:   # the unfinished end
            pass
    return ends


def digest(path: Path) -> tuple[str, float]:
    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime


def test_a_killed_bag_does_not_open_and_recovers_every_flushed_message(tmp_path):
    from mcap_check import check_mcap

    partial = killed_bag(tmp_path)
    mcap = partial / 'bag' / 'bag.mcap'
    assert not (partial / 'bag' / 'metadata.yaml').exists()
    with pytest.raises(Exception):
        read(partial / 'bag')
    before = digest(mcap)

    report = recover_bag(partial)
    assert report.output == tmp_path / 'bag.recovered' == default_output(partial)
    assert report.chunks == 2 and report.stop == 'end of file', report
    bag = read(report.output)
    # every message of the two flushed groups, none of the group still in memory at the "kill"
    assert [m.step for _, m in bag[STATUS]] == list(range(10))
    assert [t for t, _ in bag[STATUS]] == [_t(s) for s in range(10)]
    assert [bytes(m.data)[0] for _, m in bag[IMAGE]] == [0, 2, 4, 6, 8]
    counts = {t.name: t.count for t in report.topics}
    assert counts == {STATUS: 10, IMAGE: 5}
    assert report.start_ns == _t(0) and report.end_ns == _t(9)
    text = format_report(report)
    assert 'recovered 15 messages from 2 complete chunks' in text and '(0.450 s)' in text, text
    # what the recorder writes at close: metadata.yaml, an mcap with summary, CRCs, ros2 profile
    assert (report.output / 'metadata.yaml').is_file()
    decoded = check_mcap(report.output / 'bag.recovered.mcap')
    assert {t: len(m) for t, m in decoded.items()} == counts
    # the input is untouched and stays where it was
    assert digest(mcap) == before
    assert sorted(p.name for p in partial.rglob('*')) == ['bag', 'bag.mcap']


@pytest.mark.parametrize('cut', ['inside_chunk_2', 'after_chunk_1', 'header_only'])
def test_a_file_cut_anywhere_keeps_the_complete_chunks_before_the_cut(tmp_path, cut):
    partial = killed_bag(tmp_path)
    whole = (partial / 'bag' / 'bag.mcap').read_bytes()
    ends = chunk_ends(partial / 'bag' / 'bag.mcap')
    assert len(ends) == 2
    at = {'inside_chunk_2': (ends[0] + ends[1]) // 2, 'after_chunk_1': ends[0],
          'header_only': 30}[cut]
    cut_file = tmp_path / 'cut.mcap'
    cut_file.write_bytes(whole[:at])

    report = recover_bag(cut_file, tmp_path / 'out')
    kept = {'inside_chunk_2': 5, 'after_chunk_1': 5, 'header_only': 0}[cut]
    assert report.message_count == (0 if not kept else kept + 3), report
    if kept:
        assert [m.step for _, m in read(tmp_path / 'out')[STATUS]] == list(range(kept))
    else:
        assert read(tmp_path / 'out') == {}
    assert report.stop.startswith('end of file'), report.stop
    assert (cut == 'after_chunk_1') == (report.stop == 'end of file'), report.stop


def test_a_damaged_chunk_ends_the_recovery_there(tmp_path):
    partial = killed_bag(tmp_path)
    data = bytearray((partial / 'bag' / 'bag.mcap').read_bytes())
    ends = chunk_ends(partial / 'bag' / 'bag.mcap')
    data[ends[1] - 20] ^= 0xFF   # a byte of the second chunk's compressed data
    damaged = tmp_path / 'damaged.mcap'
    damaged.write_bytes(bytes(data))
    report = recover_bag(damaged, tmp_path / 'out')
    assert report.chunks == 1 and report.message_count == 8
    assert 'record at byte' in report.stop, report.stop


def test_a_finished_bag_is_copied_whole(tmp_path):
    with BagWriter(tmp_path / 'done', 'mcap') as bag:
        bag.add_topic(STATUS, 'i2d_interfaces/msg/StepStatus')
        for step in range(7):
            bag.write(STATUS, _t(step), _status(step))
    report = recover_bag(tmp_path / 'done', tmp_path / 'copy')
    assert report.stop == 'footer' and report.message_count == 7
    assert [m.step for _, m in read(tmp_path / 'copy')[STATUS]] == list(range(7))


def test_not_an_mcap_is_a_clear_error_and_writes_nothing(tmp_path, capsys):
    from i2d_bringup.topic_tool import main as topic_main

    (tmp_path / 'text.mcap').write_text('hello, not a bag\n')
    (tmp_path / 'empty.mcap').write_bytes(b'')
    with pytest.raises(NotMcapError, match='not an MCAP file'):
        recover_bag(tmp_path / 'text.mcap')
    with pytest.raises(NotMcapError, match='empty'):
        recover_bag(tmp_path / 'empty.mcap')
    (tmp_path / 'nothing').mkdir()
    with pytest.raises(NotMcapError, match='no .mcap'):
        recover_bag(tmp_path / 'nothing')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['empty.mcap', 'nothing', 'text.mcap']

    assert topic_main(['bag', 'recover', str(tmp_path / 'text.mcap')]) == 1
    err = capsys.readouterr().err
    assert err.startswith('topic bag recover: ') and 'not an MCAP file' in err, err
    # an existing output is refused; the CLI prints the counts and the span
    partial = killed_bag(tmp_path)
    (tmp_path / 'taken').mkdir()
    assert topic_main(['bag', 'recover', str(partial), str(tmp_path / 'taken')]) == 1
    assert 'exists already' in capsys.readouterr().err
    assert topic_main(['bag', 'recover', str(partial / 'bag' / 'bag.mcap')]) == 0
    out = capsys.readouterr().out
    assert f'bag: {tmp_path / "bag.recovered"}' in out and '/sim/status' in out, out
    assert 'time span:' in out
    with pytest.raises(BagExistsError):   # recovering twice never overwrites the first
        recover_bag(partial)


@pytest.mark.parametrize('interval', [0.2, 0.0])
def test_flush_interval_bounds_what_a_kill_loses(tmp_path, interval):
    """With ``flush_interval`` the messages are in the file (recoverable) about that long after
    they were written, while the writer is still open; with 0 they wait for a full chunk."""
    bag = ThreadedBagWriter(BagWriter(tmp_path / 'live', 'mcap'), flush_interval=interval)
    try:
        bag.add_topic(STATUS, 'i2d_interfaces/msg/StepStatus')
        for step in range(20):
            bag.write(STATUS, _t(step), _status(step))
        deadline = time.monotonic() + 10.0
        while interval and bag.flushes == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)
        # read what is in the file now, as after a kill at this moment
        report = recover_bag(partial_path(tmp_path / 'live'), tmp_path / 'now')
        assert report.message_count == (20 if interval else 0), (interval, report)
        assert bag.flushes == (1 if interval else 0)   # one per interval with messages only
    finally:
        bag.close()
    assert read(tmp_path / 'live')[STATUS][-1][1].step == 19


def test_flush_interval_must_not_be_negative(tmp_path):
    with pytest.raises(ValueError, match='flush_interval'):
        ThreadedBagWriter(BagWriter(tmp_path / 'x', 'mcap'), flush_interval=-1.0)
