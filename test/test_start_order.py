"""Any start order works: the README's `ros2 run` sequence (exo_sim in real time, the joint
controller, the task sequencer), started from the installed executables one by one, in each
of the six orders and with a pause between them as a user typing them has, reaches a state
where a goal is accepted without a manual reset; the task then stops on a cancel.

A node is started once the previous one is in the graph, then PAUSE_S later: the arm must
not fall, trip or fault while the loop is incomplete (exo_sim rests until a controller
answers; the controller starts from the torque that holds the resting arm and holds; the
sequencer waits for the controller's latched totals).
The DDS transport is the stack's (tools/env.sh, UDPv4 on loopback): with Fast DDS's shared
memory a node joining the running loop can stop a loop process for 333 ms, and the arm falls
(docs/design-decisions.md, "DDS transport").
"""

from __future__ import annotations

import itertools

import pytest

from rosutil import ROOT, Process, spin_until

INSTALL = ROOT / "install"
#: The README's commands, as (name, executable, ROS arguments).
NODES = {
    "exo_sim": (INSTALL / "exo_sim/lib/exo_sim/sim_node", ["-p", "mode:=realtime"]),
    "joint_controller": (
        INSTALL / "exo_control/lib/exo_control/joint_controller",
        ["-p", "controller:=fsmc", "-p", "gravity:=partial"],
    ),
    "task_sequencer": (INSTALL / "exo_planning/lib/exo_planning/task_sequencer", ["-p", "use_sim_time:=true"]),
}
#: Pause between one node appearing in the graph and the next start, s: a user typing the
#: next command. Long enough for the simulated arm to fall if it were not resting (it falls
#: to the elbow's stop in about 0.5 s).
PAUSE_S = 1.0
#: The task, shortened: drinking at a fifth of its length (peak reference speed 0.69 rad/s).
TIME_SCALE = 0.2


@pytest.mark.parametrize("order", list(itertools.permutations(NODES)), ids=lambda o: "-then-".join(o))
def test_any_start_order_reaches_an_accepted_goal(ros_node, tmp_path, order):
    from rclpy.action import ActionClient

    from exo_msgs.action import ExecuteTask
    from exo_msgs.msg import TaskStatus

    statuses = []
    ros_node.create_subscription(TaskStatus, "/exo/task/status", statuses.append, 10)
    procs = []
    try:
        for name in order:
            exe, params = NODES[name]
            procs.append(Process([exe, "--ros-args", *params], name, tmp_path))
            # 30 s: a node's start-up (imports, compiled kernels from the cache) on a loaded machine
            assert spin_until(ros_node, lambda n=name: n in ros_node.get_node_names(), 30.0), procs[-1].output()
            spin_until(ros_node, lambda: False, PAUSE_S)  # the user's pause before the next command
        outputs = lambda: "\n".join(f"--- {p.name}\n{p.output()[-3000:]}" for p in procs)  # noqa: E731
        # Ready without a reset: the sequencer's refusal clears (it holds the controller's
        # totals and the controller is not in fault). 20 s: discovery among four new processes.
        ready = lambda: statuses and statuses[-1].refusal == "" and statuses[-1].state == "idle"  # noqa: E731
        assert spin_until(ros_node, ready, 20.0), f"{statuses[-1:]}\n{outputs()}"
        client = ActionClient(ros_node, ExecuteTask, "/exo/execute_task")
        assert client.wait_for_server(timeout_sec=10.0)
        sent = client.send_goal_async(ExecuteTask.Goal(task="drinking", time_scale=TIME_SCALE))
        assert spin_until(ros_node, sent.done, 10.0) and sent.result().accepted, outputs()
        handle = sent.result()
        # The start order is what is tested: the accepted task is stopped smoothly at once (a
        # cancel). A whole task in real time on this 2-core machine meets the loop stalls of
        # docs/benchmarks.md ("Gaps when a process joins").
        canceled = handle.cancel_goal_async()
        assert spin_until(ros_node, canceled.done, 10.0), outputs()
        result = handle.get_result_async()
        assert spin_until(ros_node, result.done, 10.0), outputs()
        assert "cancel" in result.result().result.message, result.result().result.message
    finally:
        for proc in reversed(procs):
            proc.stop()
