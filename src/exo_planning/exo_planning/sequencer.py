"""Task sequencing logic, ROS-free: what the sequencer sends when, and the task's score.

A `TaskRun` is one execution of a loaded Task that started at absolute time t0 (the moment
the goal was accepted, in the clock the system runs on: sim time in simulation). The node
calls `due(now)` from a timer and sends what it returns:

- every motion segment as one JointTrajectory stamped with its absolute start time
  t0 + phase.start_s, sent `lookahead_s` before that time, so that it has arrived when it
  starts however late the message is (the controller samples it by stamp, and a lockstep
  run is reproducible bit for bit);
- every glove event at its phase time, stamped with that time (the device times the
  glove from the stamp).

If the arm is not at the task's initial pose when the task starts, an approach segment
(minimum-jerk from the measured pose to the initial pose over the first hold, at most
`approach_s`) is sent first, so the first reference never jumps.

`stop_segment` gives the smooth stop of a cancel: from the reference's current position,
velocity and acceleration to rest in `stop_s`, ending where a constant deceleration would.

Units: s, rad, rad/s, rad/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .tasks import Task
from .trajectory import JointTrajectorySpline, min_jerk_segment

#: Below this distance (rad, max over joints) the arm counts as at the initial pose.
APPROACH_TOLERANCE_RAD = 1e-3


@dataclass
class Outgoing:
    """A message to send: kind 'trajectory' (spline) or 'glove' (command), stamp (s)."""

    kind: str
    stamp_s: float
    phase: str
    trajectory: JointTrajectorySpline | None = None
    glove: str | None = None


@dataclass
class TaskRun:
    task: Task
    t0: float
    lookahead_s: float = 0.5
    measured_start: np.ndarray | None = None
    approach_s: float = 5.0
    _queue: list = field(default_factory=list, init=False)
    _sq_error: np.ndarray = field(default=None, init=False)
    _samples: int = field(default=0, init=False)
    _max_error: np.ndarray = field(default=None, init=False)

    def __post_init__(self):
        n = self.task.initial_pose.size
        self._sq_error = np.zeros(n)
        self._max_error = np.zeros(n)
        queue = []
        start = self.task.initial_pose
        if self.measured_start is not None:
            measured = np.asarray(self.measured_start, dtype=float)
            if np.max(np.abs(measured - start)) > APPROACH_TOLERANCE_RAD:
                first = self.task.phases[0]
                duration = min(self.approach_s, first.duration_s) if first.kind == "hold" else self.approach_s
                queue.append(
                    Outgoing("trajectory", self.t0, "approach", min_jerk_segment(measured, start, self.t0, duration))
                )
        for phase, spline in self.task.segments(start_time_s=self.t0):
            queue.append(Outgoing("trajectory", self.t0 + phase.start_s, phase.name, trajectory=spline))
        for event in self.task.glove_events:
            queue.append(Outgoing("glove", self.t0 + event.time_s, event.phase, glove=event.command))
        # Send order: by the time each is due (trajectories early by the lookahead).
        queue.sort(key=lambda o: (self._send_time(o), o.kind))
        self._queue = queue

    def _send_time(self, item: Outgoing) -> float:
        return item.stamp_s - (self.lookahead_s if item.kind == "trajectory" else 0.0)

    @property
    def end_time(self) -> float:
        """Absolute time at which the task ends, s."""
        return self.t0 + self.task.duration_s

    def due(self, now: float) -> list:
        """Messages whose send time has come (each returned once), in send order."""
        out = []
        while self._queue and self._send_time(self._queue[0]) <= now:
            out.append(self._queue.pop(0))
        return out

    @property
    def pending(self) -> int:
        return len(self._queue)

    def elapsed(self, now: float) -> float:
        return max(0.0, now - self.t0)

    def finished(self, now: float) -> bool:
        return now >= self.end_time and not self._queue

    def phase(self, now: float):
        """(phase name, phase index) at absolute time now."""
        phase = self.task.phase_at(self.elapsed(now))
        return phase.name, self.task.phases.index(phase)

    def progress(self, now: float) -> float:
        return self.task.progress(self.elapsed(now))

    def add_error_sample(self, stamp_s: float, error) -> None:
        """Accumulate one controller-state tracking error (rad) taken inside the task."""
        if self.t0 <= stamp_s <= self.end_time:
            e = np.asarray(error, dtype=float)
            if e.shape == self._sq_error.shape and np.all(np.isfinite(e)):
                self._sq_error += e * e
                self._max_error = np.maximum(self._max_error, np.abs(e))
                self._samples += 1

    @property
    def samples(self) -> int:
        return self._samples

    def rmse(self) -> np.ndarray:
        """Root mean square tracking error per joint over the samples so far, rad."""
        if self._samples == 0:
            return np.full(self._sq_error.shape, np.nan)
        return np.sqrt(self._sq_error / self._samples)

    def cancel(self) -> None:
        """Forget everything not yet sent."""
        self._queue.clear()


def stop_segment(q, dq, ddq, stop_s: float = 0.5) -> JointTrajectorySpline:
    """A smooth stop (stamp 0 = start now): from (q, dq, ddq) to rest in stop_s seconds.

    The end position is q + dq * stop_s / 2 (where a constant deceleration would stop), so
    the quintic between the two states does not overshoot for moderate accelerations.
    """
    q = np.asarray(q, dtype=float)
    dq = np.asarray(dq, dtype=float)
    ddq = np.asarray(ddq, dtype=float)
    end = q + dq * stop_s / 2.0
    return JointTrajectorySpline(
        [0.0, stop_s], [q, end], velocities=[dq, np.zeros_like(dq)], accelerations=[ddq, np.zeros_like(ddq)]
    )
