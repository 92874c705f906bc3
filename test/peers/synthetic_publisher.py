"""Peer process for the recording tests: publishes the control topics with known analytic values.

Cycle k (k = 0, 1, ...) at RATE Hz carries sim time t_k = T0 + k / RATE (T0 = 1000 s), written
in every header stamp and in /clock. With s = k / RATE and joint j = 0, 1, 2:

    reference_position_j = 0.3 (j + 1) sin(2 pi 0.5 s) + 0.1 j          rad
    error_j              = 0.01 (j + 1) sin(2 pi 2 s) + 0.002 (j + 1)   rad
    position_j           = reference_position_j - error_j               rad
    effort_j             = 2 (j + 1) sin(2 pi 1 s) + 0.2 sin(2 pi 40 s + j)   N m

/joint_states carries position, velocity = k + 0.5 j (a counter, to spot a lost or reordered
message) and effort; /exo/joint_commands the effort. /exo/task/status is published every 10th
cycle and at every phase change: phases "initial_hold" [0, 0.25 D), "reach" [0.25 D, 0.75 D),
"hold" [0.75 D, D) of the run duration D, then one "succeeded" status. A log line is written
before anything is published (it reaches the recorder only through /rosout's transient-local
history when the recorder matches later).

Options: --rate HZ --duration S --wait S (wait up to S s until every publisher has a
subscriber, i.e. the recorder) --out FILE (JSON: counts per topic and T0, written at the end).
"""

import argparse
import json
import math
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from exo_msgs.msg import ControllerState, JointCommand, TaskStatus

JOINTS = ["shoulder_abduction", "shoulder_flexion", "elbow_flexion"]
T0 = 1000.0


def values(k: int, rate: float):
    s = k / rate
    ref = [0.3 * (j + 1) * math.sin(2 * math.pi * 0.5 * s) + 0.1 * j for j in range(3)]
    err = [0.01 * (j + 1) * math.sin(2 * math.pi * 2.0 * s) + 0.002 * (j + 1) for j in range(3)]
    pos = [r - e for r, e in zip(ref, err, strict=True)]
    eff = [
        2.0 * (j + 1) * math.sin(2 * math.pi * 1.0 * s) + 0.2 * math.sin(2 * math.pi * 40.0 * s + j) for j in range(3)
    ]
    return ref, err, pos, eff


def phase_of(s: float, duration: float):
    if s < 0.25 * duration:
        return 0, "initial_hold"
    if s < 0.75 * duration:
        return 1, "reach"
    return 2, "hold"


class SyntheticPublisher(Node):
    def __init__(self):
        super().__init__("synthetic_publisher")
        qos = QoSProfile(depth=1000)
        self.pubs = {
            "/joint_states": self.create_publisher(JointState, "/joint_states", qos),
            "/exo/joint_commands": self.create_publisher(JointCommand, "/exo/joint_commands", qos),
            "/exo/controller_state": self.create_publisher(ControllerState, "/exo/controller_state", qos),
            "/exo/task/status": self.create_publisher(TaskStatus, "/exo/task/status", qos),
            "/clock": self.create_publisher(Clock, "/clock", qos),
        }
        self.counts = dict.fromkeys(self.pubs, 0)

    def publish(self, topic, msg):
        self.pubs[topic].publish(msg)
        self.counts[topic] += 1

    def cycle(self, k: int, rate: float, duration: float, last_phase):
        t = T0 + k / rate
        sec = int(math.floor(t))
        nanosec = int(round((t - sec) * 1e9))
        if nanosec >= 1_000_000_000:
            sec, nanosec = sec + 1, nanosec - 1_000_000_000
        ref, err, pos, eff = values(k, rate)
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = sec, nanosec
        self.publish("/clock", clock)
        js = JointState(name=JOINTS, position=pos, velocity=[k + 0.5 * j for j in range(3)], effort=eff)
        js.header.stamp.sec, js.header.stamp.nanosec = sec, nanosec
        self.publish("/joint_states", js)
        state = ControllerState(
            joint_names=JOINTS,
            reference_position=ref,
            reference_velocity=[0.0, 0.0, 0.0],
            position=pos,
            velocity=[0.0, 0.0, 0.0],
            error=err,
            error_rate=[0.0, 0.0, 0.0],
            sliding_surface=[0.0, 0.0, 0.0],
            equivalent_control=eff,
            switching_control=[0.0, 0.0, 0.0],
            gravity_torque=[0.0, 0.0, 0.0],
            effort=eff,
            controller="fsmc",
            gravity="partial",
            safety_state="ok",
        )
        state.header.stamp = js.header.stamp
        self.publish("/exo/controller_state", state)
        cmd = JointCommand(name=JOINTS, effort=eff)
        cmd.header.stamp = js.header.stamp
        self.publish("/exo/joint_commands", cmd)
        index, phase = phase_of(k / rate, duration)
        if k % 10 == 0 or index != last_phase:
            status = TaskStatus(
                task="synthetic",
                phase=phase,
                phase_index=index,
                progress=float(k / rate / duration),
                elapsed=k / rate,
                duration=duration,
                state="running",
            )
            status.header.stamp = js.header.stamp
            self.publish("/exo/task/status", status)
        return index

    def finish(self, k: int, rate: float, duration: float):
        t = T0 + k / rate
        status = TaskStatus(task="synthetic", phase="done", phase_index=3, progress=1.0, state="succeeded")
        status.elapsed, status.duration = k / rate, duration
        status.header.stamp.sec = int(t)
        status.header.stamp.nanosec = int(round((t - int(t)) * 1e9))
        self.publish("/exo/task/status", status)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--rate", type=float, default=300.0)
    parser.add_argument("--duration", type=float, default=2.0)
    parser.add_argument("--wait", type=float, default=30.0)
    parser.add_argument("--out", default="")
    args = parser.parse_args(remove_ros_args(sys.argv)[1:])
    rclpy.init()
    node = SyntheticPublisher()
    node.get_logger().info("synthetic publisher started")
    try:
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline and not all(p.get_subscription_count() > 0 for p in node.pubs.values()):
            rclpy.spin_once(node, timeout_sec=0.05)
        print("subscribers:", {t: p.get_subscription_count() for t, p in node.pubs.items()}, flush=True)
        time.sleep(0.3)  # let the reliable matches settle on both sides
        n = int(round(args.rate * args.duration))
        start = time.monotonic()
        last_phase = None
        for k in range(n):
            last_phase = node.cycle(k, args.rate, args.duration, last_phase)
            delay = start + (k + 1) / args.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        node.finish(n, args.rate, args.duration)
        print(f"published {n} cycles in {time.monotonic() - start:.3f} s: {node.counts}", flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump({"counts": node.counts, "t0": T0, "rate": args.rate, "duration": args.duration}, f)
        time.sleep(1.0)  # reliable delivery of the last samples before the writers go away
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
