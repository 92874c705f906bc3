"""Where things are for a task: the bottle on the table and the user's mouth. ROS-free.

The simulated bottle stands where the hand is when the glove first closes (the pose held
during that glove step), and the hand counts as "at the mouth" near the task's pose named
``mouth`` (drinking happens there). A task without a glove close has no bottle; one without
a ``mouth`` pose has no drinking. Positions are the hand's grasp point in frame 0, m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from exo_planning.glove import GloveSchedule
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


def apply_due_gloves(schedule: GloveSchedule, simulator) -> int:
    """Send the simulator every glove command whose stamp has come (exo_planning.glove);
    returns how many.

    A command applies at the first control step that starts at or after its stamp, whenever
    its message arrived; the sim node and the offline runner both step through this, so they
    switch the glove at the same step.
    """
    due = schedule.pop_due(seconds_to_ns(simulator.time_s))
    for closed in due:
        simulator.command_glove(closed)
    return len(due)
