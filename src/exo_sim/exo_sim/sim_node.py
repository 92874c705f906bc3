"""Simulated exoskeleton node: the plant behind /joint_states, and the system's clock.

Interfaces (docs/interfaces.md):
  pub  /joint_states              sensor_msgs/JointState   measured q (rad), dq (rad/s), applied effort (N m)
  pub  /clock                     rosgraph_msgs/Clock      sim time, one tick per control period
  pub  /exo/glove/state           exo_msgs/GloveState      on change and every 0.1 s of sim time
  pub  /diagnostics               diagnostic_msgs/DiagnosticArray  steps, timeouts, late/rejected commands
  sub  /exo/joint_commands        exo_msgs/JointCommand    effort (N m); stamp = the state it answers
  sub  /exo/glove/command         exo_msgs/GloveCommand    applied at its stamp (sim time)
  srv  /exo/sim/start             std_srvs/Trigger         start stepping (when autostart is false)
  srv  /exo/sim/reset             exo_msgs/ResetSim        to a pose, at rest; sim time keeps running
  srv  /exo/sim/set_payload       exo_msgs/SetPayload      bottle mass in the hand
  srv  /exo/sim/inject_disturbance exo_msgs/InjectDisturbance  extra joint torque for a while

Modes:
- lockstep: after publishing the state of step k the node waits for the JointCommand whose
  stamp equals that state's stamp, then advances one period (event-driven, in the command
  callback: one DDS hop each way per cycle). A run's messages depend only on the seed, not
  on machine load. A command that does not come within command_timeout_s (wall clock) is
  counted and the step is taken with the stale-command policy below.
  Start: the first state is published only once a controller is connected (this node's
  /joint_states publisher has a subscriber AND its /exo/joint_commands subscription has a
  publisher), so the first state is not lost to DDS discovery and a run does not depend on
  which process came up first. autostart waits for that indefinitely; /exo/sim/start waits
  at most command_timeout_s, then starts anyway (an absent controller is then handled by
  the timeout policy).
  Pace: as fast as the loop runs, or with max_real_time_factor F > 0 at most F times real
  time (exo_sim.pacing.RealTimeCap: the node waits in the command callback, at most one
  period, before publishing the next state; the messages are the same). `exo run --gui`
  runs at 1, so the console shows the arm moving as it would.
- realtime: a steady-clock timer steps on the wall clock like hardware: sim time t0 + k T_s
  follows wall time since the start.
  Start: until a controller is connected (as in lockstep) the arm rests where it is, as on
  the wheelchair's arm rest with the drives off: the dynamics are not integrated
  (ExoSimulator.rest), and the resting state (velocity and effort zero) is published every
  REST_PUBLISH_PERIOD_S with its stamp (and /clock) following the wall clock, so a controller
  that comes up later starts from it and not from an arm that has been falling (it would
  trip its velocity limit). Stepping begins when a connected controller's command answers
  the newest resting state, with that command in force. autostart rests indefinitely;
  /exo/sim/start rests at most command_timeout_s, then steps anyway. Once stepping, a controller that goes away is
  handled by the stale-command policy (limp; the end stops catch the arm). Stepping: a tick that comes late takes every step that is due
  (at most MAX_CATCH_UP_STEPS; beyond that the lost wall time is skipped and counted as
  overruns), so a busy machine slows the plant's clock only in overruns, never silently.
  The command in force is the newest valid one received, even when it answers an older
  state than the last published; a step taken before the command answering the previous
  state arrived counts as a late command.

Stale-command policy (both modes): the last valid command stays in force for at most
stale_command_limit_s of sim time, after which the simulated driver applies zero torque
(goes limp), as the firmware's watchdog does. The freshness rule, this policy and the
real-time catch-up are exo_sim.stepping (ROS-free, tested with explicit times); this node
wires them to its subscription and timers. Bad commands (unknown or missing joint names,
wrong length, NaN or inf) are rejected with a logged reason and do not replace the last
valid command.

Reset (/exo/sim/reset) while running publishes the reset state one period later
(t + T_s), so /joint_states and /clock stamps strictly increase and a command computed for
the state before the reset can never be taken as the answer to the reset state.

Rejected commands are logged with their reason; each kind of reason (names, length,
non-finite) is logged at its first occurrence and then at most once per second.

The physics is exo_sim.simulator.ExoSimulator, the same object the offline runner uses.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from exo_msgs.msg import GloveCommand, GloveState, JointCommand
from exo_msgs.srv import InjectDisturbance, ResetSim, SetPayload
from exo_planning.glove import GloveSchedule
from exo_planning.qos import event_qos, every_sample_qos
from exo_planning.robot_model import (
    ACTUATED_JOINTS,
    JointCountError,
    JointOrderError,
    load_robot_model,
    values_in_joint_order,
)
from exo_planning.spinning import run_nodes
from exo_planning.stamps import seconds_to_ns, split_ns, stamp_to_ns
from exo_planning.tasks import TaskError, load_task
from exo_sim.pacing import RealTimeCap
from exo_sim.scene import apply_due_gloves, apply_scene, task_scene
from exo_sim.simulator import ExoSimulator, SimulatorError, load_sim_config
from exo_sim.stepping import MAX_CATCH_UP_STEPS, CommandPolicy, RealTimeSchedule
from exo_sim.verdict import SIM_STATUS_NAME

MODES = ("lockstep", "realtime")
GLOVE_STATE_PERIOD_S = 0.1
#: realtime: a tick this many periods late or more is logged (20 ms at 2 ms: the controller
#: has been out of the loop long enough for the arm to move under the command in force).
STALL_LOG_STEPS = 10
#: realtime, before a controller connects: period of the resting state's publication, s.
#: Half the controller's default watchdog_timeout_s (0.1 s), so a controller started
#: meanwhile is fed often enough not to trip its watchdog; 20 Hz instead of 500 Hz.
REST_PUBLISH_PERIOD_S = 0.05
#: lockstep: period at which the first state is published again until a command answers it,
#: s. A controller whose reader matches this node's writer a moment after the first state
#: was written never receives it (volatile readers take no history), and the loop would
#: wait command_timeout_s; the repeat carries the same stamp, and the controller answers a
#: state it has already answered with the same command, so the run is unchanged.
FIRST_STATE_REPEAT_S = 0.05
#: Least wall time between two log lines of the same kind of rejected command, s.
REJECT_LOG_PERIOD_S = 1.0
#: Response times kept for the diagnostics' percentiles (10 s at 1 kHz).
RESPONSE_WINDOW = 10_000


def stamp_ns_of(measurement) -> int:
    """The stamp (ns) of a Measurement's state."""
    return seconds_to_ns(measurement.time_s)


