"""The joint controller node over real DDS, from another process (real rclpy, no stubs).

The node runs as its installed executable (install/exo_control/lib/exo_control/joint_controller)
in a child process. This test process plays the plant: it publishes sensor_msgs/JointState
(joints in a foreign order, with the passive shoulder_rotation among them), waits for the
answering exo_msgs/JointCommand and ControllerState, and calls the node's services and
parameter services. Every torque is checked against a "mirror": the ROS-free
exo_control.controller.JointController constructed with the node's parameters and driven in
this process with the same inputs, the same events (gain change, mode switch, e-stop,
watchdog trip, reset) at the same points of the history. Float64 crosses DDS unchanged and
the arithmetic is the same code, so the comparison is exact.
"""

from __future__ import annotations

import copy
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from exo_control.controller import CONTROLLER_STATE_FIELDS
from exo_control.names import CONTROLLER_STATUS_NAME
from rosutil import ROOT, Process, spin_until

pytestmark = pytest.mark.ros

CONTROLLER_EXE = ROOT / "install" / "exo_control" / "lib" / "exo_control" / "joint_controller"
#: Order of the joints in the published JointState: not ACTUATED_JOINTS, and with the passive joint.
STATE_ORDER = ("elbow_flexion", "shoulder_rotation", "shoulder_abduction", "shoulder_flexion")
#: The ControllerState arrays the controller fills (the core's list; test_interfaces_ros checks
#: it against the message definition).
FIELDS = CONTROLLER_STATE_FIELDS
PERIOD_NS = 2_000_000  # the law's T_s (gains.yaml): states are stamped one period apart
T0_NS = 1000 * 1_000_000_000 + 123_456_789  # an arbitrary first stamp, with a nanosecond part
Q0 = np.array([0.2, -1.0, 1.2])  # rad, well inside the limits
AMPLITUDE = np.array([0.03, -0.04, 0.05])  # rad, of the states' slow sinusoid (1 Hz)


def stop_all(processes):
    """SIGINT to every child first, then wait for each (they shut down in parallel)."""
    for proc in processes:
        if proc.alive():
            proc.popen.send_signal(signal.SIGINT)
    for proc in processes:
        try:
            proc.popen.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            pass
        proc.stop()


def start_controller(tmp_path, **params):
    args = [CONTROLLER_EXE, "--ros-args"]
    for name, value in params.items():
        args += ["-p", f"{name}:={value}"]
    return Process(args, "joint_controller", tmp_path)


def stamp_to_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_seconds(ns: int) -> float:
    """The node's own conversion of a stamp (sec + nanosec * 1e-9)."""
    sec, nanosec = divmod(ns, 1_000_000_000)
    return sec + nanosec * 1e-9


def controller_statuses(node) -> list:
    """A list that fills with the joint controller's DiagnosticStatus from /diagnostics."""
    from diagnostic_msgs.msg import DiagnosticArray

    statuses = []
    node.create_subscription(
        DiagnosticArray,
        "/diagnostics",
        lambda m: statuses.extend(s for s in m.status if s.name == CONTROLLER_STATUS_NAME),
        10,
    )
    return statuses


class StatusValues:
    """The key/value dicts of a list of DiagnosticStatus, read as a list (len, [-1], [-1:])."""

    def __init__(self, statuses: list):
        self._statuses = statuses

    def __len__(self) -> int:
        return len(self._statuses)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [{kv.key: kv.value for kv in s.values} for s in self._statuses[index]]
        return {kv.key: kv.value for kv in self._statuses[index].values}


def state_at(k: int):
    """(stamp ns, q rad, dq rad/s) of the k-th scripted state: a 1 Hz sinusoid about Q0."""
    t_ns = T0_NS + k * PERIOD_NS
    w = 2.0 * math.pi
    s = k * PERIOD_NS * 1e-9
    return t_ns, Q0 + AMPLITUDE * math.sin(w * s), AMPLITUDE * w * math.cos(w * s)


def make_mirror(watchdog_timeout_s: float, controller="fsmc", gravity="partial"):
    """The ROS-free controller exactly as the node builds it from its parameters."""
    from exo_control.controller import JointController
    from exo_control.gains import load_gains
    from exo_planning.robot_model import load_robot_model

    return JointController(
        load_robot_model(),
        load_gains(),
        controller=controller,
        gravity=gravity,
        derivative="difference",
        watchdog_timeout_s=watchdog_timeout_s,
        safe_state="hold",
        transfer_time_s=0.2,
    )


