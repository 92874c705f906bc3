"""Task sequencer node: runs ADL tasks (paper Fig. 2 "ADL task planning", Fig. 6).

Interfaces (docs/interfaces.md):
  action  /exo/execute_task   exo_msgs/action/ExecuteTask   goal: task; feedback: phase, progress
  service /exo/task/start     exo_msgs/srv/StartTask        the same for scripts
  service /exo/task/stop      std_srvs/srv/Trigger          cancel: stop smoothly and hold
  topic   /exo/task/request   std_msgs/String (in)          start a task by name
  topic   /exo/task/status    exo_msgs/TaskStatus (out)     status at status_rate_hz
  topic   /exo/trajectory     trajectory_msgs/JointTrajectory (out) one per motion segment
  topic   /exo/glove/command  exo_msgs/GloveCommand (out)   at the phase times
  topic   /exo/controller_state exo_msgs/ControllerState (in) error samples, e-stop state
  topic   /exo/estop          std_msgs/Bool (in)            e-stop aborts the task

The sequencing logic is exo_planning.sequencer (ROS-free); this node only moves messages.
Task time zero is the moment a goal is accepted, in the node's clock (sim time when
use_sim_time is true), so a simulated run is reproducible.
"""

from __future__ import annotations

import threading
import time

import rclpy
from builtin_interfaces.msg import Duration
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Bool, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from exo_msgs.action import ExecuteTask
from exo_msgs.msg import ControllerState, GloveCommand, TaskStatus
from exo_msgs.srv import StartTask
from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model
from exo_planning.sequencer import TaskRun, stop_segment
from exo_planning.tasks import TaskError, list_tasks, load_task


def seconds_to_stamp(seconds: float):
    """builtin_interfaces/Time from seconds (exact nanoseconds, no float drift)."""
    return Time(nanoseconds=int(round(seconds * 1e9))).to_msg()


def spline_to_msg(spline, stamp_s: float) -> JointTrajectory:
    """A JointTrajectorySpline as trajectory_msgs/JointTrajectory (stamp = start time)."""
    msg = JointTrajectory()
    msg.header.stamp = seconds_to_stamp(stamp_s)
    msg.joint_names = list(ACTUATED_JOINTS)
    for t, q, dq, ddq in spline.points():
        point = JointTrajectoryPoint()
        point.positions = q.tolist()
        point.velocities = dq.tolist()
        point.accelerations = ddq.tolist()
        ns = int(round(t * 1e9))
        point.time_from_start = Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        msg.points.append(point)
    return msg


