"""The system's processes, described once (ROS-free).

Both the `exo run` command and the ROS 2 launch files (launch/*.launch.py) build the
system from `system_nodes(options)`, so the two ways of starting it cannot drift apart.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path

from exo_bringup.console_core import ConsoleConfig
from exo_control.names import CONTROLLERS, GRAVITY_MODES

HARDWARE = ("sim", "emulated", "serial")
MODES = ("lockstep", "realtime")
#: The operator console's port unless one is given (0 = a free one, which it logs).
DEFAULT_CONSOLE_PORT = ConsoleConfig.port

#: Topics the recorder writes by default: the control loop and the controller's tracking
#: totals (what the task's verdict was judged on), the task and glove topics, the clock,
#: diagnostics and the log. Relative names resolve in the stack's namespace; /clock is
#: remapped into it (namespace_remaps); /rosout is the one log of the whole ROS graph.
DEFAULT_TOPICS = (
    "joint_states",
    "exo/joint_commands",
    "exo/controller_state",
    "exo/controller/tracking",
    "exo/trajectory",
    "exo/glove/command",
    "exo/glove/state",
    "exo/task/status",
    "exo/estop",
    "/clock",
    "diagnostics",
    "/rosout",
)

#: A ROS 2 namespace: tokens of letters, digits and underscores (not starting with a digit),
#: joined by single slashes (the rules of rcl's namespace validation).
_NAMESPACE = re.compile(r"/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")


class OptionsError(ValueError):
    """A system option is out of range; the message names it and the allowed values."""


def normalize_namespace(namespace: str) -> str:
    """The absolute form of a stack's namespace ("left" -> "/left"; "" or "/" -> "", none).

    Raises OptionsError for a name rcl would refuse."""
    namespace = str(namespace).strip()
    if namespace in ("", "/"):
        return ""
    if not _NAMESPACE.fullmatch(namespace):
        raise OptionsError(
            f"--namespace {namespace!r}: a ROS namespace is names of letters, digits and '_' "
            "(not starting with a digit) joined by '/', for example left_arm or rig2/left"
        )
    return namespace if namespace.startswith("/") else "/" + namespace


def namespace_remaps(namespace: str) -> list:
    """The remapping arguments (after --ros-args) that put a node into the stack's namespace.

    Every name of the stack is relative, so `__ns` moves all of them. /clock is absolute
    (rclpy's time source subscribes to it), so it is remapped too: two simulators in one
    domain each drive only their own stack's sim time."""
    namespace = normalize_namespace(namespace)
    if not namespace:
        return []
    return ["-r", f"__ns:={namespace}", "-r", f"/clock:={namespace}/clock"]


@dataclass(frozen=True)
class NodeSpec:
    """One process of the system: `ros2 run <package> <executable>` with parameters."""

    package: str
    executable: str
    name: str
    parameters: dict = field(default_factory=dict)
    #: Extra command-line arguments placed before --ros-args (for non-node processes).
    arguments: tuple = ()
    #: False for processes that are not ROS nodes (the emulated device).
    is_node: bool = True
    #: A process of the real-time control loop (device, bridge, controller): `exo run` starts
    #: it ahead of everything else on the machine (LOOP_NICE, exo_bringup.cli).
    control_loop: bool = False
    #: The stack's ROS namespace ("" = root), given to the node by namespace_remaps.
    namespace: str = ""


@dataclass(frozen=True)
class SystemOptions:
    """What `exo run` and the launch files accept."""

    task: str = "drinking"
    controller: str = "fsmc"
    gravity: str = "partial"
    hardware: str = "sim"
    mode: str = "lockstep"
    port: str = ""
    seed: int = 0
    bag_dir: str = ""
    user: str = ""
    record: bool = True
    gui: bool = False
    gui_port: int = DEFAULT_CONSOLE_PORT
    control_period_s: float = 0.002
    autostart_sim: bool = True
    #: Hardware only: the bridge (a managed node) starts unconfigured; the caller configures
    #: and activates it once every process is up (`exo run` does). Else it autostarts.
    enable_after_startup: bool = False
    #: The ROS namespace of every node and name of the stack ("" = the root namespace).
    namespace: str = ""

    def validate(self) -> None:
        for name, allowed in (
            ("controller", CONTROLLERS),
            ("gravity", GRAVITY_MODES),
            ("hardware", HARDWARE),
            ("mode", MODES),
        ):
            if getattr(self, name) not in allowed:
                raise OptionsError(f"--{name} {getattr(self, name)!r}: choose one of {', '.join(allowed)}")
        if self.hardware == "serial" and not self.port:
            raise OptionsError("--hardware serial needs --port PORT (for example /dev/ttyACM0)")
        if self.hardware != "sim" and self.mode == "lockstep":
            raise OptionsError("--mode lockstep needs --hardware sim: a serial device runs on its own clock")
        if self.controller == "asmc":
            raise OptionsError(
                "--controller asmc needs the plant's regressor, which exists only for the 2-DOF benchmark "
                "(exo experiment benchmark-2dof)"
            )
        if not (self.control_period_s > 0.0):
            raise OptionsError("control period must be positive")
        normalize_namespace(self.namespace)
        if not 0 <= self.gui_port <= 65535:
            raise OptionsError(f"--gui-port {self.gui_port}: a TCP port is 0 (any free one) to 65535")


def system_nodes(options: SystemOptions) -> list:
    """The processes of the system for these options, in start order."""
    options.validate()
    use_sim_time = options.hardware == "sim"
    common = {"use_sim_time": use_sim_time}
    user = {"user": options.user} if options.user else {}
    nodes = []
    if options.record:
        nodes.append(
            NodeSpec(
                "exo_bringup",
                "recorder",
                "recorder",
                {**common, "output_dir": str(options.bag_dir), "topics": list(DEFAULT_TOPICS)},
            )
        )
    if options.hardware == "sim":
        nodes.append(
            NodeSpec(
                "exo_sim",
                "sim_node",
                "exo_sim",
                {
                    "use_sim_time": False,  # it is the clock
                    "mode": options.mode,
                    "task": options.task,
                    "seed": int(options.seed),
                    "control_period_s": options.control_period_s,
                    "autostart": options.autostart_sim,
                    # With the console, a lockstep arm moves in real time, as the operator
                    # expects to watch it (and an idle system does not take every core).
                    "max_real_time_factor": 1.0 if (options.gui and options.mode == "lockstep") else 0.0,
                    **user,
                },
            )
        )
    else:
        port = options.port
        if options.hardware == "emulated":
            port = (
                str(Path(options.bag_dir).parent / "emulated_device.pty")
                if options.bag_dir
                else f"/tmp/exo_emulated{normalize_namespace(options.namespace).replace('/', '_')}.pty"
            )
            nodes.append(
                NodeSpec(
                    "exo_hw_bridge",
                    "emulated_device",
                    "emulated_device",
                    # The device runs the same task scene, trial and control period as the
                    # simulator would (the firmware's period is 2 ms; others are for tests).
                    arguments=(
                        "--link",
                        port,
                        "--seed",
                        str(options.seed),
                        "--task",
                        options.task,
                        "--control-period",
                        repr(float(options.control_period_s)),
                        *(("--user", options.user) if options.user else ()),
                    ),
                    is_node=False,
                    control_loop=True,
                )
            )
        bridge = {"port": port, **user}
        if not options.enable_after_startup:
            bridge["autostart"] = True  # a launch file has no lifecycle manager
        nodes.append(NodeSpec("exo_hw_bridge", "serial_bridge", "serial_bridge", bridge, control_loop=True))
    nodes.append(
        NodeSpec(
            "exo_control",
            "joint_controller",
            "joint_controller",
            {
                # Its time line is the /joint_states stamp; without /clock it wakes once per
                # cycle instead of twice (exo_control.controller_node, docs/benchmarks.md).
                "use_sim_time": False,
                "controller": options.controller,
                "gravity": options.gravity,
                "control_period_s": options.control_period_s,
                # In lockstep sim time stands still while a process is stalled, so a
                # wall-clock stall is no physical hazard: the watchdog only has to catch a
                # dead simulator (1 s). On hardware and in real time it stays 0.1 s.
                "watchdog_timeout_s": 1.0 if (options.hardware == "sim" and options.mode == "lockstep") else 0.1,
                # In lockstep the plant waits for the answer to every state, so none may be
                # lost; in real time a lost state is skipped, never waited for (exo_planning.qos).
                "state_reliability": "reliable" if options.mode == "lockstep" else "best_effort",
                **user,
            },
            control_loop=options.hardware != "sim",
        )
    )
    nodes.append(NodeSpec("exo_planning", "task_sequencer", "task_sequencer", {**common, **user}))
    if options.gui:
        nodes.append(NodeSpec("exo_bringup", "operator_console", "operator_console", {"port": options.gui_port}))
    namespace = normalize_namespace(options.namespace)
    return [replace(spec, namespace=namespace) for spec in nodes]


def ros_args(spec: NodeSpec) -> list:
    """`--ros-args -r __node:=NAME [-r __ns:=NS -r /clock:=NS/clock] -p key:=value ...`."""
    if not spec.is_node:
        return list(spec.arguments)
    args = list(spec.arguments) + ["--ros-args", "-r", f"__node:={spec.name}", *namespace_remaps(spec.namespace)]
    for key, value in spec.parameters.items():
        args += ["-p", f"{key}:={_param_literal(value)}"]
    return args


def _param_literal(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_param_literal(v) for v in value) + "]"
    if isinstance(value, str):
        # Quoted so that YAML parses names like "none" or "1e3" as strings.
        return "'" + value.replace("'", "''") + "'"
    return repr(value)
