"""Open a bag's .mcap file the way MCAP tools do: mcap's readers, its checks, mcap-ros2-support.

``check_mcap(file)`` fails (AssertionError or mcap's own errors) unless the file follows the MCAP
spec and its ros2 profile as rosbag2 writes it, and returns every message decoded by
mcap-ros2-support from the schemas in the file.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

MAGIC = b'\x89MCAP0\r\n'
CHUNK_COMPRESSIONS = ('', 'lz4', 'zstd')  # what mcap's reader (and Foxglove) decompress


def check_mcap(path: Path, *, compression: str | None = 'zstd') -> dict[str, list]:
    """Validate ``path`` and return ``{topic: [(log_time, decoded message), ...]}`` in file order.

    ``compression``: the chunk compression every chunk must have (None: any readable one)."""
    from mcap.reader import SeekingReader
    from mcap.records import Chunk, DataEnd, Footer, Header, Metadata
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory

    data = Path(path).read_bytes()
    assert data[:8] == MAGIC and data[-8:] == MAGIC

    # 1. Streaming, chunks as they are: every chunk has a CRC, the data section and summary too.
    header = footer = data_end = None
    chunks, metadata = [], []
    with open(path, 'rb') as f:
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Header):
                header = record
            elif isinstance(record, Chunk):
                chunks.append(record)
            elif isinstance(record, Metadata):
                metadata.append(record)
            elif isinstance(record, DataEnd):
                data_end = record
            elif isinstance(record, Footer):
                footer = record
    assert header is not None and header.profile == 'ros2', header
    assert footer is not None and data_end is not None
    assert data_end.data_section_crc != 0
    for chunk in chunks:
        assert chunk.compression in CHUNK_COMPRESSIONS, chunk.compression
        assert compression is None or chunk.compression == compression, chunk.compression
        assert chunk.uncompressed_crc != 0
        assert chunk.message_start_time <= chunk.message_end_time
    # summary CRC: from the summary's start through the footer's summary_offset_start field
    assert footer.summary_start and footer.summary_crc != 0
    end = len(data) - len(MAGIC) - 4
    assert struct.unpack('<I', data[end:end + 4])[0] == footer.summary_crc
    assert zlib.crc32(data[footer.summary_start:end]) == footer.summary_crc
    rosbag2 = [m for m in metadata if m.name == 'rosbag2']
    assert len(rosbag2) == 1 and rosbag2[0].metadata.get('ROS_DISTRO'), metadata

    # 2. Streaming through the chunks' records: chunk CRCs and the data-section CRC checked.
    with open(path, 'rb') as f:
        streamed = sum(1 for r in StreamReader(f, validate_crcs=True).records
                       if type(r).__name__ == 'Message')

    # 3. Seeking, through the summary and indexes, decoded with mcap-ros2-support.
    decoded: dict[str, list] = {}
    with open(path, 'rb') as f:
        reader = SeekingReader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for schema in summary.schemas.values():
            assert schema.encoding == 'ros2msg' and schema.data, schema.name
        for channel in summary.channels.values():
            decoded[channel.topic] = []
            assert channel.message_encoding == 'cdr', channel.topic
            assert channel.schema_id in summary.schemas, channel.topic
            assert set(channel.metadata) >= {'offered_qos_profiles', 'topic_type_hash'}
            assert channel.metadata['topic_type_hash'].startswith('RIHS01_'), channel.metadata
        assert [c.compression for c in summary.chunk_indexes] == [c.compression for c in chunks]
        for index in summary.chunk_indexes:
            assert index.message_index_offsets, 'a chunk without message indexes'
        for schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            decoded[channel.topic].append((message.log_time, msg))
    stats = summary.statistics
    times = [t for msgs in decoded.values() for t, _ in msgs]
    assert stats.message_count == len(times) == streamed
    assert stats.channel_count == len(summary.channels)
    assert stats.schema_count == len(summary.schemas)
    assert stats.chunk_count == len(chunks)
    by_id = {c.id: c.topic for c in summary.channels.values()}
    assert {by_id[i]: n for i, n in stats.channel_message_counts.items() if n} == \
        {t: len(m) for t, m in decoded.items() if m}
    assert (stats.message_start_time, stats.message_end_time) == \
        ((min(times), max(times)) if times else (0, 0))
    return decoded
