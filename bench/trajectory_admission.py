"""CPU time of one /exo/trajectory message in the joint controller (ms), by points per message.

What the controller does with each message in the callback that also serves its control
cycle (exo_control.controller_node.admit_trajectory): the size checks, rclpy's
deserialization, the spline and the admission against robot.yaml's limits. The messages are
admissible rest-to-rest motions through the middle of the range (the costliest path: every
check runs to its end), serialized as the task sequencer serializes them; the largest count
is exo_planning.admission.MAX_TRAJECTORY_POINTS, the bound that keeps a message under 1 ms.
Also the refusal of an oversized message (the size check alone).
Usage: python bench/trajectory_admission.py [--points 2 8 16] [--calls 300]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import write_result  # noqa: E402


def serialized_motion(points: int, model) -> bytes:
    """A JointTrajectory of `points` points, 0.5 s apart, at rest, near the middle of the range."""
    from rclpy.serialization import serialize_message
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from exo_planning.robot_model import ACTUATED_JOINTS

    middle = model.position_limits_rad.mean(axis=1)
    msg = JointTrajectory(joint_names=list(ACTUATED_JOINTS))
    for k in range(points):
        point = JointTrajectoryPoint(
            positions=(middle + 0.002 * (k % 2)).tolist(), velocities=[0.0] * 3, accelerations=[0.0] * 3
        )
        point.time_from_start.sec, point.time_from_start.nanosec = divmod(k * 500_000_000, 1_000_000_000)
        msg.points.append(point)
    return serialize_message(msg)


def cpu_ms(call, calls: int) -> dict:
    """Median and max of `calls` calls' thread CPU time, ms."""
    samples = []
    for _ in range(calls):
        started = time.thread_time()
        call()
        samples.append((time.thread_time() - started) * 1e3)
    return {"median_ms": round(statistics.median(samples), 3), "max_ms": round(max(samples), 3)}


def main(argv=None) -> int:
    from exo_control.controller_node import admit_trajectory
    from exo_planning.admission import MAX_TRAJECTORY_POINTS
    from exo_planning.robot_model import load_robot_model
    from exo_planning.trajectory import warm

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, nargs="+", default=[2, 8, MAX_TRAJECTORY_POINTS])
    p.add_argument("--calls", type=int, default=300)
    args = p.parse_args(argv)
    warm()
    model = load_robot_model()
    reference = model.position_limits_rad.mean(axis=1)
    result = {"max_points": MAX_TRAJECTORY_POINTS, "points": {}}
    for n in args.points:
        data = serialized_motion(n, model)
        call = lambda data=data: admit_trajectory(data, model, lambda *_: reference)  # noqa: E731
        call()  # the first call pays type support and first paths; the node warms them at start
        result["points"][str(n)] = {"bytes": len(data), **cpu_ms(call, args.calls)}
    oversized = serialized_motion(10_000, model)

    def refuse():
        try:
            admit_trajectory(oversized, model, None)
        except ValueError:
            pass

    result["refused_10000_points"] = {"bytes": len(oversized), **cpu_ms(refuse, args.calls)}
    write_result("trajectory_admission", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
