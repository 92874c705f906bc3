"""Task sequencing logic, ROS-free: what the sequencer sends when, the smooth stop, the score.

A `TaskRun` is one execution of a loaded Task that started at absolute time t0 (the moment
the goal was accepted, in the clock the system runs on: sim time in simulation). The node
calls `due(now)` from a timer and sends what it returns:

- every motion segment as one JointTrajectory stamped with its absolute start time
  t0 + phase.start_s, sent `lookahead_s` before that time, so that it has arrived when it
  starts however late the message is (the controller samples it by stamp, and a lockstep
  run is reproducible bit for bit);
- every glove event stamped with its phase time and sent `lookahead_s` ahead as well: the
  simulator (and the serial bridge) switch the glove at the stamp, so a lockstep run
  switches it at the same control step every time, whatever the message latency.

Approach. If the arm (the controller's reference) is not at the task's initial pose when
the task starts, an approach segment (minimum-jerk from that pose to the initial pose) is
sent first, stamped t0, lasting the first hold phase (at most `approach_s`), so the first
move starts from where the arm is and the reference never jumps. A task that does not
start with a hold, or an approach faster than `max_approach_speed_rad_s` (1.875 |dq| / T),
is refused with SequencerError: the task's own timing cannot be kept otherwise.

Smooth stop (a cancel): `TaskRun.stop` forgets everything not sent and returns
`stop_segment` from the controller's reference (its latest ControllerState carried forward
to now along the plan) with its velocity and acceleration, to rest in `stop_s`, ending
where a constant deceleration would; the node sends it with stamp 0 ("start now") and the
controller then holds its end pose. The controller switches to it one message hop later,
so the reference steps by (reference speed x hop latency).

Score: the controller's running tracking totals (exo_planning.tracking, published as
exo_msgs/TrackingStatistics every few cycles) are given to `observe_totals`: the last
totals before t0 open the window, the first at or after the task's end close it, and
`score()` is the window between them: per-joint RMSE of e = q_d - q over the cycles in it
(Table III's measure), the cycles counted, and the cycles not under the law's control. The
window (start_s, end_s] is reported with the score; it covers [t0, t0 + duration] and
overhangs it by less than one publication interval of the totals on each side.

Task lookup: `find_task(name, user_task_dir)` prefers a user's copy
(<user_task_dir>/<name>.yaml, where teach mode writes) over the shipped task.

Units: s, rad, rad/s, rad/s^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .admission import segment_refusal
from .robot_model import ACTUATED_JOINTS, RobotModel
from .tasks import Task, TaskError, list_tasks, task_path
from .tracking import TrackingTotals, TrackingWindow
from .trajectory import JointTrajectorySpline, _finite_array, min_jerk_peak_speed, min_jerk_segment

#: Below this distance (rad, max over joints) the arm counts as at the initial pose.
APPROACH_TOLERANCE_RAD = 1e-3
#: Where teach mode writes per-user task copies and the sequencer looks first.
DEFAULT_USER_TASK_DIR = "~/.exo/tasks"
#: Longest extrapolation of a controller reference to "now" in a stop, s (older = stale).
MAX_REFERENCE_AGE_S = 0.1
#: The plan's acceleration is used in a stop only when the controller's reference is this
#: close (rad, max over joints) to the plan: otherwise the controller follows something else.
PLAN_AGREEMENT_RAD = 1e-2


class ControllerReference(NamedTuple):
    """The controller's latest reference (ControllerState): its stamp (s) and reference
    position (rad) and velocity (rad/s), (3,) in ACTUATED_JOINTS order."""

    stamp_s: float
    position: np.ndarray
    velocity: np.ndarray


#: Safety states of the controller that abort a running task (latched in the controller).
ABORTING_SAFETY_STATES = ("estop", "fault")


def goal_refusal(
    *,
    estop: str | None,
    controller_safety: tuple | None,
    running_task: str | None,
    require_controller: bool,
    controller_cycles: int | None,
    controller_age_s: float,
    controller_timeout_s: float,
) -> str:
    """Why no task can start now ('' when one can): the task sequencer's refusal rules.

    estop: the latched e-stop's reason, or None. controller_safety: (state, reason) of the
    controller's latest totals, or None. running_task: the name of the running task, or None.
    require_controller: refuse without the controller's totals. controller_cycles: the cycles
    in its latest totals (None: no totals yet); controller_age_s: steady time since they
    arrived, s; controller_timeout_s: how old totals of a controller that has cycled may be
    (0: no limit). The controller announces its totals at start (zero cycles) and they are
    latched: a controller that has not cycled is waiting for its first state and is ready;
    one that cycled and went quiet is not.
    """
    if estop is not None:
        return f"e-stop is active ({estop}): reset the controller first; a new goal is needed afterwards"
    if controller_safety is not None and controller_safety[0] in ABORTING_SAFETY_STATES:
        state, reason = controller_safety
        return f"the controller is in {state} ({reason or 'no reason given'}): reset it first"
    if running_task is not None:
        return f"task {running_task!r} is running; cancel it first"
    if require_controller:
        if controller_cycles is None:
            return "no tracking statistics from the joint controller yet: is it running?"
        if controller_cycles > 0 and controller_timeout_s > 0.0 and controller_age_s > controller_timeout_s:
            return (
                f"the controller's last tracking statistics are {controller_age_s:.2f} s old: "
                "is the joint controller running?"
            )
    return ""


class EStopLatch:
    """The task sequencer's e-stop latch, ROS-free: who set it, and when a reset clears it.

    ``reason`` is None while clear. Two sources set it: an /exo/estop message
    (on_estop_message) and controller totals in state "estop" (on_controller_safety). A reset
    shows as totals in state "ok" after the latch was set; they clear it only once the
    controller has been seen in "estop" since (it acknowledged the e-stop), or, for an
    /exo/estop the controller never reported, once ack_timeout_s has passed since it (totals
    in flight when the message came still say "ok" and must not clear it at once). Times are
    the sequencer's clock, s, passed in.
    """

    def __init__(self) -> None:
        self.reason: str | None = None
        self.set_at_s = 0.0
        self.acknowledged = False

    def on_estop_message(self, source: str, now_s: float) -> bool:
        """An /exo/estop true from source (the topic's name): True when it set the latch now."""
        if self.reason is not None:
            return False
        self.reason, self.set_at_s, self.acknowledged = source, float(now_s), False
        return True

    def on_controller_safety(self, state: str, reason: str, now_s: float, ack_timeout_s: float) -> str | None:
        """The controller's safety state in its latest totals; the reason of the latch it
        cleared now (a reset seen), else None."""
        if state == "estop":
            if self.reason is None:
                self.reason, self.set_at_s = f"controller: {reason or 'e-stop'}", float(now_s)
            self.acknowledged = True
        elif state == "ok" and self.reason is not None:
            if self.acknowledged or now_s - self.set_at_s > ack_timeout_s:
                cleared, self.reason = self.reason, None
                return cleared
        return None


def controller_silence(*, states_seen: int, silent_s: float | None, timeout_s: float) -> float | None:
    """How long the controller's totals have been silent (steady clock, s) when that means it
    is lost, else None: the run has seen its totals (states_seen > 0), a limit is set
    (timeout_s > 0) and silent_s (None: never heard) exceeds it."""
    if states_seen and timeout_s > 0.0 and silent_s is not None and silent_s > timeout_s:
        return silent_s
    return None


class SequencerError(ValueError):
    """A task run cannot be made or fed as asked (bad time, shape, infeasible approach)."""


def _finite(value, name: str, shape=None) -> np.ndarray:
    return _finite_array(value, name, shape, error=SequencerError)


def _time(value, name: str) -> float:
    return float(_finite(value, name, ()))


@dataclass
class Outgoing:
    """A message to send: kind 'trajectory' (spline) or 'glove' (command), stamp (s)."""

    kind: str
    stamp_s: float
    phase: str
    trajectory: JointTrajectorySpline | None = None
    glove: str | None = None

    @property
    def send_time_offset(self) -> float:
        """How much earlier than the stamp it is sent, in units of the lookahead (both kinds: 1)."""
        return 1.0


@dataclass
class TaskRun:
    """One execution of ``task`` from absolute time ``t0`` (s).

    lookahead_s: how early a trajectory segment is sent before its stamp (s, >= 0).
    measured_start: the controller's reference (rad, (3,)) at t0, or None (assume the arm is
    at the initial pose). approach_s: longest approach (s). max_approach_speed_rad_s: (3,)
    peak speed allowed in the approach, or None (no check). model: the robot description
    whose trajectory admission limits every segment must meet (exo_planning.admission), or
    None (no check). Raises SequencerError.
    """

    task: Task
    t0: float
    lookahead_s: float = 0.5
    measured_start: np.ndarray | None = None
    approach_s: float = 5.0
    max_approach_speed_rad_s: np.ndarray | None = None
    model: RobotModel | None = None
    _queue: list = field(default_factory=list, init=False, repr=False)
    _plan: list = field(default_factory=list, init=False, repr=False)
    _opening: TrackingTotals | None = field(default=None, init=False, repr=False)
    _latest: TrackingTotals | None = field(default=None, init=False, repr=False)
    _closing: TrackingTotals | None = field(default=None, init=False, repr=False)
    _restarted: bool = field(default=False, init=False, repr=False)
    #: failure kind -> (task time s, safety reason) of the first totals in the task that showed it
    _first_seen: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self):
        self.t0 = _time(self.t0, "t0")
        self.lookahead_s = _time(self.lookahead_s, "lookahead_s")
        if self.lookahead_s < 0.0:
            raise SequencerError(f"lookahead_s must be >= 0, got {self.lookahead_s}")
        self.approach_s = _time(self.approach_s, "approach_s")
        if self.approach_s <= 0.0:
            raise SequencerError(f"approach_s must be positive, got {self.approach_s}")
        n = self.task.initial_pose.size
        queue = []
        start = self.task.initial_pose
        self._start_pose = start
        if self.measured_start is not None:
            measured = _finite(self.measured_start, "measured_start", (n,))
            self.measured_start = measured
            approach = self._approach(measured, start)
            if approach is not None:
                queue.append(Outgoing("trajectory", self.t0, "approach", trajectory=approach))
                self._start_pose = measured
        for phase, spline in self.task.segments(start_time_s=self.t0):
            segment = stamped_at_first_point(spline)
            queue.append(Outgoing("trajectory", segment.start_time_s, phase.name, trajectory=segment))
        if self.model is not None:  # the controller would refuse it: refuse the task before it starts
            for item in queue:
                refusal = segment_refusal(item.trajectory, self.model, ACTUATED_JOINTS)
                if refusal:
                    raise SequencerError(f"task {self.task.name!r}, {item.phase}: {refusal}")
        for event in self.task.glove_events:
            queue.append(Outgoing("glove", self.t0 + event.time_s, event.phase, glove=event.command))
        # Send order: by the time each is due (trajectories early by the lookahead), stable.
        queue.sort(key=lambda o: (self._send_time(o), o.stamp_s, o.kind))
        self._queue = queue
        self._plan = sorted((o for o in queue if o.kind == "trajectory"), key=lambda o: o.stamp_s)

    def _approach(self, measured: np.ndarray, start: np.ndarray) -> JointTrajectorySpline | None:
        distance = np.abs(measured - start)
        if np.max(distance) <= APPROACH_TOLERANCE_RAD:
            return None
        worst = int(np.argmax(distance))
        first = self.task.phases[0]
        where = f"{ACTUATED_JOINTS[worst]} is {distance[worst]:.3f} rad from the initial pose {self.task.initial_pose_name!r}"
        if first.kind != "hold":
            raise SequencerError(
                f"the arm is not at the start of task {self.task.name!r} ({where}) and the task begins with a "
                f"{first.kind} step, which leaves no time to approach it: move the arm there first"
            )
        duration = min(self.approach_s, first.duration_s)
        if self.max_approach_speed_rad_s is not None:
            limit = _finite(self.max_approach_speed_rad_s, "max_approach_speed_rad_s", measured.shape)
            speed = min_jerk_peak_speed(measured, start, duration)
            over = np.nonzero(speed > limit)[0]
            if over.size:
                j = int(over[0])
                raise SequencerError(
                    f"the arm is too far from the start of task {self.task.name!r} ({where}): an approach in "
                    f"{duration:.2f} s (the first hold) would move {ACTUATED_JOINTS[j]} at {speed[j]:.2f} rad/s, "
                    f"above {limit[j]:.2f} rad/s; move the arm to the initial pose first or use a larger time_scale"
                )
        return min_jerk_segment(measured, start, self.t0, duration)

    def _send_time(self, item: Outgoing) -> float:
        return item.stamp_s - self.lookahead_s * item.send_time_offset

    # --- timeline -------------------------------------------------------------------------
    @property
    def end_time(self) -> float:
        """Absolute time at which the task ends, s."""
        return self.t0 + self.task.duration_s

    @property
    def approach(self) -> bool:
        """True when the run starts with an approach segment."""
        return bool(self._plan) and self._plan[0].phase == "approach"

    def due(self, now: float) -> list:
        """Messages whose send time has come (each returned once), in send order."""
        now = _time(now, "now")
        out = []
        while self._queue and self._send_time(self._queue[0]) <= now:
            out.append(self._queue.pop(0))
        return out

    @property
    def pending(self) -> int:
        """How many messages are still to be sent."""
        return len(self._queue)

    def elapsed(self, now: float) -> float:
        """Task time at absolute time now (s, >= 0)."""
        return max(0.0, _time(now, "now") - self.t0)

    def finished(self, now: float) -> bool:
        """True once the task's end time has passed and everything was sent."""
        return _time(now, "now") >= self.end_time and not self._queue

    def phase(self, now: float):
        """(phase name, phase index) at absolute time now."""
        phase = self.task.phase_at(self.elapsed(now))
        return phase.name, self.task.phases.index(phase)

    def progress(self, now: float) -> float:
        """Fraction of the task done at absolute time now, 0..1."""
        return self.task.progress(self.elapsed(now))

    def planned_reference(self, t: float):
        """(q, dq, ddq) of the plan at absolute time t: what the controller tracks if every
        segment arrived (the latest segment started at or before t; before the first one the
        start pose is held)."""
        t = _time(t, "t")
        active = None
        for item in self._plan:
            if item.stamp_s <= t:
                active = item
            else:
                break
        if active is None:
            q = self._start_pose.copy()
            return q, np.zeros_like(q), np.zeros_like(q)
        return active.trajectory.sample(t)

    # --- stopping -------------------------------------------------------------------------
    def cancel(self) -> None:
        """Forget everything not yet sent."""
        self._queue.clear()

    def stop(self, now: float, reference=None, stop_s: float = 0.5, limits=None) -> JointTrajectorySpline:
        """Forget everything not sent and return the smooth stop from the reference at ``now``.

        reference: the controller's latest reference (ControllerReference, or any
        (stamp_s, q, dq)), or None to use the plan. It is carried forward to now: when it agrees with the plan
        at its stamp (within PLAN_AGREEMENT_RAD) as the plan's state at now plus the
        controller's offset from the plan at the stamp (exact when the controller follows
        the plan, whatever the age), otherwise by q + dq age with zero acceleration; the age
        is clipped to [0, MAX_REFERENCE_AGE_S].
        limits: (3, 2) position limits the stop's end is clipped into, or None.
        """
        now = _time(now, "now")
        self.cancel()
        q_plan, dq_plan, ddq_plan = self.planned_reference(now)
        if reference is None:
            return stop_segment(q_plan, dq_plan, ddq_plan, stop_s, limits)
        stamp, q, dq = reference
        stamp = _time(stamp, "reference stamp")
        q = _finite(q, "reference position", q_plan.shape)
        dq = _finite(dq, "reference velocity", q_plan.shape)
        age = min(max(now - stamp, 0.0), MAX_REFERENCE_AGE_S)
        q_then, dq_then, _ = self.planned_reference(stamp)
        if np.max(np.abs(q - q_then)) <= PLAN_AGREEMENT_RAD:
            q_eval, dq_eval, ddq_eval = self.planned_reference(stamp + age)
            start, speed, accel = q_eval + (q - q_then), dq_eval + (dq - dq_then), ddq_eval
        else:
            start, speed, accel = q + dq * age, dq, np.zeros_like(q)
        return stop_segment(start, speed, accel, stop_s, limits)

    # --- score ----------------------------------------------------------------------------
    def observe_totals(self, totals: TrackingTotals, opening: bool = False, safety_reason: str = "") -> None:
        """Take the controller's running totals (stamped on the joint states' time line).

        opening: these are the latest totals known when the task starts (the node gives
        them first): they open the window whatever their stamp, since the plant's stamp
        and the node's clock may differ by a cycle. Later totals stamped before t0 move the
        opening forward; the first totals stamped at or after end_time close the window;
        later ones are ignored. Totals of a restarted controller (counts that went down)
        reopen the window at that start. safety_reason: the controller's reason with these
        totals; the first totals in the task that show a failure (a safe-state cycle, a
        watchdog trip, a non-finite error) give its time and reason in control_failures.
        """
        if self._closing is not None:
            return
        previous = self._latest
        if previous is not None and totals.cycles < previous.cycles:
            self._opening = None
            self._restarted = True
            previous = None
        if opening or totals.stamp_s < self.t0:
            self._opening = totals
        else:
            if totals.stamp_s >= self.end_time:
                self._closing = totals
            self._note_first_failures(previous if previous is not None else self._opening, totals, safety_reason)
        self._latest = totals

    def _note_first_failures(self, before: TrackingTotals | None, totals: TrackingTotals, reason: str) -> None:
        """Remember when each kind of failure first showed in the totals (task time, s)."""
        if before is None:
            before = TrackingTotals(-math.inf, 0, 0, totals.sum_squared_error * 0.0, 0, 0)
        grew = {
            "not_ok": totals.cycles_not_ok > before.cycles_not_ok,
            "watchdog": totals.watchdog_trips > before.watchdog_trips,
            "non_finite": totals.cycles - totals.scored_cycles > before.cycles - before.scored_cycles,
        }
        for kind, happened in grew.items():
            if happened and kind not in self._first_seen:
                self._first_seen[kind] = (totals.stamp_s - self.t0, reason)

    def _when(self, kind: str) -> str:
        """ ", first by t = ... s of the task (reason)" for a failure kind seen, else ""."""
        if kind not in self._first_seen:
            return ""
        t, reason = self._first_seen[kind]
        return f", first by t = {t:.3f} s of the task" + (f" ({reason})" if reason else "")

    @property
    def scored_to_end(self) -> bool:
        """True once totals at or after the task's end have been observed."""
        return self._closing is not None

    def score(self) -> TrackingWindow | None:
        """The window from the opening totals to the closing (else the latest) ones; None
        before any totals were observed."""
        last = self._closing if self._closing is not None else self._latest
        if last is None:
            return None
        if self._opening is None and last.stamp_s < self.t0:
            return last.since(last)  # nothing of the task yet
        return last.since(self._opening)

    def control_failures(self) -> list[str]:
        """Why the task's window does not show the arm under the law's control; empty when
        it does. Call once the task has ended.

        Under control means: the controller's totals from before the task (the window's
        opening) and from its end (the closing) were received from one controller run, every
        cycle in between was scored (a finite error) and in state ok, and the controller's
        watchdog did not trip. Anything else is a failure, whatever the RMSE.
        """
        window = self.score()
        if window is None:
            return ["no tracking statistics from the joint controller: nothing shows the arm was controlled"]
        failures = []
        if self._restarted:
            failures.append("the joint controller restarted during the task")
        elif self._opening is None:
            failures.append("the controller's totals from before the task were not received (window unknown)")
        if self._closing is None:
            failures.append(
                f"no controller totals at or after the task's end (last at {window.end_s - self.t0:.3f} s "
                f"of {self.task.duration_s:.3f} s): the controller stopped"
            )
        if window.samples == 0:
            failures.append("no control cycle in the task's window")
        if window.cycles > window.samples:
            failures.append(
                f"{window.cycles - window.samples} control cycles with a non-finite tracking error"
                + self._when("non_finite")
            )
        if window.cycles_not_ok:
            failures.append(
                f"{window.cycles_not_ok} control cycles under a safe-state torque (watchdog, fault, e-stop)"
                + self._when("not_ok")
            )
        if window.watchdog_trips:
            failures.append(f"{window.watchdog_trips} controller watchdog trips" + self._when("watchdog"))
        return failures

    @property
    def samples(self) -> int:
        """Number of control cycles scored so far."""
        window = self.score()
        return 0 if window is None else window.samples

    def rmse(self) -> np.ndarray:
        """Root mean square tracking error per joint over the cycles so far, rad (NaN if none)."""
        window = self.score()
        return np.full(self.task.initial_pose.size, np.nan) if window is None else window.rmse


