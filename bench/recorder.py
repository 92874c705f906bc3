"""Recorder throughput: the highest message rate it records with zero drops, and bytes per second.

For each target rate, a fresh recorder process (the installed exo_bringup recorder, default
settings: lz4 chunks, subscription depth 1000) records one topic, /bench/controller_state,
while this process publishes exo_msgs/ControllerState (the largest per-cycle message of the
system, 3 joints, every field random so that lz4 cannot shrink it more than live data) at that rate for --duration s, reliable, depth 1000
(as the controller node publishes it). The recorder is then stopped with SIGINT (it closes
the bag) and the MCAP file is read back with the independent `mcap` reader: recorded = the
messages in the file, dropped = published - recorded. Bytes per second = the file's size over
the publishing time.

The full system at T_s = 2 ms records about 4 messages per control cycle (/joint_states,
/clock, /exo/joint_commands, /exo/controller_state), i.e. 2,000 messages/s at 500 Hz: the
target is zero drops at least at that rate.
Usage: python bench/recorder.py [--duration 8] [--rates 500 1000 2000 4000 6000 8000 12000]
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import RECORDER, spawn, stop, write_result  # noqa: E402

TOPIC = "/bench/controller_state"
#: Messages per second the full system records at T_s = 2 ms (4 per cycle).
FULL_CONTROL_RATE_MSGS = 2000


def _messages(n: int = 1024, seed: int = 0) -> list:
    """n ControllerStates with every field random (as incompressible as live data gets; n
    messages span more than lz4's 64 kB window, so the cycle does not compress either)."""
    import numpy as np

    from exo_control.controller import CONTROLLER_STATE_FIELDS
    from exo_msgs.msg import ControllerState
    from exo_planning.robot_model import ACTUATED_JOINTS

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        msg = ControllerState(
            joint_names=list(ACTUATED_JOINTS), controller="fsmc", gravity="partial", safety_state="ok"
        )
        for name in CONTROLLER_STATE_FIELDS:
            setattr(msg, name, rng.normal(size=3).tolist())
        out.append(msg)
    return out


def _recorder_summary(log: Path) -> dict:
    """The recorder's own count from its last log line: written, dropped (sequence gaps + queue)."""
    found = re.findall(r"(\d+) messages written, (\d+) dropped", log.read_text(errors="replace"))
    return {"written": int(found[-1][0]), "dropped": int(found[-1][1])} if found else {}


def _count_messages(bag_dir: Path) -> tuple[int, int]:
    """(messages on TOPIC, total file bytes) of the MCAP bag in bag_dir, read with `mcap`."""
    from mcap.reader import make_reader

    files = sorted(bag_dir.glob("*.mcap"))
    if not files:
        raise RuntimeError(f"no .mcap file in {bag_dir}")
    count = 0
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, _message in reader.iter_messages(topics=[TOPIC]):
                count += 1 if channel.topic == TOPIC else 0
    return count, sum(p.stat().st_size for p in files)


def run_rate(node, rate_hz: float, duration_s: float, logs: Path) -> dict:
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from exo_msgs.msg import ControllerState

    bag_dir = logs / f"bag_{int(rate_hz)}"
    log = logs / f"recorder_{int(rate_hz)}.log"
    recorder = spawn([RECORDER, "--ros-args", "-p", f"output_dir:={bag_dir}", "-p", f"topics:=['{TOPIC}']"], log)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(ControllerState, TOPIC, qos)
    pool = _messages()
    try:
        deadline = time.monotonic() + 60.0
        while pub.get_subscription_count() == 0:
            rclpy.spin_once(node, timeout_sec=0.05)
            if recorder.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the recorder did not subscribe to {TOPIC} (log in {logs})")
        time.sleep(0.5)  # let the reliable match settle on both sides
        period = 1.0 / rate_hz
        published = 0
        start = time.perf_counter()
        end = start + duration_s
        due = start
        while True:
            now = time.perf_counter()
            if now >= end:
                break
            if now < due:
                if due - now > 0.0005:
                    time.sleep(due - now - 0.0003)
                continue
            msg = pool[published % len(pool)]
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
            pub.publish(msg)
            published += 1
            due += period
            if now - due > 0.1:  # more than 100 ms behind: the publisher cannot keep the rate
                due = now
        wall = time.perf_counter() - start
        time.sleep(1.5)  # the recorder's queue drains and the chunk is flushed
    finally:
        stop([recorder], timeout_s=15.0)
        node.destroy_publisher(pub)
    recorded, size = _count_messages(bag_dir)
    return {
        "target_hz": rate_hz,
        "achieved_hz": round(published / wall, 1),
        "published": published,
        "recorded": recorded,
        "dropped": published - recorded,
        "file_bytes": size,
        "bytes_per_s": round(size / wall),
        "bytes_per_message": round(size / max(recorded, 1), 1),
        "recorder_says": _recorder_summary(log),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=8.0, help="s of publishing per rate")
    p.add_argument(
        "--rates", type=float, nargs="+", default=[500, 1000, 2000, 4000, 6000, 8000, 12000], help="messages/s"
    )
    args = p.parse_args(argv)

    import rclpy

    logs = Path(tempfile.mkdtemp(prefix="bench-recorder-"))
    rclpy.init()
    node = rclpy.create_node("bench_recorder_publisher")
    rows = []
    try:
        for rate in sorted(args.rates):
            row = run_rate(node, rate, args.duration, logs)
            rows.append(row)
            print(f"# {row}", file=sys.stderr, flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    clean = [r for r in rows if r["dropped"] == 0]
    highest = 0.0
    for r in rows:  # the highest rate below which every rate recorded everything
        if r["dropped"] != 0:
            break
        highest = r["achieved_hz"]
    write_result(
        "recorder",
        {
            "topic": TOPIC,
            "duration_s": args.duration,
            "logs": str(logs),
            "rates": rows,
            "highest_zero_drop_hz": highest,
            "zero_drop_rates": len(clean),
            "full_control_rate_msgs": FULL_CONTROL_RATE_MSGS,
            "target_met": highest >= FULL_CONTROL_RATE_MSGS,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
