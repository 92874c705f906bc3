"""The drinking task through the real serial path in real time, against the plain simulator.

joint_controller + serial_bridge + pseudo-terminal + emulated device (+ task_sequencer with
use_sim_time false): every process on the wall clock, as with the real exoskeleton. The
tracking (per-joint RMSE of the recorded ControllerState errors) must match the offline
runner's for the same task, controller, gravity mode, seed, time scale and plant
configuration (exo_bringup.experiments.offline.run_task_offline: the same JointController,
ExoSimulator, trial parameters and task, stepped without ROS), within a tolerance.

The plant is sim.yaml's with one change on both paths: the band-limited random disturbance
is off. It is the only random input that depends on the plant's clock, and the two clocks
cannot be aligned (offline, task time 0 is sim time 0; here the emulated plant's time starts
at the first enable, seconds before the goal), so with it the comparison would measure the
disturbance's phase: offline, switching it off moves the per-joint RMSE by 2.0-7.1 mrad
(seed 2, x0.2). Everything else (friction, human arm and actuator gain errors, the glove,
the 14-bit encoder, the one-sample actuator delay) is on, identical on both paths.

What still differs, and the tolerance (per joint: ABS_TOL + REL_TOL x offline RMSE):

- Start: offline the RMSE window starts 1.6 s after the controller's start (the end of the
  initial hold, where the first move begins); here the loop has held the initial pose for
  a few seconds, so the FSMC integral starts the move from another value. Both are compared
  over the same window in task time, from the end of the initial hold.
- One extra sample of delay: a command that reaches the device after the next tick acts one
  period later than offline (emulated_device.py, "Real time"). Offline, raising the actuator
  delay from 1 to 2 samples changes the RMSE by at most 0.14 mrad. The bridge reports the
  fraction of such ticks (late_tick_fraction) and the mean command delay, printed below.
- Real-time jitter: on a loaded machine the controller falls behind (its reliable
  /joint_states queue of 10 then adds up to 10 periods of delay), the device catches up
  after a stall with several steps under one command, and a stall over 50 ms trips the
  device watchdog (zero torque until the next command). This is the largest term; it only
  ever makes tracking worse.
- Encoder and torque resolution of the protocol: 30.7 urad per count (the simulated 14-bit
  encoder, the same on both paths, is 12.5 times coarser), about 0.002 N m per driver count.

ABS_TOL = 1.0 mrad, REL_TOL = 0.15 (the RMSE here is 26-36 mrad: 5-6.5 mrad in all).

Control period 4 ms in both paths (test_bridge_ros.py says why: this shared machine); the
offline RMSE at 4 ms and at 2 ms differ by less than 0.1 mrad. Time scale 0.2 (13.6 s), not
0.1: with the calibrated actuator gain the arm's peak speed at x0.1 is 1.9 rad/s offline, too
close to the controller's 2 rad/s velocity trip for a loop with real-time jitter (x0.2:
1.0 rad/s). The controller's watchdog is 0.3 s here (default 0.1 s): this virtual machine
is sometimes paused for 100-150 ms as a whole (seen: real-time processes skipping 60 ms),
and a tripped watchdog re-bases the reference on the measured pose mid-task, so the next
planned segment starts with a jump. The watchdogs themselves are test_bridge_ros.py's and
the controller's own tests' subject.

The three processes of the control loop (device, bridge, controller) run at nice -10 (where
permitted), ahead of everything else on the machine. A loop through two DDS hops and a pty
must answer within about a period; at normal priority, with other suites keeping both cores
busy, processes stalled for 50 ms and more (seen: the device watchdog tripping, the arm
sagging, and the torque burst that follows tripping the controller's velocity limit).

An earlier version ran them SCHED_FIFO 20 (chrt): shorter sleep jitter (12 ms against 26 ms
in a 1 ms sleep loop). But the loop needs about 0.8 of a core at 250 Hz, and the kernel's
RT throttling (sched_rt_runtime_us 950000 per 1 s; dmesg: "sched: RT throttling
activated") then stops every real-time task for the rest of a period. Measured: 0.3 s
stalls of the bridge (its reader thread's longest gap 288-335 ms) in 8 of 22 runs with
SCHED_FIFO, and in 0 of 20 with nice -10, back to back on 2026-12-13.
The motors are enabled (/exo/bridge/enable; the bridge runs with auto_enable false) only
once every process is up and the controller streams. A start-up whose loop is disturbed
before the goal is accepted (a pause of the virtual machine trips a watchdog, the arm
drops, the returning torque trips the velocity limit: seen on CI) is not tracking,
this test's subject: the stack is started afresh, at most ATTEMPTS times, and each retry
is printed with the processes' output. The same holds for a task that fails with a
watchdog trip in it (the trip is the pause's signature); a task that fails without one,
and every tracking number, count at once.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rosutil import ROOT, Process, python_module, spin_until

pytestmark = pytest.mark.ros

PERIOD_S = 0.004
TIME_SCALE = 0.2
SEED = 2
ABS_TOL = 1.0e-3  # rad
REL_TOL = 0.15
HOLD_S = 8.0 * TIME_SCALE  # drinking.yaml's initial hold, scaled


def loop_priority() -> list:
    """Command prefix giving the control loop's processes priority (see the module docstring:
    nice -10, not SCHED_FIFO, which RT throttling stalls for 0.3 s)."""
    for prefix in (["nice", "-n", "-10"],):
        if shutil.which(prefix[0]):
            probe = subprocess.run([*prefix, "true"], capture_output=True, text=True)
            if probe.returncode == 0 and not probe.stderr:
                return prefix
    return []


PRIORITY = loop_priority()


def child_env() -> dict:
    src = [str(ROOT / "src" / p) for p in ("exo_hw_bridge", "exo_sim", "exo_planning", "exo_control")]
    return {"PYTHONPATH": os.pathsep.join(src + [os.environ.get("PYTHONPATH", "")])}


def sim_config(folder: Path) -> Path:
    """exo_sim's sim.yaml without the random disturbance (see the module docstring)."""
    import yaml

    from exo_sim.realism import sim_config_path

    data = yaml.safe_load(sim_config_path().read_text())
    data["uncertainty"]["disturbance"]["enabled"] = False
    path = folder / "sim.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def bridge_config(folder: Path) -> Path:
    import yaml

    from exo_hw_bridge.calibration import config_path

    data = yaml.safe_load(config_path().read_text())
    data["device"]["control_period_us"] = int(round(PERIOD_S * 1e6))
    path = folder / "bridge.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def start_stack(logs: Path) -> list:
    """The four processes of the serial path, started (a fresh emulated arm at its initial pose)."""
    link = logs / "exo_due"
    env = child_env()
    return [
        Process(
            PRIORITY
            + python_module(
                "exo_hw_bridge.emulated_device",
                *("--link", link, "--seed", SEED, "--task", "drinking", "--control-period", PERIOD_S),
                *("--sim-config", sim_config(logs)),
            ),
            "emulated_device",
            logs,
            env,
        ),
        Process(
            PRIORITY
            + python_module(
                "exo_hw_bridge.bridge_node",
                *("--ros-args", "-p", f"port:={link}", "-p", f"config:={bridge_config(logs)}"),
                *("-p", "stale_timeout_s:=0.05", "-p", "diagnostics_period_s:=0.5", "-p", "auto_enable:=false"),
            ),
            "serial_bridge",
            logs,
            env,
        ),
        Process(
            PRIORITY
            + python_module(
                "exo_control.controller_node",
                *("--ros-args", "-p", "controller:=fsmc", "-p", "gravity:=partial"),
                *("-p", f"control_period_s:={PERIOD_S}", "-p", "watchdog_timeout_s:=0.3"),
            ),
            "joint_controller",
            logs,
            env,
        ),
        Process(
            python_module(
                "exo_planning.task_sequencer_node",
                *("--ros-args", "-p", "use_sim_time:=false", "-p", "user_task_dir:=''"),
            ),
            "task_sequencer",
            logs,
            env,
        ),
    ]