def per_joint(names, values, what: str) -> np.ndarray:
    """values (one per name; empty names = ACTUATED_JOINTS order) in ACTUATED_JOINTS order.

    ValueError with the reason for unknown, missing or repeated names or a wrong count.
    """
    try:
        return values_in_joint_order(list(names) or ACTUATED_JOINTS, values)
    except JointOrderError as exc:
        raise ValueError(f"{what}: {exc}") from None


class SimNode(Node):
    def __init__(self):
        super().__init__("exo_sim")
        d = ParameterDescriptor
        self.declare_parameter("mode", "lockstep", d(description="lockstep | realtime", read_only=True))
        self.declare_parameter("control_period_s", 0.002, d(description="control period T_s, s", read_only=True))
        self.declare_parameter("seed", 0, d(description="seed of every random effect", read_only=True))
        # Everything below is read once at start-up: read-only, so a run-time set is refused
        # with a reason instead of being silently ignored.
        self.declare_parameter(
            "autostart",
            True,
            d(description="start once a controller is connected (else wait for /exo/sim/start)", read_only=True),
        )
        self.declare_parameter(
            "task", "drinking", d(description="task whose scene (bottle, mouth) is set up", read_only=True)
        )
        self.declare_parameter(
            "initial_pose",
            [0.0],
            d(description="start pose, rad (3 values; default: the task's initial pose)", read_only=True),
        )
        self.declare_parameter("user", "", d(description="user profile (config/users)", read_only=True))
        self.declare_parameter(
            "sim_config", "", d(description="sim.yaml path (default: the package's)", read_only=True)
        )
        self.declare_parameter(
            "command_timeout_s", 1.0, d(description="lockstep: wall time to wait for a command, s", read_only=True)
        )
        self.declare_parameter(
            "stale_command_limit_s",
            0.05,
            d(description="sim time a stale command stays in force before limp, s", read_only=True),
        )
        self.declare_parameter("diagnostics_period_s", 1.0, d(description="/diagnostics period, s", read_only=True))
        self.declare_parameter(
            "max_real_time_factor",
            0.0,
            d(
                description="lockstep: sim time at most this many times wall time (1 = real time; 0 = no cap)",
                read_only=True,
            ),
        )
        self._mode = self.get_parameter("mode").value
        if self._mode not in MODES:
            raise ValueError(f"mode {self._mode!r}: choose one of {', '.join(MODES)}")
        self._period = float(self.get_parameter("control_period_s").value)
        self._period_ns = seconds_to_ns(self._period)
        self._timeout = float(self.get_parameter("command_timeout_s").value)
        self._stale_limit = float(self.get_parameter("stale_command_limit_s").value)
        self._stale_limit_ns = seconds_to_ns(self._stale_limit)
        if self._period_ns <= 0 or self._timeout <= 0.0 or self._stale_limit < 0.0:
            raise ValueError(
                "control_period_s and command_timeout_s must be > 0 and stale_command_limit_s >= 0, got "
                f"{self._period}, {self._timeout}, {self._stale_limit}"
            )

        factor = float(self.get_parameter("max_real_time_factor").value)
        if self._mode == "realtime" and factor != 0.0:
            raise ValueError(f"max_real_time_factor {factor:g}: lockstep only (realtime follows the wall clock)")
        self._cap = RealTimeCap(factor, behind_limit_s=MAX_CATCH_UP_STEPS * self._period)

        model = load_robot_model(user=self.get_parameter("user").value or None)
        sim_config, uncertainty = load_sim_config(self.get_parameter("sim_config").value or None)
        sim_config = sim_config.with_control_period(self._period)
        self._sim = ExoSimulator(model, uncertainty, sim_config, n_trials=1, seed=int(self.get_parameter("seed").value))
        try:
            self._scene = task_scene(load_task(self.get_parameter("task").value, model))
        except TaskError as exc:
            raise ValueError(f"parameter task: {exc}") from exc
        pose = list(self.get_parameter("initial_pose").value)
        self._initial_pose = np.array(pose if len(pose) == 3 else self._scene.initial_pose, dtype=float)
        self._measurement = self._reset(self._initial_pose, t0=0.0)

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        # Every state is a sample the recorder must keep: a long publisher history
        # (exo_planning.qos); the command subscription keeps a short one.
        self._state_pub = self.create_publisher(JointState, "joint_states", every_sample_qos())
        self._clock_pub = self.create_publisher(ClockMsg, "/clock", every_sample_qos())  # the bag's time line
        self._glove_pub = self.create_publisher(GloveState, "exo/glove/state", event_qos())
        self._diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        self._cmd_sub = self.create_subscription(JointCommand, "exo/joint_commands", self._on_command, reliable)
        self.create_subscription(GloveCommand, "exo/glove/command", self._on_glove, 10)
        self.create_service(Trigger, "exo/sim/start", self._on_start)
        self.create_service(ResetSim, "exo/sim/reset", self._on_reset)
        self.create_service(SetPayload, "exo/sim/set_payload", self._on_set_payload)
        self.create_service(InjectDisturbance, "exo/sim/inject_disturbance", self._on_disturbance)

        self._state_msg = JointState(name=list(ACTUATED_JOINTS))
        self._clock_msg = ClockMsg()
        self._glove_schedule = GloveSchedule()
        self._policy = CommandPolicy(self._mode == "lockstep", self._stale_limit_ns)  # exo_sim.stepping
        self._schedule = RealTimeSchedule(self._period)
        self._published_at = 0.0
        self._last_glove = None
        self._counts = {
            "steps": 0,
            "timeouts": 0,
            "late_commands": 0,
            "rejected_commands": 0,
        }
        self._step_work_s = 0.0  # wall time spent in _step, summed, s (diagnostics)
        # Steady time from publishing a state to the arrival of the command answering it, s,
        # the last RESPONSE_WINDOW of them (diagnostics: the controller's response time).
        self._response_s = deque(maxlen=RESPONSE_WINDOW)
        self._interval_s = deque(maxlen=RESPONSE_WINDOW)  # steady time between published states, s
        self._publish_times = deque(maxlen=64)  # (stamp ns, steady time) of the newest states
        self._reject_logged = {}  # kind of rejection -> steady time of its last log line
        self._running = False
        self._first_state_due = None  # lockstep start: steady time after which to start anyway
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._clock_timer = self.create_timer(0.1, self._publish_idle_clock, clock=steady)
        self.create_timer(
            float(self.get_parameter("diagnostics_period_s").value), self._publish_diagnostics, clock=steady
        )
        if self._mode == "lockstep":
            self.create_timer(min(0.01, self._timeout / 4), self._check_timeout, clock=steady)
            self._repeat_timer = self.create_timer(
                FIRST_STATE_REPEAT_S, self._repeat_first_state, clock=steady, autostart=False
            )
        else:
            self._step_timer = self.create_timer(self._period, self._realtime_tick, clock=steady, autostart=False)
            self._rest_timer = self.create_timer(REST_PUBLISH_PERIOD_S, self._rest_tick, clock=steady, autostart=False)
        self._resting = False  # realtime: the arm rests until a controller connects
        self._rest_deadline = None  # ... or until this steady time (/exo/sim/start)
        self._rest_origin_s = 0.0  # sim time at the start of the rest, s
        self._autostart = bool(self.get_parameter("autostart").value)
        if self._autostart:
            self._start_timer = self.create_timer(0.05, self._autostart_when_subscribed, clock=steady)
        self.get_logger().info(
            f"simulated exoskeleton: {self._mode}, T_s {self._period * 1e3:.2f} ms, seed {self._sim.seed}, "
            f"pose {np.round(self._initial_pose, 3).tolist()} rad"
            + ("" if self._autostart else "; waiting for /exo/sim/start")
        )

    # --- set-up -----------------------------------------------------------------------------
    def _reset(self, pose, t0: float):
        measurement = self._sim.reset(pose, seed=self._sim.seed, t0=t0)
        apply_scene(self._sim, self._scene)
        return measurement

    def _publish_idle_clock(self):
        if self._schedule.start_s is None:
            self._publish_clock(seconds_to_ns(self._sim.time_s))

    def _controller_connected(self) -> bool:
        return self._state_pub.get_subscription_count() > 0 and self._cmd_sub.get_publisher_count() > 0

    def _autostart_when_subscribed(self):
        if self._mode == "realtime" or self._controller_connected():
            self._start_timer.cancel()
            self._start(wait_indefinitely=True)

    def _start(self, wait_indefinitely: bool = False) -> bool:
        if self._running:
            return False
        self._running = True
        if self._mode == "realtime":
            self._begin_rest(None if wait_indefinitely else time.monotonic() + self._timeout)
        elif not self._controller_connected():
            self._first_state_due = time.monotonic() + self._timeout  # _check_timeout begins
        else:
            self._begin()
        return True

    def _begin_rest(self, deadline) -> None:
        """realtime: the wall-clock time line starts; the arm rests until a controller connects
        (or the steady time deadline passes), its state published every REST_PUBLISH_PERIOD_S."""
        self._clock_timer.cancel()
        self._schedule.start(time.monotonic())
        self._rest_origin_s = self._sim.time_s
        self._rest_deadline = deadline
        self._resting = True
        self.get_logger().info(
            "realtime: the arm rests (drives off, not integrated) until a controller connects"
            + ("" if deadline is None else f" or {self._timeout} s pass")
            + f"; its state is published every {REST_PUBLISH_PERIOD_S} s meanwhile"
        )
        self._publish_state(self._measurement)
        self._rest_timer.reset()

    def _rest_to_now(self) -> None:
        """Sim time to the wall clock's control instant, the arm at rest (no integration)."""
        periods = self._schedule.advance_to(time.monotonic())
        if periods is not None:
            self._measurement = self._sim.rest(self._rest_origin_s + periods * self._period)

    def _rest_tick(self) -> None:
        self._rest_to_now()
        if self._rest_deadline is not None and time.monotonic() >= self._rest_deadline:
            self._end_rest(f"no controller within {self._timeout} s of /exo/sim/start")
        elif stamp_ns_of(self._measurement) != self._policy.awaiting_ns:
            self._publish_state(self._measurement)

    def _end_rest(self, why: str) -> None:
        """realtime: stop resting and step on the wall clock from now on."""
        self._rest_timer.cancel()
        self._resting = False
        self._rest_to_now()
        self.get_logger().info(f"{why}: stepping in real time from t = {self._sim.time_s:.3f} s")
        if stamp_ns_of(self._measurement) != self._policy.awaiting_ns:  # (a state is never published twice)
            self._publish_state(self._measurement)
        self._step_timer.reset()

    def _begin(self) -> None:
        """lockstep: publish the first state (realtime starts with _begin_rest)."""
        self._first_state_due = None
        self._clock_timer.cancel()
        self._schedule.start(time.monotonic())
        self._cap.start(self._sim.time_s, self._schedule.start_s)
        self._publish_state(self._measurement)
        self._repeat_timer.reset()

    def _repeat_first_state(self) -> None:
        """lockstep: the first state again (same message, same stamp) until it is answered."""
        if self._policy.answered or self._sim.step_count > 0:
            self._repeat_timer.cancel()
            return
        self._state_pub.publish(self._state_msg)

    def _on_start(self, request, response):
        started = self._start()
        response.success = True
        response.message = "started" if started else "already running"
        return response

    # --- stepping ---------------------------------------------------------------------------
    def _publish_clock(self, ns: int):
        self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = split_ns(ns)
        self._clock_pub.publish(self._clock_msg)

    def _publish_state(self, m) -> None:
        ns = seconds_to_ns(m.time_s)
        msg = self._state_msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = split_ns(ns)
        msg.position = m.position_rad[0].tolist()
        msg.velocity = m.velocity_rad_s[0].tolist()
        msg.effort = m.effort_nm[0].tolist()
        self._publish_clock(ns)
        self._state_pub.publish(msg)
        self._policy.published(ns)
        now = time.monotonic()
        if self._published_at:
            self._interval_s.append(now - self._published_at)
        self._published_at = now
        self._publish_times.append((ns, now))
        self._publish_glove_state(force=False)

    def _sim_ns(self) -> int:
        return seconds_to_ns(self._sim.time_s)

    def _command_in_force(self) -> np.ndarray:
        """The stale-command policy (exo_sim.stepping): the last valid command, or zero once it is too old."""
        return self._policy.in_force(self._sim_ns())

    def _step(self, effort) -> None:
        started = time.perf_counter()
        self._apply_glove_commands()
        try:
            self._measurement = self._sim.step(effort)
        except SimulatorError as exc:
            self.get_logger().fatal(f"simulation diverged: {exc}")
            raise
        self._counts["steps"] += 1
        wait = self._cap.wait_s(self._sim.time_s, time.monotonic())
        if wait > 0.0:  # lockstep under max_real_time_factor: at most one period, in this callback
            self._step_work_s += time.perf_counter() - started
            time.sleep(wait)
            started = time.perf_counter()
        self._publish_state(self._measurement)
        self._step_work_s += time.perf_counter() - started

    def _on_command(self, msg: JointCommand):
        effort = self._parse_command(msg)
        if effort is None:
            return
        ns = stamp_to_ns(msg.header.stamp)
        if not self._policy.offer(ns, effort):  # exo_sim.stepping: fresh or counted as stale
            return
        self._note_response(ns)
        if ns == self._policy.awaiting_ns:
            if self._resting and self._controller_connected():
                # A controller answers the resting state: it is in the loop, start stepping
                # with its command (connected alone is not enough: DDS can report its
                # endpoints tens of ms before its first command gets here).
                self._end_rest("controller connected")
        if self._mode == "lockstep":
            self._step(effort)

    def _note_response(self, ns: int) -> None:
        """Record the response time of a fresh command answering the state stamped ns, late or not."""
        for stamp, published in reversed(self._publish_times):
            if stamp == ns:
                self._response_s.append(time.monotonic() - published)
                return

    def _parse_command(self, msg: JointCommand):
        """The effort (N m, ACTUATED_JOINTS order) of a valid command; None (counted, logged) otherwise.

        Validation only: nothing is latched in the simulator here (a valid command may still be
        stale); the step passes the command in force explicitly.
        """
        kind, reason, effort = "", "", None
        try:
            effort = values_in_joint_order(msg.name, msg.effort, quantity="efforts")
        except JointCountError as exc:
            kind, reason = "length", str(exc)
        except JointOrderError as exc:
            kind, reason = "names", str(exc)
        else:
            # The simulator's own test (CommandError): a sum overflowing to inf is refused too.
            if not (np.all(np.isfinite(effort)) and math.isfinite(float(effort.sum()))):
                kind, reason = "non-finite", f"non-finite effort {effort.tolist()}"
        if reason:
            self._counts["rejected_commands"] += 1
            self._log_rejection(
                kind,
                f"command rejected: {reason}; the previous command stays in force for at most {self._stale_limit} s",
            )
            return None
        return effort

    def _log_rejection(self, kind: str, text: str) -> None:
        """Log the first rejection of each kind at once, then at most once per REJECT_LOG_PERIOD_S."""
        now = time.monotonic()
        last = self._reject_logged.get(kind)
        if last is None or now - last >= REJECT_LOG_PERIOD_S:
            self._reject_logged[kind] = now
            self.get_logger().error(text)

    def _check_timeout(self):
        if self._first_state_due is not None:
            if self._controller_connected() or time.monotonic() >= self._first_state_due:
                self._begin()
            return
        if not self._running or self._policy.answered or self._schedule.start_s is None:
            return
        if time.monotonic() - self._published_at > self._timeout:
            self._counts["timeouts"] += 1
            self.get_logger().warning(
                f"no command for the state at t = {self._sim.time_s:.3f} s within {self._timeout} s; "
                "stepping with the stale-command policy",
                throttle_duration_sec=1.0,
            )
            self._step(self._command_in_force())

    def _realtime_tick(self):
        now = time.monotonic()  # one reading: the log's count is the steps due() takes
        late = self._schedule.elapsed_periods(now) - self._schedule.periods
        if late >= STALL_LOG_STEPS:
            self.get_logger().warning(
                f"realtime: this tick came {late * self._period * 1e3:.0f} ms late: "
                f"{min(late, MAX_CATCH_UP_STEPS)} steps taken at once with the command in force "
                f"(t = {self._sim.time_s:.3f} s)",
                throttle_duration_sec=1.0,
            )
        for _ in range(self._schedule.due(now)):  # a stalled process skips the excess
            if not self._policy.answered:
                self._counts["late_commands"] += 1
            self._step(self._command_in_force())

    # --- glove ------------------------------------------------------------------------------
    def _on_glove(self, msg: GloveCommand):
        if msg.command not in (GloveCommand.OPEN, GloveCommand.CLOSE):
            self.get_logger().error(f"glove command rejected: unknown command {msg.command}")
            return
        self._glove_schedule.add(stamp_to_ns(msg.header.stamp), msg.command == GloveCommand.CLOSE)

    def _apply_glove_commands(self) -> None:
        if apply_due_gloves(self._glove_schedule, self._sim):
            self._publish_glove_state(force=True)

    def _publish_glove_state(self, force: bool) -> None:
        state = int(self._sim.glove_state)
        k = self._sim.step_count
        every = max(1, int(round(GLOVE_STATE_PERIOD_S / self._period)))
        if not force and state == self._last_glove and k % every:
            return
        self._last_glove = state
        msg = GloveState()
        msg.header.stamp = self._state_msg.header.stamp
        msg.state = state
        msg.grip_strength = 1.0 if state in (GloveState.CLOSING, GloveState.CLOSED) else 0.0
        msg.holding_object = bool(self._sim.holding[0])
        msg.payload_mass = float(self._sim.payload_kg[0])
        self._glove_pub.publish(msg)

    # --- services ---------------------------------------------------------------------------
    def _on_reset(self, request, response):
        try:
            if len(request.position):
                pose = per_joint(request.name, request.position, "position")
            else:
                pose = self._initial_pose
            # Running: the reset state is the next sample (t + T_s), so stamps strictly increase.
            published = self._schedule.start_s is not None
            t0 = self._sim.time_s + (self._period if published else 0.0)
            self._measurement = self._reset(pose, t0=t0)
        except (ValueError, SimulatorError) as exc:
            response.success, response.message = False, f"reset refused: {exc}"
            return response
        # At rest with zero torque; a command computed before the reset is stale from now on.
        self._policy.discard(self._sim_ns())
        self._glove_schedule.clear()
        if published:
            self._schedule.skip()  # realtime: the skipped period keeps sim time on the wall clock
            self._publish_state(self._measurement)
        response.success, response.message = True, f"reset to {np.round(pose, 4).tolist()} rad"
        return response

    def _on_set_payload(self, request, response):
        try:
            if request.attach_now:
                self._sim.set_payload(request.mass)  # in the hand now (0 empties it)
            else:
                self._sim.set_bottle_mass(request.mass)  # the bottle the glove picks up next
            response.success, response.message = True, f"payload {request.mass} kg"
        except (ValueError, SimulatorError) as exc:
            response.success, response.message = False, f"payload refused: {exc}"
        return response

    def _on_disturbance(self, request, response):
        try:
            torque = per_joint(request.name, request.torque, "torque")
            self._sim.inject_disturbance(torque, request.duration)
            response.success, response.message = True, f"{torque.tolist()} N m for {request.duration} s"
        except (ValueError, SimulatorError) as exc:
            response.success, response.message = False, f"disturbance refused: {exc}"
        return response

    # --- diagnostics ------------------------------------------------------------------------
    def _response_percentiles(self) -> dict:
        """p50 / p99 / max over the last RESPONSE_WINDOW steps, us: response (a state published
        -> the command answering it in) and step interval (between published states)."""
        out = {}
        for key, samples in (("response", self._response_s), ("step_interval", self._interval_s)):
            if samples:
                p50, p99, top = np.percentile(np.fromiter(samples, float), [50.0, 99.0, 100.0]) * 1e6
                out.update(
                    {f"{key}_p50_us": f"{p50:.0f}", f"{key}_p99_us": f"{p99:.0f}", f"{key}_max_us": f"{top:.0f}"}
                )
        return out

    def _all_counts(self) -> dict:
        """The node's counters and the stepping policy's (stale_commands, limp_steps, overruns)."""
        return {**self._counts, **self._policy.counts, "overruns": self._schedule.overruns}

    def _publish_diagnostics(self):
        start = self._schedule.start_s
        wall = time.monotonic() - start if start else 0.0
        status = DiagnosticStatus(name=SIM_STATUS_NAME, hardware_id="exo_sim")
        problems = self._counts["timeouts"] + self._counts["rejected_commands"]
        status.level = DiagnosticStatus.OK if problems == 0 else DiagnosticStatus.WARN
        status.message = f"{self._mode}, t = {self._sim.time_s:.2f} s"
        values = {
            "mode": self._mode,
            "resting": "true" if self._resting else "false",
            "sim_time_s": f"{self._sim.time_s:.3f}",
            "wall_time_s": f"{wall:.3f}",
            "real_time_factor": f"{self._sim.time_s / wall:.3f}" if wall > 0 else "0",
            "payload_kg": f"{float(self._sim.payload_kg[0]):.3f}",
            # Work per step inside this node (glove, integration, /joint_states and /clock
            # publication), us: the rest of a lockstep cycle is DDS and the executors.
            "step_work_mean_us": f"{1e6 * self._step_work_s / max(self._counts['steps'], 1):.1f}",
            **self._response_percentiles(),
            **{k: str(v) for k, v in self._all_counts().items()},
        }
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self._state_msg.header.stamp
        self._diag_pub.publish(msg)


def main(args=None) -> int:
    from exo_sim.kernel import warm

    warm()  # load the compiled kernels before the node is visible, not in its first cycle
    # A bad parameter (ValueError): one line, status 2, before anything is published.
    return run_nodes(SimNode, args, program="exo_sim", refused=(ValueError,), refused_status=2)


if __name__ == "__main__":
    sys.exit(main())
