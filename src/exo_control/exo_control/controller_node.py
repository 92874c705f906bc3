"""Joint controller node: one torque command for each joint state (paper Fig. 2, eq. 24).

Interfaces (docs/interfaces.md):
  sub  /joint_states            sensor_msgs/JointState        measured q (rad), dq (rad/s)
  sub  /exo/trajectory          trajectory_msgs/JointTrajectory  segments; stamp = start time
  sub  /exo/estop               std_msgs/Bool                 true latches zero torque
  pub  /exo/joint_commands      exo_msgs/JointCommand         effort (N m); stamp = the state's
  pub  /exo/controller_state    exo_msgs/ControllerState      every term of the law, every cycle
  pub  /exo/controller/monitor  exo_msgs/ControllerState      every statistics_decimation-th cycle (displays)
  pub  /exo/controller/tracking exo_msgs/TrackingStatistics   running totals (scoring), same decimation
  pub  /diagnostics             diagnostic_msgs/DiagnosticArray loop statistics, faults
  srv  /exo/controller/set_mode exo_msgs/srv/SetControlMode   switch law / gravity, bumpless
  srv  /exo/controller/estop    std_srvs/srv/Trigger          e-stop (zero torque, latched)
  srv  /exo/controller/reset    std_srvs/srv/Trigger          release; re-base on the measured pose

All mathematics is exo_control.controller.JointController (ROS-free), the same object the
offline experiment runner uses; trajectory messages become references through
exo_control.reference.segment_from_trajectory_msg (built on segment_from_points, which the
offline runner uses too). The watchdog runs on
the steady (wall) clock: sim time stops when the simulator stops, so it cannot tell that
states stopped arriving.

Time: the controller's time line is the stamp of /joint_states (sim time in simulation,
wall time on hardware). It needs no /clock: what it stamps outside a cycle (a watchdog
output, /diagnostics) is the last state's stamp plus the steady time since it arrived. So
the system starts it with use_sim_time false even in simulation, which saves one executor
wake-up per control cycle (/clock ticks once per step): +23 % lockstep cycles per second,
measured (docs/benchmarks.md). use_sim_time true still works and changes nothing else.

The parameters `controller` and `gravity` always show the active mode: a switch through
/exo/controller/set_mode updates them too.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from exo_control.admission_delay import LOOP_IDLE_PERIODS, AdmissionDelayMeter, admit_now
from exo_control.controller import CONTROLLER_STATE_FIELDS, ControllerInputError, JointController, ModeError
from exo_control.gains import GainError, load_gains
from exo_control.names import CONTROLLER_STATUS_NAME, GAIN_PARAMETERS
from exo_control.reference import ReferenceQueue, ReferenceQueueError, segment_from_trajectory_msg
from exo_msgs.msg import ControllerState, JointCommand, TrackingStatistics
from exo_msgs.srv import SetControlMode
from exo_planning.admission import segment_refusal, size_refusal
from exo_planning.qos import every_sample_qos, latched_qos, newest_state_qos
from exo_planning.robot_model import ACTUATED_JOINTS, JointOrderError, joint_order, load_robot_model
from exo_planning.spinning import run_nodes
from exo_planning.stamps import seconds_to_stamp, stamp_to_seconds
from exo_planning.tracking import TrackingAccumulator
from exo_planning.trajectory import TrajectoryError

#: Tracking totals the publisher keeps for late readers: 100 messages, 2 s at 500 Hz with the
#: default decimation of 10 (a late reader's history starts before a task that just began).
TRACKING_HISTORY = 100


def parse_trajectory(data: bytes):
    """(segment, start_now) of a serialized trajectory_msgs/JointTrajectory, or ValueError with
    the reason: its size before anything is deserialized (exo_planning.admission), then its
    points, then the spline (the first half of admit_trajectory)."""
    refusal = size_refusal(serialized_bytes=len(data))
    if refusal:
        raise ValueError(refusal)
    msg = deserialize_message(data, JointTrajectory)
    refusal = size_refusal(points=len(msg.points))
    if refusal:
        raise ValueError(refusal)
    return segment_from_trajectory_msg(msg, ACTUATED_JOINTS)


def check_trajectory(segment, start_now: bool, model, reference_at) -> None:
    """ValueError with the reason unless the arm can follow `segment`: the spline against
    robot.yaml's limits and, when reference_at(segment, start_now) gives the reference
    position in force at its start (rad, (3,)), its first point against that. reference_at
    None: no reference yet (the second half of admit_trajectory)."""
    reference = None if reference_at is None else reference_at(segment, start_now)
    refusal = segment_refusal(segment, model, ACTUATED_JOINTS, reference)
    if refusal:
        raise ValueError(refusal)


def admit_trajectory(data: bytes, model, reference_at):
    """(segment, start_now) of a serialized trajectory_msgs/JointTrajectory the arm can follow,
    or ValueError with the reason: parse_trajectory, then check_trajectory."""
    segment, start_now = parse_trajectory(data)
    check_trajectory(segment, start_now, model, reference_at)
    return segment, start_now


class JointControllerNode(Node):
    def __init__(self):
        super().__init__("joint_controller")
        describe = ParameterDescriptor
        self.declare_parameter("controller", "fsmc", describe(description="control law: pd | smc | fsmc"))
        self.declare_parameter(
            "gravity", "partial", describe(description="gravity compensation: none | partial | full")
        )
        self.declare_parameter("user", "", describe(description="user profile (config/users)", read_only=True))
        self.declare_parameter(
            "control_period_s", 0.0, describe(description="law sampling time T_s, s (0: gains.yaml's)", read_only=True)
        )
        self.declare_parameter(
            "derivative", "difference", describe(description="error rate: difference | velocity", read_only=True)
        )
        self.declare_parameter("watchdog_timeout_s", 0.1, describe(description="states older than this trip, s"))
        self.declare_parameter("safe_state", "hold", describe(description="after a watchdog trip: hold | zero"))
        self.declare_parameter(
            "state_reliability",
            "reliable",
            describe(
                description="/joint_states subscription: reliable (lockstep) | best_effort (real time)",
                read_only=True,
            ),
        )
        self.declare_parameter("transfer_time_s", 0.2, describe(description="bumpless transfer crossfade, s"))
        self.declare_parameter("diagnostics_period_s", 1.0, describe(description="/diagnostics period, s"))
        self.declare_parameter(
            "statistics_decimation",
            10,
            describe(
                description="cycles between two TrackingStatistics and monitor ControllerStates (>= 1)",
                read_only=True,
            ),
        )

        self._state_qos = newest_state_qos(self.get_parameter("state_reliability").value)
        user = self.get_parameter("user").value or None
        self._model = load_robot_model(user=user)
        gains = load_gains()
        period = float(self.get_parameter("control_period_s").value)
        if period > 0.0:
            gains = replace(gains, sampling_time_s=period)
        for joint_index, joint in enumerate(ACTUATED_JOINTS):
            for param, attr in GAIN_PARAMETERS.items():
                low, high = 0.0, float(getattr(gains.bounds, f"{attr}_max"))
                self.declare_parameter(
                    f"{joint}.{param}",
                    float(getattr(gains, attr)[joint_index]),
                    describe(
                        description=f"{param} of {joint} (Table II); refused outside [{low}, {high}]",
                        floating_point_range=[FloatingPointRange(from_value=float(low), to_value=float(high))],
                    ),
                )
                value = float(self.get_parameter(f"{joint}.{param}").value)
                gains = gains.with_joint(joint, **{attr: value})
        self._controller = JointController(
            self._model,
            gains,
            controller=self.get_parameter("controller").value,
            gravity=self.get_parameter("gravity").value,
            derivative=self.get_parameter("derivative").value,
            watchdog_timeout_s=float(self.get_parameter("watchdog_timeout_s").value),
            safe_state=self.get_parameter("safe_state").value,
            transfer_time_s=float(self.get_parameter("transfer_time_s").value),
        )
        self._reference = None  # ReferenceQueue, made at the first state (needs the pose)
        self._pending_segments = []
        # [steady-clock reception time s, serialized message or parsed (segment, start_now),
        # CPU s so far] of each /exo/trajectory message received while the loop runs, parsed
        # after the command of one on-time cycle and checked after the next (_admit_received).
        self._received_trajectories = []
        self._admission_delay = AdmissionDelayMeter()
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._index = None  # joint order of the incoming JointState
        self._index_names = None
        self._last_arrival = None  # steady-clock time of the last state, s
        self._last_stamp = None
        self._stats = {
            "states": 0,
            "rejected_states": 0,
            "late_cycles": 0,
            "max_cycle_s": 0.0,
            "sum_cycle_s": 0.0,
            "trajectories_accepted": 0,
            "trajectories_refused": 0,
            "trajectory_cpu_max_s": 0.0,
        }
        self._window = (time.monotonic(), 0)
        self._rate_hz = 0.0

        decimation = int(self.get_parameter("statistics_decimation").value)
        if decimation < 1:
            raise ValueError(f"statistics_decimation must be >= 1, got {decimation}")
        self._decimation = decimation
        self._tracking = TrackingAccumulator(len(ACTUATED_JOINTS))
        self._last_safety_state = None
        # Per-cycle readers (the plant's side, the recorder) must see every sample: the
        # publishers keep a long history (exo_planning.qos). The state subscription keeps
        # only the newest state: a controller that fell behind answers the pose the arm is
        # in, never a backlog of poses it has left (in lockstep one state is in flight at a
        # time, so none is lost); in real time it may be best effort (newest_state_qos).
        self._cmd_pub = self.create_publisher(JointCommand, "exo/joint_commands", every_sample_qos())
        self._state_pub = self.create_publisher(ControllerState, "exo/controller_state", every_sample_qos())
        self._monitor_pub = self.create_publisher(ControllerState, "exo/controller/monitor", 10)
        # Latched: a scorer that matches late (or restarts) receives the latest totals at once,
        # so it knows the window's opening and the safety state without waiting for a cycle.
        self._tracking_pub = self.create_publisher(
            TrackingStatistics, "exo/controller/tracking", latched_qos(TRACKING_HISTORY)
        )
        self._diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        self.create_subscription(JointState, "joint_states", self._on_joint_state, self._state_qos)
        # Raw: a message's size is checked before it is deserialized (exo_planning.admission).
        self.create_subscription(JointTrajectory, "exo/trajectory", self._on_trajectory, 10, raw=True)
        self.create_subscription(Bool, "exo/estop", self._on_estop_topic, 10)
        self.create_service(SetControlMode, "exo/controller/set_mode", self._on_set_mode)
        self.create_service(Trigger, "exo/controller/estop", self._on_estop_service)
        self.create_service(Trigger, "exo/controller/reset", self._on_reset)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        timeout = float(self.get_parameter("watchdog_timeout_s").value)
        self.create_timer(max(timeout / 4.0, 0.005), self._check_watchdog, clock=steady)
        self.create_timer(
            float(self.get_parameter("diagnostics_period_s").value), self._publish_diagnostics, clock=steady
        )

        self._cmd = JointCommand(name=list(ACTUATED_JOINTS))
        self._state_msg = ControllerState(joint_names=list(ACTUATED_JOINTS))
        self._tracking_msg = TrackingStatistics(joint_names=list(ACTUATED_JOINTS))
        self._announce_tracking()
        self._warm_admission()
        self.get_logger().info(
            f"joint controller: {self._controller.controller}, gravity {self._controller.gravity_mode}, "
            f"T_s {self._controller.sampling_time_s * 1e3:.2f} ms"
        )

    # --- the control cycle ----------------------------------------------------------------
    def _joint_order(self, names) -> np.ndarray | None:
        if names == self._index_names:
            return self._index
        try:
            index = np.array(joint_order(names))
        except JointOrderError:
            return None
        self._index, self._index_names = index, list(names)
        return index

    def _on_joint_state(self, msg: JointState, info: dict):
        arrival = time.monotonic()
        received_ns = info.get("received_timestamp") or 0  # system clock, 0 if rmw gives none
        if self._admission_delay.pending:  # did this state wait on a trajectory's admission?
            self._admission_delay.state_received(received_ns)
        index = self._joint_order(list(msg.name))
        n = len(msg.name)
        if index is None or len(msg.position) != n or len(msg.velocity) != n:
            self._stats["rejected_states"] += 1
            self.get_logger().error(
                f"joint state rejected: needs {list(ACTUATED_JOINTS)} with position and velocity, got names "
                f"{list(msg.name)}, {len(msg.position)} positions, {len(msg.velocity)} velocities",
                throttle_duration_sec=1.0,
            )
            return
        t = stamp_to_seconds(msg.header.stamp)
        if t == self._last_stamp:
            # The same state again (the simulator repeats its first state until answered):
            # answer it with the same command, never a second cycle of the law.
            self._cmd_pub.publish(self._cmd)
            return
        q = np.asarray(msg.position, dtype=float)[index]
        dq = np.asarray(msg.velocity, dtype=float)[index]
        if self._reference is None:
            hold = q if np.all(np.isfinite(q)) else np.zeros(3)
            self._reference = ReferenceQueue(hold)
            for segment, start_now in self._pending_segments:
                self._reference.add(segment, start_now)
            self._pending_segments.clear()
            self._controller.set_reference(self._reference)
        out = self._controller.compute(t, q, dq)
        self._last_arrival, self._last_stamp = arrival, t
        self._tracking.add(out.error, out.safety_state == "ok")
        self._publish(msg.header.stamp, out, cycle=True)
        cycle = time.monotonic() - arrival
        stats = self._stats
        stats["states"] += 1
        stats["sum_cycle_s"] += cycle
        stats["max_cycle_s"] = max(stats["max_cycle_s"], cycle)
        period = self._controller.sampling_time_s
        if cycle > period:
            stats["late_cycles"] += 1
        if self._received_trajectories:
            since_reception = (time.time_ns() - received_ns) * 1e-9 if received_ns else cycle
            if admit_now(since_reception, time.monotonic() - self._received_trajectories[0][0], period):
                self._admit_received(steps=1)  # one step per cycle: the next state is half a period away

    def _publish(self, stamp, out, cycle: bool = False) -> None:
        """The command and the ControllerState of `out`; every statistics_decimation-th cycle,
        and whenever the safety state changes, the monitor copy and the tracking totals too."""
        cmd = self._cmd
        cmd.header.stamp = stamp
        cmd.effort = out.effort_nm.tolist()
        self._cmd_pub.publish(cmd)
        state = self._state_msg
        state.header.stamp = stamp
        for name in CONTROLLER_STATE_FIELDS:
            setattr(state, name, getattr(out, name).tolist())
        state.controller = out.controller
        state.gravity = out.gravity_mode
        state.safety_state = out.safety_state
        state.safety_reason = out.safety_reason
        self._state_pub.publish(state)
        changed = out.safety_state != self._last_safety_state
        if changed and self._last_safety_state is not None:  # every transition is in the log
            transition = f"safety state {self._last_safety_state} -> {out.safety_state}"
            if out.safety_state == "ok":  # one call site per severity (rclpy's rule)
                self.get_logger().info(f"{transition}: the law again")
            else:
                self.get_logger().warning(f"{transition}: {out.safety_reason}")
        if changed or (cycle and self._tracking.cycles % self._decimation == 0):
            self._last_safety_state = out.safety_state
            self._monitor_pub.publish(state)
            self._publish_tracking(stamp, out)

    def _publish_tracking(self, stamp, out) -> None:
        totals = self._tracking.totals(stamp_to_seconds(stamp), self._controller.status.counters["watchdog_trips"])
        msg = self._tracking_msg
        msg.header.stamp = stamp
        msg.cycles = totals.cycles
        msg.scored_cycles = totals.scored_cycles
        msg.sum_squared_error = totals.sum_squared_error.tolist()
        msg.cycles_not_ok = totals.cycles_not_ok
        msg.watchdog_trips = totals.watchdog_trips
        msg.reference_position = out.reference_position.tolist()
        msg.reference_velocity = out.reference_velocity.tolist()
        msg.safety_state = out.safety_state
        msg.safety_reason = out.safety_reason
        self._tracking_pub.publish(msg)

    def _announce_tracking(self) -> None:
        """The totals now, outside a cycle: at start-up (no cycle yet: zero counts, stamp 0,
        no reference) and when the safety state changes by a request (e-stop, reset) while no
        state may come to publish it, as in lockstep before the simulator starts."""
        out = self._controller.last_output
        status = self._controller.status
        if out is None:
            stamp = seconds_to_stamp(self._last_stamp or 0.0)
            totals = self._tracking.totals(self._last_stamp or 0.0, status.counters["watchdog_trips"])
            msg = self._tracking_msg
            msg.header.stamp = stamp
            msg.cycles, msg.scored_cycles = totals.cycles, totals.scored_cycles
            msg.sum_squared_error = totals.sum_squared_error.tolist()
            msg.cycles_not_ok, msg.watchdog_trips = totals.cycles_not_ok, totals.watchdog_trips
            msg.reference_position = [float("nan")] * len(ACTUATED_JOINTS)
            msg.reference_velocity = [float("nan")] * len(ACTUATED_JOINTS)
            msg.safety_state, msg.safety_reason = status.state, status.reason
            self._tracking_pub.publish(msg)
        else:
            out = replace(out, safety_state=status.state, safety_reason=status.reason)
            self._publish_tracking(seconds_to_stamp(self._last_stamp), out)
        self._last_safety_state = status.state

    def _state_time_now(self) -> float | None:
        """Now on the joint states' time line (s): the last stamp plus the steady time since
        it arrived; None before the first state."""
        if self._last_arrival is None:
            return None
        return self._last_stamp + (time.monotonic() - self._last_arrival)

    def _check_watchdog(self):
        if self._received_trajectories and self._loop_idle():
            self._admit_received()
        now = self._state_time_now()
        if now is None:
            return
        out = self._controller.check_watchdog(now)
        if out is not None:
            self.get_logger().warning(f"{out.safety_reason}; output {out.safety_state}", throttle_duration_sec=1.0)
            self._publish(seconds_to_stamp(max(now, 0.0)), out)

    # --- references -----------------------------------------------------------------------
    def _on_trajectory(self, data: bytes):
        """A /exo/trajectory message (serialized). While states stream it waits for the command
        of the next cycle that is on time (exo_control.admission_delay.admit_now), so that its
        parse and admission fall in the idle part of a period, never between a state's
        arrival and its answer; with no state for LOOP_IDLE_PERIODS (no loop running) it is
        admitted at once. Segments are sent ahead of their start (the sequencer's lookahead_s, 0.5 s),
        so the wait (at most MAX_WAIT_PERIODS) changes no reference; a stop (stamp 0, start
        now) starts that much later at most. A message left waiting when the states stop is
        admitted by the watchdog's timer."""
        self._received_trajectories.append([time.monotonic(), data, 0.0])
        if self._loop_idle():
            self._admit_received()

    def _loop_idle(self) -> bool:
        """No state for LOOP_IDLE_PERIODS control periods (or none yet): no loop is running,
        no cycle waits on this thread (a loaded machine's loop pauses for a few periods)."""
        idle_after_s = LOOP_IDLE_PERIODS * self._controller.sampling_time_s
        return self._last_arrival is None or time.monotonic() - self._last_arrival > idle_after_s

    def _admit_received(self, steps: int | None = None) -> None:
        """Admit (exo_planning.admission) and queue the received trajectories, oldest first,
        or refuse each with the reason, in at most `steps` steps (None: all); a message takes
        two, its parse and its check. The CPU time each message took, and the delay the
        steps caused the next state (exo_control.admission_delay), are in /diagnostics."""
        window_start, cpu_start = time.time_ns(), time.thread_time()
        done = 0
        while self._received_trajectories and (steps is None or done < steps):
            done += 1
            entry = self._received_trajectories[0]
            started = time.thread_time()
            refusal = None
            try:
                if isinstance(entry[1], bytes):
                    entry[1] = parse_trajectory(entry[1])
                    entry[2] += time.thread_time() - started
                    continue
                segment, start_now = entry[1]
                check_trajectory(segment, start_now, self._model, self._reference_at())
            except (TrajectoryError, ReferenceQueueError, ValueError) as exc:
                refusal = exc
            self._received_trajectories.pop(0)
            self._note_trajectory_cpu(entry[2] + time.thread_time() - started)
            if refusal is not None:
                self._stats["trajectories_refused"] += 1
                self.get_logger().error(f"trajectory refused: {refusal}")
                continue
            self._stats["trajectories_accepted"] += 1
            if self._reference is None:
                self._pending_segments.append((segment, start_now))
            else:
                self._reference.add(segment, start_now)
        self._admission_delay.admitted(window_start, time.time_ns(), time.thread_time() - cpu_start)

    def _warm_admission(self) -> None:
        """Admit (and drop) a trajectory holding the middle of the range, and refuse one that
        leaves it: the first real message then pays no first-call cost (type support, numpy
        paths, the refusal's formatting)."""
        middle = self._model.position_limits_rad.mean(axis=1)
        msg = JointTrajectory(joint_names=list(ACTUATED_JOINTS))
        msg.points = [JointTrajectoryPoint(positions=middle.tolist()), JointTrajectoryPoint(positions=middle.tolist())]
        msg.points[1].time_from_start.sec = 1
        self._admit(serialize_message(msg))
        msg.points[1].positions = (self._model.position_limits_rad[:, 1] + 1.0).tolist()
        try:
            self._admit(serialize_message(msg))
        except ValueError:
            pass

    def _note_trajectory_cpu(self, cpu: float) -> None:
        self._stats["trajectory_cpu_max_s"] = max(self._stats["trajectory_cpu_max_s"], cpu)
        self.get_logger().debug(f"trajectory handled in {cpu * 1e3:.3f} ms of CPU")

    def _reference_at(self):
        """reference_at(segment, start_now) for check_trajectory: the reference position in
        force where the segment starts (now for a stop); None before the first state."""
        reference = self._reference
        if reference is None:
            return None

        def reference_at(segment, start_now):
            return reference.position_at(self._last_stamp if start_now else segment.start_time_s)

        return reference_at

    def _admit(self, data: bytes):
        """(segment, start_now) of a serialized JointTrajectory the arm can follow; ValueError
        with the reason otherwise."""
        return admit_trajectory(data, self._model, self._reference_at())

    # --- modes, gains, e-stop -------------------------------------------------------------
    def _on_set_mode(self, request, response):
        try:
            self._controller.set_mode(controller=request.controller or None, gravity=request.gravity or None)
            response.accepted, response.reason = True, ""
            self.get_logger().info(
                f"mode: controller {self._controller.controller}, gravity {self._controller.gravity_mode}"
            )
        except ModeError as exc:
            response.accepted, response.reason = False, str(exc)
            self.get_logger().warning(f"set_mode refused: {exc}")
        response.controller = self._controller.controller
        response.gravity = self._controller.gravity_mode
        if response.accepted:
            self._sync_mode_parameters()
        return response

    def _sync_mode_parameters(self) -> None:
        """Make the controller/gravity parameters show the active mode (no-op in the callback)."""
        wanted = {"controller": self._controller.controller, "gravity": self._controller.gravity_mode}
        changed = [Parameter(k, value=v) for k, v in wanted.items() if self.get_parameter(k).value != v]
        if changed:
            self.set_parameters(changed)

    def _on_set_parameters(self, params) -> SetParametersResult:
        gains = self._controller.gains
        kind, mode = None, None
        try:
            for p in params:
                joint, _, gain = p.name.partition(".")
                if joint in ACTUATED_JOINTS and gain in GAIN_PARAMETERS:
                    value = p.value
                    if not isinstance(value, (int, float)) or isinstance(value, bool):
                        raise GainError(f"{p.name}: expected a number, got {value!r}")
                    gains = gains.with_joint(joint, **{GAIN_PARAMETERS[gain]: float(value)})
                elif p.name == "controller":
                    kind = p.value
                elif p.name == "gravity":
                    mode = p.value
                elif p.name in ("safe_state", "watchdog_timeout_s", "transfer_time_s", "diagnostics_period_s"):
                    raise GainError(f"{p.name} can only be set at start-up")
            if kind is not None or mode is not None:
                self._controller.set_mode(controller=kind, gravity=mode)
            if gains is not self._controller.gains:
                self._controller.set_gain_set(gains)
        except (GainError, ModeError, ControllerInputError) as exc:
            self.get_logger().warning(f"parameter change refused: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _on_estop_topic(self, msg: Bool):
        if msg.data:
            self._controller.estop("e-stop topic")
            self._announce_tracking()
            self.get_logger().error("E-STOP (topic): zero torque, latched until /exo/controller/reset")

    def _on_estop_service(self, request, response):
        self._controller.estop("e-stop service")
        self._announce_tracking()
        self.get_logger().error("E-STOP (service): zero torque, latched until /exo/controller/reset")
        response.success, response.message = True, "e-stop latched: zero torque until reset"
        return response

    def _on_reset(self, request, response):
        # The controller re-bases at the next state: it tells the ReferenceQueue to hold the
        # measured (last finite) pose, dropping queued segments. (Holding last_output.position
        # here, as before, raised and killed the node when the last state had a NaN in it.)
        before = self._controller.status.state
        self._controller.reset()
        self._announce_tracking()
        response.success = True
        response.message = f"reset from {before}: holding the measured pose"
        self.get_logger().info(response.message)
        return response

    # --- diagnostics ----------------------------------------------------------------------
    def _publish_diagnostics(self):
        start, count = self._window
        now = time.monotonic()
        states = self._stats["states"]
        self._rate_hz = (states - count) / max(now - start, 1e-9)
        self._window = (now, states)
        status = self._controller.status
        diag = DiagnosticStatus(name=CONTROLLER_STATUS_NAME, hardware_id="exoskeleton")
        diag.level = DiagnosticStatus.OK if status.state == "ok" else DiagnosticStatus.ERROR
        diag.message = status.state if not status.reason else f"{status.state}: {status.reason}"
        mean = self._stats["sum_cycle_s"] / states if states else 0.0
        values = {
            "rate_hz": f"{self._rate_hz:.1f}",
            "states": str(states),
            "rejected_states": str(self._stats["rejected_states"]),
            "late_cycles": str(self._stats["late_cycles"]),
            "trajectories_accepted": str(self._stats["trajectories_accepted"]),
            "trajectories_refused": str(self._stats["trajectories_refused"]),
            # CPU time of the worst /exo/trajectory message (parse and admission), ms
            "trajectory_cpu_max_ms": f"{self._stats['trajectory_cpu_max_s'] * 1e3:.3f}",
            # the most a state waited on an admission: the admission's CPU after its arrival, ms
            "trajectory_delay_max_ms": f"{self._admission_delay.max_delay_s * 1e3:.3f}",
            "cycle_mean_us": f"{mean * 1e6:.1f}",
            "cycle_max_us": f"{self._stats['max_cycle_s'] * 1e6:.1f}",
            "controller": self._controller.controller,
            "gravity": self._controller.gravity_mode,
        }
        values.update({k: str(v) for k, v in status.counters.items()})
        diag.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[diag])
        now = self._state_time_now()
        array.header.stamp = self.get_clock().now().to_msg() if now is None else seconds_to_stamp(max(now, 0.0))
        self._diag_pub.publish(array)


def main(args=None) -> int:
    from exo_planning.trajectory import warm

    warm()  # the compiled sampler of the trajectory admission loads now, not at the first message
    return run_nodes(
        JointControllerNode,
        args,
        program="joint_controller",
        refused=(ValueError, InvalidParameterValueException),
        refused_status=2,
        freeze_gc=True,
    )


if __name__ == "__main__":
    sys.exit(main())
