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
- realtime: a steady-clock timer steps every control period like hardware; the command in
  force is the newest received; a step whose answering command has not arrived is late.

Stale-command policy (both modes): the last valid command stays in force for at most
stale_command_limit_s of sim time, after which the simulated driver applies zero torque
(goes limp), as the firmware's watchdog does. Bad commands (unknown or missing joint names,
wrong length, NaN or inf) are rejected with a logged reason and do not replace the last
valid command.

The physics is exo_sim.simulator.ExoSimulator, the same object the offline runner uses.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from exo_msgs.msg import GloveCommand, GloveState, JointCommand
from exo_msgs.srv import InjectDisturbance, ResetSim, SetPayload
from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model
from exo_planning.tasks import TaskError, load_task
from exo_sim.scene import GloveSchedule, apply_scene, task_scene
from exo_sim.simulator import CommandError, ExoSimulator, SimulatorError, load_sim_config

MODES = ("lockstep", "realtime")
GLOVE_STATE_PERIOD_S = 0.1


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class SimNode(Node):
    def __init__(self):
        super().__init__("exo_sim")
        d = ParameterDescriptor
        self.declare_parameter("mode", "lockstep", d(description="lockstep | realtime", read_only=True))
        self.declare_parameter("control_period_s", 0.002, d(description="control period T_s, s", read_only=True))
        self.declare_parameter("seed", 0, d(description="seed of every random effect", read_only=True))
        self.declare_parameter("autostart", True, d(description="start stepping at once (else /exo/sim/start)"))
        self.declare_parameter("task", "drinking", d(description="task whose scene (bottle, mouth) is set up"))
        self.declare_parameter(
            "initial_pose", [0.0], d(description="start pose, rad (3 values; default: the task's initial pose)")
        )
        self.declare_parameter("user", "", d(description="user profile (config/users)", read_only=True))
        self.declare_parameter("sim_config", "", d(description="sim.yaml path (default: the package's)"))
        self.declare_parameter("command_timeout_s", 1.0, d(description="lockstep: wall time to wait for a command, s"))
        self.declare_parameter(
            "stale_command_limit_s", 0.05, d(description="sim time a stale command stays in force before limp, s")
        )
        self._mode = self.get_parameter("mode").value
        if self._mode not in MODES:
            raise ValueError(f"mode {self._mode!r}: choose one of {', '.join(MODES)}")
        self._period = float(self.get_parameter("control_period_s").value)
        self._period_ns = int(round(self._period * 1e9))
        self._timeout = float(self.get_parameter("command_timeout_s").value)
        self._stale_limit = float(self.get_parameter("stale_command_limit_s").value)

        model = load_robot_model(user=self.get_parameter("user").value or None)
        sim_config, uncertainty = load_sim_config(self.get_parameter("sim_config").value or None)
        sim_config = replace(sim_config, control_period_s=self._period)
        self._sim = ExoSimulator(model, uncertainty, sim_config, n_trials=1, seed=int(self.get_parameter("seed").value))
        try:
            self._scene = task_scene(load_task(self.get_parameter("task").value, model))
        except TaskError as exc:
            raise ValueError(f"parameter task: {exc}") from exc
        pose = list(self.get_parameter("initial_pose").value)
        self._initial_pose = np.array(pose if len(pose) == 3 else self._scene.initial_pose, dtype=float)
        self._measurement = self._reset(self._initial_pose, t0=0.0)

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._state_pub = self.create_publisher(JointState, "/joint_states", reliable)
        self._clock_pub = self.create_publisher(ClockMsg, "/clock", 10)
        self._glove_pub = self.create_publisher(GloveState, "/exo/glove/state", 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(JointCommand, "/exo/joint_commands", self._on_command, reliable)
        self.create_subscription(GloveCommand, "/exo/glove/command", self._on_glove, 10)
        self.create_service(Trigger, "/exo/sim/start", self._on_start)
        self.create_service(ResetSim, "/exo/sim/reset", self._on_reset)
        self.create_service(SetPayload, "/exo/sim/set_payload", self._on_set_payload)
        self.create_service(InjectDisturbance, "/exo/sim/inject_disturbance", self._on_disturbance)

        self._state_msg = JointState(name=list(ACTUATED_JOINTS))
        self._clock_msg = ClockMsg()
        self._glove_schedule = GloveSchedule()
        self._last_valid_command = np.zeros(3)
        self._last_valid_time = 0.0  # sim time of the state the last valid command answered
        self._awaiting_ns = None  # stamp of the published state awaiting its command (lockstep)
        self._answered = True  # realtime: the newest command answers the last state
        self._published_at = 0.0
        self._last_glove = None
        self._counts = {"steps": 0, "timeouts": 0, "late_commands": 0, "rejected_commands": 0, "stale_commands": 0}
        self._running = False
        self._wall_start = None
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._clock_timer = self.create_timer(0.1, self._publish_idle_clock, clock=steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        if self._mode == "lockstep":
            self.create_timer(min(0.01, self._timeout / 4), self._check_timeout, clock=steady)
        else:
            self._step_timer = self.create_timer(self._period, self._realtime_tick, clock=steady, autostart=False)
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
        if not self._running:
            self._publish_clock(int(round(self._sim.time_s * 1e9)))

    def _autostart_when_subscribed(self):
        if self._state_pub.get_subscription_count() > 0 or self._mode == "realtime":
            self._start_timer.cancel()
            self._start()

    def _start(self) -> bool:
        if self._running:
            return False
        self._running = True
        self._wall_start = time.monotonic()
        self._clock_timer.cancel()
        if self._mode == "lockstep":
            self._publish_state(self._measurement)
        else:
            self._publish_state(self._measurement)
            self._step_timer.reset()
        return True

    def _on_start(self, request, response):
        started = self._start()
        response.success = True
        response.message = "started" if started else "already running"
        return response

    # --- stepping ---------------------------------------------------------------------------
    def _publish_clock(self, ns: int):
        self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = divmod(ns, 1_000_000_000)
        self._clock_pub.publish(self._clock_msg)

    def _publish_state(self, m) -> None:
        ns = int(round(m.time_s * 1e9))
        msg = self._state_msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        msg.position = m.position_rad[0].tolist()
        msg.velocity = m.velocity_rad_s[0].tolist()
        msg.effort = m.effort_nm[0].tolist()
        self._publish_clock(ns)
        self._state_pub.publish(msg)
        self._awaiting_ns = ns
        self._answered = False
        self._published_at = time.monotonic()
        self._publish_glove_state(force=False)

    def _command_in_force(self) -> np.ndarray:
        """The stale-command policy: the last valid command, or zero once it is too old."""
        if self._sim.time_s - self._last_valid_time > self._stale_limit + 1e-12:
            return np.zeros(3)
        return self._last_valid_command

    def _step(self, effort) -> None:
        self._apply_glove_commands()
        try:
            self._measurement = self._sim.step(effort)
        except SimulatorError as exc:
            self.get_logger().fatal(f"simulation diverged: {exc}")
            raise
        self._counts["steps"] += 1
        self._publish_state(self._measurement)

    def _on_command(self, msg: JointCommand):
        effort = self._parse_command(msg)
        if effort is None:
            return
        ns = stamp_ns(msg.header.stamp)
        if ns != self._awaiting_ns or self._answered:
            self._counts["stale_commands"] += 1
            return
        self._last_valid_command = effort
        self._last_valid_time = self._sim.time_s
        self._answered = True
        if self._mode == "lockstep" and self._running:
            self._step(effort)

    def _parse_command(self, msg: JointCommand):
        names = list(msg.name)
        reason = ""
        if sorted(names) != sorted(ACTUATED_JOINTS):
            reason = f"joint names {names} are not {list(ACTUATED_JOINTS)}"
        elif len(msg.effort) != len(names):
            reason = f"{len(msg.effort)} efforts for {len(names)} joints"
        else:
            effort = np.array([msg.effort[names.index(j)] for j in ACTUATED_JOINTS], dtype=float)
            if not np.all(np.isfinite(effort)):
                reason = f"non-finite effort {effort.tolist()}"
        if reason:
            self._counts["rejected_commands"] += 1
            self.get_logger().error(
                f"command rejected: {reason}; the previous command stays in force for at most {self._stale_limit} s",
                throttle_duration_sec=1.0,
            )
            return None
        try:
            self._sim.set_command(effort)  # the simulator's own validation
        except CommandError as exc:
            self._counts["rejected_commands"] += 1
            self.get_logger().error(f"command rejected: {exc}", throttle_duration_sec=1.0)
            return None
        return effort

    def _check_timeout(self):
        if not self._running or self._answered:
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
        if not self._answered:
            self._counts["late_commands"] += 1
        self._step(self._command_in_force())

    # --- glove ------------------------------------------------------------------------------
    def _on_glove(self, msg: GloveCommand):
        if msg.command not in (GloveCommand.OPEN, GloveCommand.CLOSE):
            self.get_logger().error(f"glove command rejected: unknown command {msg.command}")
            return
        self._glove_schedule.add(stamp_ns(msg.header.stamp), msg.command == GloveCommand.CLOSE)

    def _apply_glove_commands(self) -> None:
        if self._glove_schedule.apply_due(self._sim):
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
            if request.position:
                names = list(request.name) or list(ACTUATED_JOINTS)
                pose = np.array([request.position[names.index(j)] for j in ACTUATED_JOINTS], dtype=float)
            else:
                pose = self._initial_pose
            self._measurement = self._reset(pose, t0=self._sim.time_s)
        except (ValueError, IndexError, SimulatorError) as exc:
            response.success, response.message = False, f"reset refused: {exc}"
            return response
        self._last_valid_command = np.zeros(3)
        self._glove_schedule.clear()
        if self._running:
            self._publish_state(self._measurement)
        response.success, response.message = True, f"reset to {np.round(pose, 4).tolist()} rad"
        return response

    def _on_set_payload(self, request, response):
        try:
            if request.attach_now:
                self._sim.set_payload(request.mass)
            else:
                mass = float(request.mass)
                if not (np.isfinite(mass) and mass >= 0.0):
                    raise ValueError(f"payload mass must be finite and >= 0 kg, got {request.mass}")
                bottle = self._sim.bottle  # the bottle the glove will pick up next
                bottle.full_mass_kg[:] = mass
                bottle.mass_kg[:] = np.where(bottle.held, bottle.mass_kg, mass)
            response.success, response.message = True, f"payload {request.mass} kg"
        except (ValueError, AttributeError, SimulatorError) as exc:
            response.success, response.message = False, str(exc)
        return response

    def _on_disturbance(self, request, response):
        try:
            names = list(request.name) or list(ACTUATED_JOINTS)
            torque = np.array([request.torque[names.index(j)] for j in ACTUATED_JOINTS], dtype=float)
            self._sim.inject_disturbance(torque, request.duration)
            response.success, response.message = True, f"{torque.tolist()} N m for {request.duration} s"
        except (ValueError, IndexError, SimulatorError) as exc:
            response.success, response.message = False, str(exc)
        return response

    # --- diagnostics ------------------------------------------------------------------------
    def _publish_diagnostics(self):
        wall = time.monotonic() - self._wall_start if self._wall_start else 0.0
        status = DiagnosticStatus(name="exo_sim: simulated exoskeleton", hardware_id="exo_sim")
        problems = self._counts["timeouts"] + self._counts["rejected_commands"]
        status.level = DiagnosticStatus.OK if problems == 0 else DiagnosticStatus.WARN
        status.message = f"{self._mode}, t = {self._sim.time_s:.2f} s"
        values = {
            "mode": self._mode,
            "sim_time_s": f"{self._sim.time_s:.3f}",
            "real_time_factor": f"{self._sim.time_s / wall:.3f}" if wall > 0 else "0",
            "payload_kg": f"{float(self._sim.payload_kg[0]):.3f}",
            **{k: str(v) for k, v in self._counts.items()},
        }
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self._state_msg.header.stamp
        self._diag_pub.publish(msg)


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = SimNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
