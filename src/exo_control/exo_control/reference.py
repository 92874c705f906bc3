"""The controller's reference: trajectory segments queued by start time (ROS-free).

The task sequencer sends each motion segment as a trajectory_msgs/JointTrajectory whose
header.stamp is the segment's start time (sim time in simulation) and sends it ahead of
that time, so the controller samples the same reference in every run whatever the message
latency. The controller samples the active segment itself at the stamp of each joint state.

Semantics (those of ros2_control's joint_trajectory_controller, reduced to what the ADL
tasks need):

- a segment becomes active at its start time and stays active until a later one starts;
  after its last point the last position is held (zero velocity);
- a new segment replaces every queued segment that starts at or after its own start time
  (so a corrected plan overrides the old one from its start on);
- a segment with stamp 0 ("now") starts at the time of the next sample and replaces
  everything (used for a smooth stop on cancel); segments added after it and before that
  sample are applied after it, in arrival order (so a later message is never undone by an
  earlier one);
- with no segment (at start-up or after a re-base) the reference holds a fixed pose;
- sample times are expected not to decrease: segments that can never be active again are
  dropped as time passes.

Bad input (a segment without start_time_s / sample, a non-finite start time, hold pose or
sample time) raises ReferenceQueueError and changes nothing.

Units: time s, positions rad, velocities rad/s, accelerations rad/s^2.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from exo_planning.robot_model import joint_order
from exo_planning.stamps import ns_to_seconds, seconds_to_ns, stamp_to_ns


class ReferenceQueueError(ValueError):
    """A segment, hold pose or sample time the queue cannot use; the queue is unchanged."""


def _finite_time(value, name: str) -> float:
    try:
        t = float(value)
    except (TypeError, ValueError):
        raise ReferenceQueueError(f"{name} must be a number (s), got {value!r}") from None
    if not math.isfinite(t):
        raise ReferenceQueueError(f"{name} must be finite, got {t}")
    return t


class ReferenceQueue:
    """Segments (objects with start_time_s, sample(t) -> (q, dq, ddq) and, for stamp-0
    segments, shifted(t0)) by start time."""

    def __init__(self, hold_position):
        self._starts: list = []
        self._segments: list = []
        self._pending: list = []  # [(segment, start_now)] waiting for a stamp-0 segment's sample
        self.hold(hold_position)

    def hold(self, position) -> None:
        """Drop every segment and hold `position` (rad) with zero velocity."""
        try:
            q = np.array(position, dtype=float)
        except (TypeError, ValueError):
            raise ReferenceQueueError(f"hold position must be numeric, got {position!r}") from None
        if q.ndim != 1 or q.size == 0 or not np.all(np.isfinite(q)):
            raise ReferenceQueueError(f"hold position must be a non-empty 1-D array of finite angles, got {position!r}")
        self._starts.clear()
        self._segments.clear()
        self._pending.clear()
        self._hold = q

    def add(self, segment, start_now: bool = False) -> None:
        """Queue a segment at its start time, replacing those that start at or after it.

        start_now: the segment's times count from the next sample time (stamp 0).
        """
        if not callable(getattr(segment, "sample", None)):
            raise ReferenceQueueError(f"a segment needs sample(t) -> (q, dq, ddq), got {type(segment).__name__}")
        if start_now:
            if not callable(getattr(segment, "shifted", None)):
                raise ReferenceQueueError("a stamp-0 segment needs shifted(start_time_s)")
            self._pending.append((segment, True))
            return
        start = _finite_time(getattr(segment, "start_time_s", None), "segment start_time_s")
        if self._pending:  # after a stamp-0 segment that is not applied yet: keep arrival order
            self._pending.append((segment, False))
            return
        self._insert(start, segment)

    def _insert(self, start: float, segment) -> None:
        index = bisect.bisect_left(self._starts, start)
        del self._starts[index:], self._segments[index:]
        self._starts.append(start)
        self._segments.append(segment)

    def __len__(self) -> int:
        return len(self._segments) + len(self._pending)

    def schedule(self):
        """(hold position (J,) rad, start times (tuple, s), segments (tuple)): what sample()
        chooses from (the hold before the first start, then the last segment started), or
        None while a stamp-0 segment, or one queued after it, waits for the next sample."""
        if self._pending:
            return None
        return self._hold.copy(), tuple(self._starts), tuple(self._segments)

    def position_at(self, t: float) -> np.ndarray | None:
        """The reference position (rad, (J,)) in force at time t (s) as queued now, changing
        nothing; None while a stamp-0 segment waits for the next sample (its place in time
        is not known yet)."""
        t = _finite_time(t, "time")
        if self._pending:
            return None
        index = bisect.bisect_right(self._starts, t) - 1
        if index < 0:
            return self._hold.copy()
        q, _, _ = self._segments[index].sample(t)
        return np.asarray(q, dtype=float)

    def sample(self, t: float):
        """(q_d, dq_d, ddq_d) at time t (s)."""
        t = _finite_time(t, "sample time")
        if self._pending:
            pending, self._pending = self._pending, []
            for segment, start_now in pending:
                if start_now:
                    self._starts[:] = [t]
                    self._segments[:] = [segment.shifted(t)]
                else:
                    self._insert(float(segment.start_time_s), segment)
        index = bisect.bisect_right(self._starts, t) - 1
        if index < 0:
            q = self._hold.copy()
            return q, np.zeros_like(q), np.zeros_like(q)
        if index > 0:  # segments that can never be active again are dropped
            del self._starts[:index], self._segments[:index]
        return self._segments[0].sample(t)


def segment_from_points(stamp_ns: int, times_from_start_ns, positions, velocities, accelerations):
    """The spline a trajectory_msgs/JointTrajectory describes (ROS-free).

    stamp_ns: header.stamp in ns (absolute time of time_from_start = 0); times_from_start_ns:
    (N,) ns; positions, velocities, accelerations: (N, 3) rad, rad/s, rad/s^2 in
    ACTUATED_JOINTS order. Both the controller node and the offline runner build their
    references with this function, from the same integer nanoseconds, so they sample the
    same numbers.
    """
    from exo_planning.trajectory import JointTrajectorySpline

    rel = np.asarray(times_from_start_ns, dtype=np.int64)
    return JointTrajectorySpline(
        ns_to_seconds(rel),
        positions,
        velocities,
        accelerations,
        start_time_s=ns_to_seconds(int(stamp_ns)),
    )


def spline_points_ns(spline):
    """(stamp_ns, times_from_start_ns, q, dq, ddq) of a spline as a JointTrajectory carries it:
    the stamp is the absolute time of the first point, times count from it."""
    first = spline.start_time
    stamp_ns = seconds_to_ns(first)
    rel = np.array([seconds_to_ns(t - first) for t in spline.times], dtype=np.int64)
    return stamp_ns, rel, spline.positions, spline.velocities, spline.accelerations


def segment_from_trajectory_msg(msg, joint_names):
    """(spline, start_now) from a trajectory_msgs/JointTrajectory (any object with its fields).

    Joints are reordered to ``joint_names``; missing velocities or accelerations are zero;
    start_now is True for stamp 0 ("start on receipt"). Raises ValueError with the reason
    for wrong joint names, an empty trajectory, wrong array lengths or a non-finite
    position. Times go through integer nanoseconds (segment_from_points), so every reader of
    the message (controller node, test stubs) rebuilds the spline bit for bit.
    """
    names = list(msg.joint_names)
    order = joint_order(names, joint_names, exact=True)
    if not msg.points:
        raise ValueError("no points")
    n = len(names)
    times_ns, q, dq, ddq = [], [], [], []
    zeros = [0.0] * n
    for i, point in enumerate(msg.points):
        if len(point.positions) != n:
            raise ValueError(f"point {i}: {len(point.positions)} positions for {n} joints")
        for field in ("velocities", "accelerations"):
            if len(getattr(point, field)) not in (0, n):
                raise ValueError(f"point {i}: {len(getattr(point, field))} {field} for {n} joints")
        times_ns.append(stamp_to_ns(point.time_from_start))
        q.append(point.positions)
        dq.append(point.velocities if len(point.velocities) else zeros)
        ddq.append(point.accelerations if len(point.accelerations) else zeros)
    # one array per field, columns put in joint_names order at once
    positions, dq, ddq = (np.array(rows, dtype=float)[:, order] for rows in (q, dq, ddq))
    if not np.all(np.isfinite(positions)):
        raise ValueError("a point has a non-finite position")
    stamp_ns = stamp_to_ns(msg.header.stamp)
    return segment_from_points(stamp_ns, times_ns, positions, dq, ddq), stamp_ns == 0
