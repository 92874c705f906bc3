"""Trajectory admission: which reference segments the arm may be asked to follow (ROS-free).

A segment (a JointTrajectorySpline, as /exo/trajectory carries it) is admitted only if, over
its whole time span,

    lower_j <= q_j(t) <= upper_j,   |dq_j(t)| <= v_ref_j,   |ddq_j(t)| <= a_ref_j,

with the position limits and the reference velocity and acceleration limits of robot.yaml
(`limits.position_rad`, `limits.reference_velocity_rad_s`,
`limits.reference_acceleration_rad_s2`), and if its first point continues the reference in
force at its start: |q(t_start) - q_d(t_start)| <= `limits.reference_jump_rad` on every
joint (a single point far from the reference is a step, whatever its velocities say). The
quintic of every interval is sampled at SAMPLES_PER_INTERVAL + 1 evenly spaced times,
knots included.

Size is bounded before anything is parsed: a message over MAX_TRAJECTORY_BYTES serialized,
or with more than MAX_TRAJECTORY_POINTS points, is refused. The controller parses, builds
and checks a message on the thread that also runs its control cycle, and these bounds are
what bounds that work: rclpy's deserialization, the spline and the checks take about 0.2 ms
plus 15 us per point of three joints here. The controller handles a message after a cycle's
command, in the idle part of the period (exo_control.controller_node), so that no message
delays a cycle (docs/benchmarks.md, "Trajectory admission").
The task sequencer checks its segments with the same function before a task starts; the
joint controller checks every message it receives.
"""

from __future__ import annotations

import numpy as np

from .robot_model import RobotModel

#: Most points of one /exo/trajectory message. A task's phases are two-point quintics; a
#: longer motion is sent as several segments, which the controller queues. 16 points cost
#: 0.45 ms of the controller's CPU here when the call repeats, up to 1.5 ms for a single
#: message arriving cold; 64 cost 1.8 ms repeated (docs/benchmarks.md, "Trajectory admission").
MAX_TRAJECTORY_POINTS = 16
#: Largest serialized /exo/trajectory message, bytes: 16 points of three joints with
#: positions, velocities, accelerations and efforts take about 2.4 kB in CDR; the rest
#: leaves room for long joint names and a frame id.
MAX_TRAJECTORY_BYTES = 4096
#: Evaluation times per interval between two points, for the velocity and acceleration
#: bounds (the knots are evaluated too).
SAMPLES_PER_INTERVAL = 32


def size_refusal(serialized_bytes: int | None = None, points: int | None = None) -> str:
    """Why a message of this size is refused ('' when it is not)."""
    if serialized_bytes is not None and serialized_bytes > MAX_TRAJECTORY_BYTES:
        return (
            f"{serialized_bytes} bytes serialized > {MAX_TRAJECTORY_BYTES} "
            f"(at most {MAX_TRAJECTORY_POINTS} points per message: send a longer motion as several segments)"
        )
    if points is not None and points > MAX_TRAJECTORY_POINTS:
        return f"{points} points > {MAX_TRAJECTORY_POINTS} per message: send a longer motion as several segments"
    return ""


def sample_times(segment) -> np.ndarray:
    """Absolute times (s) at which a segment's bounds are checked: every knot and
    SAMPLES_PER_INTERVAL evenly spaced times in each interval."""
    knots = np.asarray(segment.times, dtype=float)
    if knots.size < 2:
        return knots.copy()
    fractions = np.arange(SAMPLES_PER_INTERVAL) / SAMPLES_PER_INTERVAL
    inner = knots[:-1, None] + np.diff(knots)[:, None] * fractions[None, :]
    return np.concatenate([inner.ravel(), knots[-1:]])


def segment_refusal(segment, model: RobotModel, joint_names, reference_at_start=None) -> str:
    """Why the arm cannot be asked to follow `segment` ('' when it can).

    model: the robot description (its limits). joint_names: the segment's joint order, for
    the message. reference_at_start: the reference position in force at the segment's start
    (rad, (J,)), or None when there is none yet (the controller before its first state).
    """
    times = sample_times(segment)
    q, dq, ddq = segment.sample(times)
    q, dq, ddq = (np.atleast_2d(x) for x in (q, dq, ddq))
    lower, upper = model.position_limits_rad[:, 0], model.position_limits_rad[:, 1]
    checks = (
        ("position", q, lambda x: (x < lower) | (x > upper), "rad", lambda j: f"[{lower[j]:.3f}, {upper[j]:.3f}]"),
        (
            "velocity",
            dq,
            lambda x: np.abs(x) > model.reference_velocity_limits_rad_s,
            "rad/s",
            lambda j: f"|dq| <= {model.reference_velocity_limits_rad_s[j]:.3f}",
        ),
        (
            "acceleration",
            ddq,
            lambda x: np.abs(x) > model.reference_acceleration_limits_rad_s2,
            "rad/s^2",
            lambda j: f"|ddq| <= {model.reference_acceleration_limits_rad_s2[j]:.3f}",
        ),
    )
    for what, values, outside, unit, allowed in checks:
        bad = outside(values)
        if np.any(bad):
            k, j = np.argwhere(bad)[0]
            return (
                f"{what} of {joint_names[j]} {values[k, j]:.3f} {unit} at t = {times[k] - times[0]:.3f} s "
                f"of the segment is outside the limit {allowed(j)} (robot.yaml)"
            )
    if reference_at_start is not None:
        jump = np.abs(q[0] - np.asarray(reference_at_start, dtype=float))
        j = int(np.argmax(jump))
        if jump[j] > model.reference_jump_rad:
            return (
                f"the segment starts {jump[j]:.3f} rad away from the reference on {joint_names[j]} "
                f"(at most {model.reference_jump_rad:.3f} rad, robot.yaml): a step the arm cannot follow"
            )
    return ""


__all__ = [
    "MAX_TRAJECTORY_BYTES",
    "MAX_TRAJECTORY_POINTS",
    "SAMPLES_PER_INTERVAL",
    "sample_times",
    "segment_refusal",
    "size_refusal",
]
