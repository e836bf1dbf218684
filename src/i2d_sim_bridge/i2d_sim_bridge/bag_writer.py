"""Write serialized (CDR) messages into a rosbag2 with ``rosbags``: the ROS-free core of the recorder.

``BagWriter`` stores the bytes it is given exactly as they are, under a receive time in
nanoseconds, with each topic's full message definition and type hash (see :mod:`.msgdefs`), so
that ``rosbags.highlevel.AnyReader`` reads the bag with no typestore. ``rosbags`` writes the
rosbag2 side (``metadata.yaml``, the sqlite3 storage); the ``.mcap`` file of an mcap bag is written
with the ``mcap`` library (:mod:`.mcap_storage`: zstd chunks, CRCs, indexes and summary, the ROS 2
channel metadata), so that ``mcap``'s readers, ``mcap-ros2-support`` and Foxglove open it too.

Crash safety: a bag for ``<output>`` is written inside ``<output>.partial/`` and moved to
``<output>`` only by :meth:`BagWriter.close`. A bag whose writer was never closed (the process was
killed) stays in ``<output>.partial/``; an existing ``<output>`` or ``<output>.partial`` is never
overwritten (:class:`BagExistsError`). Such a bag has no ``metadata.yaml`` and its ``.mcap`` no
summary; its complete chunks are made into a bag again by :func:`.bag_recovery.recover_bag`
(``topic bag recover``). What reaches the file is bounded in time by :meth:`BagWriter.flush`
(mcap: the chunk being filled is finished early), which ``ThreadedBagWriter`` calls every
``flush_interval`` seconds while messages come in: a SIGKILL then loses at most about that much of
the recording instead of a whole chunk (1 MiB). An sqlite3 bag is committed at close only
(rosbags' writer): a killed one keeps no message.

``ThreadedBagWriter`` wraps a ``BagWriter`` for callers that receive messages in callbacks (the
bag_recorder node): ``write`` only appends to a queue, a writer thread does the file I/O (and the
periodic flush), and ``close`` writes everything queued before it finishes the bag.

    with BagWriter('/tmp/run1', 'mcap') as bag:
        bag.add_topic('/sim/status', 'i2d_interfaces/msg/StepStatus')
        bag.write('/sim/status', t_ns, cdr_bytes)
    # -> /tmp/run1/{metadata.yaml, run1.mcap}
"""
from __future__ import annotations

import collections
import threading
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

from .mcap_storage import CHUNK_COMPRESSIONS, DEFAULT_CHUNK_COMPRESSION, rosbag2_writer
from .msgdefs import DefinitionError, MessageDefinitions, hash_of_definition, normalize_msgtype

#: Storage plugin names (as rosbag2 spells them) this writer supports.
STORAGES = ('mcap', 'sqlite3')
PARTIAL_SUFFIX = '.partial'
#: rosbag2 metadata format version written (NOTES.md section 3).
BAG_VERSION = 9

__all__ = ['BAG_VERSION', 'BagExistsError', 'BagWriter', 'CHUNK_COMPRESSIONS', 'DefinitionError',
           'PARTIAL_SUFFIX', 'STORAGES', 'ThreadedBagWriter', 'partial_path']


class BagExistsError(FileExistsError):
    """The output bag (or the unfinished ``.partial`` of an earlier one) exists already."""


def partial_path(output: str | Path) -> Path:
    """Where the bag for ``output`` is written until it is closed: ``<output>.partial/``."""
    output = Path(output)
    return output.with_name(output.name + PARTIAL_SUFFIX)


