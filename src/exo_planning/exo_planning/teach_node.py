"""Teach mode node: store the arm's current pose as a named pose of a task (paper section V.B).

The paper's poses were "predefined via human demonstration": the user (or a therapist)
moves the arm, and the current joint angles become a pose of the task. This node keeps the
latest /joint_states and, on /exo/teach/capture (exo_msgs/srv/CapturePose: task, pose ->
success, message, position), writes those angles into the task file with
exo_planning.teach.capture_pose (validated as a whole task, the file replaced atomically).

Where it writes: a task given by name is written to ``<output_dir>/<task>.yaml``, the
per-user copy the task sequencer looks up first (default ~/.exo/tasks); on the first
capture for a shipped task the shipped file is copied there, so the installed file is
never edited. A task given as a path (contains "/" or ends in .yaml) is edited in place.

One-shot CLI: ``teach_pose --task drinking --pose grasp`` waits for one joint state,
captures it, prints the result and exits (0 on success, 1 when refused, 2 on a timeout).
Without --task/--pose it runs as a node. ROS arguments follow ``--ros-args`` as usual.

Units: rad, rad/s, s.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import JointState

from exo_msgs.srv import CapturePose
from exo_planning.robot_model import ACTUATED_JOINTS, JointOrderError, joint_order, load_robot_model
from exo_planning.sequencer import DEFAULT_USER_TASK_DIR
from exo_planning.spinning import sigint_through_rclpy, signal_ends_normally
from exo_planning.tasks import TaskError, task_path
from exo_planning.teach import TeachError, capture_pose


class CaptureRefused(ValueError):
    """A capture cannot be made (no or stale joint state, arm moving, bad task or pose)."""


def joint_angles_from_state(msg: JointState) -> tuple:
    """(q, dq or None) of the actuated joints (ACTUATED_JOINTS order) from a JointState.

    CaptureRefused when a joint is missing or a value is not finite. dq is None when the
    message carries no velocities.
    """
    names = list(msg.name)
    try:
        index = joint_order(names)
    except JointOrderError as exc:
        raise CaptureRefused(f"the joint state's {exc}") from None
    if len(msg.position) != len(names):
        raise CaptureRefused(f"the joint state has {len(msg.position)} positions for {len(names)} joints")
    q = np.asarray(msg.position, dtype=float)[index]
    if not np.all(np.isfinite(q)):
        raise CaptureRefused(f"the joint state has non-finite positions {q.tolist()}")
    dq = None
    if len(msg.velocity) == len(names):
        dq = np.asarray(msg.velocity, dtype=float)[index]
        if not np.all(np.isfinite(dq)):
            raise CaptureRefused(f"the joint state has non-finite velocities {dq.tolist()}")
    return q, dq


def target_file(task: str, output_dir) -> tuple:
    """(path to write, shipped file to copy first or None) for a task name or path.

    A path is edited in place; a name is written to <output_dir>/<name>.yaml, created as a
    copy of the shipped task when it does not exist yet. TaskError for an unknown name.
    """
    text = str(task).strip()
    if not text:
        raise CaptureRefused("empty task name")
    if "/" in text or text.endswith((".yaml", ".yml")):
        return task_path(Path(text).expanduser()), None
    if not output_dir:
        raise CaptureRefused("output_dir is empty: give the task as a path to the file to edit")
    target = Path(str(output_dir)).expanduser() / f"{text}.yaml"
    if target.is_file():
        return target, None
    return target, task_path(text)  # TaskError (listing the tasks) when there is no such task


class TeachNode(Node):
    def __init__(self, node_name: str = "teach_pose", **kwargs):
        super().__init__(node_name, **kwargs)

        def declare(name, default, description):
            self.declare_parameter(name, default, ParameterDescriptor(description=description))

        declare("output_dir", DEFAULT_USER_TASK_DIR, "folder of the per-user task copies that captures write")
        declare("user", "", "user profile (config/users): limits and link lengths for validation")
        declare("space", "joints", "store joints_rad ('joints') or the hand position_m by FK ('position')")
        declare("max_state_age_s", 1.0, "refuse a capture when the last joint state is older (wall clock), s")
        declare("max_speed_rad_s", 0.05, "refuse a capture while any actuated joint moves faster, rad/s")
        declare("note", "", "end-of-line comment on the stored pose (empty: 'taught <time>')")
        self._model = load_robot_model(user=self.get_parameter("user").value or None)
        self._lock = threading.Lock()
        self._state = None  # (JointState, monotonic arrival time)
        self.state_received = threading.Event()
        self.create_subscription(JointState, "joint_states", self._on_joint_state, 10)
        self.create_service(CapturePose, "exo/teach/capture", self._on_capture)
        self.get_logger().info(f"teach mode ready; captures go to {self.get_parameter('output_dir').value}")

    def _on_joint_state(self, msg: JointState):
        with self._lock:
            self._state = (msg, time.monotonic())
        self.state_received.set()

    def capture(self, task: str, pose: str) -> tuple:
        """Store the latest joint state as pose ``pose`` of ``task``: (q, path, message).

        Raises CaptureRefused, TeachError or TaskError with the reason; no file changes then.
        """
        with self._lock:
            state = self._state
        if state is None:
            raise CaptureRefused("no joint state received on /joint_states yet")
        msg, arrival = state
        age = time.monotonic() - arrival
        max_age = float(self.get_parameter("max_state_age_s").value)
        if age > max_age:
            raise CaptureRefused(f"the last joint state is {age:.2f} s old (max_state_age_s {max_age} s)")
        q, dq = joint_angles_from_state(msg)
        max_speed = float(self.get_parameter("max_speed_rad_s").value)
        if dq is not None and np.max(np.abs(dq)) > max_speed:
            j = int(np.argmax(np.abs(dq)))
            raise CaptureRefused(
                f"the arm is moving ({ACTUATED_JOINTS[j]} at {dq[j]:.3f} rad/s > max_speed_rad_s {max_speed}): "
                "hold it still to capture"
            )
        path, shipped = target_file(task, self.get_parameter("output_dir").value)
        created = False
        if shipped is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(shipped.read_text(encoding="utf-8"), encoding="utf-8")
            created = True
        note = self.get_parameter("note").value or None
        try:
            capture_pose(path, pose, q, self._model, space=self.get_parameter("space").value, note=note)
        except BaseException:
            if created:  # leave no copy behind for a refused first capture
                path.unlink(missing_ok=True)
            raise
        where = f"{path} (a copy of {shipped})" if created else str(path)
        message = f"pose {pose!r} of task {task!r} = {np.round(q, 6).tolist()} rad stored in {where}"
        self.get_logger().info(message)
        return q, path, message

    def _on_capture(self, request, response):
        try:
            q, _, message = self.capture(request.task, request.pose)
        except (CaptureRefused, TeachError, TaskError, OSError) as exc:
            response.success, response.message, response.position = False, str(exc), []
            self.get_logger().warning(f"capture {request.task!r}/{request.pose!r} refused: {exc}")
            return response
        response.success, response.message, response.position = True, message, q.tolist()
        return response


def _parse(argv):
    parser = argparse.ArgumentParser(
        prog="teach_pose",
        description="Teach mode: store the arm's current pose (/joint_states) as a named pose of a task. "
        "Without --task/--pose: run the node (service /exo/teach/capture).",
    )
    parser.add_argument("--task", help="task name (writes <output-dir>/<task>.yaml) or path of a task file")
    parser.add_argument("--pose", help="name of the pose to create or overwrite")
    parser.add_argument(
        "--output-dir", help=f"per-user task folder (default: parameter output_dir, {DEFAULT_USER_TASK_DIR})"
    )
    parser.add_argument("--user", help="user profile (config/users)")
    parser.add_argument("--space", choices=("joints", "position"), help="store joint angles or the hand position")
    parser.add_argument("--timeout", type=float, default=10.0, help="how long to wait for a joint state, s")
    args = parser.parse_args(argv)
    if (args.task is None) != (args.pose is None):
        parser.error("--task and --pose go together")
    return args


def main(argv=None):
    argv = list(sys.argv if argv is None else argv)
    args = _parse(remove_ros_args(argv)[1:])
    overrides = {"output_dir": args.output_dir, "user": args.user, "space": args.space}
    parameter_overrides = [
        Parameter(k, value=os.fspath(v) if k == "output_dir" else v) for k, v in overrides.items() if v is not None
    ]
    sigint_through_rclpy()  # KeyboardInterrupt never lands inside rclpy (exo_planning.spinning)
    rclpy.init(args=argv)
    node = None
    status = 0
    try:
        with signal_ends_normally():
            # The one-shot run is a node of its own name, beside a running teach_pose node.
            name = "teach_pose" if args.task is None else "teach_pose_once"
            node = TeachNode(name, parameter_overrides=parameter_overrides)
            if args.task is None:
                rclpy.spin(node)
            else:
                deadline = time.monotonic() + args.timeout
                while not node.state_received.is_set() and time.monotonic() < deadline:
                    rclpy.spin_once(node, timeout_sec=0.05)
                if not node.state_received.is_set():
                    print(f"teach_pose: no joint state on /joint_states within {args.timeout} s", file=sys.stderr)
                    status = 2
                else:
                    try:
                        _, _, message = node.capture(args.task, args.pose)
                        print(message)
                    except (CaptureRefused, TeachError, TaskError, OSError) as exc:
                        print(f"teach_pose: refused: {exc}", file=sys.stderr)
                        status = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