def stamped_at_first_point(spline: JointTrajectorySpline) -> JointTrajectorySpline:
    """The same motion with its stamp (start_time_s) at its first waypoint, whose
    time_from_start is then 0: the form of one JointTrajectory message per segment."""
    return JointTrajectorySpline(
        spline.times - spline.start_time,
        spline.positions,
        spline.velocities,
        spline.accelerations,
        start_time_s=spline.start_time,
    )


def stop_segment(q, dq, ddq, stop_s: float = 0.5, limits=None) -> JointTrajectorySpline:
    """A smooth stop (times from 0 = start now): from (q, dq, ddq) to rest in stop_s seconds.

    The end position is q + dq * stop_s / 2 (where a constant deceleration would stop),
    clipped into ``limits`` ((n, 2) rad) when given; the quintic between the two states
    matches position, velocity and acceleration at both ends.
    """
    q = _finite(q, "stop position")
    if q.ndim != 1:
        raise SequencerError(f"stop position must be 1-D, got shape {q.shape}")
    dq = _finite(dq, "stop velocity", q.shape)
    ddq = _finite(ddq, "stop acceleration", q.shape)
    stop_s = _time(stop_s, "stop_s")
    if stop_s <= 0.0:
        raise SequencerError(f"stop_s must be positive, got {stop_s}")
    end = q + dq * stop_s / 2.0
    if limits is not None:
        lim = _finite(limits, "limits", q.shape + (2,))
        end = np.clip(end, lim[:, 0], lim[:, 1])
    return JointTrajectorySpline(
        [0.0, stop_s], [q, end], velocities=[dq, np.zeros_like(dq)], accelerations=[ddq, np.zeros_like(ddq)]
    )


