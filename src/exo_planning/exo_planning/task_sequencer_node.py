"""Task sequencer node: runs ADL tasks (paper Fig. 2 "ADL task planning", Fig. 6).

Interfaces (docs/interfaces.md; behaviour in exo_planning/README.md, "Nodes"):
  action  /exo/execute_task     exo_msgs/action/ExecuteTask     goal: task, time_scale, user;
                                                                feedback: phase, progress; result: RMSE
  service /exo/task/start       exo_msgs/srv/StartTask          the same for scripts (accepted, reason)
  service /exo/task/stop        std_srvs/srv/Trigger            cancel: stop smoothly and hold
  sub     /exo/task/request     std_msgs/String                 "<task> [time_scale]" starts a task
  pub     /exo/task/status      exo_msgs/TaskStatus             at status_rate_hz (wall clock)
  pub     /exo/trajectory       trajectory_msgs/JointTrajectory one per motion segment, stamp = start
  pub     /exo/glove/command    exo_msgs/GloveCommand           at the glove phases' start times
  sub     /exo/controller/tracking exo_msgs/TrackingStatistics tracking totals (the score), reference,
                                                                safety state; a few per control period
  sub     /exo/estop            std_msgs/Bool                   true aborts the task (latched)

The sequencing logic is exo_planning.sequencer (ROS-free); this node only moves messages.
Task time zero is the moment a goal is accepted, in the node's clock (sim time when
use_sim_time is true), so a simulated run is reproducible.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from builtin_interfaces.msg import Duration
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from exo_msgs.action import ExecuteTask
from exo_msgs.msg import GloveCommand, TaskStatus, TrackingStatistics
from exo_msgs.srv import StartTask
from exo_planning.qos import event_qos, latched_qos
from exo_planning.robot_model import ACTUATED_JOINTS, joint_order, load_robot_model
from exo_planning.sequencer import (
    ABORTING_SAFETY_STATES,
    DEFAULT_USER_TASK_DIR,
    ControllerReference,
    EStopLatch,
    SequencerError,
    TaskRun,
    controller_silence,
    find_task,
    goal_refusal,
)
from exo_planning.spinning import run_nodes
from exo_planning.stamps import seconds_to_ns, seconds_to_stamp, split_ns, stamp_to_seconds
from exo_planning.tasks import TaskError, load_task, time_scale_refusal
from exo_planning.tracking import TrackingTotals
from exo_planning.trajectory import JointTrajectorySpline

#: Approach segments may use at most this fraction of robot.yaml's velocity limits (the
#: limits are the supervisor's trip level; half leaves room for the tracking error).
APPROACH_SPEED_FRACTION = 0.5
#: History depth of the TrackingStatistics subscription (messages): 2 s of them at the
#: default decimation (one per 10 cycles of 2 ms).
TRACKING_DEPTH = 100
#: Period of the steady-clock check for a lost controller, s (a tenth of the default timeout).
CONTROLLER_WATCH_PERIOD_S = 0.1


def spline_to_msg(spline: JointTrajectorySpline, stamp_s: float) -> JointTrajectory:
    """A JointTrajectorySpline as trajectory_msgs/JointTrajectory (stamp = start time; 0 = now)."""
    msg = JointTrajectory()
    msg.header.stamp = seconds_to_stamp(stamp_s)
    msg.joint_names = list(ACTUATED_JOINTS)
    for t, q, dq, ddq in spline.points():
        point = JointTrajectoryPoint()
        point.positions = q.tolist()
        point.velocities = dq.tolist()
        point.accelerations = ddq.tolist()
        sec, nanosec = split_ns(seconds_to_ns(t))
        point.time_from_start = Duration(sec=sec, nanosec=nanosec)
        msg.points.append(point)
    return msg


@dataclass
class _Job:
    """One task execution and how it ended. source: action | service | topic."""

    run: TaskRun
    source: str
    goal: object = None
    done: Future = field(default_factory=Future)
    state: str = "running"
    message: str = ""
    ended_at: float | None = None  # node-clock time of the end, s
    cancel_by_goal: bool = False
    states_seen: int = 0


class TaskSequencer(Node):
    def __init__(self, **kwargs):
        super().__init__("task_sequencer", **kwargs)

        def declare(name, default, description, read_only=False):
            self.declare_parameter(name, default, ParameterDescriptor(description=description, read_only=read_only))

        declare("user", "", "user profile (config/users); a goal naming another user is refused", True)
        declare(
            "user_task_dir",
            DEFAULT_USER_TASK_DIR,
            "folder searched first for <task>.yaml (teach mode's per-user copies); empty: shipped tasks only",
        )
        declare("lookahead_s", 0.5, "how early each trajectory segment is sent before its start time, s")
        declare("tick_period_s", 0.01, "period of the send timer (node clock: sim time with use_sim_time), s", True)
        declare("status_rate_hz", 10.0, "TaskStatus and action feedback rate (wall clock), Hz", True)
        declare("stop_duration_s", 0.5, "length of the smooth stop sent on a cancel, s")
        declare("approach_s", 5.0, "longest approach from the arm's pose to the task's initial pose, s")
        declare(
            "require_controller_state",
            True,
            "refuse tasks until the controller's tracking statistics have been received (a live controller);"
            " false only for tests of the sequencer alone: such a task cannot succeed",
        )
        declare(
            "controller_timeout_s",
            1.0,
            "abort a running task when the controller's tracking statistics stop for this long (steady clock), s;"
            " 0 = never",
        )
        # The closing totals come within a decimation (20 ms) of the end, so the grace only runs
        # out when they are missing; in real time the sequencer's clock runs on while the
        # process waits for a core, with the totals queued, so the grace is the controller-loss
        # limit's second, not a fraction of it.
        declare("result_grace_s", 1.0, "after the task's end, wait this long for its last controller states, s")
        declare("estop_ack_timeout_s", 1.0, "an /exo/estop is cleared by 'ok' states only this long after it, s")
        declare("grip_strength", 1.0, "GloveCommand.grip_strength of a close command, 0..1")

        user = self.get_parameter("user").value or None
        self._model = load_robot_model(user=user)
        self._limits = self._model.position_limits_rad.copy()
        self._lock = threading.RLock()
        self._job: _Job | None = None
        self._prepared = None  # (goal request, Task) checked by the goal callback
        self._accept_refusals = {}  # goal id (bytes) -> reason, when a start raced another
        self._estop = EStopLatch()  # exo_planning.sequencer: set by /exo/estop or the controller
        self._ctrl: ControllerReference | None = None  # the controller's latest reference
        self._ctrl_arrival = (
            None  # steady-clock time it arrived, s (a sim clock in fast lockstep or before /clock would mislead)
        )
        self._ctrl_safety = None  # (state, reason) of the latest TrackingStatistics
        self._totals = None  # the latest TrackingTotals (opens the window of the next task)

        self._reentrant = ReentrantCallbackGroup()
        # No QoS event handlers: each is one more entity in every wait of the executor, and
        # the node wakes at the rate of the clock and of the controller's statistics.
        quiet_pub = {"event_callbacks": PublisherEventCallbacks(use_default_callbacks=False)}
        quiet_sub = {"event_callbacks": SubscriptionEventCallbacks(use_default_callbacks=False)}
        self._traj_pub = self.create_publisher(JointTrajectory, "exo/trajectory", event_qos(), **quiet_pub)
        self._glove_pub = self.create_publisher(GloveCommand, "exo/glove/command", event_qos(), **quiet_pub)
        self._status_pub = self.create_publisher(TaskStatus, "exo/task/status", event_qos(), **quiet_pub)
        # The score comes from the controller's running totals, a few per control period:
        # the sequencer is not woken by every control cycle.
        self.create_subscription(
            TrackingStatistics, "exo/controller/tracking", self._on_tracking, latched_qos(TRACKING_DEPTH), **quiet_sub
        )
        # Resolved names (in the node's namespace) for the log and the abort messages.
        self._estop_topic = self.create_subscription(Bool, "exo/estop", self._on_estop, 10, **quiet_sub).topic_name
        self._request_topic = self.create_subscription(
            String, "exo/task/request", self._on_request, 10, **quiet_sub
        ).topic_name
        self.create_service(StartTask, "exo/task/start", self._on_start_service)
        self.create_service(Trigger, "exo/task/stop", self._on_stop_service)
        self._action = ActionServer(
            self,
            ExecuteTask,
            "exo/execute_task",
            execute_callback=self._execute,
            goal_callback=self._on_goal,
            handle_accepted_callback=self._on_accepted,
            cancel_callback=self._on_cancel,
            callback_group=self._reentrant,
        )
        self.create_timer(
            float(self.get_parameter("tick_period_s").value),
            self._tick,
            callback_group=MutuallyExclusiveCallbackGroup(),
        )
        self.create_timer(
            CONTROLLER_WATCH_PERIOD_S,
            self._watch_controller,
            callback_group=MutuallyExclusiveCallbackGroup(),
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        rate = float(self.get_parameter("status_rate_hz").value)
        self.create_timer(
            1.0 / rate,
            self._publish_status,
            callback_group=MutuallyExclusiveCallbackGroup(),
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        self.get_logger().info(
            f"task sequencer ready (user {self._model.user!r}); tasks from "
            f"{self.get_parameter('user_task_dir').value or '(none)'} and the shipped folder"
        )

    # --- helpers --------------------------------------------------------------------------
    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _param(self, name):
        return self.get_parameter(name).value

    def _load(self, task: str, time_scale: float, user: str = ""):
        """The Task for a request; TaskError with the reason when it cannot run."""
        if user and user != self._model.user:
            raise TaskError(task, None, f"goal is for user {user!r} but this system runs user {self._model.user!r}")
        scale = 1.0 if time_scale in (0.0, None) else float(time_scale)  # 0: the message's default
        refusal = time_scale_refusal(scale)
        if refusal:
            raise TaskError(task, None, f"{refusal} (0 = 1.0)")
        path = find_task(task, self._param("user_task_dir"))
        return load_task(path, self._model, time_scale=scale)

    def _refusal_locked(self) -> str:
        """Why no task can start now ('' when one can; exo_planning.sequencer.goal_refusal). Caller holds the lock."""
        job = self._job
        return goal_refusal(
            estop=self._estop.reason,
            controller_safety=self._ctrl_safety,
            running_task=job.run.task.name if job is not None and job.state == "running" else None,
            require_controller=bool(self._param("require_controller_state")),
            controller_cycles=None if self._totals is None else self._totals.cycles,
            controller_age_s=0.0 if self._ctrl_arrival is None else time.monotonic() - self._ctrl_arrival,
            controller_timeout_s=float(self._param("controller_timeout_s")),
        )

    def _measured_start(self):
        """The controller's reference now, if recent tracking statistics gave one."""
        if self._ctrl is None:
            return None
        timeout = float(self._param("controller_timeout_s"))
        if timeout > 0.0 and time.monotonic() - self._ctrl_arrival > timeout:
            return None
        return self._ctrl.position

    # --- starting -------------------------------------------------------------------------
    def _make_run(self, task) -> TaskRun:
        """A TaskRun of task starting now (SequencerError when the approach is infeasible)."""
        return TaskRun(
            task,
            self._now(),
            lookahead_s=float(self._param("lookahead_s")),
            measured_start=self._measured_start(),
            approach_s=float(self._param("approach_s")),
            max_approach_speed_rad_s=APPROACH_SPEED_FRACTION * self._model.velocity_limits_rad_s,
            model=self._model,
        )

    def _start(self, task_name: str, time_scale: float, source: str, user: str = "", goal=None, task=None) -> str:
        """Start a task now; returns '' or the reason it was refused."""
        reason = ""
        with self._lock:
            reason = self._refusal_locked()
            if not reason:
                try:
                    task = task if task is not None else self._load(task_name, time_scale, user)
                    run = self._make_run(task)
                except (TaskError, SequencerError) as exc:
                    reason = str(exc)
            if not reason:
                if self._totals is not None:
                    run.observe_totals(self._totals, opening=True)
                self._job = _Job(run, source, goal)
        if reason:
            self.get_logger().warning(f"refused task {task_name!r} ({source}): {reason}")
            return reason
        self.get_logger().info(
            f"task {task.name!r} started ({source}) at t = {run.t0:.3f} s, {task.duration_s:.2f} s long"
            + (", approaching the initial pose first" if run.approach else "")
        )
        self._tick()  # send what is due at t0 (an approach) without waiting for the timer
        return ""

    def _on_goal(self, goal):
        with self._lock:
            reason = self._refusal_locked()
        if not reason:
            try:
                task = self._load(goal.task, goal.time_scale, goal.user)
                with self._lock:
                    self._make_run(task)  # a dry run: refuse an infeasible approach here, with the reason
                self._prepared = (goal, task)
            except (TaskError, SequencerError) as exc:
                reason = str(exc)
        if reason:
            self.get_logger().warning(f"rejected goal {goal.task!r}: {reason}")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _on_accepted(self, goal_handle):
        request = goal_handle.request
        prepared = self._prepared
        task = prepared[1] if prepared is not None and prepared[0] is request else None
        self._prepared = None
        reason = self._start(request.task, request.time_scale, "action", request.user, goal_handle, task)
        if reason:  # raced with another start between the goal check and the acceptance
            self._accept_refusals[bytes(goal_handle.goal_id.uuid)] = reason
        goal_handle.execute()

    def _on_request(self, msg: String):
        words = msg.data.split()
        if not words or len(words) > 2:
            self.get_logger().warning(f"{self._request_topic}: expected '<task> [time_scale]', got {msg.data!r}")
            return
        try:
            scale = float(words[1]) if len(words) == 2 else 1.0
        except ValueError:
            self.get_logger().warning(f"{self._request_topic}: time_scale must be a number, got {words[1]!r}")
            return
        self._start(words[0], scale, "topic")

    def _on_start_service(self, request, response):
        reason = self._start(request.task, request.time_scale, "service")
        response.accepted = not reason
        response.reason = reason
        return response

    # --- stopping -------------------------------------------------------------------------
    def _finish_locked(self, job: _Job, state: str, message: str) -> bool:
        if job.state != "running":
            return False
        job.run.cancel()
        job.state, job.message, job.ended_at = state, message, self._now()
        job.done.set_result(state)
        # rclpy ties a severity to each logging call site: one call per severity.
        if state == "succeeded":
            self.get_logger().info(f"task {job.run.task.name!r} {state}: {message}")
        else:
            self.get_logger().warning(f"task {job.run.task.name!r} {state}: {message}")
        return True

    def _stop(self, why: str, by_goal=None) -> str:
        """Stop the running task smoothly (a cancel); returns '' or why nothing was stopped."""
        with self._lock:
            job = self._job
            if job is None or job.state != "running":
                return "no task is running"
            if by_goal is not None and job.goal is not by_goal:
                return "that goal is not the running task"
            now = self._now()
            stop_s = float(self._param("stop_duration_s"))
            spline = job.run.stop(now, self._ctrl, stop_s, self._limits)
            self._traj_pub.publish(spline_to_msg(spline, 0.0))  # stamp 0: start now
            name, _ = job.run.phase(now)
            job.cancel_by_goal = by_goal is not None
            q0, dq0 = spline.positions[0], spline.velocities[0]
            self._finish_locked(
                job,
                "canceled",
                f"{why} at t = {job.run.elapsed(now):.3f} s during phase {name}; stopping in {stop_s:.2f} s "
                f"from {np.round(q0, 4).tolist()} rad at {np.round(dq0, 4).tolist()} rad/s and holding",
            )
        return ""

    def _on_cancel(self, goal_handle):
        reason = self._stop("goal canceled", by_goal=goal_handle)
        if reason:
            self.get_logger().warning(f"cancel refused: {reason}")
            return CancelResponse.REJECT
        return CancelResponse.ACCEPT

    def _on_stop_service(self, request, response):
        reason = self._stop("stop requested (/exo/task/stop)")
        response.success = not reason
        with self._lock:
            response.message = reason or self._job.message
        return response

    def _abort(self, message: str) -> None:
        with self._lock:
            if self._job is not None:
                self._finish_locked(self._job, "aborted", message)

    def _on_estop(self, msg: Bool):
        if not msg.data:
            return
        with self._lock:
            fresh = self._estop.on_estop_message(self._estop_topic, self._now())
        if fresh:
            self.get_logger().error(f"e-stop ({self._estop_topic}): task aborted; a new goal is needed after the reset")
        self._abort(f"e-stop ({self._estop_topic}): motors off; reset the controller, then send a new goal")

    def _on_tracking(self, msg: TrackingStatistics):
        stamp = stamp_to_seconds(msg.header.stamp)
        names = list(msg.joint_names)
        try:
            order = joint_order(names or ACTUATED_JOINTS)
            q = np.asarray(msg.reference_position, dtype=float)[order]
            dq = np.asarray(msg.reference_velocity, dtype=float)[order]
            sum_sq = np.asarray(msg.sum_squared_error, dtype=float)[order]
        except (ValueError, IndexError):
            self.get_logger().error(
                f"tracking statistics ignored: needs joints {list(ACTUATED_JOINTS)} with reference position, "
                f"velocity and squared errors, got {names}",
                throttle_duration_sec=5.0,
            )
            return
        totals = TrackingTotals(
            stamp_s=stamp,
            cycles=int(msg.cycles),
            scored_cycles=int(msg.scored_cycles),
            sum_squared_error=sum_sq,
            cycles_not_ok=int(msg.cycles_not_ok),
            watchdog_trips=int(msg.watchdog_trips),
        )
        state, reason = msg.safety_state, msg.safety_reason
        now = self._now()
        with self._lock:
            self._totals = totals
            self._ctrl_safety = (state, reason)
            self._ctrl_arrival = time.monotonic()
            if np.all(np.isfinite(q)) and np.all(np.isfinite(dq)):
                self._ctrl = ControllerReference(stamp, q, dq)
            job = self._job if self._job is not None and self._job.state == "running" else None
            cleared = self._estop.on_controller_safety(
                state, reason, now, ack_timeout_s=float(self._param("estop_ack_timeout_s"))
            )
            if cleared is not None:
                self.get_logger().info(f"e-stop ({cleared}) reset seen: ready for a new goal")
            if job is not None:
                job.run.observe_totals(totals, safety_reason=reason)
                job.states_seen += 1
                if state in ABORTING_SAFETY_STATES:
                    self._finish_locked(
                        job, "aborted", f"controller {state} ({reason or 'no reason given'}); a new goal is needed"
                    )

    # --- running --------------------------------------------------------------------------
    def _tick(self):
        with self._lock:
            job = self._job
            if job is None or job.state != "running":
                return
            run = job.run
            now = self._now()
            for item in run.due(now):
                if item.kind == "trajectory":
                    self._traj_pub.publish(spline_to_msg(item.trajectory, item.stamp_s))
                else:
                    msg = GloveCommand()
                    msg.header.stamp = seconds_to_stamp(item.stamp_s)
                    msg.command = GloveCommand.CLOSE if item.glove == "close" else GloveCommand.OPEN
                    msg.grip_strength = float(self._param("grip_strength")) if item.glove == "close" else 0.0
                    self._glove_pub.publish(msg)
                    self.get_logger().info(f"glove {item.glove} at t = {now - run.t0:.3f} s ({item.phase})")
            if self._controller_lost_locked(job):
                return
            if run.finished(now) and (run.scored_to_end or now >= run.end_time + self._param("result_grace_s")):
                window = run.score()
                failures = run.control_failures()
                score = "" if window is None else f"; {window.describe()}"
                if failures:
                    self._finish_locked(
                        job, "aborted", f"{run.task.name} ended not under control: {'; '.join(failures)}{score}"
                    )
                else:
                    self._finish_locked(job, "succeeded", f"{run.task.name} done{score}")

    def _controller_lost_locked(self, job) -> bool:
        """Abort job when the controller's statistics stopped for controller_timeout_s of
        the steady clock; True when it did. Caller holds the lock."""
        silent = controller_silence(
            states_seen=job.states_seen,
            silent_s=None if self._ctrl_arrival is None else time.monotonic() - self._ctrl_arrival,
            timeout_s=float(self._param("controller_timeout_s")),
        )
        if silent is None:
            return False
        self._finish_locked(
            job, "aborted", f"no controller tracking statistics for {silent:.2f} s (steady clock): controller lost"
        )
        return True

    def _watch_controller(self):
        """Steady timer: a dead controller stops the simulator, and with it the sim clock that
        drives _tick, so its loss is checked on the steady clock too."""
        with self._lock:
            job = self._job
            if job is not None and job.state == "running":
                self._controller_lost_locked(job)

    def _status(self) -> TaskStatus:
        msg = TaskStatus()
        with self._lock:
            job = self._job
            now = self._now()
            msg.header.stamp = seconds_to_stamp(now)
            msg.refusal = self._refusal_locked()
            if job is None:
                msg.state = "idle"
                return msg
            run = job.run
            msg.state = job.state
            t = now if job.ended_at is None else job.ended_at
            msg.task = run.task.name
            msg.phase, msg.phase_index = run.phase(t)
            msg.progress = 1.0 if job.state == "succeeded" else float(run.progress(t))
            msg.elapsed = float(now - run.t0) if job.ended_at is None else float(run.elapsed(t))
            msg.duration = float(run.task.duration_s)
        return msg

    def _publish_status(self):
        status = self._status()
        self._status_pub.publish(status)
        with self._lock:
            job = self._job
        if job is not None and job.goal is not None and job.state == "running":
            feedback = ExecuteTask.Feedback(
                phase=status.phase, phase_index=status.phase_index, progress=status.progress, elapsed=status.elapsed
            )
            job.goal.publish_feedback(feedback)

    async def _sleep(self, seconds: float) -> None:
        """Yield to the executor for about `seconds` of wall time (inside a coroutine callback)."""
        future = Future()
        timer = self.create_timer(
            seconds, lambda: future.done() or future.set_result(None), clock=Clock(clock_type=ClockType.STEADY_TIME)
        )
        try:
            await future
        finally:
            self.destroy_timer(timer)

    async def _execute(self, goal_handle):
        """The action's execute callback, a coroutine: it waits for the job to end without
        holding a thread, so the node runs on a SingleThreadedExecutor."""
        result = ExecuteTask.Result(joint_names=list(ACTUATED_JOINTS))
        refused = self._accept_refusals.pop(bytes(goal_handle.goal_id.uuid), None)
        with self._lock:
            job = self._job if self._job is not None and self._job.goal is goal_handle else None
        if refused is not None or job is None:
            goal_handle.abort()
            result.success = False
            result.message = refused or "task did not start"
            return result
        await job.done
        if job.cancel_by_goal:  # the server marks the goal canceling right after the cancel callback
            for _ in range(200):
                if goal_handle.is_cancel_requested:
                    break
                await self._sleep(0.01)
        with self._lock:
            state, message, run = job.state, job.message, job.run
            window = run.score()
            if window is not None:
                result.rmse = [float(e) for e in window.rmse]
                result.samples = window.samples
                result.window_start, result.window_end = float(window.start_s), float(window.end_s)
                result.cycles_not_ok, result.watchdog_trips = window.cycles_not_ok, window.watchdog_trips
            else:
                result.rmse = [float("nan")] * len(ACTUATED_JOINTS)
            result.elapsed = float(run.elapsed(job.ended_at if job.ended_at is not None else self._now()))
        result.message = message
        result.success = state == "succeeded"
        if state == "succeeded":
            goal_handle.succeed()
        elif state == "canceled" and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        return result


def main(args=None) -> int:
    from exo_planning.trajectory import warm

    warm()  # the compiled sampler loads now, not at the first stop or approach
    # One thread: rclpy's MultiThreadedExecutor costs several times more CPU per callback,
    # and /clock ticks every control period.
    return run_nodes(TaskSequencer, args, program="task_sequencer")


if __name__ == "__main__":
    sys.exit(main())