class Plant:
    """The test process's side of the loop: JointState out, JointCommand/ControllerState in."""

    def __init__(self, node, process):
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool
        from trajectory_msgs.msg import JointTrajectory

        from exo_msgs.msg import ControllerState, JointCommand

        self.node, self.process = node, process
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.commands, self.controller_states = [], []
        self.command_at, self.state_at = {}, {}
        self.state_pub = node.create_publisher(JointState, "/joint_states", reliable)
        self.trajectory_pub = node.create_publisher(JointTrajectory, "/exo/trajectory", reliable)
        self.estop_pub = node.create_publisher(Bool, "/exo/estop", reliable)
        self.command_sub = node.create_subscription(JointCommand, "/exo/joint_commands", self._on_command, reliable)
        self.cs_sub = node.create_subscription(ControllerState, "/exo/controller_state", self._on_cs, reliable)
        self._joint_state = JointState
        endpoints_ready = lambda: (  # noqa: E731
            self.state_pub.get_subscription_count() > 0
            and self.trajectory_pub.get_subscription_count() > 0
            and self.estop_pub.get_subscription_count() > 0
            and self.command_sub.get_publisher_count() > 0
            and self.cs_sub.get_publisher_count() > 0
        )
        assert spin_until(node, endpoints_ready, 30.0), "controller endpoints not matched\n" + process.output()

    def _on_command(self, msg):
        self.commands.append(msg)
        self.command_at[stamp_to_ns(msg.header.stamp)] = msg

    def _on_cs(self, msg):
        self.controller_states.append(msg)
        self.state_at[stamp_to_ns(msg.header.stamp)] = msg

    def publish_state(self, t_ns, q, dq, drop_velocity=False):
        from exo_planning.robot_model import ACTUATED_JOINTS

        full = dict(zip(ACTUATED_JOINTS, np.asarray(q, dtype=float).tolist(), strict=True))
        rate = dict(zip(ACTUATED_JOINTS, np.asarray(dq, dtype=float).tolist(), strict=True))
        full["shoulder_rotation"], rate["shoulder_rotation"] = math.pi / 2, 0.0
        msg = self._joint_state(name=list(STATE_ORDER))
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
        msg.position = [full[j] for j in STATE_ORDER]
        msg.velocity = [] if drop_velocity else [rate[j] for j in STATE_ORDER]
        msg.effort = [0.0] * len(STATE_ORDER)
        self.state_pub.publish(msg)

    def exchange(self, t_ns, q, dq):
        """Publish one state and wait for the command and controller state stamped with it."""
        self.publish_state(t_ns, q, dq)
        done = lambda: t_ns in self.command_at and t_ns in self.state_at  # noqa: E731
        assert spin_until(self.node, done, 10.0), f"no answer to the state at {t_ns} ns\n" + self.process.output()
        return self.command_at[t_ns], self.state_at[t_ns]

    def call(self, client, request, timeout=10.0):
        assert client.wait_for_service(timeout_sec=timeout), f"{client.srv_name} not available"
        future = client.call_async(request)
        assert spin_until(self.node, future.done, timeout), f"{client.srv_name} did not answer"
        return future.result()


def assert_matches(cmd, cs, out, t_ns, what=""):
    """The node's answer equals the mirror's ControlOutput, field by field, exactly."""
    from exo_planning.robot_model import ACTUATED_JOINTS

    assert stamp_to_ns(cmd.header.stamp) == t_ns and stamp_to_ns(cs.header.stamp) == t_ns
    assert list(cmd.name) == list(ACTUATED_JOINTS) and list(cs.joint_names) == list(ACTUATED_JOINTS)
    assert list(cmd.effort) == out.effort_nm.tolist(), f"{what}: effort {list(cmd.effort)} != {out.effort_nm}"
    for field in FIELDS:  # exact; NaN (the law's state right after a NaN input) equals NaN
        np.testing.assert_array_equal(getattr(cs, field), getattr(out, field), f"{what}: ControllerState.{field}")
    assert (cs.controller, cs.gravity, cs.safety_state, cs.safety_reason) == (
        out.controller,
        out.gravity_mode,
        out.safety_state,
        out.safety_reason,
    )


