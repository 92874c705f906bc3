"""`exo replay BAG [--rate R] [--topics T ...]`: republish a recorded bag as if it were live.

Every selected message is published again as the serialized bytes that were recorded (no
deserialisation: a publisher per topic with the recorded type, `publish(bytes)`), at its
recorded log time relative to the first message, divided by --rate. Subscribers (the operator
console, Foxglove, any node) cannot tell the difference from the live system.

/clock: when the bag holds /clock and it is among the replayed topics, the recorded clock is
replayed like any topic (in simulation it is the sim time the recorded stamps refer to).
Otherwise a rosgraph_msgs/Clock is synthesised at --clock-hz (100 Hz; 0 turns it off) carrying
the bag's own time line (first log time + elapsed wall time x rate), as `ros2 bag play --clock`
does, so nodes with use_sim_time follow the replay.

QoS per topic: the recorded publishers' reliability and durability when they all agreed (so a
latched topic stays latched), otherwise reliable/volatile; history keep-last 1000.

--wait-for-subscribers S waits up to S seconds until every replayed topic has a subscriber
before the first message (useful in scripts and tests: a volatile topic drops what is
published before the subscriber is matched); --delay S simply waits S seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

from exo_planning.stamps import split_ns

REPLAY_DEPTH = 1000
#: How long the end of a replay waits for subscribers to acknowledge the last messages, s.
ACK_TIMEOUT_S = 3.0


class ReplayError(Exception):
    """The bag cannot be replayed as asked (no such topic, nothing to replay, bad option)."""


@dataclass
class ReplayStats:
    published: dict = field(default_factory=dict)
    clock_messages: int = 0
    skipped_topics: dict = field(default_factory=dict)
    wall_duration_s: float = 0.0
    bag_duration_s: float = 0.0


def _positive(text: str) -> float:
    value = float(text)
    if not (value > 0.0):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _non_negative(text: str) -> float:
    value = float(text)
    if not (value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="exo replay", description=__doc__.split("\n")[0])
    parser.add_argument("bag", help="bag folder or .mcap file")
    parser.add_argument("--rate", type=_positive, default=1.0, help="playback speed factor (2 = twice as fast)")
    parser.add_argument("--topics", nargs="+", help="replay only these topics (default: all)")
    parser.add_argument("--clock-hz", type=_non_negative, default=100.0, help="synthesised /clock rate, Hz (0: off)")
    parser.add_argument("--delay", type=_non_negative, default=0.0, help="wait this long before starting, s")
    parser.add_argument(
        "--wait-for-subscribers", type=_non_negative, default=0.0, help="wait up to S s for a subscriber on every topic"
    )
    return parser


def publisher_qos(profiles_yaml: str):
    """rosbag2's adapt_offer_to_recorded_offers: the recorded offer when all publishers agreed."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from exo_bringup.recorder import yaml_profiles

    profiles = yaml_profiles(profiles_yaml)
    reliability, durability = ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE
    if profiles:
        rel = {p.get("reliability") for p in profiles}
        dur = {p.get("durability") for p in profiles}
        if len(rel) == 1 and len(dur) == 1:
            if rel == {"best_effort"}:
                reliability = ReliabilityPolicy.BEST_EFFORT
            if dur == {"transient_local"}:
                durability = DurabilityPolicy.TRANSIENT_LOCAL
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=REPLAY_DEPTH, reliability=reliability, durability=durability
    )


def load(bag, topics=None):
    """(messages sorted by log time, {topic: summary}) of the selected topics of a bag."""
    from exo_bringup.bag import bag_summary, read_raw

    summary = bag_summary(bag)
    if topics:
        missing = sorted(set(topics) - set(summary))
        if missing:
            raise ReplayError(f"not in {bag}: {missing}; it holds {sorted(summary)}")
        summary = {t: summary[t] for t in topics}
    messages = sorted(read_raw(bag, topics=list(summary)), key=lambda m: m.log_time_ns)
    if not messages:
        raise ReplayError(f"nothing to replay in {bag} (topics {sorted(summary)})")
    return messages, summary


