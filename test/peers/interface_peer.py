"""Peer process for test_interfaces_ros: echoes every custom message, serves the services
and the action. Started as its own process by the test, so everything crosses DDS."""

import time

import rclpy
from rclpy.action import ActionServer
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from exo_msgs.action import ExecuteTask
from exo_msgs.msg import ControllerState, GloveCommand, GloveState, JointCommand, TaskStatus
from exo_msgs.srv import SetControlMode, StartTask

MESSAGES = {
    "joint_command": JointCommand,
    "controller_state": ControllerState,
    "glove_command": GloveCommand,
    "glove_state": GloveState,
    "task_status": TaskStatus,
}


class InterfacePeer(Node):
    def __init__(self):
        super().__init__("interface_peer")
        self._echo_publishers = {}
        for topic, msg_type in MESSAGES.items():
            self._echo_publishers[topic] = self.create_publisher(msg_type, f"echo/{topic}", 10)
            self.create_subscription(msg_type, f"in/{topic}", self._echo(topic), 10)
        self.create_service(SetControlMode, "set_control_mode", self._set_mode)
        self.create_service(StartTask, "start_task", self._start_task)
        self._action = ActionServer(self, ExecuteTask, "execute_task", self._execute)

    def _echo(self, topic):
        return lambda msg: self._echo_publishers[topic].publish(msg)

    def _set_mode(self, request, response):
        response.accepted = request.controller in ("pd", "smc", "fsmc")
        response.reason = "" if response.accepted else f"peer refuses {request.controller!r}"
        response.controller = request.controller
        response.gravity = request.gravity
        return response

    def _start_task(self, request, response):
        response.accepted = request.task == "drinking"
        response.reason = f"task {request.task!r} at scale {request.time_scale}"
        return response

    def _execute(self, goal_handle):
        for i in range(3):
            feedback = ExecuteTask.Feedback()
            feedback.phase = f"phase_{i}"
            feedback.phase_index = i
            feedback.progress = (i + 1) / 3.0
            feedback.elapsed = float(i)
            goal_handle.publish_feedback(feedback)
            time.sleep(0.2)  # a real task's feedback is spread over time
        goal_handle.succeed()
        result = ExecuteTask.Result()
        result.success = True
        result.message = f"ran {goal_handle.request.task} x{goal_handle.request.time_scale}"
        result.joint_names = ["shoulder_abduction", "shoulder_flexion", "elbow_flexion"]
        result.rmse = [0.01, 0.02, 0.03]
        result.elapsed = 68.0
        return result


def main():
    rclpy.init()
    node = InterfacePeer()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
