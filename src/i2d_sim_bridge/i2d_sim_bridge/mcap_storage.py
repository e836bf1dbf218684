"""The ``.mcap`` file of a rosbag2, written with the ``mcap`` library: the storage behind ``BagWriter``.

``rosbags.rosbag2.Writer`` keeps the rosbag2 side (connections, QoS, ``metadata.yaml``) and hands
every schema, channel and message to a storage object; :class:`McapStorage` is that object for the
mcap storage, written with ``mcap.writer.Writer`` (the format's own Python library) instead of the
writer rosbags ships. What the file holds, as rosbag2 (Jazzy) writes it and the MCAP ``ros2``
profile asks:

- header profile ``ros2``;
- one schema per message type: encoding ``ros2msg``, the full definition with nested types;
- one channel per topic: message encoding ``cdr``, metadata ``offered_qos_profiles`` (YAML) and
  ``topic_type_hash`` (``RIHS01_...``);
- messages with log time = publish time = the receive time given to ``write``;
- a ``rosbag2`` metadata record with ``ROS_DISTRO`` (read by rosbag2's mcap plugin) and
  ``serialized_metadata`` (the bag's metadata, as older rosbag2 releases wrote it);
- chunks (1 MiB, ``zstd`` by default) with CRCs, message indexes, and a summary (schemas,
  channels, statistics, chunk and metadata indexes, summary offsets) with its CRC; a data-section
  CRC as well.

Until ``close`` the file holds the header and every chunk finished so far, each followed by its
message indexes; the chunk being filled is in memory only. :meth:`McapStorage.flush` finishes it
early (``mcap.writer.Writer.flush``: a shorter chunk, then the file flushed), so that a process
killed without ``close`` loses no more than what came after the last flush; ``topic bag recover``
(:mod:`.bag_recovery`) makes a complete bag of such a file.

The storage protocol is rosbags' (``rosbags.rosbag2.writer.StorageWriter``): ``path``,
``add_msgtype``, ``add_connection``, ``write``, ``close(version, metadata)``, ``abort``. rosbags'
own mcap writer leaves every CRC zero, the channels without ``topic_type_hash``, the metadata
record without ``ROS_DISTRO``, and gives a bag without messages (or a chunk holding only a late
topic's channel) a start time of 2**63 - 1 where MCAP says 0.
"""
from __future__ import annotations

from functools import partial
from importlib.metadata import version
from pathlib import Path
from typing import Any

#: Chunk compressions (the names MCAP files carry; '' = none), all read by mcap's and rosbags' readers.
CHUNK_COMPRESSIONS = ('zstd', 'lz4', '')
DEFAULT_CHUNK_COMPRESSION = 'zstd'
CHUNK_SIZE = 1024 * 1024
#: ``ROS_DISTRO`` of the ``rosbag2`` metadata record: the ROS 2 wheels the project runs on.
ROS_DISTRO = 'jazzy'

__all__ = ['CHUNK_COMPRESSIONS', 'CHUNK_SIZE', 'DEFAULT_CHUNK_COMPRESSION', 'McapStorage',
           'ROS_DISTRO', 'rosbag2_writer']


class McapStorage:
    """One ``<bag>/<bag name>.mcap``, written through ``mcap.writer.Writer``.

    ``compression`` is rosbags' ``CompressionMode``: only NONE (rosbag2's file and message
    compression are not MCAP chunk compression, and no MCAP tool reads them). The chunks are
    compressed with ``chunk_compression`` (one of :data:`CHUNK_COMPRESSIONS`).
    """

    def __init__(self, path: Path, compression: Any = None, *,
                 chunk_compression: str = DEFAULT_CHUNK_COMPRESSION) -> None:
        from mcap.writer import CompressionType, Writer
        from rosbags.rosbag2.enums import CompressionMode

        if compression not in (None, CompressionMode.NONE):
            raise ValueError(f'rosbag2 {compression.name.lower()} compression is not readable '
                             'by MCAP tools: use the chunk compression')
        kind = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                '': CompressionType.NONE}.get(chunk_compression)
        if kind is None:
            raise ValueError(f'chunk compression must be one of {CHUNK_COMPRESSIONS}, '
                             f'got {chunk_compression!r}')
        self.path = Path(path) / f'{Path(path).name}.mcap'
        self._file = self.path.open('xb')
        try:
            self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=kind,
                                  enable_crcs=True, enable_data_crcs=True)
            self._writer.start(profile='ros2', library=(
                f'i2d_sim_bridge.bag_writer; mcap-python {version("mcap")}, '
                f'rosbags {version("rosbags")}'))
            self._file.flush()   # a file killed before its first chunk is still MCAP
        except BaseException:
            self._file.close()
            raise
        self._schemas: dict[str, int] = {}
        self._channels: dict[int, int] = {}

    def add_msgtype(self, connection: Any) -> None:
        from rosbags.interfaces import MessageDefinitionFormat

        encoding = ('ros2idl' if connection.msgdef.format == MessageDefinitionFormat.IDL
                    else 'ros2msg')
        self._schemas[connection.msgtype] = self._writer.register_schema(
            name=connection.msgtype, encoding=encoding,
            data=connection.msgdef.data.encode('utf-8'))

    def add_connection(self, connection: Any, offered_qos_profiles: str) -> None:
        self._channels[connection.id] = self._writer.register_channel(
            topic=connection.topic,
            message_encoding=connection.ext.serialization_format,
            schema_id=self._schemas[connection.msgtype],
            metadata={'offered_qos_profiles': offered_qos_profiles,
                      'topic_type_hash': connection.digest or ''})

    def write(self, connection: Any, timestamp: int, data: bytes | memoryview) -> None:
        self._writer.add_message(channel_id=self._channels[connection.id], log_time=timestamp,
                                 data=data, publish_time=timestamp)

    def flush(self) -> None:
        """Finish the chunk being filled (if it holds a message) and flush the file to the OS: what
        was written so far survives the process (no fsync: a power cut may still lose it)."""
        self._writer.flush()

    def close(self, version: int, metadata: str) -> None:
        """The ``rosbag2`` metadata record, the last chunk, the summary and the footer."""
        del version  # in ``metadata`` already
        try:
            self._writer.add_metadata('rosbag2', {'ROS_DISTRO': ROS_DISTRO,
                                                  'serialized_metadata': metadata})
            self._writer.finish()
        finally:
            self._file.close()

    def abort(self) -> None:
        """Stop without a summary (what was flushed stays readable by a streaming reader)."""
        self._file.close()


def rosbag2_writer(path: Path, storage: str, version: int,
                   chunk_compression: str = DEFAULT_CHUNK_COMPRESSION):
    """A ``rosbags.rosbag2.Writer`` for ``path`` (not opened yet); with ``storage='mcap'`` its
    storage is :class:`McapStorage` with ``chunk_compression``, with ``'sqlite3'`` rosbags' own."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    if chunk_compression not in CHUNK_COMPRESSIONS:
        raise ValueError(f'chunk compression must be one of {CHUNK_COMPRESSIONS}, '
                         f'got {chunk_compression!r}')
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    writer = Writer(path, version=version, storage_plugin=plugin)
    # rosbags calls STORAGE_PLUGINS[plugin](path, compression_mode) in open(): this instance's
    # mcap entry builds the mcap library's file instead of rosbags' own.
    writer.STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: partial(
        McapStorage, chunk_compression=chunk_compression)}
    return writer