class Script:
    """Drives the node and the mirror(s) through the same states."""

    def __init__(self, plant, *mirrors):
        self.plant, self.mirrors, self.k = plant, list(mirrors), 0
        self.sent = 0  # valid states published

    def first(self, q):
        from exo_control.reference import ReferenceQueue

        for mirror in self.mirrors:  # the node makes a ReferenceQueue holding the first pose
            mirror.set_reference(ReferenceQueue(q))

    def run(self, n, what="", q_offset=None, t_offset_ns=0, hold=False):
        """n states; compare with mirrors[0]; return [(cmd, cs, outputs of every mirror)]."""
        q_offset = np.zeros(3) if q_offset is None else q_offset
        answers = []
        for _ in range(n):
            t_ns, q, dq = state_at(self.k)
            if hold:
                dq = np.zeros(3)
            q, t_ns = q + q_offset, t_ns + t_offset_ns
            if self.k == 0:
                self.first(q)
            cmd, cs = self.plant.exchange(t_ns, q, dq)
            outs = [m.compute(ns_to_seconds(t_ns), q, dq) for m in self.mirrors]
            assert_matches(cmd, cs, outs[0], t_ns, f"{what} state {self.k}")
            answers.append((cmd, cs, outs))
            self.k += 1
            self.sent += 1
        return answers


def param_clients(node):
    from rcl_interfaces.srv import GetParameters, SetParameters

    return (
        node.create_client(SetParameters, "/joint_controller/set_parameters"),
        node.create_client(GetParameters, "/joint_controller/get_parameters"),
    )


def set_param(plant, client, name, value):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    return plant.call(client, request).results[0]


def get_params(plant, client, *names):
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python

    values = plant.call(client, GetParameters.Request(names=list(names))).values
    return [parameter_value_to_python(v) for v in values]


def test_state_to_command_parameters_and_modes(ros_node, tmp_path):
    """JointState -> JointCommand (stamp, effort), ControllerState; gains refused/applied; modes."""
    from exo_control.controller import ASMC_REASON
    from exo_msgs.srv import SetControlMode

    watchdog = 5.0  # long: a scheduling hiccup of a loaded machine must not trip it here
    proc = start_controller(tmp_path, watchdog_timeout_s=watchdog)
    try:
        plant = Plant(ros_node, proc)
        mirror = make_mirror(watchdog)
        script = Script(plant, mirror)
        set_client, get_client = param_clients(ros_node)
        mode_client = ros_node.create_client(SetControlMode, "/exo/controller/set_mode")

        answers = script.run(40, "start-up")
        cmd, cs, _ = answers[-1]
        assert cs.safety_state == "ok" and cs.controller == "fsmc" and cs.gravity == "partial"
        assert all(len(getattr(cs, f)) == 3 for f in FIELDS)
        # The state's sinusoid moved the arm off the held first pose: the law is working.
        assert max(abs(e) for e in cs.error) > 0.01 and max(abs(u) for u in cs.effort) > 0.1

        # Refused gains: the reason comes back, the old value stays (and the torques prove it).
        refusals = {
            "below the range": ("shoulder_abduction.k1", -1.0, "out of range"),
            "NaN": ("shoulder_abduction.k1", float("nan"), "nan"),
            "above the bound": ("shoulder_abduction.k1", 1000.0, "out of range"),
            "lambda = 0": ("elbow_flexion.lambda", 0.0, "(0, 200"),
        }
        for what, (name, value, words) in refusals.items():
            result = set_param(plant, set_client, name, value)
            assert not result.successful, f"{what}: accepted"
            assert words in result.reason and name.split(".")[0] in result.reason, f"{what}: {result.reason!r}"
        assert get_params(plant, get_client, "shoulder_abduction.k1", "elbow_flexion.lambda") == [11.0, 2.0]
        script.run(15, "after refused gains")

        # A valid gain takes effect at once (crossfaded), exactly as JointController.set_gains.
        unchanged = copy.deepcopy(mirror)
        script.mirrors.append(unchanged)
        result = set_param(plant, set_client, "shoulder_abduction.k1", 15.0)
        assert result.successful, result.reason
        mirror.set_gains("shoulder_abduction", k1=15.0)
        assert get_params(plant, get_client, "shoulder_abduction.k1") == [15.0]
        answers = script.run(20, "after k1 = 15")
        differences = [abs(cmd.effort[0] - outs[1].effort_nm[0]) for cmd, _, outs in answers]
        assert max(differences) > 1e-3, "the new k1 changed nothing"
        script.mirrors.pop()

        # SetControlMode: asmc refused with its reason, nothing changes.
        refused = plant.call(mode_client, SetControlMode.Request(controller="asmc", gravity=""))
        assert not refused.accepted and refused.reason == ASMC_REASON
        assert (refused.controller, refused.gravity) == ("fsmc", "partial")
        script.run(5, "after asmc refused")
        # ... a real switch is applied bumplessly and shows in the parameters too.
        switched = plant.call(mode_client, SetControlMode.Request(controller="pd", gravity="full"))
        assert switched.accepted and switched.reason == "", switched.reason
        assert (switched.controller, switched.gravity) == ("pd", "full")
        mirror.set_mode(controller="pd", gravity="full")
        answers = script.run(20, "after pd/full")
        assert all(cs.controller == "pd" and cs.gravity == "full" for _, cs, _ in answers)
        assert all(list(cs.switching_control) == [0.0, 0.0, 0.0] for _, cs, _ in answers)
        assert get_params(plant, get_client, "controller", "gravity") == ["pd", "full"]
        # The controller parameter refuses asmc the same way.
        result = set_param(plant, set_client, "controller", "asmc")
        assert not result.successful and result.reason == ASMC_REASON
        script.run(5, "after asmc parameter refused")
        assert proc.alive(), proc.output()
    finally:
        stop_all([proc])


