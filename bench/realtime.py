"""Realtime mode at 500 Hz and 1 kHz with the controller: late steps and cycle-time jitter.

For each control period (0.002 s, 0.001 s): sim_node (mode realtime) + joint_controller as
separate processes for --duration s of wall time. late share = delta late_commands / delta
steps between the first and last /diagnostics of exo_sim. Jitter: a subscriber in this
process measures the receive-time intervals between consecutive /joint_states (p50, p99,
max), and the count of sim steps per received state (states the subscriber missed).
Targets: 1 kHz <= 1 % late, 500 Hz <= 0.1 % late.
Usage: python bench/realtime.py [--duration 60] [--periods 0.002 0.001]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import percentiles_us, spawn, stop, write_result  # noqa: E402
from lockstep import collect_diagnostics, controller_command, sim_command  # noqa: E402

TARGET_LATE_SHARE = {0.002: 0.001, 0.001: 0.01}


def run_realtime(period_s: float, duration_s: float) -> dict:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    logs = Path(tempfile.mkdtemp(prefix=f"bench-realtime-{int(round(1 / period_s))}hz-"))
    received = []

    def subscribe(node):
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(JointState, "/joint_states", lambda m: received.append(time.monotonic()), qos)

    procs = [spawn(sim_command("realtime", period_s), logs / "sim.log"), spawn(controller_command(), logs / "ctrl.log")]
    try:
        diags = collect_diagnostics(duration_s, on_node=subscribe)
    finally:
        stop(procs)
    if len(diags) < 2:
        raise RuntimeError(f"fewer than 2 diagnostics with steps > 0 (logs in {logs})")
    (t0, first), (t1, last) = diags[0], diags[-1]
    steps = int(last["steps"]) - int(first["steps"])
    late = int(last["late_commands"]) - int(first["late_commands"])
    overruns = int(last["overruns"]) - int(first["overruns"])
    window = [t for t in received if t0 <= t <= t1]
    intervals = [b - a for a, b in zip(window, window[1:], strict=False)]
    share = late / steps if steps else None
    target = TARGET_LATE_SHARE.get(period_s)
    return {
        "control_period_s": period_s,
        "rate_hz": round(1 / period_s),
        "logs": str(logs),
        "wall_s": round(float(last["wall_time_s"]) - float(first["wall_time_s"]), 3),
        "steps": steps,
        "late_commands": late,
        "late_share": round(share, 5) if share is not None else None,
        "overruns": overruns,
        "real_time_factor": float(last["real_time_factor"]),
        "states_received": len(window),
        "receive_interval": percentiles_us(intervals),
        "target_late_share": target,
        "target_met": share is not None and target is not None and share <= target,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="s of wall time per rate")
    p.add_argument("--periods", type=float, nargs="+", default=[0.002, 0.001], help="control periods, s")
    args = p.parse_args(argv)
    write_result(
        "realtime", {"duration_s": args.duration, "runs": [run_realtime(T, args.duration) for T in args.periods]}
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
