"""Operator console node: the paper's MATLAB GUI as a web page served on this machine.

Node operator_console (docs/console.md). It uses only topics, services and an action, so it
works the same against the simulator, the emulated device, the real bridge and a replay:
  sub  /exo/controller_state  exo_msgs/ControllerState  plots (decimated), mode, safety state
  sub  /joint_states          sensor_msgs/JointState    measured pose and effort, link alive
  sub  /exo/glove/state       exo_msgs/GloveState
  sub  /exo/task/status       exo_msgs/TaskStatus
  sub  /diagnostics           diagnostic_msgs/DiagnosticArray
  sub  /parameter_events      rcl_interfaces/ParameterEvent  gain changes made by anyone
  sub  /rosout                rcl_interfaces/Log        warnings and errors into the event log
  pub  /exo/estop             std_msgs/Bool             e-stop (true), with the service below
  pub  /exo/glove/command     exo_msgs/GloveCommand     open / close by hand (no task running)
  cli  /exo/controller/set_mode  exo_msgs/srv/SetControlMode
  cli  <controller_node>/set_parameters, get_parameters  rcl_interfaces  gains <joint>.<gain>
  cli  /exo/controller/estop, /exo/controller/reset, /exo/task/stop  std_srvs/Trigger
  act  /exo/execute_task      exo_msgs/action/ExecuteTask
HTTP on bind_address:port: / (the page), /app.js, /style.css, /api/state (GET: the state
as JSON), /api/estop (POST: e-stop for scripts and as the page's fallback), WebSockets
/ws/stream and /ws/control (protocol in console_core).

The two 500 Hz topics are taken by the frame clock from a never-spun helper node
(operator_console_sampler), not delivered one callback each (see OperatorConsole.__init__).

Threads: the rclpy executor spins in a background thread; the web server is an asyncio
loop in the main thread (the `websockets` package). Every ROS call the server makes is
handed to the executor thread (a queue and a guard condition), except the e-stop topic,
which is published at once from the thread that received the click.
"""

from __future__ import annotations

import asyncio
import json
import queue
import signal
import sys
import threading
import time
from http import HTTPStatus
from pathlib import Path

import rclpy
import rclpy.parameter
from action_msgs.msg import GoalStatus
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Log, Parameter, ParameterEvent, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.action import ActionClient
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger
from websockets.asyncio.server import serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Response

from exo_bringup.console_core import (
    DEFAULT_JOINTS,
    DEFAULT_TASKS,
    GAIN_NAMES,
    SECURITY_HEADERS,
    ConsoleConfig,
    ConsoleConfigError,
    ConsoleError,
    ConsoleState,
    ProtocolError,
    cdr_header_stamp,
    encode_plot_frame,
    parse_command,
    request_refusal,
    result_message,
    static_file,
)
from exo_msgs.action import ExecuteTask
from exo_msgs.msg import ControllerState, GloveCommand, GloveState, TaskStatus
from exo_msgs.srv import SetControlMode
from exo_planning.qos import event_qos
from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model
from exo_planning.spinning import signal_ends_normally
from exo_planning.stamps import stamp_to_seconds


def anatomical_offsets(joints) -> tuple:
    """The robot description's anatomical offsets (rad) in the order of the console's joints."""
    offsets = dict(zip(ACTUATED_JOINTS, load_robot_model().anatomical_offset_rad.tolist(), strict=True))
    return tuple(offsets.get(joint, 0.0) for joint in joints)


SERVICE_TIMEOUT_S = 3.0  # a service that does not answer in this time is reported as such
DISCOVERY_WAIT_S = 1.0  # how long a call waits for its server to appear
LOG_WARN = 30  # rcl_interfaces/Log levels: WARN 30, ERROR 40, FATAL 50
#: How a command's result reads in the shared event log (the result text follows).
EVENT_LABELS = {"set_mode": "mode: ", "cancel_task": "cancel: ", "reset": "reset: "}
GOAL_STATES = {
    GoalStatus.STATUS_SUCCEEDED: "succeeded",
    GoalStatus.STATUS_CANCELED: "canceled",
    GoalStatus.STATUS_ABORTED: "aborted",
}