class BagWriter:
    """One rosbag2 (mcap or sqlite3) written through ``rosbags.rosbag2.Writer(version=9)``.

    Not thread-safe: use it from one thread (or through :class:`ThreadedBagWriter`).
    """

    def __init__(self, path: str | Path | None = None, storage: str = 'mcap', *,
                 definitions: MessageDefinitions | None = None,
                 chunk_compression: str = DEFAULT_CHUNK_COMPRESSION):
        """``path``/``storage`` are used by ``with BagWriter(path) as bag`` (or ``open()``).
        ``chunk_compression``: of the mcap chunks, one of ``CHUNK_COMPRESSIONS`` ('' = none)."""
        if chunk_compression not in CHUNK_COMPRESSIONS:
            raise ValueError(f'chunk_compression must be one of {CHUNK_COMPRESSIONS}, '
                             f'got {chunk_compression!r}')
        self._path = None if path is None else Path(path)
        self._storage = storage
        self._chunk_compression = chunk_compression
        self.definitions = MessageDefinitions() if definitions is None else definitions
        self._writer = None
        self._connections: dict[str, object] = {}
        self._types: dict[str, str] = {}
        self._counts: dict[str, int] = {}
        self._custom: dict[str, str] = {}
        self._final: Path | None = None

    # -- life cycle -----------------------------------------------------------------------------
    def open(self, path: str | Path | None = None, storage: str | None = None) -> 'BagWriter':
        """Create ``<path>.partial/<name>/`` and open the storage. Returns ``self``.

        Raises :class:`BagExistsError` if ``path`` or ``<path>.partial`` exists, ``ValueError``
        for an unknown storage.
        """
        if self._writer is not None:
            raise RuntimeError(f'bag {self._final} is open already')
        path = Path(path) if path is not None else self._path
        storage = storage if storage is not None else self._storage
        if path is None:
            raise ValueError('no output path given')
        if storage not in STORAGES:
            raise ValueError(f'storage must be one of {STORAGES}, got {storage!r}')
        path = path.expanduser().absolute()
        partial = partial_path(path)
        if path.exists():
            raise BagExistsError(f'output {path} exists already: not overwriting it; '
                                 'choose another output name')
        if partial.exists():
            raise BagExistsError(f'{partial} exists: an unfinished bag of an earlier recording '
                                 f'to {path.name}; move or remove it, or choose another '
                                 'output name')
        writer = rosbag2_writer(partial / path.name, storage, BAG_VERSION, self._chunk_compression)
        writer.open()  # creates partial/ and partial/<name>/
        self._writer, self._path, self._storage, self._final = writer, path, storage, path
        self._connections.clear()
        self._types.clear()
        self._counts.clear()
        return self

    def close(self) -> Path:
        """Finish the storage and metadata.yaml, then move the bag to its output path.

        Returns the bag's path. If the output path appeared meanwhile, the finished bag is left
        in ``<output>.partial/<name>`` and :class:`BagExistsError` says so.
        """
        if self._writer is None:
            raise RuntimeError('bag is not open')
        writer, self._writer = self._writer, None
        for key, value in self._custom.items():
            writer.set_custom_data(key, value)
        writer.close()
        final = self._final
        partial = partial_path(final)
        if final.exists():
            raise BagExistsError(f'{final} appeared while recording: the bag is left complete in '
                                 f'{partial / final.name}')
        (partial / final.name).rename(final)
        try:
            partial.rmdir()
        except OSError:  # something else was put there: leave it
            pass
        return final

    def flush(self) -> None:
        """Put everything written so far into the file (mcap: finish the chunk being filled, then
        flush the file; sqlite3: nothing, rosbags commits at close). A process killed afterwards
        leaves these messages in ``<output>.partial/`` for ``topic bag recover``."""
        if self._writer is None:
            raise RuntimeError('bag is not open')
        flush = getattr(self._writer.storage, 'flush', None)
        if flush is not None:
            flush()

    def abort(self) -> None:
        """Give up the bag (after an error): it stays, unfinished, in ``<output>.partial/``."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()

    @property
    def is_open(self) -> bool:
        return self._writer is not None

    @property
    def path(self) -> Path | None:
        """The bag's final path (where it is once closed)."""
        return self._final if self._final is not None else self._path

    @property
    def storage(self) -> str:
        return self._storage

    def __enter__(self) -> 'BagWriter':
        if self._writer is None:
            self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        # What was written is valid whatever the caller's error was: finish the bag.
        if self._writer is not None:
            try:
                self.close()
            except BagExistsError:
                raise
            except Exception:
                self.abort()
                raise
        return False

    # -- topics and messages --------------------------------------------------------------------
    def add_topic(self, topic: str, msgtype: str, msgdef: str | None = None,
                  type_hash: str | None = None, offered_qos: Sequence[object] = ()) -> None:
        """Register a topic. ``msgdef`` (ros2msg text with nested types) and ``type_hash``
        (``RIHS01_...``) default to the installed definition (:class:`MessageDefinitions`);
        a ``msgdef`` without hash gets the hash rosbags computes from it. ``offered_qos``:
        ``rosbags.interfaces.Qos`` of the publishers, stored in the metadata.
        """
        if self._writer is None:
            raise RuntimeError('bag is not open')
        if topic in self._connections:
            raise ValueError(f'topic {topic} is in the bag already (as {self._types[topic]})')
        msgtype = normalize_msgtype(msgtype)
        if msgdef is None:
            found = self.definitions.get(msgtype)
            msgdef, type_hash = found.text, type_hash or found.type_hash
        elif type_hash is None:
            type_hash = hash_of_definition(msgtype, msgdef)
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, msgdef=msgdef, rihs01=type_hash,
            offered_qos_profiles=list(offered_qos))
        self._types[topic] = msgtype
        self._counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        return topic in self._connections

    def write(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        """Store one serialized message of ``topic`` under timestamp ``t_ns`` (ns)."""
        if self._writer is None:
            raise RuntimeError('bag is not open')
        try:
            connection = self._connections[topic]
        except KeyError:
            raise KeyError(f'topic {topic} was not added to the bag') from None
        self._writer.write(connection, int(t_ns), data)
        self._counts[topic] += 1

    def set_custom_data(self, key: str, value: str) -> None:
        """A string stored under ``custom_data`` in metadata.yaml (written at close)."""
        self._custom[str(key)] = str(value)

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic (a copy)."""
        return dict(self._counts)

    @property
    def topics(self) -> dict[str, str]:
        """Topic -> message type of the topics added."""
        return dict(self._types)


class ThreadedBagWriter:
    """A :class:`BagWriter` fed through a queue and written by a background thread.

    The thread opens the bag (sqlite3 connections belong to the thread that made them); the
    constructor waits for that and re-raises its error (:class:`BagExistsError` ...).
    ``write`` (callable from any thread, e.g. subscription callbacks) is one ``deque.append``: it
    never blocks on disk I/O, and a ``KeyboardInterrupt`` raised in the calling thread cannot tear
    a half-written record. ``add_topic`` resolves the definition in the caller (so a missing one
    raises there) and queues the registration ahead of the topic's messages. ``close`` stops
    accepting writes, lets the thread write everything queued, closes the bag and returns its
    path. The thread is not a daemon and also finishes the bag once the main thread has ended,
    so a bag whose ``close`` was interrupted or never called is still completed at exit.

        bag = ThreadedBagWriter(BagWriter('/tmp/run1', 'sqlite3'))
    """

    def __init__(self, writer: BagWriter, *, poll_s: float = 0.005, flush_interval: float = 0.0,
                 on_error: Callable[[str], None] | None = None):
        """``flush_interval`` > 0: :meth:`BagWriter.flush` once the oldest message written since
        the last flush is that many seconds old (so a message is in the file at most about
        ``flush_interval`` after it was queued); 0: chunks end by size only."""
        if writer.is_open:
            raise RuntimeError('give ThreadedBagWriter a BagWriter that is not open yet')
        if not flush_interval >= 0.0:
            raise ValueError(f'flush_interval must be >= 0, got {flush_interval}')
        self._writer = writer
        self._flush_interval = float(flush_interval)
        self._unflushed_since: float | None = None
        self.flushes = 0
        """Flushes done by the writer thread (for tests and statistics)."""
        self._queue: collections.deque = collections.deque()
        self._poll_s = poll_s
        self._on_error = on_error
        self._stop = threading.Event()
        self._accepting = True
        self._opened = threading.Event()
        self._done = threading.Event()
        self._result: Path | None = None
        self._error: BaseException | None = None
        self._topics: dict[str, str] = {}
        self.errors: list[str] = []
        self._thread = threading.Thread(target=self._run, name='bag-writer', daemon=False)
        self._thread.start()
        self._opened.wait()
        if self._error is not None:
            self._thread.join()
            raise self._error

    def add_topic(self, topic: str, msgtype: str, msgdef: str | None = None,
                  type_hash: str | None = None, offered_qos: Sequence[object] = ()) -> None:
        if topic in self._topics:
            raise ValueError(f'topic {topic} is in the bag already (as {self._topics[topic]})')
        msgtype = normalize_msgtype(msgtype)
        if msgdef is None:
            found = self._writer.definitions.get(msgtype)
            msgdef, type_hash = found.text, type_hash or found.type_hash
        self._topics[topic] = msgtype
        self._queue.append(('topic', topic, msgtype, msgdef, type_hash, tuple(offered_qos)))

    def write(self, topic: str, t_ns: int, data: bytes | memoryview) -> bool:
        """Queue one message; False (and nothing queued) once ``close`` has begun."""
        if not self._accepting:
            return False
        self._queue.append(('msg', topic, t_ns, data))
        return True

    def set_custom_data(self, key: str, value: str) -> None:
        self._writer.set_custom_data(key, value)  # a dict assignment, read only at close

    @property
    def pending(self) -> int:
        """Messages queued and not written yet."""
        return len(self._queue)

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far per topic (after ``close``: all of them)."""
        return self._writer.counts

    @property
    def topics(self) -> dict[str, str]:
        return dict(self._topics)

    @property
    def path(self) -> Path | None:
        return self._writer.path

    @property
    def closed(self) -> bool:
        return self._done.is_set()

    def close(self, timeout: float | None = None) -> Path:
        """Write what is queued, close the bag and return its path (re-raises a close error)."""
        self._accepting = False
        self._stop.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f'bag writer still busy after {timeout} s ({self.pending} queued)')
        if self._queue:  # appended by a thread that passed the gate as close() began
            self._report(f'{len(self._queue)} messages arrived during close and were not written')
            self._queue.clear()
        if self._error is not None:
            raise self._error
        return self._result

    # -- the writer thread ----------------------------------------------------------------------
    def _drain(self) -> None:
        queue = self._queue
        while queue:
            item = queue.popleft()
            try:
                if item[0] == 'msg':
                    self._writer.write(item[1], item[2], item[3])
                    if self._unflushed_since is None:
                        self._unflushed_since = time.monotonic()
                    else:  # a long burst: flush on time inside it too
                        self._maybe_flush()
                else:
                    _, topic, msgtype, msgdef, type_hash, qos = item
                    self._writer.add_topic(topic, msgtype, msgdef, type_hash, qos)
            except Exception as exc:  # keep writing the other messages
                self._report(f'{item[0]} {item[1]}: {exc}')

    def _maybe_flush(self) -> None:
        since = self._unflushed_since
        if (self._flush_interval > 0.0 and since is not None
                and time.monotonic() - since >= self._flush_interval):
            self._unflushed_since = None
            try:
                self._writer.flush()
                self.flushes += 1
            except Exception as exc:  # a full disk...: said; the next message tries again
                self._report(f'flush: {exc}')

    def _report(self, text: str) -> None:
        if len(self.errors) < 100:
            self.errors.append(text)
        if self._on_error is not None:
            try:
                self._on_error(text)
            except Exception:
                pass

    def _run(self) -> None:
        try:
            self._writer.open()
        except BaseException as exc:
            self._error = exc
            self._done.set()
            return
        finally:
            self._opened.set()
        main = threading.main_thread()
        try:
            # Also ends when the main thread has finished (interpreter shutdown): an owner that
            # never got to close() -- an exception, a second Ctrl-C -- still gets a complete bag.
            while not self._stop.is_set() and main.is_alive():
                self._drain()
                self._maybe_flush()
                self._stop.wait(self._poll_s)
            self._accepting = False
            self._drain()  # what was queued before close() stopped the writes
            self._result = self._writer.close()
        except BaseException as exc:
            self._error = exc
            if self._writer.is_open:
                self._writer.abort()
        finally:
            self._done.set()


_RMW_INFINITE_NS = 9223372036854775807


def qos_for_metadata(profiles: Sequence[Mapping[str, object]]) -> list[object]:
    """``rosbags.interfaces.Qos`` from plain dicts (history, depth, reliability, durability, ...)
    as the node reads them off the graph; missing keys are SYSTEM_DEFAULT / zero."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    def time_of(ns: object) -> QosTime:
        ns = int(ns or 0)
        if ns >= _RMW_INFINITE_NS:  # written the way rosbag2 writes an infinite duration
            return QosTime(2147483647, 4294967295)
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    out = []
    for p in profiles:
        out.append(Qos(
            history=QosHistory(int(p.get('history', 0))),
            depth=int(p.get('depth', 0)),
            reliability=QosReliability(int(p.get('reliability', 0))),
            durability=QosDurability(int(p.get('durability', 0))),
            deadline=time_of(p.get('deadline_ns')),
            lifespan=time_of(p.get('lifespan_ns')),
            liveliness=QosLiveliness(int(p.get('liveliness', 0))),
            liveliness_lease_duration=time_of(p.get('liveliness_lease_duration_ns')),
            avoid_ros_namespace_conventions=bool(p.get('avoid_ros_namespace_conventions', False)),
        ))
    return out