class TaskSequencer(Node):
    def __init__(self):
        super().__init__("task_sequencer")
        self.declare_parameter("user", "", ParameterDescriptor(description="user profile name (config/users)"))
        self.declare_parameter(
            "lookahead_s",
            0.5,
            ParameterDescriptor(description="how early each trajectory segment is sent before its start, s"),
        )
        self.declare_parameter("status_rate_hz", 10.0, ParameterDescriptor(description="TaskStatus rate, Hz"))
        self.declare_parameter("stop_duration_s", 0.5, ParameterDescriptor(description="smooth stop on cancel, s"))
        user = self.get_parameter("user").value or None
        self._model = load_robot_model(user=user)
        self._lock = threading.RLock()
        self._run: TaskRun | None = None
        self._state = "idle"
        self._message = ""
        self._done = threading.Event()
        self._estopped = False
        self._last_reference = None  # (q, dq) from the controller state

        timers = MutuallyExclusiveCallbackGroup()
        self._reentrant = ReentrantCallbackGroup()
        self._traj_pub = self.create_publisher(JointTrajectory, "/exo/trajectory", 10)
        self._glove_pub = self.create_publisher(GloveCommand, "/exo/glove/command", 10)
        self._status_pub = self.create_publisher(TaskStatus, "/exo/task/status", 10)
        self.create_subscription(ControllerState, "/exo/controller_state", self._on_controller_state, 10)
        self.create_subscription(Bool, "/exo/estop", self._on_estop, 10)
        self.create_subscription(String, "/exo/task/request", self._on_request, 10)
        self.create_service(StartTask, "/exo/task/start", self._on_start_service)
        self.create_service(Trigger, "/exo/task/stop", self._on_stop_service)
        self._action = ActionServer(
            self,
            ExecuteTask,
            "/exo/execute_task",
            execute_callback=self._execute,
            goal_callback=self._on_goal,
            handle_accepted_callback=self._on_accepted,
            cancel_callback=lambda _: CancelResponse.ACCEPT,
            callback_group=self._reentrant,
        )
        self.create_timer(0.01, self._tick, callback_group=timers)
        rate = float(self.get_parameter("status_rate_hz").value)
        self.create_timer(1.0 / rate, self._publish_status, callback_group=timers)
        self.get_logger().info(f"task sequencer ready; tasks: {', '.join(list_tasks())}")

    # --- starting -------------------------------------------------------------------------
    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _refusal(self, task: str, time_scale: float) -> str:
        """Why a task cannot start now ('' when it can)."""
        with self._lock:
            if self._estopped:
                return "e-stop is active: reset the controller first"
            if self._state == "running":
                return f"task {self._run.task.name!r} is running; cancel it first"
        try:
            self._load(task, time_scale)
        except TaskError as exc:
            return str(exc)
        return ""

    def _load(self, task: str, time_scale: float):
        scale = 1.0 if time_scale in (0.0, None) else float(time_scale)
        if not scale > 0.0:
            raise TaskError(task, None, f"time_scale must be positive, got {time_scale}")
        return load_task(task, self._model, time_scale=scale)

    def _start(self, task_name: str, time_scale: float) -> str:
        """Start a task now; returns '' or the reason it was refused."""
        reason = self._refusal(task_name, time_scale)
        if reason:
            self.get_logger().warning(f"refused task {task_name!r}: {reason}")
            return reason
        task = self._load(task_name, time_scale)
        with self._lock:
            self._run = TaskRun(task, self._now(), lookahead_s=float(self.get_parameter("lookahead_s").value))
            self._state = "running"
            self._message = ""
            self._done.clear()
        self.get_logger().info(f"task {task.name!r} started at t = {self._run.t0:.3f} s ({task.duration_s:.1f} s long)")
        return ""

    def _on_goal(self, goal):
        reason = self._refusal(goal.task, goal.time_scale)
        if reason:
            self.get_logger().warning(f"refused goal {goal.task!r}: {reason}")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _on_accepted(self, goal_handle):
        reason = self._start(goal_handle.request.task, goal_handle.request.time_scale)
        if reason:  # raced with another start between goal check and acceptance
            self._message = reason
        goal_handle.execute()

    def _on_request(self, msg: String):
        self._start(msg.data.strip(), 1.0)

    def _on_start_service(self, request, response):
        reason = self._start(request.task, request.time_scale)
        response.accepted = not reason
        response.reason = reason
        return response

    # --- stopping -------------------------------------------------------------------------
    def _finish(self, state: str, message: str) -> None:
        with self._lock:
            if self._state != "running":
                return
            self._state = state
            self._message = message
            if self._run is not None:
                self._run.cancel()
            self._done.set()
        log = self.get_logger().info if state == "succeeded" else self.get_logger().warning
        log(f"task {state}: {message}")

    def _cancel(self, why: str) -> bool:
        with self._lock:
            if self._state != "running":
                return False
            reference = self._last_reference
        if reference is not None:
            q, dq = reference
            stop = stop_segment(q, dq, [0.0] * len(q), float(self.get_parameter("stop_duration_s").value))
            self._traj_pub.publish(spline_to_msg(stop, 0.0))  # stamp 0: start now
        name, _ = self._run.phase(self._now())
        self._finish("canceled", f"{why} during phase {name}; holding the pose")
        return True

    def _on_stop_service(self, request, response):
        response.success = self._cancel("stop requested")
        response.message = self._message if response.success else "no task is running"
        return response

    def _on_estop(self, msg: Bool):
        if msg.data:
            self._enter_estop("e-stop topic")

    def _enter_estop(self, source: str):
        with self._lock:
            already = self._estopped
            self._estopped = True
        if not already:
            self.get_logger().error(f"e-stop ({source}): task aborted; a new goal is needed after the reset")
        self._finish("aborted", f"e-stop ({source})")

    def _on_controller_state(self, msg: ControllerState):
        if msg.safety_state == "estop":
            self._enter_estop("controller")
            return
        with self._lock:
            if self._estopped and msg.safety_state == "ok":
                self._estopped = False
                self.get_logger().info("e-stop reset seen; ready for a new goal")
            self._last_reference = (list(msg.reference_position), list(msg.reference_velocity))
            run = self._run if self._state == "running" else None
        if run is not None:
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            run.add_error_sample(stamp, msg.error)

    # --- running --------------------------------------------------------------------------
    def _tick(self):
        with self._lock:
            if self._state != "running":
                return
            run = self._run
        now = self._now()
        for item in run.due(now):
            if item.kind == "trajectory":
                self._traj_pub.publish(spline_to_msg(item.trajectory, item.stamp_s))
            else:
                msg = GloveCommand()
                msg.header.stamp = seconds_to_stamp(item.stamp_s)
                msg.command = GloveCommand.CLOSE if item.glove == "close" else GloveCommand.OPEN
                msg.grip_strength = 1.0 if item.glove == "close" else 0.0
                self._glove_pub.publish(msg)
                self.get_logger().info(f"glove {item.glove} at t = {item.stamp_s - run.t0:.3f} s ({item.phase})")
        if run.finished(now):
            rmse = ", ".join(f"{j} {e:.4f}" for j, e in zip(ACTUATED_JOINTS, run.rmse(), strict=True))
            self._finish("succeeded", f"{run.task.name} done; RMSE rad: {rmse}")

    def _status(self) -> TaskStatus:
        msg = TaskStatus()
        msg.header.stamp = self.get_clock().now().to_msg()
        with self._lock:
            run, state = self._run, self._state
        msg.state = state
        if run is not None:
            now = self._now() if state == "running" else min(self._now(), run.end_time)
            msg.task = run.task.name
            msg.phase, msg.phase_index = run.phase(now)
            msg.progress = float(run.progress(now)) if state != "succeeded" else 1.0
            msg.elapsed = float(run.elapsed(now))
            msg.duration = float(run.task.duration_s)
        return msg

    def _publish_status(self):
        self._status_pub.publish(self._status())

    def _execute(self, goal_handle):
        result = ExecuteTask.Result()
        result.joint_names = list(ACTUATED_JOINTS)
        with self._lock:
            run = self._run
            refused = self._message if self._state != "running" else ""
        if refused or run is None:
            goal_handle.abort()
            result.success = False
            result.message = refused or "task did not start"
            return result
        while not self._done.wait(0.1):
            if goal_handle.is_cancel_requested:
                self._cancel("goal canceled")
                break
            status = self._status()
            feedback = ExecuteTask.Feedback()
            feedback.phase, feedback.phase_index = status.phase, status.phase_index
            feedback.progress, feedback.elapsed = status.progress, status.elapsed
            goal_handle.publish_feedback(feedback)
        self._done.wait(1.0)
        # The last controller states of the task may still be in flight.
        time.sleep(0.05)
        with self._lock:
            state, message = self._state, self._message
        result.rmse = [float(e) for e in run.rmse()]
        result.elapsed = float(run.elapsed(min(self._now(), run.end_time)))
        result.message = message
        result.success = state == "succeeded"
        if state == "succeeded":
            goal_handle.succeed()
        elif state == "canceled" and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        return result


def main(args=None):
    rclpy.init(args=args)
    node = TaskSequencer()
    executor = MultiThreadedExecutor(num_threads=3)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
