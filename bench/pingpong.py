"""Raw ping-pong between two rclpy processes: the cost of one DDS round trip.

sensor_msgs/JointState, depth 1, reliable. The pong is a child process (this script with
--pong) that echoes every /bench/ping on /bench/pong; the ping side sends the next message
as soon as the echo of the previous one arrives, for --duration s.
Usage: python bench/pingpong.py [--duration 10]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import percentiles_us, spawn, stop, write_result  # noqa: E402

QOS_DEPTH = 1


def _qos():
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=QOS_DEPTH, reliability=ReliabilityPolicy.RELIABLE)


def pong() -> None:
    import rclpy
    from sensor_msgs.msg import JointState

    rclpy.init()
    node = rclpy.create_node("bench_pong")
    pub = node.create_publisher(JointState, "/bench/pong", _qos())
    node.create_subscription(JointState, "/bench/ping", pub.publish, _qos())
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, Exception):
        pass


def run_pingpong(duration_s: float = 10.0) -> dict:
    """Round trips/s and p50/p99/max round-trip latency over duration_s (after discovery)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    child = spawn([sys.executable, os.path.abspath(__file__), "--pong"])
    own_context = not rclpy.ok()
    if own_context:
        rclpy.init()
    node = rclpy.create_node("bench_ping")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        pub = node.create_publisher(JointState, "/bench/ping", _qos())
        msg = JointState(name=["a", "b", "c"], position=[0.0, 0.0, 0.0])
        state = {"sent": 0.0, "seq": 0, "got": -1}
        rtts = []

        def on_pong(m):
            state["got"] = int(m.position[0])

        node.create_subscription(JointState, "/bench/pong", on_pong, _qos())
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() == 0 or node.count_publishers("/bench/pong") == 0:
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError("pong process not discovered within 30 s")
        # Warm-up: until the first echo comes back (the pong's publisher may still be matching).
        while state["got"] < 0:
            msg.position[0] = 0.0
            pub.publish(msg)
            executor.spin_once(timeout_sec=0.1)
            if time.monotonic() > deadline:
                raise RuntimeError("no echo within 30 s")
        start = time.monotonic()
        end = start + duration_s
        seq = 1
        lost = 0
        while True:
            now = time.monotonic()
            if now >= end:
                break
            msg.position[0] = float(seq)
            sent = time.perf_counter()
            pub.publish(msg)
            wait_until = now + 1.0
            while state["got"] != seq and time.monotonic() < wait_until:
                executor.spin_once(timeout_sec=0.01)
            if state["got"] == seq:
                rtts.append(time.perf_counter() - sent)
            else:
                lost += 1
            seq += 1
        wall = time.monotonic() - start
    finally:
        executor.shutdown()
        node.destroy_node()
        if own_context:
            rclpy.try_shutdown()
        stop([child])
    return {
        "duration_s": round(wall, 3),
        "round_trips": len(rtts),
        "lost": lost,
        "round_trips_per_s": round(len(rtts) / wall, 1),
        "rtt": percentiles_us(rtts),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=10.0, help="s of ping-pong")
    p.add_argument("--pong", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.pong:
        pong()
        return 0
    write_result("pingpong", {"qos": {"depth": QOS_DEPTH, "reliability": "reliable"}, **run_pingpong(args.duration)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
