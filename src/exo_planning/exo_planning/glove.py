"""Glove commands that wait for their stamp (ROS-free).

The task sequencer stamps each glove command with the time of its phase. The simulator (the
sim node and the offline runner, in sim time) and the hardware bridge (in host time) hold a
command until that time and then switch the glove, so one glove command means the same on
the simulated and the real arm.
"""

from __future__ import annotations


class GloveSchedule:
    """Glove commands waiting for their stamp (ns), handed out in stamp order (equal stamps in
    the order they were added)."""

    def __init__(self):
        self._queue: list = []  # (due ns, closed), sorted by due

    def __len__(self) -> int:
        return len(self._queue)

    def add(self, stamp_ns: int, closed: bool) -> None:
        self._queue.append((int(stamp_ns), bool(closed)))
        self._queue.sort(key=lambda item: item[0])

    def clear(self) -> None:
        self._queue.clear()

    def pop_due(self, now_ns: int) -> list[bool]:
        """The commands (True = close) whose stamp is at or before now_ns, oldest first; they
        leave the schedule."""
        due = []
        while self._queue and self._queue[0][0] <= now_ns:
            due.append(self._queue.pop(0)[1])
        return due
