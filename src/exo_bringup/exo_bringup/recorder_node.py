"""The `recorder` node: records topics into a rosbag2-compatible MCAP bag (see recorder.py).

Parameters (read once at start-up, hence read-only):
    output_dir (string)          bag folder; default rosbag2_YYYY_MM_DD-HH_MM_SS in the
                                 working directory (rosbag2's naming); must not hold files.
    topics (string[])            topics to record (default: exo_bringup.system.DEFAULT_TOPICS).
    all_topics (bool)            record every topic that appears instead (`ros2 bag record -a`).
    flush_period_s (double)      close the chunk and flush the file this often (0.5 s): about
                                 the most a SIGKILL can lose (`exo bag recover` keeps the rest).
    discovery_period_s (double)  how often the ROS graph is polled for new topics (0.5 s).
    subscription_depth (int)     history depth of each subscription (10000): how far the recorder
                                 may fall behind without losing a sample (20 s at 500 Hz).
    chunk_size (int)             bytes after which an MCAP chunk is closed (262144).
    compression (string)         chunk compression: lz4 | zstd | none (lz4).
    max_queued (int)             messages the writer thread may lag behind before it drops (100000).
    use_sim_time (bool)          the standard one: log times follow /clock, else they are the
                                 middleware's reception times (rosbag2_log_time_ns, as rosbag2 does).

Subscriptions are raw (the serialized CDR bytes go to the file untouched). Topics that appear
later are picked up by polling the graph; a topic is subscribed once it has a publisher and its
type resolves (Python message class importable and a .msg definition on AMENT_PREFIX_PATH);
other topics are reported once and retried on later polls. QoS follows rosbag2's rule: reliable
only when every publisher offers reliable, transient-local only when every publisher offers it
(so latched topics such as /rosout deliver their history); a subscription is re-created with the
weaker policy when a new publisher would be incompatible.

Stopping: SIGINT or SIGTERM ends the recording, not the node at once: the recorder first takes
what its subscriptions still hold (on a loaded machine it may be seconds behind the loop; the
subscription depth keeps those samples), at most DRAIN_LIMIT_S, then closes the bag.

Published: /diagnostics (diagnostic_msgs/DiagnosticArray, 1 Hz): messages written, dropped
(writer queue overflow + gaps in the publishers' sequence numbers), queued, per-topic counts.
"""

from __future__ import annotations

import sys
import time
from datetime import datetime

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from exo_bringup.recorder import (
    COMPRESSIONS,
    FLUSH_PERIOD_S,
    BagWriter,
    MessageDefinitionError,
    RecorderError,
    SequenceGapDetector,
    ThreadedBagWriter,
    import_message_class,
    message_definition,
    qos_profile_dict,
    rosbag2_log_time_ns,
    type_description_hash,
)
from exo_bringup.system import DEFAULT_TOPICS
from exo_planning.spinning import run_nodes

#: Messages that arrive before /clock (use_sim_time) wait, at most this many, for a valid time.
MAX_PRE_CLOCK = 10_000


#: History depth of each subscription, messages: 20 s of a 500 Hz topic. A reader that falls
#: further behind than its depth loses the oldest samples (the publishers' own histories only
#: cover repairs); the recorder, a Python process beside a loop that may fill the machine,
#: falls behind by seconds and catches up after the task (docs/interfaces.md, "QoS").
SUBSCRIPTION_DEPTH = 10000
#: After a signal: the longest the recorder keeps taking what its subscriptions hold, s (exo
#: run gives each process 10 s to stop); a wait of DRAIN_QUIET_S with nothing to take ends it.
DRAIN_LIMIT_S = 5.0
DRAIN_QUIET_S = 0.05


def _policy_name(policy) -> str:
    return policy.name.lower()


def _duration_ns(duration) -> int:
    ns = int(duration.nanoseconds)
    return max(0, ns)


