"""Every custom interface of exo_msgs crosses a real process boundary over real DDS.

A peer process (peers/interface_peer.py) echoes each message, serves SetControlMode and
StartTask and runs ExecuteTask; this test publishes, calls and sends goals, and asserts on
the content that arrived back.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from rosutil import Process, spin_until

pytestmark = pytest.mark.ros

PEER = Path(__file__).resolve().parent / "peers" / "interface_peer.py"


@pytest.fixture
def peer(tmp_path):
    import sys

    proc = Process([sys.executable, PEER], "interface_peer", tmp_path)
    yield proc
    proc.stop()


def _array_fields(message_class) -> tuple:
    """The float64[] fields of a message class, in the order of its definition."""
    return tuple(
        name for name, kind in message_class.get_fields_and_field_types().items() if kind == "sequence<double>"
    )


def test_the_controller_core_fills_every_array_of_controller_state():
    """exo_control.controller.CONTROLLER_STATE_FIELDS (the ROS-free core's list, which the node
    and the offline runner fill) is the message's list of float64[] fields, in its order."""
    from exo_control.controller import CONTROLLER_STATE_FIELDS
    from exo_msgs.msg import ControllerState

    assert CONTROLLER_STATE_FIELDS == _array_fields(ControllerState)


def _filled_messages():
    from exo_msgs.msg import ControllerState, GloveCommand, GloveState, JointCommand, TaskStatus

    names = ["shoulder_abduction", "shoulder_flexion", "elbow_flexion"]
    cmd = JointCommand(name=names, effort=[1.5, -2.25, 0.125])
    cmd.header.stamp.sec, cmd.header.stamp.nanosec = 12, 345
    state = ControllerState(joint_names=names, controller="fsmc", gravity="partial", safety_state="ok")
    for i, field in enumerate(_array_fields(ControllerState)):
        setattr(state, field, [i + 0.1, i + 0.2, i + 0.3])
    glove_cmd = GloveCommand(command=GloveCommand.CLOSE, grip_strength=0.75)
    glove_state = GloveState(state=GloveState.CLOSED, grip_strength=0.5, holding_object=True, payload_mass=0.55)
    status = TaskStatus(
        task="drinking", phase="to_mouth", phase_index=3, progress=0.25, elapsed=17.0, duration=68.0, state="running"
    )
    return {
        "joint_command": cmd,
        "controller_state": state,
        "glove_command": glove_cmd,
        "glove_state": glove_state,
        "task_status": status,
    }


def _wait_for_subscribers(node, publishers, timeout=20.0):
    assert spin_until(node, lambda: all(p.get_subscription_count() > 0 for p in publishers), timeout), (
        "peer did not discover the test's publishers"
    )


def test_every_message_crosses_the_process_boundary(ros_node, peer):
    messages = _filled_messages()
    received = {}
    publishers = []
    for topic, msg in messages.items():
        ros_node.create_subscription(type(msg), f"echo/{topic}", lambda m, t=topic: received.setdefault(t, m), 10)
        publishers.append(ros_node.create_publisher(type(msg), f"in/{topic}", 10))
    _wait_for_subscribers(ros_node, publishers)
    # Wait until the peer's echo publishers have matched our subscriptions too.
    assert spin_until(ros_node, lambda: all(ros_node.count_publishers(f"echo/{t}") > 0 for t in messages), 20.0), (
        peer.output()
    )
    deadline = time.monotonic() + 20.0
    while len(received) < len(messages) and time.monotonic() < deadline:
        for pub, (topic, msg) in zip(publishers, messages.items(), strict=True):
            if topic not in received:
                pub.publish(msg)
        spin_until(ros_node, lambda: len(received) == len(messages), 0.3)
    assert set(received) == set(messages), f"missing echoes: {set(messages) - set(received)}\n{peer.output()}"
    for topic, msg in messages.items():
        assert received[topic] == msg, f"{topic}: sent {msg}, got back {received[topic]}"
    assert received["controller_state"].sliding_surface.tolist() == pytest.approx([6.1, 6.2, 6.3])
    assert received["joint_command"].header.stamp.nanosec == 345


def _call(node, client, request, timeout=20.0):
    assert client.wait_for_service(timeout_sec=timeout), f"service {client.srv_name} not available"
    future = client.call_async(request)
    assert spin_until(node, future.done, timeout)
    return future.result()


def test_services_answer_from_another_process(ros_node, peer):
    from exo_msgs.srv import SetControlMode, StartTask

    mode = ros_node.create_client(SetControlMode, "set_control_mode")
    ok = _call(ros_node, mode, SetControlMode.Request(controller="fsmc", gravity="partial"))
    assert (ok.accepted, ok.controller, ok.gravity) == (True, "fsmc", "partial")
    refused = _call(ros_node, mode, SetControlMode.Request(controller="bogus", gravity="none"))
    assert not refused.accepted and "bogus" in refused.reason
    start = ros_node.create_client(StartTask, "start_task")
    answer = _call(ros_node, start, StartTask.Request(task="drinking", time_scale=0.5))
    assert answer.accepted and "0.5" in answer.reason


def test_action_runs_to_completion_with_feedback(ros_node, peer):
    from rclpy.action import ActionClient

    from exo_msgs.action import ExecuteTask

    client = ActionClient(ros_node, ExecuteTask, "execute_task")
    assert client.wait_for_server(timeout_sec=20.0), peer.output()
    feedback = []
    goal_future = client.send_goal_async(
        ExecuteTask.Goal(task="drinking", time_scale=0.1), feedback_callback=lambda f: feedback.append(f.feedback)
    )
    assert spin_until(ros_node, goal_future.done, 20.0)
    handle = goal_future.result()
    assert handle.accepted
    result_future = handle.get_result_async()
    assert spin_until(ros_node, result_future.done, 20.0)
    result = result_future.result().result
    assert result.success and result.message == "ran drinking x0.1"
    assert list(result.rmse) == [0.01, 0.02, 0.03]
    assert result.joint_names == ["shoulder_abduction", "shoulder_flexion", "elbow_flexion"]
    spin_until(ros_node, lambda: len(feedback) == 3, 2.0)
    assert [f.phase_index for f in feedback] == [0, 1, 2], "feedback lost or reordered"
