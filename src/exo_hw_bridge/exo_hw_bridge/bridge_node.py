"""Serial bridge node: the exoskeleton's Arduino Due (or the emulated device) as ROS topics.

Interfaces (docs/interfaces.md; behaviour in README.md "Bridge node" and bridge_core.py):
  pub  /joint_states         sensor_msgs/JointState   the three actuated joints: position rad,
                                                      velocity rad/s, effort N m (applied driver
                                                      command); stamp = sample time (device clock
                                                      mapped to the node's clock)
  pub  /exo/glove/state      exo_msgs/GloveState      on every device GLOVE_STATE (switch, 10 Hz)
  pub  /exo/estop            std_msgs/Bool            true when the device e-stopped or faulted
  pub  /diagnostics          diagnostic_msgs/DiagnosticArray  link health
  sub  /exo/joint_commands   exo_msgs/JointCommand    effort N m -> TORQUE_CMD driver counts
  sub  /exo/glove/command    exo_msgs/GloveCommand    OPEN/CLOSE -> GLOVE_CMD at its stamp
  sub  /exo/estop            std_msgs/Bool            true -> device ESTOP (latched)
  srv  /exo/bridge/reset     std_srvs/Trigger         ESTOP_RESET: release the e-stop latch
  lifecycle (lifecycle_msgs, /serial_bridge/change_state, `ros2 lifecycle set`):
    configure   open the port and check the device: FIRMWARE_VERSION compatible, every
                parameter acknowledged within configure_timeout_s; else the transition
                fails, the port is closed again and the reason is logged
    activate    commands reach the device; ENABLE (acknowledged, or the transition fails),
                and again after a device watchdog trip while commands stream; with an
                e-stop latched the motors stay off until /exo/bridge/reset
    deactivate  commands withheld, DISABLE: the device is limp within its watchdog period
    cleanup     close the port;  shutdown: deactivate and close, from any state
  With autostart (parameter) the node configures itself, retrying every
  reconnect_interval_s until a device answers, then activates.

Threads: a reader thread blocks on the serial port (transport.wait_readable) and publishes
each joint state as soon as it is decoded (a timer-polled reader would add up to one timer
period to every control cycle, doc/protocol.md section 9); the executor thread runs the
subscriptions, services and the diagnostics timer. Both go through exo_hw_bridge.bridge_core
.BridgeCore, which holds a lock; torque commands are written from the subscription callback
at once. rclpy holds the GIL through rcl_publish, so a publish that blocks inside DDS stops
both threads (seen at start-up: 0.33 s, docs/benchmarks.md "The real-time serial path").
"""

from __future__ import annotations

import sys
import threading
import time
import traceback

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger

from exo_hw_bridge.bridge_core import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    LOG_ERROR,
    LOG_WARN,
    BridgeCore,
    BridgeError,
    order_efforts,
)
from exo_hw_bridge.calibration import CalibrationError, load_bridge_config
from exo_hw_bridge.link_verdict import BRIDGE_STATUS_NAME
from exo_hw_bridge.protocol import AckResult
from exo_hw_bridge.transport import SerialTransport, TransportError
from exo_msgs.msg import GloveCommand, GloveState, JointCommand
from exo_planning.qos import event_qos, every_sample_qos
from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model
from exo_planning.spinning import run_nodes
from exo_planning.stamps import split_ns, stamp_to_ns

#: How long a service or a transition waits for the device's ACK, s.
SERVICE_ACK_TIMEOUT_S = 1.0
#: How often a transition waiting for the device looks again, s.
READY_POLL_S = 0.01
#: Reader thread: longest wait for input before the timers (acks, enable, glove) run, s.
READER_WAIT_S = 0.005
#: /exo/joint_commands: only the newest command is written (an older one is already superseded);
#: best effort, which matches a reliable or a best-effort controller.
LATEST_COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
#: The node's duration parameters, s, all read-only: (name, default, description, lowest,
#: highest). None: bridge.yaml's link section gives the default.
# fmt: off
DURATION_PARAMETERS = (
    ("stale_timeout_s", None, "host watchdog: no joint state for this long = stale", 0.001, 10.0),
    ("reconnect_interval_s", None, "time between re-open attempts of a lost port", 0.01, 60.0),
    ("configure_timeout_s", 2.0, "configure: time an open port has to show a compatible, configured device", 0.05, 60.0),
    ("command_timeout_s", 0.1, "a command stream counts as live this long after the last JointCommand", 0.001, 10.0),
    ("ack_timeout_s", 0.05, "resend an acknowledged command after this long without ACK", 0.001, 10.0),
    ("max_state_age_s", 0.1, "joint states older than this when read (a backlog after a stall) are dropped", 0.001, 10.0),
    ("diagnostics_period_s", 1.0, "/diagnostics period", 0.01, 60.0),
)
# fmt: on
_LEVELS = {LEVEL_OK: DiagnosticStatus.OK, LEVEL_WARN: DiagnosticStatus.WARN, LEVEL_ERROR: DiagnosticStatus.ERROR}


