"""The controller's reference queue (ROS-free): segments by start time, stamp-0 stops, holds."""

import numpy as np
import pytest

from exo_control.reference import ReferenceQueue, ReferenceQueueError
from exo_planning.sequencer import TaskRun, stop_segment
from exo_planning.tasks import load_task
from exo_planning.trajectory import min_jerk_segment

HOME = np.array([0.0, -1.2, 1.4])


def _move(q0, q1, start, duration=1.0):
    return min_jerk_segment(np.asarray(q0, float), np.asarray(q1, float), start, duration)


def test_holds_the_pose_until_the_first_segment_starts_and_returns_copies():
    queue = ReferenceQueue(HOME)
    segment = _move(HOME, HOME + 0.3, start=10.0)
    queue.add(segment)
    q, dq, ddq = queue.sample(9.999)
    np.testing.assert_array_equal(q, HOME)
    np.testing.assert_array_equal(dq, 0.0)
    q[:] = 99.0  # the caller's array is its own
    np.testing.assert_array_equal(queue.sample(5.0)[0], HOME)
    for got, expected in zip(queue.sample(10.4), segment.sample(10.4), strict=True):
        np.testing.assert_array_equal(got, expected)
    np.testing.assert_allclose(queue.sample(20.0)[0], HOME + 0.3)  # after its end: its last point held
    np.testing.assert_array_equal(queue.sample(20.0)[1], 0.0)


def test_a_new_segment_replaces_those_starting_at_or_after_it():
    queue = ReferenceQueue(HOME)
    a, b = _move(HOME, HOME + 0.1, 1.0), _move(HOME + 0.1, HOME + 0.2, 3.0)
    queue.add(a)
    queue.add(b)
    c = _move(HOME + 0.1, HOME - 0.2, 2.0, duration=2.5)
    queue.add(c)  # a corrected plan from t = 2 on: b is dropped
    assert len(queue) == 2
    np.testing.assert_array_equal(queue.sample(1.5)[0], a.sample(1.5)[0])
    np.testing.assert_array_equal(queue.sample(3.5)[0], c.sample(3.5)[0])
    same = _move(HOME, HOME + 0.5, 2.0)
    queue.add(same)  # the same start time replaces too
    np.testing.assert_array_equal(queue.sample(2.5)[0], same.sample(2.5)[0])
    assert len(queue) == 1  # a, no longer reachable, was dropped when 'same' became active


def test_a_stamp_zero_segment_starts_at_the_next_sample_and_replaces_everything():
    queue = ReferenceQueue(HOME)
    queue.add(_move(HOME, HOME + 0.4, 0.0, 4.0))
    later = _move(HOME + 0.4, HOME, 10.0)
    queue.add(later)
    q, dq, ddq = queue.sample(2.0)
    stop = stop_segment(q, dq, ddq, 0.5)  # times from 0 = "now"
    queue.add(stop, start_now=True)
    q_now, dq_now, _ = queue.sample(2.01)  # the next sample: the stop starts here
    np.testing.assert_allclose(q_now, q, atol=1e-15)
    np.testing.assert_allclose(dq_now, dq, atol=1e-15)
    np.testing.assert_allclose(queue.sample(2.51)[0], q + dq * 0.25, atol=1e-15)
    np.testing.assert_allclose(queue.sample(11.0)[0], q + dq * 0.25, atol=1e-15)  # 'later' never starts
    np.testing.assert_array_equal(queue.sample(11.0)[1], 0.0)


def test_segments_added_after_a_pending_stop_keep_their_arrival_order():
    """A stop and then a new plan arrive between two samples: the plan is not wiped by the stop."""
    queue = ReferenceQueue(HOME)
    queue.add(_move(HOME, HOME + 0.4, 0.0, 4.0))
    q, dq, ddq = queue.sample(2.0)
    queue.add(stop_segment(q, dq, ddq, 0.5), start_now=True)
    plan = _move(q + dq * 0.25, HOME, 5.0)
    queue.add(plan)
    assert len(queue) == 3
    queue.sample(2.01)
    np.testing.assert_array_equal(queue.sample(5.5)[0], plan.sample(5.5)[0])
    # ...and a stamped segment that starts before the next sample replaces the stop, as in order.
    early = ReferenceQueue(HOME)
    early.add(stop_segment(HOME, np.zeros(3), np.zeros(3)), start_now=True)
    back = _move(HOME, HOME + 0.2, 0.5)
    early.add(back)
    np.testing.assert_array_equal(early.sample(1.0)[0], back.sample(1.0)[0])