def _never_called(_msg) -> None:
    """Callback of the polled subscriptions (their node is never spun)."""


class CallFailed(Exception):
    """A ROS call could not be made or got no answer; the text says why."""


def controller_dict(msg: ControllerState) -> dict:
    return {
        "joint_names": list(msg.joint_names),
        "reference_position": list(msg.reference_position),
        "position": list(msg.position),
        "error": list(msg.error),
        "effort": list(msg.effort),
        "controller": msg.controller,
        "gravity": msg.gravity,
        "safety_state": msg.safety_state,
        "safety_reason": msg.safety_reason,
        "stamp_s": stamp_to_seconds(msg.header.stamp),
    }


def default_web_dir() -> Path:
    """share/exo_bringup/web when installed, else the source tree's web folder."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            installed = Path(get_package_share_directory("exo_bringup")) / "web"
            if (installed / "index.html").is_file():
                return installed
        except PackageNotFoundError:
            pass
    except ImportError:
        pass
    return Path(__file__).resolve().parent.parent / "web"


class OperatorConsole(Node):
    """The ROS side: subscriptions fill ConsoleState; calls are made in the executor thread."""

    def __init__(self):
        super().__init__("operator_console")
        for name in (
            "port",
            "bind_address",
            "plot_window_s",
            "publish_rate_hz",
            "plot_sample_rate_hz",
            "state_rate_hz",
        ):
            self.declare_parameter(name, getattr(ConsoleConfig, name))  # the defaults are ConsoleConfig's
        self.declare_parameter("tasks", list(DEFAULT_TASKS))
        self.declare_parameter("controller_node", "joint_controller")  # relative: in this node's namespace
        self.declare_parameter("web_dir", "")
        # A string array without default (an empty list would be typed as bytes): unset is none.
        self.declare_parameter("allowed_hosts", rclpy.parameter.Parameter.Type.STRING_ARRAY)
        p = self.get_parameter
        self.config = ConsoleConfig(
            port=int(p("port").value),
            bind_address=str(p("bind_address").value),
            plot_window_s=float(p("plot_window_s").value),
            publish_rate_hz=float(p("publish_rate_hz").value),
            plot_sample_rate_hz=float(p("plot_sample_rate_hz").value),
            state_rate_hz=float(p("state_rate_hz").value),
            tasks=tuple(p("tasks").value),
            allowed_hosts=self._allowed_hosts(),
            anatomical_offset_rad=anatomical_offsets(DEFAULT_JOINTS),
        )
        self.web_dir = Path(p("web_dir").value) if p("web_dir").value else default_web_dir()
        if not (self.web_dir / "index.html").is_file():
            raise ConsoleConfigError(f"web_dir {self.web_dir}: no index.html (set the web_dir parameter)")
        if self.config.bind_address not in ("127.0.0.1", "localhost", "::1"):
            self.get_logger().warning(
                f"bind_address {self.config.bind_address}: the console has no authentication; anyone who can "
                "reach this port can command the exoskeleton"
            )
        # The fully qualified name: what /parameter_events carries and services hang from.
        self.controller_node = str(p("controller_node").value).rstrip("/") or "joint_controller"
        if not self.controller_node.startswith("/"):
            self.controller_node = f"{self.get_namespace().rstrip('/')}/{self.controller_node}"
        # Warnings of this stack's nodes only: /rosout is shared by every stack in the domain,
        # and a node in namespace /a/b logs as "a.b.<name>".
        self._log_prefix = self.get_namespace().strip("/").replace("/", ".")

        self.lock = threading.Lock()
        self.state = ConsoleState(self.config)
        self._work = queue.SimpleQueue()
        self._guard = self.create_guard_condition(self._run_work)

        # The 500 Hz topics are not delivered by the executor: one Python callback per
        # message costs about 0.3-0.5 ms here (measured: a third of a core at 500 Hz for
        # nothing but the dispatch). Their subscriptions live on a node that is never spun and
        # the frame clock takes whatever queued, as bytes, once per frame (poll_fast_topics;
        # rclpy's own wait_for_message takes messages the same way). Best effort: the console
        # must never make the controller or the plant resend anything for it. Depth: 0.4 s
        # of messages at 500 Hz, far more than one frame period.
        self._sampler = rclpy.create_node(
            "operator_console_sampler", context=self.context, start_parameter_services=False, enable_rosout=False
        )
        fast = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
        self._fast_subs = {
            "controller_state": self._sampler.create_subscription(
                ControllerState, "exo/controller_state", _never_called, fast, raw=True
            ),
            "joint_states": self._sampler.create_subscription(
                JointState, "joint_states", _never_called, fast, raw=True
            ),
        }
        self.create_subscription(GloveState, "exo/glove/state", self._on_glove, 10)
        self.create_subscription(TaskStatus, "exo/task/status", self._on_task_status, 10)
        self.create_subscription(DiagnosticArray, "diagnostics", self._on_diagnostics, 10)
        self.create_subscription(ParameterEvent, "/parameter_events", self._on_parameter_event, 50)
        self.create_subscription(Log, "/rosout", self._on_log, 50)
        self.estop_pub = self.create_publisher(Bool, "exo/estop", 10)
        self.glove_pub = self.create_publisher(GloveCommand, "exo/glove/command", event_qos())
        self.clients_ = {
            "set_mode": self.create_client(SetControlMode, "exo/controller/set_mode"),
            "set_parameters": self.create_client(SetParameters, f"{self.controller_node}/set_parameters"),
            "get_parameters": self.create_client(GetParameters, f"{self.controller_node}/get_parameters"),
            "estop": self.create_client(Trigger, "exo/controller/estop"),
            "reset": self.create_client(Trigger, "exo/controller/reset"),
            "task_stop": self.create_client(Trigger, "exo/task/stop"),
        }
        self.task_action = ActionClient(self, ExecuteTask, "exo/execute_task")
        self._gains_fetching = False
        self._params_ready = False
        self._goal_handle = None
        self._recent_logs = []  # (monotonic time, node name, text) of recent warnings
        self.create_timer(1.0, self._check_services, clock=Clock(clock_type=ClockType.STEADY_TIME))

    # --- work handed to the executor thread ----------------------------------------------
    def submit(self, fn) -> None:
        """Run fn() in the executor thread (rclpy entities are used from one thread)."""
        self._work.put(fn)
        self._guard.trigger()

    def _allowed_hosts(self) -> tuple:
        try:
            return tuple(self.get_parameter("allowed_hosts").value)
        except ParameterUninitializedException:
            return ()

    def _run_work(self):
        while True:
            try:
                fn = self._work.get_nowait()
            except queue.Empty:
                return
            try:
                fn()
            except Exception as exc:  # a failed call must not stop the executor
                self.get_logger().error(f"console call failed: {exc!r}")

    def _event(self, kind: str, text: str, ok: bool = True) -> None:
        with self.lock:
            self.state.add_event(time.time(), kind, text, ok)

    # --- subscriptions ----------------------------------------------------------------------
    def poll_fast_topics(self) -> None:
        """Take every queued controller and joint state (called by the frame clock, in the
        asyncio thread, the only user of these subscriptions): count them, offer each to
        the plot decimator (reading only its stamp unless it is kept), and deserialise the
        newest of each for the state shown on the page."""
        now = time.monotonic()
        newest = {}
        for source, sub in self._fast_subs.items():
            for _ in range(1000):  # bounded: never spin here if a publisher floods
                taken = sub.handle.take_message(sub.msg_type, True)
                if taken is None:
                    break
                raw = taken[0]
                newest[source] = raw
                with self.lock:
                    self.state.note_arrival(source, now)
                if source == "controller_state":
                    self._offer_plot_sample(raw)
        raw_c, raw_j = newest.get("controller_state"), newest.get("joint_states")
        c = controller_dict(deserialize_message(raw_c, ControllerState)) if raw_c is not None else None
        j = deserialize_message(raw_j, JointState) if raw_j is not None else None
        with self.lock:
            if c is not None:
                self.state.update_controller(now, c)
            if j is not None:
                self.state.update_joint_state(
                    {"name": list(j.name), "position": j.position, "velocity": j.velocity, "effort": j.effort}
                )

    def _offer_plot_sample(self, raw: bytes) -> None:
        t = cdr_header_stamp(raw)
        if t is not None:
            with self.lock:
                if not self.state.wants_plot_sample(t):
                    return
        d = controller_dict(deserialize_message(raw, ControllerState))
        with self.lock:
            if t is None and not self.state.wants_plot_sample(d["stamp_s"]):
                return
            self.state.add_plot_sample(d)

    def destroy_node(self):
        self._sampler.destroy_node()
        return super().destroy_node()

    def _on_glove(self, msg: GloveState):
        with self.lock:
            self.state.note_arrival("glove", time.monotonic())
            self.state.update_glove(msg.state, msg.grip_strength, msg.holding_object, msg.payload_mass)

    def _on_task_status(self, msg: TaskStatus):
        status = {
            "task": msg.task,
            "phase": msg.phase,
            "phase_index": msg.phase_index,
            "progress": round(float(msg.progress), 4),
            "elapsed": round(msg.elapsed, 3),
            "duration": round(msg.duration, 3),
            "state": msg.state,
            "refusal": msg.refusal,
        }
        with self.lock:
            self.state.note_arrival("task_status", time.monotonic())
            self.state.update_task_status(status)

    def _on_diagnostics(self, msg: DiagnosticArray):
        now = time.monotonic()
        with self.lock:
            self.state.note_arrival("diagnostics", now)
            self.state.update_diagnostics(
                now, [(s.name, int.from_bytes(s.level, "little"), s.message) for s in msg.status]
            )

    def _on_parameter_event(self, msg: ParameterEvent):
        if msg.node != self.controller_node:
            return
        with self.lock:
            for p in list(msg.new_parameters) + list(msg.changed_parameters):
                joint, _, gain = p.name.partition(".")
                if gain in GAIN_NAMES and p.value.type == ParameterType.PARAMETER_DOUBLE:
                    self.state.set_gain(joint, gain, p.value.double_value)

    def _on_log(self, msg: Log):
        level = int.from_bytes(msg.level, "little") if isinstance(msg.level, bytes) else int(msg.level)
        if level < LOG_WARN or msg.name == self.get_logger().name:
            return
        if self._log_prefix and not msg.name.startswith(self._log_prefix + "."):
            return  # another stack's
        text = msg.msg if len(msg.msg) <= 300 else msg.msg[:297] + "..."
        now = time.monotonic()
        with self.lock:
            self._recent_logs = [e for e in self._recent_logs if now - e[0] < 5.0][-20:] + [(now, msg.name, text)]
            self.state.add_event(time.time(), "log", f"[{msg.name}] {text}", ok=False)

    def _logger_name(self, node_name: str) -> str:
        """The /rosout name of a node of this stack ("left.task_sequencer" in namespace /left)."""
        return f"{self._log_prefix}.{node_name}" if self._log_prefix else node_name

    def recent_log(self, node_name: str, contains: str, since: float) -> str | None:
        with self.lock:
            for t, name, text in reversed(self._recent_logs):
                if t >= since and name == self._logger_name(node_name) and contains in text:
                    return text
        return None

    # --- services and the controller's gains -------------------------------------------------
    def _check_services(self):
        available = {name: c.service_is_ready() for name, c in self.clients_.items()}
        available["execute_task"] = self.task_action.server_is_ready()
        with self.lock:
            self.state.set_services(available)
            known = self.state.gains_known
        ready = available["get_parameters"]
        if ready and (not known or not self._params_ready) and not self._gains_fetching:
            self._fetch_gains()
        self._params_ready = ready

    def _fetch_gains(self):
        names = [f"{j}.{g}" for j in self.config.joints for g in GAIN_NAMES]
        self._gains_fetching = True
        future = self.clients_["get_parameters"].call_async(GetParameters.Request(names=names))

        def done(f):
            self._gains_fetching = False
            response = f.result()
            if response is None or len(response.values) != len(names):
                return
            with self.lock:
                for name, value in zip(names, response.values, strict=True):
                    if value.type == ParameterType.PARAMETER_DOUBLE:
                        joint, _, gain = name.partition(".")
                        self.state.set_gain(joint, gain, value.double_value)
                self.state.set_gains_known()

        future.add_done_callback(done)

    async def call(self, name: str, request, timeout: float = SERVICE_TIMEOUT_S):
        """Call service `name` (a key of clients_) from the asyncio thread; its response or
        CallFailed with the reason (not available, no answer in time)."""
        client = self.clients_[name]
        deadline = time.monotonic() + DISCOVERY_WAIT_S
        while not client.service_is_ready():
            if time.monotonic() > deadline:
                raise CallFailed(f"service {client.srv_name} is not available")
            await asyncio.sleep(0.05)
        loop = asyncio.get_running_loop()
        result = loop.create_future()
        holder = {}

        def settle(f):
            if not result.done():
                exc = f.exception()
                if exc is not None:
                    result.set_exception(CallFailed(f"{client.srv_name}: {exc}"))
                else:
                    result.set_result(f.result())

        def start():
            future = client.call_async(request)
            holder["future"] = future
            future.add_done_callback(lambda f: loop.call_soon_threadsafe(settle, f))

        self.submit(start)
        try:
            return await asyncio.wait_for(result, timeout)
        except TimeoutError:
            future = holder.get("future")
            if future is not None:
                self.submit(lambda: client.remove_pending_request(future))
            raise CallFailed(f"service {client.srv_name} did not answer within {timeout:.1f} s") from None

    # --- the commands ------------------------------------------------------------------------
    def publish_estop(self) -> None:
        """Publish std_msgs/Bool true on /exo/estop now (thread safe, no queue)."""
        self.estop_pub.publish(Bool(data=True))

    async def estop(self, published: bool = False) -> tuple[bool, str]:
        """Both e-stop paths: the topic (unless the caller already published it) and the
        controller's Trigger service; (ok, message) from the service."""
        if not published:
            self.publish_estop()
        try:
            response = await self.call("estop", Trigger.Request(), timeout=1.0)
        except CallFailed as exc:
            return False, f"e-stop published on /exo/estop, but {exc}: is the controller running?"
        return bool(response.success), response.message

    async def execute(self, command) -> tuple[bool, str]:
        """Carry out a parsed Command; (ok, message for the page)."""
        op, a = command.op, command.args
        try:
            if op == "estop":
                return await self.estop()
            if op == "reset":
                r = await self.call("reset", Trigger.Request())
                return bool(r.success), r.message
            if op == "cancel_task":
                r = await self.call("task_stop", Trigger.Request())
                return bool(r.success), r.message
            if op == "set_mode":
                r = await self.call(
                    "set_mode", SetControlMode.Request(controller=a["controller"], gravity=a["gravity"])
                )
                text = f"controller {r.controller}, gravity {r.gravity}"
                return bool(r.accepted), (text if r.accepted else f"refused: {r.reason} (active: {text})")
            if op == "set_gain":
                return await self._set_gain(a["joint"], a["gain"], a["value"])
            if op == "start_task":
                return await self._start_task(a["task"], a["time_scale"])
            if op == "glove":
                return self._glove(a["command"])
        except CallFailed as exc:
            return False, str(exc)
        return False, f"unknown op {op}"

    async def _set_gain(self, joint: str, gain: str, value: float) -> tuple[bool, str]:
        name = f"{joint}.{gain}"
        param = Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value))
        r = await self.call("set_parameters", SetParameters.Request(parameters=[param]))
        if len(r.results) != 1:
            return False, f"{name}: the controller answered {len(r.results)} results for one parameter"
        if not r.results[0].successful:
            return False, f"{name} = {value:g} refused: {r.results[0].reason or 'no reason given'}"
        with self.lock:
            self.state.set_gain(joint, gain, value)
        return True, f"{name} = {value:g}"

    def _glove(self, command: str) -> tuple[bool, str]:
        """Open or close the glove by hand (the paper's glove is switched on and off). Stamp 0:
        take effect at once. Refused while a task runs: the task sequencer commands the glove
        at its phases, and a hand command would fight it."""
        with self.lock:
            task = self.state.task
        if task and task.get("state") == "running":
            return False, f"task {task.get('task')} is running and commands the glove: cancel it first"
        close = command == "close"
        msg = GloveCommand(
            command=GloveCommand.CLOSE if close else GloveCommand.OPEN, grip_strength=1.0 if close else 0.0
        )
        self.glove_pub.publish(msg)
        return True, f"glove {command} sent" + (" (grip strength 1.0)" if close else "")

    async def _start_task(self, task: str, time_scale: float) -> tuple[bool, str]:
        deadline = time.monotonic() + DISCOVERY_WAIT_S
        while not self.task_action.server_is_ready():
            if time.monotonic() > deadline:
                return False, "action /exo/execute_task is not available: is the task sequencer running?"
            await asyncio.sleep(0.05)
        loop = asyncio.get_running_loop()
        accepted = loop.create_future()
        sent_at = time.monotonic()
        goal = ExecuteTask.Goal(task=task, time_scale=time_scale)

        def on_feedback(msg):
            fb = msg.feedback
            with self.lock:
                self.state.set_goal(phase=fb.phase, progress=round(float(fb.progress), 4), elapsed=fb.elapsed)

        def on_result(f):
            wrapped = f.result()
            state = GOAL_STATES.get(wrapped.status, f"status {wrapped.status}")
            res = wrapped.result
            rmse = ", ".join(f"{n} {v * 1e3:.2f} mrad" for n, v in zip(res.joint_names, res.rmse, strict=False))
            text = f"task {task} {state}: {res.message}" + (f" (RMSE {rmse})" if rmse else "")
            with self.lock:
                self.state.set_goal(state=state, message=res.message)
                self.state.add_event(time.time(), "task", text, ok=state == "succeeded")

        def on_goal_response(f):
            handle = f.result()
            if handle is not None and handle.accepted:
                self._goal_handle = handle
                handle.get_result_async().add_done_callback(on_result)
            loop.call_soon_threadsafe(lambda: accepted.done() or accepted.set_result(bool(handle and handle.accepted)))

        def start():
            future = self.task_action.send_goal_async(goal, feedback_callback=on_feedback)
            future.add_done_callback(on_goal_response)

        self.submit(start)
        try:
            ok = await asyncio.wait_for(accepted, SERVICE_TIMEOUT_S)
        except TimeoutError:
            return False, f"the task sequencer did not answer the goal within {SERVICE_TIMEOUT_S:.1f} s"
        if ok:
            with self.lock:
                self.state.set_goal(task=task, time_scale=time_scale, state="running", phase="", progress=0.0)
            return True, f"task {task} started (time scale {time_scale:g})"
        # The action carries no reason; the sequencer logs it ("rejected goal ...: reason").
        for _ in range(10):
            reason = self.recent_log("task_sequencer", "rejected goal", sent_at)
            if reason:
                return False, f"refused by the task sequencer: {reason.split(': ', 1)[-1]}"
            await asyncio.sleep(0.05)
        return False, "refused by the task sequencer (no reason received; see its log)"