def test_watchdog_trips_to_safe_torque_and_rebases_on_resume(ros_node, tmp_path):
    """No states for > watchdog_timeout_s: "watchdog" with the hold torque; resume re-bases."""
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from exo_control.gains import load_gains
    from exo_control.reference import segment_from_points

    watchdog = 0.8  # shorter ones were tripped by scheduling hiccups of a loaded 2-core machine
    proc = start_controller(tmp_path, watchdog_timeout_s=watchdog, diagnostics_period_s=0.1)
    try:
        plant = Plant(ros_node, proc)
        diagnostics = StatusValues(controller_statuses(ros_node))
        mirror = make_mirror(watchdog)
        script = Script(plant, mirror)

        # A queued segment that starts after the pause: at resume it would pull the elbow
        # 0.3 rad away from where the arm is, unless the controller re-bases.
        start_ns, _, _ = state_at(100)
        target = Q0 + np.array([0.0, 0.0, 0.3])
        traj = JointTrajectory(joint_names=["elbow_flexion", "shoulder_abduction", "shoulder_flexion"])
        traj.header.stamp.sec, traj.header.stamp.nanosec = divmod(start_ns, 1_000_000_000)
        for t_rel, q in ((0, Q0), (300_000_000, target)):
            point = JointTrajectoryPoint(positions=[q[2], q[0], q[1]])
            point.time_from_start.sec, point.time_from_start.nanosec = divmod(t_rel, 1_000_000_000)
            traj.points.append(point)
        plant.trajectory_pub.publish(traj)
        segment = segment_from_points(start_ns, [0, 300_000_000], np.stack([Q0, target]), np.zeros((2, 3)), None)

        def first_with_segment(q):
            from exo_control.reference import ReferenceQueue

            queue = ReferenceQueue(q)
            queue.add(segment)
            mirror.set_reference(queue)

        accepted = lambda: len(diagnostics) and diagnostics[-1]["trajectories_accepted"] == "1"  # noqa: E731
        assert spin_until(ros_node, accepted, 10.0), proc.output()  # the trajectory is queued first
        script.first = first_with_segment
        answers = script.run(30, "before the pause")
        last_cmd, last_cs, _ = answers[-1]

        n_before = len(plant.commands)
        tripped = lambda: any(cs.safety_state == "watchdog" for cs in plant.controller_states)  # noqa: E731
        t_pause = time.monotonic()
        assert spin_until(ros_node, tripped, 5.0), proc.output()
        latency = time.monotonic() - t_pause
        n_tripped = len(plant.commands)
        assert spin_until(ros_node, lambda: len(plant.commands) >= n_tripped + 2, 5.0), proc.output()
        watchdog_cmds = plant.commands[n_before:]  # the safe torque keeps being sent
        watchdog_cs = [cs for cs in plant.controller_states if cs.safety_state == "watchdog"]
        assert watchdog < latency < watchdog + 1.0, f"tripped after {latency:.3f} s"
        assert len(watchdog_cmds) >= 2 and watchdog_cs[0].safety_reason.startswith("watchdog: no joint state")
        safe = mirror.check_watchdog(ns_to_seconds(state_at(29)[0]) + 10.0)
        assert safe is not None and safe.safety_state == "watchdog"
        for cmd in watchdog_cmds:
            assert list(cmd.effort) == safe.effort_nm.tolist()
        # The hold torque, independently: gravity compensation of the last state plus the PD
        # toward the trip pose (zero error), i.e. tau_g - command gain * k2 * dq (N m).
        k2 = np.asarray(load_gains().k2)
        from exo_planning.robot_model import load_robot_model

        gain = np.asarray(load_robot_model().command_gain_nm_per_unit)
        expected = np.asarray(last_cs.gravity_torque) - gain * k2 * np.asarray(last_cs.velocity)
        np.testing.assert_allclose(watchdog_cmds[-1].effort, expected, rtol=0, atol=1e-9)
        assert np.max(np.abs(np.asarray(watchdog_cmds[-1].effort) - last_cmd.effort)) > 1e-3

        # States resume 1 s of stamp later with the arm moved (and the segment long due).
        moved = np.array([0.03, -0.04, 0.05])
        resumed = script.run(25, "after resume", q_offset=moved, t_offset_ns=1_000_000_000, hold=True)
        first_cs = resumed[0][1]
        q_resume = np.asarray(first_cs.position)
        assert first_cs.safety_state == "ok"
        assert list(first_cs.reference_position) == q_resume.tolist() and list(first_cs.error) == [0.0] * 3
        for _, cs, _ in resumed:  # the stale segment never comes back
            np.testing.assert_allclose(cs.reference_position, q_resume, rtol=0, atol=1e-12)
        # Crossfade from the safe torque: no jump at the first resumed command.
        jump = np.max(np.abs(np.asarray(resumed[0][0].effort) - safe.effort_nm))
        assert jump < 0.5, f"torque jumped by {jump:.3f} N m at resume"
        assert proc.alive(), proc.output()
    finally:
        stop_all([proc])