def stop_stack(procs) -> None:
    for proc in procs:
        if proc.alive():
            proc.popen.send_signal(signal.SIGINT)
    for proc in procs:
        proc.stop()


class Stack:
    """The serial path's processes; restart() replaces them with fresh ones."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.attempt = 0
        self.procs = []
        self.restart()

    def restart(self) -> None:
        stop_stack(self.procs)
        self.attempt += 1
        self.folder = self.logs / f"attempt{self.attempt}"
        self.folder.mkdir()
        self.procs = start_stack(self.folder)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    logs = tmp_path_factory.mktemp("emulated_drinking")
    holder = Stack(logs)
    yield holder, logs
    stop_stack(holder.procs)


def outputs(procs) -> str:
    return "\n".join(f"--- {p.name}\n{p.output()[-4000:]}" for p in procs)


def stamp_s(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


#: Attempts the test may take. A stall of the machine (under SCHED_FIFO, RT throttling
#: stalled the loop for 0.3 s in 8 of 22 runs; at nice -10 none in 20, but a virtual machine
#: may still pause) trips a watchdog, the motors go off, the arm drops and the returning
#: torque trips the velocity limit: that says nothing about tracking, this test's subject,
#: so the whole stack is started afresh. A start-up that does not reach an accepted goal on
#: a healthy loop, and a failed task with a watchdog trip in it, are retried; a failed task
#: without one, or wrong tracking, fails at once.
ATTEMPTS = 3


def test_drinking_through_the_serial_path_matches_the_simulator(ros_node, stack):
    holder, logs = stack
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.action import ActionClient
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_srvs.srv import Trigger

    from exo_bringup.experiments.offline import run_task_offline
    from exo_msgs.action import ExecuteTask
    from exo_msgs.msg import ControllerState, TaskStatus
    from exo_planning.tasks import load_task
    from exo_sim.simulator import load_sim_config

    node = ros_node
    reliable = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)
    states, statuses, diags = [], [], []
    node.create_subscription(ControllerState, "/exo/controller_state", states.append, reliable)
    node.create_subscription(TaskStatus, "/exo/task/status", statuses.append, 50)

    def on_diag(msg):
        for status in msg.status:
            if status.name == "exo_hw_bridge: serial_bridge":
                diags.append({kv.key: kv.value for kv in status.values})

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)

    client = ActionClient(node, ExecuteTask, "/exo/execute_task")
    enable = node.create_client(Trigger, "/exo/bridge/enable")

    def holding():
        recent = states[-50:]
        return all(s.safety_state == "ok" for s in recent) and diags and diags[-1].get("device_mode") == "enabled"

    def start_up():
        """Motors on once every process is up and the controller streams (the operator's
        "enable" after start-up; the emulated arm rests on the armrest until then: the CPU
        storm of four processes starting must not fall into the first seconds of control),
        a settle, the goal. ('', goal handle) when it was accepted on a healthy loop, else
        (why not, None)."""
        stack = holder.procs
        assert client.wait_for_server(timeout_sec=60.0), "no task sequencer\n" + outputs(stack)
        assert spin_until(node, lambda: len(states) > 1.0 / PERIOD_S, 60.0), "no controller states\n" + outputs(stack)
        assert enable.wait_for_service(timeout_sec=10.0)
        future = enable.call_async(Trigger.Request())
        assert spin_until(node, future.done, 10.0) and future.result().success, outputs(stack)
        if not spin_until(node, holding, 30.0):
            return "the loop did not close", None
        spin_until(node, lambda: False, 1.5)  # settle: the start-up transient is not part of the task
        if not holding():
            return "the loop was disturbed while settling", None
        sent = client.send_goal_async(ExecuteTask.Goal(task="drinking", time_scale=TIME_SCALE))
        assert spin_until(node, sent.done, 10.0), "no answer to the goal\n" + outputs(stack)
        handle = sent.result()
        return ("", handle) if handle.accepted else ("goal refused", None)

    def pause_seen() -> str:
        """A watchdog trip in this attempt ('' if none): the loop went without a joint state
        for the controller's 0.3 s, or without a command for the device's 50 ms."""
        if any(s.safety_state == "watchdog" for s in states):
            return "the controller's watchdog tripped"
        if any(int(d.get("device_watchdog_trips", "0")) > 0 for d in diags):
            return "the device's watchdog tripped"
        return ""

    while True:
        problem, handle = start_up()
        if not problem:
            diag_start = len(diags)
            result_future = handle.get_result_async()
            assert spin_until(node, result_future.done, 60.0), "task did not finish\n" + outputs(holder.procs)
            result = result_future.result().result
            spin_until(node, lambda: False, 0.3)  # the last controller states in flight
            # everything recorded, for a post-mortem (the attempt's log folder)
            np.savez(
                holder.folder / "controller_states.npz",
                **{
                    name: np.array([getattr(s, name) for s in states])
                    for name in ("position", "velocity", "reference_position", "error", "effort")
                },
                stamp=np.array([stamp_s(s.header.stamp) for s in states]),
                safety=np.array([s.safety_state for s in states]),
            )
            pause = pause_seen()
            if result.success or not pause:
                break
            problem = f"the task failed ({result.message}) after a pause of the machine: {pause}"
        gap = diags[-1].get("reader_max_gap_ms", "?") if diags else "?"
        print(f"\nattempt {holder.attempt}: {problem}; bridge reader's longest gap {gap} ms\n{outputs(holder.procs)}")
        assert holder.attempt < ATTEMPTS, f"{problem}, {ATTEMPTS} attempts\n" + outputs(holder.procs)
        holder.restart()
        states.clear()
        statuses.clear()
        diags.clear()
    stack = holder.procs
    assert result.success, f"{result.message} (recorded: {logs})\n" + outputs(stack)

    running = [s for s in statuses if s.state == "running" and s.task == "drinking"]
    t0 = stamp_s(running[0].header.stamp) - running[0].elapsed
    duration = load_task("drinking", time_scale=TIME_SCALE).duration_s
    t = np.array([stamp_s(s.header.stamp) for s in states])
    error = np.array([s.error for s in states])
    safety = [s.safety_state for s in states]
    in_task = (t >= t0) & (t <= t0 + duration)
    window = (t >= t0 + HOLD_S) & (t <= t0 + duration)
    assert all(safety[i] == "ok" for i in np.flatnonzero(in_task)), "safety trip during the task"
    samples = int(np.sum(window))
    expected = (duration - HOLD_S) / PERIOD_S
    assert samples > 0.8 * expected, f"{samples} controller states in the window, {expected:.0f} periods"
    rmse_ros = np.sqrt(np.mean(error[window] ** 2, axis=0))
    rmse_task = np.sqrt(np.mean(error[in_task] ** 2, axis=0))

    offline = run_task_offline(
        "drinking",
        "fsmc",
        "partial",
        seeds=[SEED],
        time_scale=TIME_SCALE,
        control_period_s=PERIOD_S,
        uncertainty=load_sim_config(holder.folder / "sim.yaml")[1],
        record=("error",),
    )
    off_window = offline.time_s >= HOLD_S
    rmse_off = np.sqrt(np.mean(offline.fields["error"][off_window, 0] ** 2, axis=0))

    link = diags[diag_start:] or diags[-1:]
    keys = ("late_tick_fraction", "command_delay_periods_mean", "loop_latency_ms_mean", "rtt_ms_mean")
    link_stats = {k: [d.get(k, "") for d in link] for k in keys}
    report = (
        f"drinking x{TIME_SCALE}, fsmc/partial, seed {SEED}, period {PERIOD_S * 1e3:.0f} ms\n"
        f"  RMSE after the initial hold, mrad: serial path {np.round(rmse_ros * 1e3, 3).tolist()}, "
        f"offline {np.round(rmse_off * 1e3, 3).tolist()}\n"
        f"  RMSE whole task, mrad: serial path {np.round(rmse_task * 1e3, 3).tolist()}, "
        f"sequencer's result {np.round(np.array(result.rmse) * 1e3, 3).tolist()}\n"
        f"  samples {samples} of {expected:.0f}; bridge during the task: {link_stats}"
    )
    print(report, file=sys.stderr)
    # the sequencer computes its RMSE from the same ControllerStates over the whole task
    assert np.allclose(result.rmse, rmse_task, rtol=0.05, atol=2e-4), report
    tolerance = ABS_TOL + REL_TOL * rmse_off
    assert np.all(np.abs(rmse_ros - rmse_off) <= tolerance), report + f"\n  tolerance {tolerance}"