def replay(node, bag, *, rate: float = 1.0, topics=None, clock_hz: float = 100.0, delay: float = 0.0, wait=0.0):
    """Replay a bag through `node` (an rclpy Node); blocks until done; ReplayStats."""
    import rclpy
    from rosgraph_msgs.msg import Clock

    from exo_bringup.recorder import MessageDefinitionError, import_message_class

    if not (rate > 0.0):
        raise ReplayError(f"rate must be > 0, got {rate}")
    messages, summary = load(bag, topics)
    stats = ReplayStats()
    publishers = {}
    for topic, info in summary.items():
        try:
            cls = import_message_class(info["type"])
        except MessageDefinitionError as exc:
            stats.skipped_topics[topic] = str(exc)
            node.get_logger().warning(f"not replaying {topic}: {exc}")
            continue
        publishers[topic] = node.create_publisher(cls, topic, publisher_qos(info["offered_qos_profiles"]))
        stats.published[topic] = 0
    if not publishers:
        raise ReplayError("no replayable topic (no message type imports)")
    clock_pub = None
    if "/clock" not in publishers and clock_hz > 0.0:
        clock_pub = node.create_publisher(Clock, "/clock", 10)

    if wait > 0.0:
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and not all(p.get_subscription_count() > 0 for p in publishers.values()):
            rclpy.spin_once(node, timeout_sec=0.02)
        lonely = sorted(t for t, p in publishers.items() if p.get_subscription_count() == 0)
        if lonely:
            node.get_logger().warning(f"starting without subscribers on {lonely}")
    if delay > 0.0:
        time.sleep(delay)

    t0_bag = messages[0].log_time_ns
    stats.bag_duration_s = (messages[-1].log_time_ns - t0_bag) / 1e9
    clock_period = 1.0 / clock_hz if clock_pub is not None else None
    t0_wall = time.monotonic()
    next_clock = t0_wall

    def publish_clock(at_wall: float) -> None:
        ns = t0_bag + int(round((at_wall - t0_wall) * rate * 1e9))
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = split_ns(ns)
        clock_pub.publish(msg)
        stats.clock_messages += 1

    for message in messages:
        pub = publishers.get(message.topic)
        if pub is None:
            continue
        target = t0_wall + (message.log_time_ns - t0_bag) / 1e9 / rate
        while True:
            if not rclpy.ok():
                stats.wall_duration_s = time.monotonic() - t0_wall
                return stats
            now = time.monotonic()
            if clock_period is not None and next_clock <= target:
                if next_clock > now:
                    time.sleep(next_clock - now)
                publish_clock(next_clock)
                next_clock += clock_period
                continue
            if now < target:
                time.sleep(target - now)
            break
        pub.publish(message.data)
        stats.published[message.topic] += 1
    if clock_pub is not None:
        publish_clock(time.monotonic())
    stats.wall_duration_s = time.monotonic() - t0_wall
    # A reliable writer that is destroyed drops what its readers have not acknowledged yet:
    # wait (bounded) for the last samples to arrive before the caller tears the node down.
    from rclpy.duration import Duration

    for pub in publishers.values():
        pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S))
    return stats


def main(argv=None) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(remove_ros_args(["exo replay", *argv])[1:])
    rclpy.init(args=["exo replay", *argv])
    node = rclpy.create_node("replay")
    code = 0
    try:
        stats = replay(
            node,
            args.bag,
            rate=args.rate,
            topics=args.topics,
            clock_hz=args.clock_hz,
            delay=args.delay,
            wait=args.wait_for_subscribers,
        )
        total = sum(stats.published.values())
        print(
            f"replayed {total} messages on {len(stats.published)} topics "
            f"({stats.clock_messages} synthesised /clock) in {stats.wall_duration_s:.3f} s "
            f"(bag span {stats.bag_duration_s:.3f} s, rate {args.rate:g})",
            flush=True,
        )
        for topic, n in sorted(stats.published.items()):
            print(f"  {topic}: {n}", flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 130
    except Exception as exc:
        from exo_bringup.bag import BagError

        if not isinstance(exc, ReplayError | BagError):
            raise
        print(f"exo replay: {exc}", file=sys.stderr)
        code = 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