def test_estop_fault_reset_and_diagnostics(ros_node, tmp_path):
    """E-stop (topic and service) latches zero torque until reset; a NaN state faults and
    reset recovers; /diagnostics carries the loop statistics."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger

    watchdog = 5.0
    proc = start_controller(tmp_path, watchdog_timeout_s=watchdog, diagnostics_period_s=0.2)
    try:
        plant = Plant(ros_node, proc)
        diagnostics = controller_statuses(ros_node)
        mirror = make_mirror(watchdog)
        script = Script(plant, mirror)
        estop_srv = ros_node.create_client(Trigger, "/exo/controller/estop")
        reset_srv = ros_node.create_client(Trigger, "/exo/controller/reset")
        script.run(20, "start-up")

        # Topic e-stop: it acts from the first state the node handles after it.
        plant.estop_pub.publish(Bool(data=True))
        for _ in range(100):
            t_ns, q, dq = state_at(script.k)
            cmd, cs = plant.exchange(t_ns, q, dq)
            if cs.safety_state == "estop":
                break
            assert_matches(cmd, cs, mirror.compute(ns_to_seconds(t_ns), q, dq), t_ns, "before the e-stop")
            script.k += 1
            script.sent += 1
        else:
            raise AssertionError("the e-stop topic never took effect\n" + proc.output())
        mirror.estop("e-stop topic")
        script.sent += 1
        assert_matches(cmd, cs, mirror.compute(ns_to_seconds(t_ns), q, dq), t_ns, "first e-stopped state")
        script.k += 1
        answers = script.run(10, "e-stopped")
        assert all(list(c.effort) == [0.0, 0.0, 0.0] and s.safety_reason == "e-stop topic" for c, s, _ in answers)
        plant.estop_pub.publish(Bool(data=False))  # not a release
        # An ignored message has nothing to wait on: 0.2 s is 200 times its delivery time here.
        spin_until(ros_node, lambda: False, 0.2)
        answers = script.run(10, "still latched")
        assert all(list(c.effort) == [0.0, 0.0, 0.0] and s.safety_state == "estop" for c, s, _ in answers)

        reply = plant.call(reset_srv, Trigger.Request())
        assert reply.success and "estop" in reply.message
        mirror.reset()
        answers = script.run(15, "after reset")
        first = answers[0][1]
        assert first.safety_state == "ok" and list(first.reference_position) == list(first.position)
        assert max(abs(u) for u in answers[-1][0].effort) > 0.1  # torque is back (crossfaded up)

        # Service e-stop: zero torque from the very next state.
        reply = plant.call(estop_srv, Trigger.Request())
        assert reply.success and "zero torque" in reply.message
        mirror.estop("e-stop service")
        answers = script.run(5, "service e-stop")
        assert all(list(c.effort) == [0.0, 0.0, 0.0] and s.safety_reason == "e-stop service" for c, s, _ in answers)
        assert plant.call(reset_srv, Trigger.Request()).success
        mirror.reset()
        script.run(10, "after the second reset")

        # A NaN in the state: fault with the reason, finite (hold) torque, latched; reset recovers.
        t_ns, q, dq = state_at(script.k)
        q_nan = q.copy()
        q_nan[2] = float("nan")
        cmd, cs = plant.exchange(t_ns, q_nan, dq)
        out = mirror.compute(ns_to_seconds(t_ns), q_nan, dq)
        assert cs.safety_state == "fault" and "non-finite input: q[elbow_flexion]=nan" in cs.safety_reason
        assert all(math.isfinite(u) for u in cmd.effort) and list(cmd.effort) == out.effort_nm.tolist()
        script.k += 1
        script.sent += 1
        answers = script.run(3, "faulted")
        assert all(s.safety_state == "fault" for _, s, _ in answers)
        reply = plant.call(reset_srv, Trigger.Request())  # this reset used to kill the node
        assert reply.success and "fault" in reply.message, reply.message
        mirror.reset()
        answers = script.run(5, "after the fault reset")
        assert answers[0][1].safety_state == "ok"

        # Two malformed states (no velocities): rejected, unanswered, counted. The controller
        # keeps only the newest state (depth 1), so the second is sent once the first is counted.
        n_cmds = len(plant.commands)
        t_ns, q, dq = state_at(script.k)

        def rejected(n):
            return lambda: (
                diagnostics and {kv.key: kv.value for kv in diagnostics[-1].values}.get("rejected_states") == str(n)
            )

        plant.publish_state(t_ns, q, dq, drop_velocity=True)
        assert spin_until(ros_node, rejected(1), 5.0), "the first malformed state was not counted"
        plant.publish_state(t_ns + 1, q, dq, drop_velocity=True)
        assert spin_until(ros_node, rejected(2), 5.0), "the second malformed state was not counted"
        script.k += 1
        script.run(2, "after malformed states")
        assert len(plant.commands) == n_cmds + 2

        expected = {
            "states": str(script.sent),
            "rejected_states": "2",
            "estops": "2",
            "resets": "3",
            "faults": "1",
            "controller": "fsmc",
            "gravity": "partial",
        }

        def current():
            return diagnostics and all(
                {kv.key: kv.value for kv in diagnostics[-1].values}.get(k) == v for k, v in expected.items()
            )

        ok = spin_until(ros_node, current, 5.0)
        values = {kv.key: kv.value for kv in diagnostics[-1].values} if diagnostics else {}
        assert ok, str({k: (v, values.get(k)) for k, v in expected.items()})
        # At least the NaN state itself (the law's state stays NaN until the reset, so its
        # torque counts too while faulted).
        assert int(values["nonfinite_inputs"]) >= 1
        assert diagnostics[-1].level == DiagnosticStatus.OK, diagnostics[-1].message
        mean, peak = float(values["cycle_mean_us"]), float(values["cycle_max_us"])
        assert 0.0 < mean <= peak < 1e6
        assert 0 <= int(values["late_cycles"]) <= script.sent
        assert max(float({kv.key: kv.value for kv in s.values}["rate_hz"]) for s in diagnostics) > 20.0
        assert proc.alive(), proc.output()
    finally:
        stop_all([proc])


def test_tracking_totals_are_latched_for_a_late_reader(ros_node, tmp_path):
    """The controller announces its totals at start-up (zero cycles) and on an e-stop or a
    reset requested while no state comes (lockstep before the simulator starts): a node that
    subscribes later receives the latest at once, the safety state with it."""
    import rclpy
    from std_srvs.srv import Trigger

    from exo_msgs.msg import TrackingStatistics
    from exo_planning.qos import latched_qos

    proc = start_controller(tmp_path)
    try:
        first = []
        ros_node.create_subscription(TrackingStatistics, "/exo/controller/tracking", first.append, latched_qos())
        # 20 s: the controller's start-up (imports, compiled kernels from the cache) on a loaded machine
        assert spin_until(ros_node, lambda: first, 20.0), proc.output()
        assert (first[0].cycles, first[0].scored_cycles, first[0].safety_state) == (0, 0, "ok")
        estop = ros_node.create_client(Trigger, "/exo/controller/estop")
        assert estop.wait_for_service(timeout_sec=10.0)
        future = estop.call_async(Trigger.Request())
        assert spin_until(ros_node, future.done, 10.0) and future.result().success
        assert spin_until(ros_node, lambda: first[-1].safety_state == "estop", 5.0), proc.output()
        late = rclpy.create_node("late_tracking_reader")
        try:
            heard = []
            late.create_subscription(TrackingStatistics, "/exo/controller/tracking", heard.append, latched_qos())
            # 5 s: one new endpoint's discovery, well under a second here
            assert spin_until(late, lambda: heard, 5.0), "the late reader received no totals"
            assert heard[0].safety_state == "estop" and heard[0].cycles == 0
        finally:
            late.destroy_node()
    finally:
        stop_all([proc])


def _trajectory(points, stamp_ns=0):
    """A JointTrajectory of (time_from_start s, q (3,) rad) points, velocities and
    accelerations zero, in ACTUATED_JOINTS order."""
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from exo_planning.robot_model import ACTUATED_JOINTS

    msg = JointTrajectory(joint_names=list(ACTUATED_JOINTS))
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    for t, q in points:
        sec, nanosec = divmod(int(round(t * 1e9)), 1_000_000_000)
        msg.points.append(
            JointTrajectoryPoint(
                positions=[float(x) for x in q],
                velocities=[0.0] * 3,
                accelerations=[0.0] * 3,
                time_from_start=Duration(sec=sec, nanosec=nanosec),
            )
        )
    return msg


def test_trajectories_the_arm_cannot_follow_are_refused_and_change_nothing(ros_node, tmp_path):
    """A step (two points 10 ms apart, and one point far from the reference), a point outside
    the range, an acceleration over robot.yaml's limit, one point over the most a message may
    hold, 10,000 and 100,000 points: each is refused with its reason and the controller's
    answers stay those of a controller that received none of them; a trajectory the arm can
    follow, of the most points a message may hold, is accepted. Size is checked before
    parsing, so no message costs the controller more than about a millisecond of CPU."""

    from exo_planning.admission import MAX_TRAJECTORY_POINTS
    from exo_planning.robot_model import load_robot_model

    model = load_robot_model()
    proc = start_controller(tmp_path, watchdog_timeout_s=5.0, diagnostics_period_s=0.2)
    try:
        plant = Plant(ros_node, proc)
        statuses = controller_statuses(ros_node)
        diagnostics = StatusValues(statuses)
        script = Script(plant, make_mirror(5.0))
        script.run(10, "start-up")
        hold = state_at(0)[1]  # the reference the controller holds: its first pose
        step = hold + np.array([0.5, 1.0, -1.2]) * 0.1
        upper = model.position_limits_rad[:, 1]
        refused = {
            "a step in 10 ms": (_trajectory([(0.0, hold), (0.01, step)]), "velocity of"),
            "a single far point": (_trajectory([(0.5, step)]), "rad away from the reference"),
            "outside the range": (_trajectory([(0.0, hold), (3.0, upper + 0.1)]), "position of"),
            # 0.1 rad in 0.2 s of a rest-to-rest quintic: peak speed 1.875 * 0.1 / 0.2 = 0.94 rad/s
            # (admitted), peak acceleration 5.77 * 0.1 / 0.2^2 = 14.4 rad/s^2 (over 10)
            "too fast a start": (
                _trajectory([(0.0, hold), (0.2, hold + np.array([0.1, 0.0, 0.0]))]),
                "acceleration of",
            ),
            "one point too many": (
                _trajectory([(0.5 * k, hold) for k in range(MAX_TRAJECTORY_POINTS + 1)]),
                f"> {MAX_TRAJECTORY_POINTS} per message",
            ),
            "10,000 points": (_trajectory([(0.001 * k, hold) for k in range(10_000)]), "bytes serialized"),
            "100,000 points": (_trajectory([(0.001 * k, hold) for k in range(100_000)]), "bytes serialized"),
        }
        for what, (msg, _) in refused.items():
            plant.trajectory_pub.publish(msg)
            script.run(5, f"after {what}")  # the mirror got nothing: the node's answers equal its own
        done = lambda: diagnostics and int(diagnostics[-1]["trajectories_refused"]) == len(refused)  # noqa: E731
        assert spin_until(ros_node, done, 10.0), f"{diagnostics[-1:]}\n{proc.output()}"
        log = proc.output()
        for what, (_, reason) in refused.items():
            assert reason in log, f"{what}: no refusal naming '{reason}'\n{log}"
        # A motion the arm can follow, starting at the reference, of the most points a message
        # may hold (rest at each, 0.2 s apart): accepted.
        steps = np.linspace(0.0, 1.0, MAX_TRAJECTORY_POINTS)[:, None] * np.array([0.1, -0.1, 0.1])
        smooth = _trajectory([(0.2 * k, hold + step) for k, step in enumerate(steps)])
        plant.trajectory_pub.publish(smooth)
        plant.exchange(*state_at(script.k)[:1], *state_at(script.k)[1:])
        accepted = lambda: diagnostics and int(diagnostics[-1]["trajectories_accepted"]) == 1  # noqa: E731
        assert spin_until(ros_node, accepted, 10.0), f"{diagnostics[-1:]}\n{proc.output()}"
        # One message's cost, in CPU time (a loaded machine's preemption is not the message's):
        # before the size check a 100,000-point message stalled the controller for 2.09 s. The
        # largest admitted message costs 0.45 ms of CPU repeated and up to 1.5 ms as a single
        # cold message (docs/benchmarks.md, "Trajectory admission"), 3.5 ms on a day the machine
        # ran 2-3x slower. 10 ms bounds that and fails on any parse of the oversized messages
        # (10,000 points: 170 ms). What a message may cost the control cycle (1 ms) is the delay
        # it causes a state in real time, test_emulated_drinking's; in this lockstep exchange the
        # next state comes as soon as this process has the command, so it is only printed.
        worst = diagnostics[-1]
        print(
            f"worst /exo/trajectory message: {worst['trajectory_cpu_max_ms']} ms of CPU, delayed a state "
            f"{worst['trajectory_delay_max_ms']} ms",
            file=sys.stderr,
        )
        assert float(worst["trajectory_cpu_max_ms"]) <= 10.0, worst
    finally:
        stop_all([proc])


@pytest.mark.parametrize("reliability", ["reliable", "best_effort"])
def test_the_state_subscription_takes_the_reliability_it_is_given(ros_node, tmp_path, reliability):
    """state_reliability sets the /joint_states subscription's reliability (exo_planning.qos:
    reliable in lockstep, best effort in real time), as the graph shows it to another process
    (the graph carries no history policy)."""
    from rclpy.qos import ReliabilityPolicy

    expected = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}[reliability]
    proc = start_controller(tmp_path, state_reliability=reliability)
    try:
        mine = lambda: [  # noqa: E731
            i for i in ros_node.get_subscriptions_info_by_topic("/joint_states") if i.node_name == "joint_controller"
        ]
        # 20 s: the controller's start-up (imports, compiled kernels from the cache) on a loaded machine
        assert spin_until(ros_node, mine, 20.0), proc.output()
        (info,) = mine()
        assert info.qos_profile.reliability == expected
    finally:
        stop_all([proc])


@pytest.mark.parametrize(
    ("parameter", "line"),
    [
        ("state_reliability:=sometimes", "state_reliability 'sometimes': one of reliable | best_effort"),
        ("safe_state:=float", "unknown safe state 'float'; choose from hold, zero"),
        ("controller:=pid", "unknown controller 'pid'; choose from pd, smc, fsmc"),
        ("shoulder_abduction.k1:=-5.0", "out of range Min: 0.0, Max: 200.0, value: -5.0"),
    ],
)
def test_bad_parameters_are_refused_in_one_line_before_the_node_starts(tmp_path, parameter, line):
    """A bad parameter at start: "joint_controller: <reason>" on one line, status 2, nothing
    published (the process ends before its first entity spins)."""
    refused = subprocess.run(
        [CONTROLLER_EXE, "--ros-args", "-p", parameter],
        capture_output=True,
        text=True,
        timeout=60,  # the node's imports on a loaded machine; a refusal itself takes no time
    )
    assert refused.returncode == 2, refused.stdout + refused.stderr
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("joint_controller: ") and line in lines[0], refused.stderr
