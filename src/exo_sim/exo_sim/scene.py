"""Where things are for a task: the bottle on the table and the user's mouth. ROS-free.

The simulated bottle stands where the hand is when the glove first closes (the pose held
during that glove step), and the hand counts as "at the mouth" near the task's pose named
``mouth`` (drinking happens there). A task without a glove close has no bottle; one without
a ``mouth`` pose has no drinking. Positions are the hand's grasp point in frame 0, m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from exo_planning.stamps import seconds_to_ns


@dataclass(frozen=True)
class Scene:
    initial_pose: np.ndarray  # (3,) actuated joint angles, rad
    grasp_position: np.ndarray | None  # (3,) m, or None
    mouth_position: np.ndarray | None  # (3,) m, or None


def task_scene(task) -> Scene:
    """The scene of an exo_planning Task."""
    grasp = None
    for phase in task.phases:
        if phase.kind == "glove" and phase.glove == "close":
            grasp = np.asarray(task.hand_positions[phase.pose], dtype=float)
            break
    mouth = task.hand_positions.get("mouth")
    return Scene(
        initial_pose=task.initial_pose,
        grasp_position=grasp,
        mouth_position=None if mouth is None else np.asarray(mouth, dtype=float),
    )


def apply_scene(simulator, scene: Scene) -> None:
    """Tell an ExoSimulator where the bottle and the mouth are."""
    if scene.grasp_position is not None:
        simulator.set_grasp_position(scene.grasp_position)
    simulator.set_mouth_position(scene.mouth_position)


class GloveSchedule:
    """Glove commands waiting for their stamp (ns of sim time), applied in stamp order.

    The sequencer stamps each glove command with its phase time; the simulator applies it at
    the first control step that starts at or after that stamp, whenever the message arrived.
    The ROS simulator node and the offline runner both use this, so they switch the glove
    at the same step.
    """

    def __init__(self):
        self._queue: list = []

    def add(self, stamp_ns: int, closed: bool) -> None:
        self._queue.append((int(stamp_ns), bool(closed)))
        self._queue.sort(key=lambda item: item[0])

    def clear(self) -> None:
        self._queue.clear()

    def apply_due(self, simulator) -> int:
        """Send every command whose stamp has come to the simulator; returns how many."""
        now_ns = seconds_to_ns(simulator.time_s)
        applied = 0
        while self._queue and self._queue[0][0] <= now_ns:
            _, closed = self._queue.pop(0)
            simulator.command_glove(closed)
            applied += 1
        return applied