def glove_msg_state(requested: bool, output: bool) -> int:
    """GloveState.state from the device's request/output bits (the glove is on/off: no
    closing time is known on the wire, so CLOSING/OPENING mean a switch still deferred by the
    device's minimum switching time)."""
    if output:
        return GloveState.CLOSED if requested else GloveState.OPENING
    return GloveState.CLOSING if requested else GloveState.OPEN


class SerialBridge(LifecycleNode):
    def __init__(self):
        super().__init__("serial_bridge")
        d = ParameterDescriptor
        self.declare_parameter(
            "config", "", d(description="bridge.yaml path ('' = the package's config/bridge.yaml)", read_only=True)
        )
        self.declare_parameter(
            "user", "", d(description="user profile (config/users): robot.yaml torque limits", read_only=True)
        )
        user = self.get_parameter("user").value or None
        config = load_bridge_config(self.get_parameter("config").value or None, robot_model=load_robot_model(user=user))
        link = config.link
        self.declare_parameter(
            "port", link.port, d(description="serial port path ('' = bridge.yaml's link.port)", read_only=True)
        )
        self.declare_parameter(
            "baud",
            link.baudrate,
            d(
                description="line rate, baud (nominal for USB CDC)",
                read_only=True,
                integer_range=[IntegerRange(from_value=1200, to_value=12_000_000, step=1)],
            ),
        )
        self.declare_parameter(
            "autostart",
            False,
            d(
                description="configure (retrying until a device answers) and activate without a lifecycle manager",
                read_only=True,
            ),
        )
        from_link = {"stale_timeout_s": link.stale_timeout_s, "reconnect_interval_s": link.reconnect_interval_s}
        for name, default, description, low, high in DURATION_PARAMETERS:
            self.declare_parameter(
                name,
                float(from_link[name] if default is None else default),
                d(
                    description=f"{description}, s",
                    read_only=True,
                    floating_point_range=[FloatingPointRange(from_value=low, to_value=high)],
                ),
            )
        port = self.get_parameter("port").value or link.port
        self._port = port
        transport = SerialTransport(
            port,
            int(self.get_parameter("baud").value),
            reconnect_interval_s=float(self.get_parameter("reconnect_interval_s").value),
            stale_timeout_s=float(self.get_parameter("stale_timeout_s").value),
        )
        self._core = BridgeCore(
            transport,
            config,
            stamp_clock=lambda: self.get_clock().now().nanoseconds,
            auto_enable=False,
            active=False,
            command_timeout_s=float(self.get_parameter("command_timeout_s").value),
            ack_timeout_s=float(self.get_parameter("ack_timeout_s").value),
            max_state_age_s=float(self.get_parameter("max_state_age_s").value),
        )
        self._configure_timeout_s = float(self.get_parameter("configure_timeout_s").value)

        # Every state counts for the recorder, so the writer keeps the every-sample history; the
        # controller takes only the newest, best effort (`exo run` sets its state_reliability),
        # so it never waits for the repair of a state the arm has left.
        self._state_pub = self.create_publisher(JointState, "joint_states", every_sample_qos())
        self._glove_pub = self.create_publisher(GloveState, "exo/glove/state", event_qos())
        # A latched e-stop is announced again to every subscriber that matches later (a
        # restarted controller, a bridge restarted with a device fault pending): /exo/estop
        # stays volatile so that any publisher (a console, `ros2 topic pub`) reaches every
        # subscriber, and the latch holder re-announces instead of relying on durability.
        self._estop_pub = self.create_publisher(
            Bool, "exo/estop", 10, event_callbacks=PublisherEventCallbacks(matched=self._on_estop_matched)
        )
        self._diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", 10)
        self.create_subscription(JointCommand, "exo/joint_commands", self._on_command, LATEST_COMMAND_QOS)
        self.create_subscription(GloveCommand, "exo/glove/command", self._on_glove, 10)
        self._estop_topic = self.create_subscription(Bool, "exo/estop", self._on_estop, 10).topic_name
        self.create_service(Trigger, "exo/bridge/reset", self._on_reset)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(
            float(self.get_parameter("diagnostics_period_s").value), self._publish_diagnostics, clock=steady
        )
        self._state_msg = JointState(name=list(ACTUATED_JOINTS))

        self.failure: Exception | None = None  # set if the reader thread died
        self.reader_max_gap_s = 0.0  # longest time between two passes of the reader thread, s
        self._window_gap_s = 0.0  # the same since the previous /diagnostics, s
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._lifecycle = "unconfigured"
        autostart = bool(self.get_parameter("autostart").value)
        self.get_logger().info(
            f"serial bridge for {port}, stale after {transport.stale_timeout_s * 1e3:.0f} ms; "
            + ("autostart: configuring" if autostart else "unconfigured: waiting for configure")
        )
        self._autostart_timer = None
        self._last_failure = None
        if autostart:
            self._autostart_timer = self.create_timer(
                float(self.get_parameter("reconnect_interval_s").value), self._autostart, clock=steady
            )
            self._autostart()

    # --- the managed life cycle -------------------------------------------------------------
    def _autostart(self) -> None:
        """Configure, and on success activate: retried by the timer until both succeeded."""
        if self._lifecycle == "unconfigured":
            self.trigger_configure()
        if self._lifecycle == "inactive":
            self.trigger_activate()
        if self._lifecycle == "active" and self._autostart_timer is not None:
            self._autostart_timer.cancel()

    def _start_reader(self) -> None:
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name="serial_reader", daemon=True)
        self._reader.start()

    def _stop_reader(self) -> None:
        self._stop.set()
        if self._reader is not None and self._reader.is_alive() and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        self._reader = None

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        if not self._core.start():
            return self._configure_failed(f"cannot open {self._port}: {self._core.transport.last_error}")
        self._start_reader()  # it reads the version and acknowledges the parameters
        deadline = time.monotonic() + self._configure_timeout_s
        while (reason := self._core.device_ready()) is not None and time.monotonic() < deadline:
            time.sleep(READY_POLL_S)
        if reason is not None:
            return self._configure_failed(f"{reason} within {self._configure_timeout_s} s")
        fw = self._core.firmware
        self._lifecycle = "inactive"
        self.get_logger().info(
            f"configured: device on {self._port}, firmware {fw.major}.{fw.minor}.{fw.patch}; motors off until activate"
        )
        return TransitionCallbackReturn.SUCCESS

    def _configure_failed(self, reason: str) -> TransitionCallbackReturn:
        self._stop_reader()
        self._core.close()
        if self._autostart_timer is None:
            self.get_logger().error(f"configure failed: {reason}")
        elif reason != self._last_failure:  # retried every reconnect_interval_s: said once
            self.get_logger().warning(f"configure failed: {reason}; retrying")
        self._last_failure = reason
        return TransitionCallbackReturn.FAILURE

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        request = self._core.activate()
        if isinstance(request, str) and self._core.host_estop:
            # Active all the same: the latch keeps the motors off until /exo/bridge/reset,
            # and then they are enabled by the rules, as after any e-stop.
            self._lifecycle = "active"
            self.get_logger().warning(f"active, but the motors stay off: {request}")
            return TransitionCallbackReturn.SUCCESS
        answer = self._answer(request, Trigger.Response(), "enable")
        if not answer.success:
            self._core.deactivate()
            self.get_logger().error(f"activate failed: {answer.message}")
            return TransitionCallbackReturn.FAILURE
        self._lifecycle = "active"
        self.get_logger().info("active: motors enabled while torque commands stream")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._limp()
        self._lifecycle = "inactive"
        return TransitionCallbackReturn.SUCCESS

    def _limp(self) -> None:
        """Withhold every command and send DISABLE; the device watchdog makes it limp anyway."""
        answer = self._answer(self._core.deactivate(), Trigger.Response(), "disable")
        if answer.success:
            self.get_logger().info("inactive: motors disabled, commands withheld")
        else:
            self.get_logger().error(
                f"{answer.message}; no torque command is sent, so the device's watchdog "
                f"({self._core.config.device.watchdog_timeout_ms} ms) takes the motors off"
            )

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_reader()
        self._core.close()
        self._lifecycle = "unconfigured"
        self.get_logger().info(f"unconfigured: {self._port} closed")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release_device()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release_device()
        return TransitionCallbackReturn.SUCCESS

    def release_device(self) -> None:
        """Limp (if active) and closed: the end of any life cycle."""
        if self._lifecycle == "active":
            if self._reader is not None and self._reader.is_alive():
                self._limp()
            else:  # nothing reads the ACK any more (the context is gone): DISABLE is sent once
                self._core.deactivate()
        self._stop_reader()
        self._core.close()
        self._lifecycle = "unconfigured"

    # --- the reader thread ----------------------------------------------------------------
    def _read_loop(self):
        core = self._core
        last = time.monotonic()
        try:
            while not self._stop.is_set() and rclpy.ok():
                now = time.monotonic()
                # Longest time between two passes (at most READER_WAIT_S plus the work when
                # healthy): a stall of this process or of the machine shows here.
                self.reader_max_gap_s = max(self.reader_max_gap_s, now - last)
                self._window_gap_s = max(self._window_gap_s, now - last)
                last = now
                events = core.poll()
                self._publish_events(events)
                if not events.frames:
                    core.wait_readable(READER_WAIT_S)
        except Exception as exc:  # a bug here must not leave a node that silently publishes nothing
            if self._stop.is_set() or not rclpy.ok():
                return  # shutting down: the context went away under a publish
            self.failure = exc
            self.get_logger().fatal(f"serial reader failed: {exc!r}; shutting down\n{traceback.format_exc()}")
            rclpy.try_shutdown()

    def _publish_events(self, events):
        msg = self._state_msg
        for s in events.joint_states:
            msg.header.stamp.sec, msg.header.stamp.nanosec = split_ns(s.stamp_ns)
            msg.position = s.position_rad.tolist()
            msg.velocity = s.velocity_rad_s.tolist()
            msg.effort = s.effort_nm.tolist()
            self._state_pub.publish(msg)
        for g in events.glove_states:
            out = GloveState()
            out.header.stamp = self.get_clock().now().to_msg()
            out.state = glove_msg_state(g.requested, g.output)
            out.grip_strength = 1.0 if g.output else 0.0
            out.holding_object = False  # not sensed on this hardware
            out.payload_mass = 0.0  # unknown
            self._glove_pub.publish(out)
        logger = self.get_logger()
        for level, text in events.logs:
            if level == LOG_ERROR:
                logger.error(text)
            elif level == LOG_WARN:
                logger.warning(text)
            else:
                logger.info(text)
        if events.estop is not None:
            self._estop_pub.publish(Bool(data=True))

    # --- commands -------------------------------------------------------------------------
    def _on_command(self, msg: JointCommand):
        try:
            effort = order_efforts(msg.name, msg.effort)
        except BridgeError as exc:
            self._core.reject_command()
            self.get_logger().error(f"joint command rejected: {exc}", throttle_duration_sec=1.0)
            return
        self._core.command_torque(effort, stamp_to_ns(msg.header.stamp) or None)

    def _on_glove(self, msg: GloveCommand):
        if msg.command not in (GloveCommand.OPEN, GloveCommand.CLOSE):
            self.get_logger().error(f"glove command rejected: unknown command {msg.command}")
            return
        self._core.command_glove(msg.command == GloveCommand.CLOSE, stamp_to_ns(msg.header.stamp))

    def _on_estop_matched(self, info) -> None:
        if info.current_count_change > 0 and self._core.host_estop:
            self._estop_pub.publish(Bool(data=True))
            self.get_logger().info(f"e-stop ({self._core.estop_reason}) announced again to a new subscriber")

    def _on_estop(self, msg: Bool):
        if not msg.data:
            return  # false means nothing: the latch is released only by /exo/bridge/reset
        if self._core.host_estop:
            return  # latched already (its reason kept; this may be the bridge's own announcement)
        self.get_logger().error("E-STOP (topic): device e-stop sent; latched until /exo/bridge/reset")
        self._core.estop(self._estop_topic)

    def _answer(self, req, response, what: str):
        if isinstance(req, str):
            response.success, response.message = False, f"{what} refused: {req}"
        elif not req.wait(SERVICE_ACK_TIMEOUT_S) or req.result is None:
            response.success = False
            response.message = f"{what}: no ACK from the device within {SERVICE_ACK_TIMEOUT_S} s"
        else:
            response.success = req.ok
            response.message = f"{what}: device answered {AckResult(req.result).name}"
        return response

    def _on_reset(self, request, response):
        self.get_logger().info("e-stop reset requested")
        return self._answer(self._core.reset_estop(), response, "e-stop reset")

    # --- diagnostics ----------------------------------------------------------------------
    def _publish_diagnostics(self):
        level, message, values = self._core.diagnostics()
        values["reader_max_gap_ms"] = f"{self.reader_max_gap_s * 1e3:.1f}"
        values["reader_window_max_gap_ms"] = f"{self._window_gap_s * 1e3:.1f}"
        values["lifecycle_state"] = self._lifecycle
        self._window_gap_s = 0.0
        status = DiagnosticStatus(name=BRIDGE_STATUS_NAME, hardware_id=self._port)
        status.level = _LEVELS[level]
        status.message = message
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    def destroy_node(self):
        self.release_device()
        return super().destroy_node()


def main(args=None) -> int:
    def failed(nodes) -> int | None:
        return 1 if nodes[0].failure is not None else None  # the bridge stopped itself on a fault

    return run_nodes(
        SerialBridge,
        args,
        program="serial_bridge",
        refused=(CalibrationError, TransportError, BridgeError),
        freeze_gc=True,
        closing=failed,
    )


if __name__ == "__main__":
    sys.exit(main())
