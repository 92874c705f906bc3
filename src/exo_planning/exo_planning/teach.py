"""Teach mode, ROS-free part: store a demonstrated pose in a task file.

The paper's poses were "predefined via human demonstration" (section V.B): the user (or a
therapist) moves the arm, and the current joint angles become a named pose of a task.
capture_pose writes that pose into the task YAML file and keeps the rest of the file as it
is (comments, order, layout): only the lines of that one pose entry are replaced, or new
lines are appended at the end of the ``poses`` block. The result is validated as a whole
task (limits, reachability, velocity of every move) before the file is replaced
atomically, so a rejected capture leaves the file untouched.

Units: rad, m.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from datetime import datetime
from pathlib import Path

import numpy as np
import yaml

from .kinematics import forward_kinematics, full_angles
from .robot_model import ACTUATED_JOINTS, RobotModel, load_robot_model
from .tasks import Task, TaskError, _Document, parse_task, task_path

_POSE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
#: Stored precision: 1e-6 rad (far below encoder resolution), 1e-5 m.
JOINT_DECIMALS = 6
POSITION_DECIMALS = 5


class TeachError(ValueError):
    """A pose cannot be captured (bad name or angles, outside limits, or the task would become invalid)."""


def _last_line(node) -> int:
    """0-based last line holding text of a node (block collections end on the next token)."""
    if isinstance(node, yaml.ScalarNode) or getattr(node, "flow_style", False):
        mark = node.end_mark
        return mark.line - 1 if mark.column == 0 and mark.line > node.start_mark.line else mark.line
    children = node.value if isinstance(node, yaml.SequenceNode) else [n for kv in node.value for n in kv]
    return max([node.start_mark.line] + [_last_line(child) for child in children])


def _validated_angles(joint_angles_3, model: RobotModel) -> np.ndarray:
    try:
        q = np.array(joint_angles_3, dtype=float)
    except (TypeError, ValueError):
        raise TeachError(f"joint angles must be 3 numbers (rad), got {joint_angles_3!r}") from None
    if q.shape != (3,) or not np.all(np.isfinite(q)):
        raise TeachError(
            f"joint angles must be 3 finite numbers (rad) in order {ACTUATED_JOINTS}, got {joint_angles_3!r}"
        )
    q = np.round(q, JOINT_DECIMALS)
    margin = model.soft_margin_rad
    for j, joint in enumerate(ACTUATED_JOINTS):
        lo, hi = model.position_limits_rad[j] + np.array([margin, -margin])
        if not lo <= q[j] <= hi:
            raise TeachError(
                f"{joint} = {q[j]:.4f} rad is outside the usable range [{lo:.4f}, {hi:.4f}] rad "
                f"(joint limits minus the soft margin {margin} rad); pose not stored"
            )
    return q


def capture_pose(
    task_file: str | Path,
    pose_name: str,
    joint_angles_3,
    model: RobotModel | None = None,
    *,
    space: str = "joints",
    description: str | None = None,
    note: str | None = None,
) -> Task:
    """Write pose ``pose_name`` = the actuated joint angles (rad, ACTUATED_JOINTS order) into a task file.

    task_file: path of the task YAML (or a shipped task name). An existing pose of that name
    is replaced (its description kept unless ``description`` is given); a new one is appended
    to the ``poses`` block. space: "joints" stores ``joints_rad`` (the demonstrated angles);
    "position" stores ``position_m``, the hand position FK(q) in frame 0, so the pose follows
    the point in space for other users (IK at load). note: end-of-line comment (default
    "taught <ISO time>"; "" for none). Returns the task as loaded from the new file.
    Raises TeachError (file unchanged) and TaskError for an already malformed file.
    """
    if not isinstance(pose_name, str) or not _POSE_NAME.match(pose_name):
        raise TeachError(f"pose name must be an identifier (letters, digits, _), got {pose_name!r}")
    if space not in ("joints", "position"):
        raise TeachError(f"space must be 'joints' or 'position', got {space!r}")
    model = model if model is not None else load_robot_model()
    q = _validated_angles(joint_angles_3, model)
    path = task_path(task_file)
    text = path.read_text(encoding="utf-8")
    doc = _Document(text, str(path))
    root = doc.root
    poses = doc.node("poses")
    if not isinstance(root, yaml.MappingNode) or poses is root or not isinstance(poses, yaml.MappingNode):
        raise TeachError(f"{path}: no 'poses' mapping to write into")
    if poses.flow_style:
        raise TeachError(
            f"{path}:{poses.start_mark.line + 1}: the poses block is in flow style; write it in block style"
        )

    if space == "joints":
        value = "joints_rad: [" + ", ".join(f"{v:.{JOINT_DECIMALS}f}" for v in q) + "]"
    else:
        p = forward_kinematics(full_angles(q), model.link_lengths)[:3, 3]
        value = "position_m: [" + ", ".join(f"{v:.{POSITION_DECIMALS}f}" for v in p) + "]"
    if note is None:
        note = f"taught {datetime.now().isoformat(timespec='seconds')}"
    comment = f"  # {note}" if note else ""

    lines = text.splitlines(keepends=True)
    entry = next(((k, v) for k, v in poses.value if isinstance(k, yaml.ScalarNode) and k.value == pose_name), None)
    if entry is not None:
        key, old = entry
        indent = key.start_mark.column
        child = old.start_mark.column if isinstance(old, yaml.MappingNode) and not old.flow_style else indent + 2
        if description is None and isinstance(doc.data["poses"][pose_name], dict):
            description = doc.data["poses"][pose_name].get("description")
        first, last = key.start_mark.line, _last_line(old)
    else:
        indent = poses.value[0][0].start_mark.column if poses.value else poses.start_mark.column
        child = indent + 2
        first = last = _last_line(poses)
        first += 1
    new = [f"{' ' * indent}{pose_name}:\n", f"{' ' * child}{value}{comment}\n"]
    if description is not None:
        new.append(f"{' ' * child}description: {json.dumps(str(description))}\n")
    if last < len(lines) and not lines[last].endswith("\n"):
        lines[last] += "\n"
    new_text = "".join(lines[:first] + new + lines[last + 1 :])

    try:
        task = parse_task(new_text, model, source=str(path))
    except TaskError as exc:
        raise TeachError(f"storing pose {pose_name!r} would make the task invalid, file unchanged: {exc}") from None
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as stream:
            stream.write(new_text)
        os.chmod(tmp, path.stat().st_mode & 0o7777)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return task
