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
  everything (used for a smooth stop on cancel);
- with no segment (at start-up or after a re-base) the reference holds a fixed pose.

Units: time s, positions rad, velocities rad/s, accelerations rad/s^2.
"""

from __future__ import annotations

import bisect

import numpy as np


class ReferenceQueue:
    """Segments (objects with start_time_s and sample(t) -> (q, dq, ddq)) by start time."""

    def __init__(self, hold_position):
        self._starts: list = []
        self._segments: list = []
        self._pending_now = None
        self.hold(hold_position)

    def hold(self, position) -> None:
        """Drop every segment and hold `position` (rad) with zero velocity."""
        self._starts.clear()
        self._segments.clear()
        self._pending_now = None
        q = np.array(position, dtype=float)
        self._hold = (q, np.zeros_like(q), np.zeros_like(q))

    def add(self, segment, start_now: bool = False) -> None:
        """Queue a segment at its start time, replacing those that start at or after it.

        start_now: the segment's times count from the next sample time (stamp 0).
        """
        if start_now:
            self._pending_now = segment
            return
        start = float(segment.start_time_s)
        index = bisect.bisect_left(self._starts, start)
        del self._starts[index:], self._segments[index:]
        self._starts.append(start)
        self._segments.append(segment)

    def __len__(self) -> int:
        return len(self._segments) + (self._pending_now is not None)

    def sample(self, t: float):
        """(q_d, dq_d, ddq_d) at time t (s)."""
        if self._pending_now is not None:
            segment = self._pending_now.shifted(float(t))
            self._pending_now = None
            self._starts[:] = [float(t)]
            self._segments[:] = [segment]
        index = bisect.bisect_right(self._starts, float(t)) - 1
        if index < 0:
            return self._hold
        if index > 0:  # segments that can never be active again are dropped
            del self._starts[:index], self._segments[:index]
        return self._segments[0].sample(float(t))