def test_the_sequencers_segments_reproduce_the_task_in_the_queue():
    """The contract with the task sequencer: queued as sent, the reference is the task's spline."""
    task = load_task("drinking", time_scale=0.1)
    t0 = 50.0
    run = TaskRun(task, t0, lookahead_s=0.5)
    queue = ReferenceQueue(task.initial_pose)
    whole = task.trajectory(t0)
    for t in np.arange(t0 - 0.5, run.end_time + 0.5, 0.002):
        for item in run.due(t):
            if item.kind == "trajectory":
                queue.add(item.trajectory)
        q, dq, ddq = queue.sample(t)
        expected = whole.sample(t)
        np.testing.assert_allclose(q, expected[0], atol=1e-12)
        np.testing.assert_allclose(dq, expected[1], atol=1e-12)


@pytest.mark.parametrize(
    "position, match",
    [([0.0, np.nan, 1.0], "finite angles"), ([], "non-empty"), ("abc", "numeric"), ([[0.0, 1.0]], "1-D")],
)
def test_bad_hold_poses_are_rejected(position, match):
    with pytest.raises(ReferenceQueueError, match=match):
        ReferenceQueue(position)


def test_bad_segments_and_times_are_rejected_and_change_nothing():
    queue = ReferenceQueue(HOME)
    segment = _move(HOME, HOME + 0.1, 1.0)
    queue.add(segment)

    class NoSample:
        start_time_s = 1.0

    class NanStart:
        start_time_s = float("nan")

        def sample(self, t):
            return HOME, HOME, HOME

    with pytest.raises(ReferenceQueueError, match="sample"):
        queue.add(NoSample())
    with pytest.raises(ReferenceQueueError, match="start_time_s must be finite"):
        queue.add(NanStart())
    with pytest.raises(ReferenceQueueError, match="shifted"):
        queue.add(NanStart(), start_now=True)
    with pytest.raises(ReferenceQueueError, match="sample time must be finite"):
        queue.sample(float("nan"))
    assert len(queue) == 1
    np.testing.assert_array_equal(queue.sample(1.5)[0], segment.sample(1.5)[0])


def test_segment_from_trajectory_msg_reorders_joints_and_rejects_bad_messages():
    """The one JointTrajectory -> spline conversion (duck-typed: no ROS needed here)."""
    from types import SimpleNamespace as NS

    from exo_control.reference import segment_from_points, segment_from_trajectory_msg

    joints = ("a", "b", "c")

    def point(t_ns, q, dq=(), ddq=()):
        return NS(
            time_from_start=NS(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000),
            positions=list(q),
            velocities=list(dq),
            accelerations=list(ddq),
        )

    msg = NS(
        joint_names=["c", "a", "b"],
        header=NS(stamp=NS(sec=8, nanosec=500_000_000)),
        points=[point(0, [3.0, 1.0, 2.0]), point(1_250_000_000, [0.3, 0.1, 0.2], [0.0, 0.0, 0.0])],
    )
    spline, start_now = segment_from_trajectory_msg(msg, joints)
    expected = segment_from_points(
        8_500_000_000, [0, 1_250_000_000], [[1.0, 2.0, 3.0], [0.1, 0.2, 0.3]], np.zeros((2, 3)), np.zeros((2, 3))
    )
    assert not start_now
    for t in (8.4, 8.5, 9.0, 9.75, 10.0):
        for got, want in zip(spline.sample(t), expected.sample(t), strict=True):
            np.testing.assert_array_equal(got, want)
    msg.header.stamp = NS(sec=0, nanosec=0)
    assert segment_from_trajectory_msg(msg, joints)[1]
    for broken, reason in (
        (NS(joint_names=["a", "b"], header=msg.header, points=msg.points), r"joint names \[.a., .b.\] are not"),
        (NS(joint_names=list(joints), header=msg.header, points=[]), "no points"),
        (NS(joint_names=list(joints), header=msg.header, points=[point(0, [1.0, 2.0])]), "positions"),
        (NS(joint_names=list(joints), header=msg.header, points=[point(0, [1.0, 2.0, 3.0], [1.0])]), "velocities"),
        (NS(joint_names=list(joints), header=msg.header, points=[point(0, [1.0, float("nan"), 3.0])]), "non-finite"),
    ):
        with pytest.raises(ValueError, match=reason):
            segment_from_trajectory_msg(broken, joints)


def test_position_at_reads_the_queue_without_changing_it():
    from exo_control.reference import ReferenceQueue
    from exo_planning.trajectory import JointTrajectorySpline

    hold = np.array([0.1, -1.0, 1.0])
    queue = ReferenceQueue(hold)
    segment = JointTrajectorySpline([0.0, 1.0], np.array([hold, hold + 0.2]), start_time_s=5.0)
    queue.add(segment)
    np.testing.assert_array_equal(queue.position_at(4.0), hold)  # the hold before the segment
    # after the segment's end: its last point, to the rounding of the quintic's sum (1 ulp)
    np.testing.assert_allclose(queue.position_at(6.0), hold + 0.2, rtol=0, atol=1e-15)
    assert len(queue) == 1
    queue.add(segment.shifted(0.0), start_now=True)
    assert queue.position_at(6.0) is None  # a stamp-0 segment has no place in time yet
