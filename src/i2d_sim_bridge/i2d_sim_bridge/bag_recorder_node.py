"""bag_recorder: record the topics it is told into a rosbag2 (mcap or sqlite3), like ``ros2 bag record``.

Messages are taken raw (the CDR bytes as received, no deserialization) and written by
:class:`~i2d_sim_bridge.bag_writer.ThreadedBagWriter` under their receive time: the node clock
(``get_clock().now()``) when the subscription callback runs, in ns. That is system time, or the
simulation time of ``clock`` when the node runs with ``use_sim_time:=true``.

Topic types come from the ROS graph; a topic that is not there yet is subscribed as soon as it
appears (the graph is polled every ``discovery_period`` s). Subscriptions are reliable, keep-last
``qos_depth``, volatile.

The bag is written in ``<output>.partial/`` and moved to ``<output>`` when the node is destroyed
(Ctrl-C, SIGTERM or shutdown: ``spin_node`` calls ``destroy_node``). Before closing, the messages
already delivered to the subscriptions but not yet taken are written too.

Killed (SIGKILL, a crash, out of memory), the node leaves ``<output>.partial/<name>/<name>.mcap``
without summary or ``metadata.yaml``: every mcap chunk finished before the kill is in it, and
``flush_interval`` (1 s) bounds how old the chunk being filled can get, so the kill loses about the
last second of recording (without it: up to a 1 MiB chunk, many seconds of a drive).
``topic bag recover <output>.partial`` writes a complete bag of what is in the file.

    bag_recorder --ros-args -p topics:="['camera/image_raw', 'sim/status']" -p output:=runs/bag1
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial

import rclpy.logging
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.exceptions import ParameterUninitializedException
from rcl_interfaces.msg import ParameterDescriptor

from i2d_common.msgtypes import import_message_type
from i2d_common.node_main import spin_node
from i2d_common.params import ParamSpec, config_from_node, declare_from_spec

from .bag_writer import STORAGES, BagWriter, ThreadedBagWriter, qos_for_metadata


@dataclass(frozen=True)
class RecorderConfig:
    output: str = ''
    """Bag directory to create; '' = i2d_bag_<date>-<time> in the working directory."""
    storage: str = 'mcap'
    """Storage plugin: 'mcap' or 'sqlite3'."""
    qos_depth: int = 1000
    """Keep-last depth of each subscription (reliable, volatile)."""
    discovery_period: float = 0.2
    """Seconds between looks at the graph for topics that are not there yet (also the longest
    a SIGTERM waits to be handled when no message arrives)."""
    flush_interval: float = 1.0
    """Seconds after which the messages written since the last flush are put into the file (the
    mcap chunk being filled is finished early): about what a SIGKILL can lose. 0 = chunks end by
    size only (1 MiB)."""


SPECS = (
    ParamSpec('output', "bag directory to create (refused if it exists); '' = "
              'i2d_bag_<date>-<time> in the working directory', read_only=True),
    ParamSpec('storage', "storage plugin: 'mcap' or 'sqlite3'", read_only=True),
    ParamSpec('qos_depth', 'keep-last depth of each (reliable, volatile) subscription',
              range=(1, 1_000_000), read_only=True),
    ParamSpec('discovery_period', 'seconds between looks at the graph for topics not there yet',
              range=(0.01, 1.0), read_only=True),
    ParamSpec('flush_interval', 'seconds after which recorded messages are put into the file '
              '(the mcap chunk being filled is finished early): about what a kill can lose; '
              '0 = chunks end by size only', range=(0.0, 3600.0), read_only=True),
)


def _qos_dict(profile) -> dict:
    return {
        'history': profile.history.value, 'depth': profile.depth,
        'reliability': profile.reliability.value, 'durability': profile.durability.value,
        'deadline_ns': profile.deadline.nanoseconds, 'lifespan_ns': profile.lifespan.nanoseconds,
        'liveliness': profile.liveliness.value,
        'liveliness_lease_duration_ns': profile.liveliness_lease_duration.nanoseconds,
        'avoid_ros_namespace_conventions': profile.avoid_ros_namespace_conventions,
    }


class BagRecorderNode(Node):
    def __init__(self, **kwargs):
        super().__init__('bag_recorder', **kwargs)
        self.declare_parameter(
            'topics', Parameter.Type.STRING_ARRAY,
            ParameterDescriptor(description='topics to record (relative names resolve in the '
                                            "node's namespace)", read_only=True))
        declare_from_spec(self, RecorderConfig(), SPECS)
        self.config = config_from_node(self, RecorderConfig, SPECS)
        try:
            topics = list(self.get_parameter('topics').value or [])
        except ParameterUninitializedException:
            topics = []
        if not topics:
            raise ValueError("parameter 'topics' is empty: give the topics to record, e.g. "
                             "-p topics:=\"['sim/status', 'camera/image_raw']\"")
        if self.config.storage not in STORAGES:
            raise ValueError(f"parameter 'storage' must be one of {STORAGES}, "
                             f'got {self.config.storage!r}')
        # Fully qualified names, remappings applied: the names the graph reports.
        self._waiting = list(dict.fromkeys(self.resolve_topic_name(t) for t in topics))
        self._subscriptions_by_topic: dict[str, object] = {}
        self._received: dict[str, int] = {}
        self._failed: dict[str, str] = {}
        self._qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.config.qos_depth,
                               reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.VOLATILE)
        self._clock = self.get_clock()

        output = self.config.output or time.strftime('i2d_bag_%Y_%m_%d-%H_%M_%S')
        writer = BagWriter(output, self.config.storage)
        writer.set_custom_data('i2d.recorder', 'i2d_sim_bridge/bag_recorder')
        sim = self.get_parameter('use_sim_time').value
        writer.set_custom_data('i2d.timestamps', 'receive time in ns, node clock: '
                               + ('simulation time (use_sim_time)' if sim else 'system time'))
        self._bag = ThreadedBagWriter(  # opens it; refuses an existing output
            writer, flush_interval=self.config.flush_interval,
            on_error=lambda text: self.get_logger().error(
                f'bag write failed: {text}', throttle_duration_sec=5.0))
        self._closed_path = None
        self._discovery_timer = None
        try:
            self.get_logger().info(f'recording into {writer.path} ({self.config.storage}; '
                                   f'written in {writer.path.name}.partial/ until closed)')
            self._discover()
            if self._waiting:
                self.get_logger().info('waiting for topics: ' + ', '.join(self._waiting))
            # Kept running once every topic is found: it also wakes the executor, so that the
            # Python-level SIGTERM handler of spin_node runs even when no message arrives.
            self._discovery_timer = self.create_timer(self.config.discovery_period,
                                                      self._discover)
        except BaseException:
            self.close_bag()  # no node comes back to destroy: do not leave the writer running
            raise

    # -- discovery ----------------------------------------------------------------------------
    def _discover(self) -> None:
        if not self._waiting:
            return
        graph = dict(self.get_topic_names_and_types())
        for topic in list(self._waiting):
            types = graph.get(topic)
            if not types:
                continue
            self._waiting.remove(topic)
            msgtype = types[0]
            if len(types) > 1:
                self.get_logger().warning(f'{topic} has several types {types}: recording {msgtype}')
            try:
                self._subscribe(topic, msgtype)
            except Exception as exc:  # unknown type, no definition: record the other topics
                self._failed[topic] = f'{msgtype}: {exc}'
                self.get_logger().error(f'cannot record {topic} [{msgtype}]: {exc}')
        if not self._waiting:
            self.get_logger().info('all topics found')

    def _subscribe(self, topic: str, msgtype: str) -> None:
        msg_class = import_message_type(msgtype)
        publishers = self.get_publishers_info_by_topic(topic)
        offered = [_qos_dict(p.qos_profile) for p in publishers]
        self._bag.add_topic(topic, msgtype, offered_qos=qos_for_metadata(offered))
        self._received.setdefault(topic, 0)
        self._subscriptions_by_topic[topic] = self.create_subscription(
            msg_class, topic, partial(self._on_message, topic), self._qos, raw=True)
        best_effort = [f'{p.node_namespace.rstrip("/")}/{p.node_name}' for p in publishers
                       if p.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT]
        self.get_logger().info(f'recording {topic} [{msgtype}]')
        if best_effort:
            self.get_logger().warning(f'{topic}: best-effort publishers {best_effort} do not match '
                                      "the recorder's reliable subscription")

    # -- messages -----------------------------------------------------------------------------
    def _on_message(self, topic: str, data: bytes) -> None:
        if self._bag.write(topic, self._clock.now().nanoseconds, data):
            self._received[topic] += 1

    def _take_pending(self) -> int:
        """Write the messages delivered to the subscriptions but not yet taken by the executor."""
        taken = 0
        for topic, sub in self._subscriptions_by_topic.items():
            try:
                with sub.handle:
                    while taken < 1_000_000:
                        got = sub.handle.take_message(sub.msg_type, sub.raw)
                        if got is None:
                            break
                        self._on_message(topic, got[0])
                        taken += 1
            except Exception:  # context already shut down: nothing more can be taken
                continue
        return taken

    @property
    def counts(self) -> dict[str, int]:
        """Messages written to the bag per topic (all of them once the bag is closed)."""
        return self._bag.counts

    @property
    def received(self) -> dict[str, int]:
        """Messages handed to the bag writer per topic (written, or queued to be)."""
        return dict(self._received)

    @property
    def subscribed_topics(self) -> dict[str, str]:
        """Topic -> type of the topics being recorded."""
        return self._bag.topics

    @property
    def bag_path(self):
        """Where the bag is (its final path once closed)."""
        return self._closed_path or self._bag.path

    def close_bag(self):
        """Stop recording, finish the bag and log what it holds. Returns its path (idempotent)."""
        if self._bag.closed:
            return self._closed_path
        if self._discovery_timer is not None:
            self._discovery_timer.cancel()
        late = self._take_pending()
        for sub in self._subscriptions_by_topic.values():
            self.destroy_subscription(sub)
        self._subscriptions_by_topic.clear()
        # After Ctrl-C rclpy has shut the context down: log without the (dead) rosout publisher.
        log = (self.get_logger() if self.context.ok()
               else rclpy.logging.get_logger(f'{self.get_name()}.close'))
        try:
            self._closed_path = self._bag.close()
        except Exception as exc:
            log.error(f'closing the bag failed: {exc}')
            raise
        counts = self._bag.counts
        total = sum(counts.values())
        lines = ''.join(f'\n  {topic}: {n}' for topic, n in counts.items())
        missing = ''.join(f'\n  {topic}: never appeared' for topic in self._waiting)
        missing += ''.join(f'\n  {topic}: not recorded ({why})'
                           for topic, why in self._failed.items())
        log.info(f'bag closed: {self._closed_path} ({total} messages'
                 f'{f", {late} taken at close" if late else ""}){lines}{missing}')
        return self._closed_path

    def destroy_node(self):
        try:
            self.close_bag()
        finally:
            super().destroy_node()


def main(args=None) -> int:
    return spin_node(BagRecorderNode, args=args)


if __name__ == '__main__':
    raise SystemExit(main())