def qos_to_dict(qos: QoSProfile) -> dict:
    """An rclpy QoSProfile (as offered by a publisher) in rosbag2's metadata form."""
    return qos_profile_dict(
        history=_policy_name(qos.history),
        depth=int(qos.depth),
        reliability=_policy_name(qos.reliability),
        durability=_policy_name(qos.durability),
        deadline_ns=_duration_ns(qos.deadline),
        lifespan_ns=_duration_ns(qos.lifespan),
        liveliness=_policy_name(qos.liveliness),
        liveliness_lease_duration_ns=_duration_ns(qos.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )


def subscription_qos(offered, depth: int) -> QoSProfile:
    """rosbag2's adaptation of the request to the offers (reliability and durability)."""
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _descriptor(description: str, kind: int) -> ParameterDescriptor:
    return ParameterDescriptor(description=description, type=kind, read_only=True)


class _Subscribed:
    """State of one recorded topic."""

    def __init__(self, channel_id: int, type_name: str, subscription, qos: QoSProfile):
        self.channel_id = channel_id
        self.type_name = type_name
        self.subscription = subscription
        self.qos = qos
        self.single_publisher = False


class Recorder(Node):
    """Records the configured topics into one rosbag2 MCAP bag until shut down."""

    def __init__(self, **kwargs):
        super().__init__("recorder", **kwargs)
        p = ParameterType
        self.declare_parameter(
            "output_dir", "", _descriptor("bag folder (created; must not hold files)", p.PARAMETER_STRING)
        )
        self.declare_parameter(
            "topics", list(DEFAULT_TOPICS), _descriptor("topics to record", p.PARAMETER_STRING_ARRAY)
        )
        self.declare_parameter("all_topics", False, _descriptor("record every topic", p.PARAMETER_BOOL))
        self.declare_parameter(
            "flush_period_s",
            FLUSH_PERIOD_S,
            _descriptor("flush period, s (about the most a SIGKILL loses)", p.PARAMETER_DOUBLE),
        )
        self.declare_parameter("discovery_period_s", 0.5, _descriptor("graph poll period, s", p.PARAMETER_DOUBLE))
        self.declare_parameter(
            "subscription_depth",
            SUBSCRIPTION_DEPTH,
            _descriptor("subscription history depth", p.PARAMETER_INTEGER),
        )
        self.declare_parameter("chunk_size", 256 * 1024, _descriptor("MCAP chunk size, bytes", p.PARAMETER_INTEGER))
        self.declare_parameter("compression", "lz4", _descriptor("lz4 | zstd | none", p.PARAMETER_STRING))
        self.declare_parameter("max_queued", 100_000, _descriptor("writer queue bound, messages", p.PARAMETER_INTEGER))

        get = self.get_parameter
        output_dir = get("output_dir").value or datetime.now().strftime("rosbag2_%Y_%m_%d-%H_%M_%S")
        self._all_topics = bool(get("all_topics").value)
        self._wanted = {self._resolve(t) for t in (get("topics").value or [])}
        flush_period = float(get("flush_period_s").value)
        discovery_period = float(get("discovery_period_s").value)
        self._depth = int(get("subscription_depth").value)
        compression = str(get("compression").value)
        chunk_size = int(get("chunk_size").value)
        max_queued = int(get("max_queued").value)
        # Every parameter is checked before the bag folder is created: a refused start leaves nothing.
        if not (flush_period > 0.0):
            raise RecorderError(f"flush_period_s must be positive, got {flush_period}")
        if chunk_size < 1 or max_queued < 1:
            raise RecorderError(f"chunk_size and max_queued must be >= 1, got {chunk_size} and {max_queued}")
        if not self._all_topics and not self._wanted:
            raise RecorderError("nothing to record: 'topics' is empty and 'all_topics' is false")
        if not (discovery_period > 0.0):
            raise RecorderError(f"discovery_period_s must be positive, got {discovery_period}")
        if self._depth < 1:
            raise RecorderError(f"subscription_depth must be >= 1, got {self._depth}")
        if compression not in COMPRESSIONS:
            raise RecorderError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")

        writer = BagWriter(output_dir, chunk_size=chunk_size, compression=compression)
        self._writer = ThreadedBagWriter(writer, flush_period_s=flush_period, max_queued=max_queued)
        self._writer.start()
        self.bag_dir = writer.bag_dir
        self._closed = False
        try:
            self._set_up(discovery_period)
        except BaseException:
            self._writer.close()
            self._closed = True
            raise
        what = "every topic" if self._all_topics else f"{len(self._wanted)} topics"
        self.get_logger().info(f"recording {what} to {writer.mcap_path}")
        self._discover()

    def _set_up(self, discovery_period: float) -> None:
        self.taken = 0  # messages taken from the subscriptions
        self._subscribed: dict[str, _Subscribed] = {}
        self._unresolvable: dict[str, str] = {}
        self._gaps = SequenceGapDetector()
        self._pre_clock: list = []
        self._reported_error = False
        self._diagnostics = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        # Steady clock: with use_sim_time the node clock stands still until /clock moves
        # (exo run keeps the simulator paused until the recorder has subscribed).
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._discovery_timer = self.create_timer(discovery_period, self._discover, clock=steady)
        self._diagnostics_timer = self.create_timer(1.0, self._publish_diagnostics, clock=steady)

    # -- discovery ---------------------------------------------------------------------------

    def _resolve(self, topic: str) -> str:
        topic = str(topic).strip()
        try:
            return self.resolve_topic_name(topic)
        except Exception:  # older rclpy: no resolver; names are taken as absolute
            return topic if topic.startswith("/") else "/" + topic

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if not self._all_topics and topic not in self._wanted:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # no one offers it yet: its QoS is unknown
            if topic in self._subscribed:
                self._update_subscription(topic, publishers)
            else:
                self._subscribe(topic, types, publishers)

    def _subscribe(self, topic: str, types, publishers) -> None:
        problems = []
        for type_name in types:
            try:
                msg_class = import_message_class(type_name)
                definition = message_definition(type_name)
            except (MessageDefinitionError, OSError, UnicodeDecodeError) as exc:
                problems.append(f"{type_name}: {exc}")
                continue
            mine = [e for e in publishers if e.topic_type == type_name]
            offered = [e.qos_profile for e in mine]
            type_hash = next((str(e.topic_type_hash) for e in mine if e.topic_type_hash), "")
            if not type_hash.startswith("RIHS01_"):
                type_hash = type_description_hash(type_name)
            channel_id = self._writer.add_topic(
                topic, type_name, definition, [qos_to_dict(q) for q in offered], type_hash
            )
            qos = subscription_qos(offered, self._depth)
            entry = _Subscribed(channel_id, type_name, None, qos)
            entry.subscription = self._create_raw_subscription(msg_class, topic, entry)
            entry.single_publisher = len(mine) == 1
            self._subscribed[topic] = entry
            if len(types) > 1:
                self.get_logger().warning(f"{topic} has several types {list(types)}; recording {type_name}")
            self.get_logger().info(
                f"recording {topic} ({type_name}, {_policy_name(qos.reliability)}, {_policy_name(qos.durability)})"
            )
            self._unresolvable.pop(topic, None)
            return
        reason = "; ".join(problems)
        if self._unresolvable.get(topic) != reason:
            self._unresolvable[topic] = reason
            self.get_logger().warning(f"not recording {topic}: its type does not resolve ({reason})")

    def _create_raw_subscription(self, msg_class, topic: str, entry: _Subscribed):
        clock = self.get_clock()
        use_sim_time = bool(self.get_parameter("use_sim_time").value)

        def clock_ns() -> int:
            return clock.now().nanoseconds

        enqueue = self._writer.enqueue
        observe = self._gaps.observe
        channel_id = entry.channel_id

        def on_message(data, info):
            self.taken += 1
            log_ns = rosbag2_log_time_ns(info.get("received_timestamp", 0), clock_ns, use_sim_time)
            seq = info.get("publication_sequence_number")
            gap = observe(channel_id, seq)
            if gap and entry.single_publisher:
                self._count_gap(topic, entry, gap)
            if log_ns <= 0:  # use_sim_time and no /clock yet
                if len(self._pre_clock) < MAX_PRE_CLOCK:
                    self._pre_clock.append((channel_id, data, info.get("source_timestamp"), seq))
                else:
                    self._writer.note_lost(channel_id, 1)
                return
            if self._pre_clock:
                self._release_pre_clock(log_ns)
            enqueue(channel_id, data, log_ns, info.get("source_timestamp"), seq or 0)

        return self.create_subscription(msg_class, topic, on_message, entry.qos, raw=True)

    def _release_pre_clock(self, log_ns: int) -> None:
        pending, self._pre_clock = self._pre_clock, []
        for channel_id, data, pub_ns, seq in pending:
            self._writer.enqueue(channel_id, data, log_ns, pub_ns, seq or 0)

    def _count_gap(self, topic: str, entry: _Subscribed, gap: int) -> None:
        # The publisher count can have changed since the last poll: check before counting.
        if self.count_publishers(topic) == 1:
            self._writer.note_lost(entry.channel_id, gap)
        else:
            entry.single_publisher = False

    def _update_subscription(self, topic: str, publishers) -> None:
        entry = self._subscribed[topic]
        mine = [e for e in publishers if e.topic_type == entry.type_name]
        offered = [e.qos_profile for e in mine]
        entry.single_publisher = len(mine) == 1
        if not offered:
            return
        self._writer.add_offered_qos(entry.channel_id, [qos_to_dict(q) for q in offered])
        wanted = subscription_qos(offered, self._depth)
        weaker = (
            entry.qos.reliability == ReliabilityPolicy.RELIABLE and wanted.reliability != ReliabilityPolicy.RELIABLE
        ) or (
            entry.qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
            and wanted.durability != DurabilityPolicy.TRANSIENT_LOCAL
        )
        if weaker:
            self.destroy_subscription(entry.subscription)
            entry.qos = wanted
            self._gaps.forget(entry.channel_id)
            entry.subscription = self._create_raw_subscription(import_message_class(entry.type_name), topic, entry)
            self.get_logger().warning(
                f"{topic}: a publisher offers weaker QoS; now subscribed "
                f"{_policy_name(wanted.reliability)}/{_policy_name(wanted.durability)}"
            )

    # -- diagnostics and shutdown --------------------------------------------------------------

    def _status(self) -> DiagnosticStatus:
        stats = self._writer.stats()
        error = self._writer.error
        if error is not None:
            level, message = DiagnosticStatus.ERROR, f"writer stopped: {error}"
            if not self._reported_error:
                self._reported_error = True
                self.get_logger().error(f"the bag writer stopped: {error!r}; further messages are dropped")
        elif stats.dropped:
            level, message = DiagnosticStatus.WARN, f"{stats.dropped} messages dropped"
        else:
            level, message = DiagnosticStatus.OK, f"recording {len(self._subscribed)} topics"
        values = [
            KeyValue(key="bag", value=str(self.bag_dir)),
            KeyValue(key="messages_written", value=str(stats.written)),
            KeyValue(key="messages_dropped", value=str(stats.dropped)),
            KeyValue(key="dropped_queue_overflow", value=str(stats.dropped_queue)),
            KeyValue(key="lost_upstream", value=str(stats.lost_upstream)),
            KeyValue(key="messages_queued", value=str(stats.queued)),
            KeyValue(key="topics", value=str(len(self._subscribed))),
        ]
        values += [KeyValue(key=f"written {t}", value=str(n)) for t, n in sorted(stats.per_topic_written.items())]
        values += [KeyValue(key=f"dropped {t}", value=str(n)) for t, n in sorted(stats.per_topic_dropped.items())]
        return DiagnosticStatus(level=level, name="recorder", message=message, hardware_id="", values=values)

    def _publish_diagnostics(self) -> None:
        msg = DiagnosticArray(status=[self._status()])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics.publish(msg)

    def drain(self, executor) -> int:
        """After a stop signal: take what the subscriptions still hold until a wait of
        DRAIN_QUIET_S finds nothing, at most DRAIN_LIMIT_S; returns how many were taken."""
        for timer in (self._discovery_timer, self._diagnostics_timer):
            timer.cancel()
        start = self.taken
        deadline = time.monotonic() + DRAIN_LIMIT_S
        while time.monotonic() < deadline:
            before, waited = self.taken, time.monotonic()
            executor.spin_once(timeout_sec=DRAIN_QUIET_S)
            if self.taken == before and time.monotonic() - waited >= DRAIN_QUIET_S:
                break
        drained = self.taken - start
        if drained:
            self.get_logger().info(f"took {drained} messages still held after the stop signal")
        return drained

    def close(self) -> dict:
        """Stop recording: write what is queued, finish the MCAP file and metadata.yaml."""
        if self._closed:
            return {}
        self._closed = True
        for timer in (self._discovery_timer, self._diagnostics_timer):
            timer.cancel()
        if self._pre_clock:  # the clock never started: keep them at the first valid time we have
            self._release_pre_clock(max(1, time.time_ns()))
        stats = self._writer.stats()
        metadata = self._writer.close(
            custom_data={
                "recorder": "exo_bringup",
                "messages_dropped": stats.dropped,
                "dropped_queue_overflow": stats.dropped_queue,
                "lost_upstream": stats.lost_upstream,
            }
        )
        stats = self._writer.stats()
        info = metadata["rosbag2_bagfile_information"]
        line = (
            f"closed {self.bag_dir}: {stats.written} messages written, {stats.dropped} dropped "
            f"({stats.dropped_queue} queue overflow, {stats.lost_upstream} lost upstream) on "
            f"{len(info['topics_with_message_count'])} topics, "
            f"{info['duration']['nanoseconds'] / 1e9:.3f} s"
        )
        if self.context.ok():
            self.get_logger().info(line)
        else:  # shut down by a signal: /rosout is gone, the console is not
            print(f"[INFO] [{time.time():.9f}] [{self.get_name()}]: {line}", flush=True)
        return metadata


def main(args=None) -> int:
    """Record until SIGINT or SIGTERM, take what the subscriptions still hold, then close the
    bag (summary, footer, metadata.yaml).

    A signal sets a flag (exo_planning.spinning.StopRequest), so the context stays valid for
    the drain; the bag is closed in every case. SIGKILL cannot be handled:
    `exo bag recover` rebuilds that bag from the chunks flushed every flush_period_s.
    """

    def close_bag(nodes) -> None:
        nodes[0].close()

    def drain(executor, nodes) -> None:
        nodes[0].drain(executor)

    return run_nodes(Recorder, args, program="recorder", refused=(RecorderError,), closing=close_bag, drain=drain)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["Recorder", "main", "qos_to_dict", "subscription_qos"]