# --- finding tasks -------------------------------------------------------------------------


def _user_dir(user_task_dir) -> Path | None:
    if user_task_dir in (None, ""):
        return None
    return Path(str(user_task_dir)).expanduser()


def available_tasks(user_task_dir=None) -> list:
    """Names of the tasks a name can refer to: the user's copies and the shipped tasks, sorted."""
    folder = _user_dir(user_task_dir)
    user = {p.stem for p in folder.glob("*.yaml")} if folder is not None and folder.is_dir() else set()
    return sorted(user | set(list_tasks()))


def find_task(name_or_path, user_task_dir=None) -> Path:
    """The file of a task: a path to a YAML file, else <user_task_dir>/<name>.yaml when it
    exists (a user's taught copy), else the shipped task. TaskError (listing the available
    tasks) when there is none."""
    text = str(name_or_path).strip()
    if not text:
        raise TaskError(
            "<task>", None, f"empty task name; available tasks: {', '.join(available_tasks(user_task_dir))}"
        )
    if isinstance(name_or_path, Path) or "/" in text or text.endswith((".yaml", ".yml")):
        return task_path(Path(text).expanduser())
    folder = _user_dir(user_task_dir)
    if folder is not None and (folder / f"{text}.yaml").is_file():
        return folder / f"{text}.yaml"
    try:
        return task_path(text)
    except TaskError:
        raise TaskError(
            text,
            None,
            f"unknown task {text!r}; available tasks: {', '.join(available_tasks(user_task_dir)) or '(none)'}",
        ) from None