class _Page:
    """One /ws/stream connection and what it has been sent."""

    def __init__(self, connection):
        self.connection = connection
        self.wake = asyncio.Event()
        self.seq = None  # last plot sample sent
        self.epoch = None
        self.version = None  # last state snapshot sent


#: Time a page gets to answer a close (1001, going away, when the console stops), s. A page that
#: does not read (a background tab, a stalled client) never answers: its connection is then cut,
#: and the console exits within 2 s of a signal (docs/console.md).
CLOSE_TIMEOUT_S = 0.5


class ConsoleServer:
    """HTTP + WebSockets on bind_address:port, in the asyncio loop of the main thread."""

    def __init__(self, node: OperatorConsole):
        self.node = node
        self.config = node.config
        self.pages: set[_Page] = set()
        self.controls = set()
        self._snapshot = None  # (version, JSON text)
        self._snapshot_at = 0.0
        self.port = None
        self.stopping = False  # the console is closing: page handlers return when woken

    # --- HTTP -------------------------------------------------------------------------------
    @staticmethod
    def _response(status: HTTPStatus, body: bytes, content_type: str) -> Response:
        headers = Headers(
            [
                ("Content-Type", content_type),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                *SECURITY_HEADERS,
            ]
        )
        return Response(status.value, status.phrase, headers, body)

    async def process_request(self, connection, request):
        path = request.path.split("?", 1)[0]
        refusal = request_refusal(request.headers.get("Host"), request.headers.get("Origin"), self.config.request_hosts)
        if refusal:  # every request, page and WebSocket alike (docs/console.md, threat model)
            return self._response(HTTPStatus.FORBIDDEN, f"refused: {refusal}\n".encode(), "text/plain")
        if path in ("/ws/stream", "/ws/control"):
            return None  # the WebSocket handshake proceeds
        if path == "/api/estop":
            if request.method != "POST":
                return self._response(HTTPStatus.METHOD_NOT_ALLOWED, b"POST only\n", "text/plain")
            ok, message = await self._run_estop("http")
            body = json.dumps({"ok": ok, "message": message}).encode()
            return self._response(HTTPStatus.OK, body, "application/json")
        if request.method != "GET":
            return self._response(HTTPStatus.METHOD_NOT_ALLOWED, b"GET only\n", "text/plain")
        if path == "/api/state":
            return self._response(HTTPStatus.OK, self._state_text().encode(), "application/json")
        found = static_file(self.node.web_dir, path)
        if found is None:
            return self._response(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
        return self._response(HTTPStatus.OK, found[0], found[1])

    # --- pages ------------------------------------------------------------------------------
    def _hello(self) -> str:
        return json.dumps({"type": "hello", "config": self.config.page_config()})

    def _state_text(self) -> str:
        with self.node.lock:
            snap = self.node.state.snapshot(time.monotonic(), time.time())
        return json.dumps(snap, allow_nan=False)

    async def handler(self, connection):
        path = connection.request.path.split("?", 1)[0]
        if path == "/ws/control":
            await self._control(connection)
        else:
            await self._stream(connection)

    def _count_clients(self):
        with self.node.lock:
            self.node.state.set_clients(len(self.pages))

    async def _stream(self, connection):
        page = _Page(connection)
        self.pages.add(page)
        self._count_clients()
        try:
            await connection.send(self._hello())
            page.wake.set()
            while True:
                await page.wake.wait()
                page.wake.clear()
                if self.stopping:
                    return
                snapshot = self._snapshot
                if snapshot is not None and snapshot[0] != page.version:
                    page.version = snapshot[0]
                    await connection.send(snapshot[1])
                with self.node.lock:
                    ring = self.node.state.ring
                    samples, reset = ring.since(page.seq, page.epoch)
                    page.seq, page.epoch = ring.last_seq, ring.epoch
                # A frame every tick, empty when no sample is new (28 bytes): the page redraws
                # at the frame rate and knows the link is alive even when the data stops.
                frame = encode_plot_frame(samples, ring.n_joints, page.seq, time.time(), reset)
                await connection.send(frame)
        except ConnectionClosed:
            pass
        finally:
            self.pages.discard(page)
            self._count_clients()

    async def _control(self, connection):
        self.controls.add(connection)
        try:
            async for raw in connection:
                try:
                    command = parse_command(raw, self.config)
                except ProtocolError as exc:  # answered to the control used, and in the shared log
                    self.node._event(exc.op, f"refused: {exc}", False)
                    await connection.send(result_message(exc.command_id, exc.op, False, f"refused: {exc}"))
                    continue
                if command.op == "estop":  # no task between the click and the publish
                    self.node.publish_estop()
                # Each command runs on its own, so a slow service never delays the next one.
                asyncio.get_running_loop().create_task(self._answer(connection, command))
        except ConnectionClosed:
            pass
        finally:
            self.controls.discard(connection)

    async def _run_estop(self, source: str, published: bool = False) -> tuple[bool, str]:
        ok, message = await self.node.estop(published)
        self.node._event("estop", f"E-STOP ({source}): {message}", ok)
        return ok, message

    async def _answer(self, connection, command):
        if command.op == "estop":
            ok, message = await self._run_estop("page", published=True)
        else:
            ok, message = await self.node.execute(command)
            self.node._event(command.op, EVENT_LABELS.get(command.op, "") + message, ok)
        try:
            await connection.send(result_message(command.id, command.op, ok, message))
        except ConnectionClosed:
            pass

    # --- the frame clock --------------------------------------------------------------------
    async def _broadcast(self):
        period = 1.0 / self.config.publish_rate_hz
        state_period = 1.0 / self.config.state_rate_hz
        next_tick = time.monotonic()
        last_version = None
        while True:
            next_tick += period
            await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
            if time.monotonic() - next_tick > 5 * period:  # fell far behind: do not burst
                next_tick = time.monotonic()
            try:
                self.node.poll_fast_topics()
                now = time.monotonic()
                with self.node.lock:
                    version = self.node.state.version
                if version != last_version or now - self._snapshot_at >= state_period:
                    text = self._state_text()
                    self._snapshot = ((self._snapshot[0] + 1) if self._snapshot else 1, text)
                    self._snapshot_at, last_version = now, version
            except Exception as exc:  # one bad message must not freeze every page
                self.node.get_logger().error(f"frame clock: {exc!r}", throttle_duration_sec=5.0)
            for page in self.pages:
                page.wake.set()

    async def run(self, stop: asyncio.Event):
        server = await serve(
            self.handler,
            self.config.bind_address,
            self.config.port,
            process_request=self.process_request,
            compression=None,  # frames are small and binary; deflate costs CPU for little
            max_size=65536,
            close_timeout=CLOSE_TIMEOUT_S,
        )
        self.port = server.sockets[0].getsockname()[1]
        self.node.get_logger().info(
            f"operator console on http://{self.config.bind_address}:{self.port}/ "
            f"({self.config.publish_rate_hz:g} frames/s, {self.config.plot_window_s:g} s window)"
        )
        broadcaster = asyncio.get_running_loop().create_task(self._broadcast())
        try:
            await stop.wait()
        finally:
            broadcaster.cancel()
            # Close every connection (1001, going away), and wake each page's handler to return:
            # it waits for its next frame, not on the socket.
            self.stopping = True
            server.close()
            for page in list(self.pages):
                page.wake.set()
            try:  # each close ends within CLOSE_TIMEOUT_S, answered or cut
                await asyncio.wait_for(server.wait_closed(), 2 * CLOSE_TIMEOUT_S)
            except TimeoutError:
                self.node.get_logger().warning(f"pages still connected after {2 * CLOSE_TIMEOUT_S:g} s; cut off")
                for connection in server.connections:
                    connection.transport.abort()


def main(args=None):
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    status = 0
    node = None
    executor = None
    spinner = None
    try:
        with signal_ends_normally():
            node = OperatorConsole()
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            spinner = threading.Thread(target=executor.spin, name="ros-executor", daemon=True)
            spinner.start()

            async def serve_until_signal():
                stop = asyncio.Event()
                loop = asyncio.get_running_loop()
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.add_signal_handler(sig, stop.set)
                await ConsoleServer(node).run(stop)

            asyncio.run(serve_until_signal())
    except ConsoleError as exc:
        print(f"operator_console: {exc}", file=sys.stderr)
        status = 2
    except OSError as exc:  # the port is taken, the address is not ours
        print(f"operator_console: cannot listen: {exc}", file=sys.stderr)
        status = 2
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if spinner is not None:
            spinner.join(timeout=2.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
