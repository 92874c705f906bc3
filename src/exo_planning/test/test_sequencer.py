"""Task sequencing (ROS-free): send times and stamps, approach, smooth stop, RMSE, task lookup."""

import re
from dataclasses import replace

import numpy as np
import pytest

from exo_planning.robot_model import load_robot_model
from exo_planning.sequencer import (
    APPROACH_TOLERANCE_RAD,
    MAX_REFERENCE_AGE_S,
    EStopLatch,
    SequencerError,
    TaskRun,
    available_tasks,
    controller_silence,
    find_task,
    goal_refusal,
    stop_segment,
)
from exo_planning.tasks import TaskError, load_task, parse_task, task_path
from exo_planning.tracking import TrackingAccumulator

MODEL = load_robot_model()
DRINKING = load_task("drinking", MODEL, time_scale=0.1)
T0 = 100.25


def _drain(run, until, step=0.001):
    """(send time, item) of everything due, stepping the clock like the node's timer."""
    sent = []
    for now in np.arange(run.t0, until, step):
        sent += [(now, item) for item in run.due(now)]
    return sent


def test_segments_and_glove_commands_are_stamped_at_their_phase_start_and_sent_one_lookahead_early():
    run = TaskRun(DRINKING, T0, lookahead_s=0.5)
    moves = [p for p in DRINKING.phases if p.kind == "move"]
    sent = _drain(run, run.end_time + 0.01)
    segments = [(t, item) for t, item in sent if item.kind == "trajectory"]
    assert [item.phase for _, item in segments] == [p.name for p in moves]
    for (t, item), phase in zip(segments, moves, strict=True):
        assert item.stamp_s == pytest.approx(T0 + phase.start_s, abs=1e-12)
        assert item.trajectory.start_time_s == item.stamp_s  # the message stamp is the first point's time
        np.testing.assert_allclose(item.trajectory.times_from_start, [0.0, phase.duration_s], atol=1e-12)
        np.testing.assert_allclose(item.trajectory.positions, [phase.start_joints, phase.target_joints])
        assert item.stamp_s - 0.5 <= t < item.stamp_s - 0.5 + 0.001  # at the first tick after its send time
    gloves = [(t, item) for t, item in sent if item.kind == "glove"]
    assert [(item.glove, item.phase) for _, item in gloves] == [("close", "grasp"), ("open", "release")]
    for t, item in gloves:
        event = next(e for e in DRINKING.glove_events if e.phase == item.phase)
        assert item.stamp_s == pytest.approx(T0 + event.time_s, abs=1e-12)
        assert item.stamp_s - 0.5 <= t < item.stamp_s - 0.5 + 0.001  # one lookahead early too
    assert run.pending == 0 and run.finished(run.end_time) and not run.finished(run.end_time - 1e-6)


def test_the_segments_reproduce_the_whole_task_trajectory():
    """What the controller follows (the latest segment started) equals the task's one spline."""
    run = TaskRun(DRINKING, T0)
    whole = DRINKING.trajectory(T0)
    times = np.random.default_rng(3).uniform(T0 - 1.0, run.end_time + 1.0, 200)
    for t in times:
        for got, expected in zip(run.planned_reference(t), whole.sample(t), strict=True):
            np.testing.assert_allclose(got, expected, atol=1e-12)


def test_phase_and_progress_follow_task_time():
    run = TaskRun(DRINKING, T0)
    assert run.phase(T0 + 1.5) == ("grasp", 2)  # 13-18 s of Fig. 6 at time_scale 0.1
    assert run.phase(T0 - 5.0) == ("initial_hold", 0)
    assert run.progress(T0 + 3.4) == pytest.approx(0.5)
    assert run.elapsed(T0 - 1.0) == 0.0


def test_an_approach_runs_from_the_arm_to_the_initial_pose_within_the_first_hold():
    start = DRINKING.initial_pose + np.array([0.05, -0.1, 0.2])
    run = TaskRun(DRINKING, T0, measured_start=start, approach_s=5.0)
    assert run.approach
    first = run.due(T0)
    assert [(i.phase, i.stamp_s) for i in first] == [("approach", T0)]
    approach = first[0].trajectory
    assert approach.duration == pytest.approx(DRINKING.phases[0].duration_s)  # 0.8 s < approach_s
    np.testing.assert_allclose(run.planned_reference(T0)[0], start)
    np.testing.assert_allclose(run.planned_reference(T0 + 0.8)[0], DRINKING.initial_pose, atol=1e-12)
    # Continuous into the first move: the approach ends where reach_grasp begins, at rest.
    q, dq, _ = run.planned_reference(T0 + 0.8 - 1e-9)
    np.testing.assert_allclose(q, DRINKING.phases[1].start_joints, atol=1e-9)
    np.testing.assert_allclose(dq, 0.0, atol=1e-6)
    near = TaskRun(DRINKING, T0, measured_start=DRINKING.initial_pose + APPROACH_TOLERANCE_RAD / 2)
    assert not near.approach and near.due(T0) == []


def test_an_approach_that_would_be_too_fast_or_has_no_hold_is_refused():
    far = DRINKING.initial_pose + np.array([0.0, 0.0, 0.6])
    with pytest.raises(SequencerError, match=r"elbow_flexion at 1\.41 rad/s, above 1\.00 rad/s"):
        TaskRun(DRINKING, T0, measured_start=far, max_approach_speed_rad_s=np.ones(3))
    text = task_path("drinking").read_text().replace("  - {phase: initial_hold, kind: hold, duration_s: 8.0}\n", "")
    no_hold = parse_task(text, MODEL)
    assert no_hold.phases[0].kind == "move"
    with pytest.raises(SequencerError, match="begins with a move step"):
        TaskRun(no_hold, T0, measured_start=no_hold.initial_pose + 0.1)
    with pytest.raises(SequencerError, match="measured_start"):
        TaskRun(DRINKING, T0, measured_start=[0.0, np.nan, 1.0])


def test_stop_segment_brings_the_reference_to_rest_without_reversing():
    q, dq, ddq = np.array([0.3, -1.0, 1.6]), np.array([0.8, -0.4, 0.0]), np.zeros(3)
    stop = stop_segment(q, dq, ddq, 0.5)
    np.testing.assert_allclose(stop.sample(0.0)[0], q)
    np.testing.assert_allclose(stop.sample(0.0)[1], dq)
    end_q, end_v, end_a = stop.sample(0.5)
    np.testing.assert_allclose(end_q, q + dq * 0.25, atol=1e-15)
    np.testing.assert_allclose(end_v, 0.0, atol=1e-12)
    np.testing.assert_allclose(end_a, 0.0, atol=1e-12)
    t = np.linspace(0.0, 0.5, 501)
    _, v, _ = stop.sample(t)
    assert np.all(v[:, 0] >= -1e-12) and np.all(v[:, 1] <= 1e-12)  # no reversal, no overshoot
    assert np.all(np.diff(np.abs(v[:, 0])) <= 1e-12)  # the speed only decreases
    # Hermite quintic from (q, v, 0) to (q + vT/2, 0, 0), solved by hand: q = q0 + vT (s - s^3 + s^4 / 2),
    # v(t) = v (1 - s)^2 (1 + 2 s), s = t / T: the speed falls monotonically to 0.
    s = t / 0.5
    np.testing.assert_allclose(v[:, 0], 0.8 * (1 - s) ** 2 * (1 + 2 * s), atol=1e-12)
    np.testing.assert_allclose(stop.sample(t)[0][:, 0], 0.3 + 0.8 * 0.5 * (s - s**3 + s**4 / 2), atol=1e-12)
    clipped = stop_segment(q, dq, ddq, 0.5, limits=[[-1.0, 0.4], [-2.0, 1.0], [0.0, 2.5]])
    assert clipped.positions[1][0] == pytest.approx(0.4)


@pytest.mark.parametrize(
    "args, match",
    [
        (([0.0, np.nan, 1.0], [0, 0, 0], [0, 0, 0], 0.5), "stop position must be finite"),
        (([0.0, 0.0, 1.0], [0, 0], [0, 0, 0], 0.5), r"stop velocity must have shape \(3,\)"),
        (([0.0, 0.0, 1.0], [0, 0, 0], [0, 0, 0], 0.0), "stop_s must be positive"),
        (([0.0, 0.0, 1.0], [0, 0, 0], [0, 0, 0], np.inf), "stop_s must be finite"),
    ],
)
def test_stop_segment_rejects_bad_input(args, match):
    with pytest.raises(SequencerError, match=match):
        stop_segment(*args)


def test_stop_starts_at_the_controller_reference_extrapolated_to_now():
    run = TaskRun(DRINKING, T0)
    to_mouth = next(p for p in DRINKING.phases if p.name == "to_mouth")
    stamp = T0 + to_mouth.start_s + 0.4 * to_mouth.duration_s
    whole = DRINKING.trajectory(T0)
    q, dq, _ = whole.sample(stamp)
    now = stamp + 0.02  # the controller state is 20 ms old
    stop = run.stop(now, reference=(stamp, q, dq), stop_s=0.5)
    q_now, dq_now, ddq_now = whole.sample(now)
    # The controller follows the plan: carried forward along it, the stop starts at the
    # plan's state at now, whatever the age of the state.
    np.testing.assert_allclose(stop.positions[0], q_now, atol=1e-12)
    np.testing.assert_allclose(stop.velocities[0], dq_now, atol=1e-12)
    np.testing.assert_allclose(stop.accelerations[0], ddq_now, atol=1e-12)
    assert run.pending == 0 and run.due(run.end_time) == []  # nothing else is sent after a stop
    # A small offset from the plan (a lagging controller) is kept.
    lag = TaskRun(DRINKING, T0).stop(now, reference=(stamp, q + 0.004, dq - 0.01))
    np.testing.assert_allclose(lag.positions[0], q_now + 0.004, atol=1e-12)
    np.testing.assert_allclose(lag.velocities[0], dq_now - 0.01, atol=1e-12)
    # A reference that is not the plan's (the controller follows something else): linear, no acceleration.
    other = TaskRun(DRINKING, T0)
    off = q + 0.1
    stop = other.stop(now, reference=(stamp, off, dq))
    np.testing.assert_allclose(stop.positions[0], off + dq * 0.02, atol=1e-15)
    np.testing.assert_allclose(stop.accelerations[0], 0.0)
    # A stale reference is extrapolated by at most MAX_REFERENCE_AGE_S.
    stale = TaskRun(DRINKING, T0).stop(stamp + 5.0, reference=(stamp, off, dq))
    np.testing.assert_allclose(stale.positions[0], off + dq * MAX_REFERENCE_AGE_S, atol=1e-15)
    # Without a controller reference the plan's own state at now is used.
    plan_stop = TaskRun(DRINKING, T0).stop(now)
    np.testing.assert_allclose(plan_stop.positions[0], q_now, atol=1e-15)
    np.testing.assert_allclose(plan_stop.velocities[0], dq_now, atol=1e-15)


def _controller_totals(stamps, errors, every, not_ok=()):
    """The TrackingTotals a controller publishes every `every` cycles over these cycles."""
    acc = TrackingAccumulator(3)
    published = []
    for k, (t, e) in enumerate(zip(stamps, errors, strict=True)):
        acc.add(e, k not in not_ok)
        if acc.cycles % every == 0:
            published.append(acc.totals(t))
    return published


def test_score_is_the_window_between_the_totals_around_the_task():
    run = TaskRun(DRINKING, T0)
    rng = np.random.default_rng(7)
    stamps = T0 - 1.0 + 0.002 * np.arange(int((run.end_time - T0 + 2.0) / 0.002))
    errors = rng.normal(0.0, [0.01, 0.02, 0.03], (stamps.size, 3))
    errors[100] = [np.nan, 0.0, 0.0]  # a faulted cycle before the task: not scored
    every = 10
    for totals in _controller_totals(stamps, errors, every, not_ok={600}):
        run.observe_totals(totals)
    window = run.score()
    assert run.scored_to_end
    # The window opens at the last totals before t0 and closes at the first at or after the
    # end: it covers the task and overhangs it by less than `every` cycles on each side.
    assert T0 - every * 0.002 < window.start_s < T0 and run.end_time <= window.end_s < run.end_time + every * 0.002
    inside = (stamps > window.start_s) & (stamps <= window.end_s)
    assert window.samples == run.samples == int(inside.sum())
    # The running sums of 34,000 squares of ~0.02 rad lose ~1e-16 relative per addition.
    np.testing.assert_allclose(window.rmse, np.sqrt(np.mean(errors[inside] ** 2, axis=0)), rtol=1e-12)
    np.testing.assert_array_equal(run.rmse(), window.rmse)
    assert window.cycles_not_ok == 1  # cycle 600 is inside the task
    assert "samples in" in window.describe()


def test_score_before_and_without_totals():
    run = TaskRun(DRINKING, T0)
    assert run.score() is None and run.samples == 0 and np.all(np.isnan(run.rmse()))
    acc = TrackingAccumulator(3)
    acc.add([0.1, 0.1, 0.1], True)
    run.observe_totals(acc.totals(T0 - 0.5))
    assert run.samples == 0 and not run.scored_to_end  # nothing of the task yet
    # A controller that restarts (its counts go down) reopens the window at its start.
    acc.add([0.1, 0.1, 0.1], True)
    run.observe_totals(acc.totals(T0 + 1.0))
    assert run.samples == 1
    restarted = TrackingAccumulator(3)
    restarted.add([0.2, 0.0, 0.0], True)
    run.observe_totals(restarted.totals(T0 + 2.0))
    assert run.samples == 1
    np.testing.assert_allclose(run.rmse(), [0.2, 0.0, 0.0])
    # The totals known at the start open the window even when stamped at t0 or later (the
    # plant's stamp may run a cycle ahead of the sequencer's clock).
    late = TaskRun(DRINKING, T0)
    acc.add([0.3, 0.0, 0.0], True)
    late.observe_totals(acc.totals(T0 + 0.002), opening=True)
    acc.add([0.4, 0.0, 0.0], True)
    late.observe_totals(acc.totals(T0 + 0.004))
    assert late.samples == 1 and late.score().start_s == T0 + 0.002
    np.testing.assert_allclose(late.rmse(), [0.4, 0.0, 0.0])


def _run_over(stamps, errors, every=10, not_ok=(), watchdog_trips_from=None, opening=True, drop_after=None):
    """A TaskRun of DRINKING at T0 fed the controller's totals over these cycles; the first
    totals (before the task) are handed over as the opening when `opening`."""
    run = TaskRun(DRINKING, T0)
    published = _controller_totals(stamps, errors, every, not_ok)
    for k, totals in enumerate(published):
        if watchdog_trips_from is not None and totals.stamp_s >= watchdog_trips_from:
            totals = replace(totals, watchdog_trips=1)
        if drop_after is not None and totals.stamp_s > drop_after:
            break
        if k == 0 and not opening:
            continue
        if totals.stamp_s >= T0 or opening:
            run.observe_totals(totals, opening=(k == 0))
    return run


def test_success_needs_a_window_under_control_from_before_to_after_the_task():
    run = TaskRun(DRINKING, T0)
    assert run.control_failures() == [
        "no tracking statistics from the joint controller: nothing shows the arm was controlled"
    ]
    stamps = T0 - 0.1 + 0.002 * np.arange(int((run.end_time - T0 + 0.2) / 0.002))
    errors = np.full((stamps.size, 3), 0.01)
    assert _run_over(stamps, errors).control_failures() == []
    # Each way of not being under control is named (one at a time), with when it first
    # showed: the first totals after it, which come every 10 cycles (20 ms) here.
    in_task = int(np.searchsorted(stamps, T0 + 1.0))

    def first_by(failure: str) -> float:
        found = re.search(r", first by t = (\d+\.\d{3}) s of the task$", failure)
        assert found, failure
        return float(found.group(1))

    (failure,) = _run_over(stamps, errors, not_ok={in_task}).control_failures()
    assert failure.startswith("1 control cycles under a safe-state torque")
    assert stamps[in_task] - T0 - 0.0005 <= first_by(failure) < stamps[in_task] - T0 + 10 * 0.002
    nan_errors = errors.copy()
    nan_errors[in_task] = np.nan
    (failure,) = _run_over(stamps, nan_errors).control_failures()
    assert failure.startswith("1 control cycles with a non-finite tracking error, first by t = ")
    assert stamps[in_task] - T0 - 0.0005 <= first_by(failure) < stamps[in_task] - T0 + 10 * 0.002
    (failure,) = _run_over(stamps, errors, watchdog_trips_from=T0 + 1.0).control_failures()
    assert failure.startswith("1 controller watchdog trips, first by t = ")
    assert 1.0 - 0.0005 <= first_by(failure) < 1.0 + 10 * 0.002
    (failure,) = _run_over(stamps, errors, opening=False).control_failures()
    assert failure.startswith("the controller's totals from before the task were not received")
    (failure,) = _run_over(stamps, errors, drop_after=T0 + 2.0).control_failures()
    assert failure.startswith("no controller totals at or after the task's end") and "the controller stopped" in failure
    # A controller that restarts mid-task: its new totals count from zero.
    restarted = _run_over(stamps, errors, drop_after=T0 + 2.0)
    later = stamps > T0 + 2.0
    for totals in _controller_totals(stamps[later], errors[later], 10):
        restarted.observe_totals(totals)
    assert restarted.control_failures() == ["the joint controller restarted during the task"]


def test_a_failure_names_the_controllers_reason_at_its_first_sight():
    run = TaskRun(DRINKING, T0)
    acc = TrackingAccumulator(3)
    acc.add([0.0, 0.0, 0.0], True)
    run.observe_totals(acc.totals(T0 - 0.002), opening=True)
    acc.add([0.0, 0.0, 0.0], True)
    run.observe_totals(acc.totals(T0 + 0.5), safety_reason="")
    acc.add([0.0, 0.0, 0.0], False)
    run.observe_totals(acc.totals(T0 + 0.75), safety_reason="fault: elbow_flexion speed 2.1 rad/s > 2.0")
    acc.add([0.0, 0.0, 0.0], False)
    run.observe_totals(acc.totals(T0 + 0.9), safety_reason="fault: later reason")
    (failure,) = [f for f in run.control_failures() if "safe-state" in f]
    assert failure.endswith(", first by t = 0.750 s of the task (fault: elbow_flexion speed 2.1 rad/s > 2.0)")


def test_accumulator_skips_nonfinite_errors_and_counts_safe_states():
    acc = TrackingAccumulator(3)
    acc.add([0.1, -0.2, 0.0], True)
    acc.add([np.nan, 0.0, 0.0], False)
    acc.add([1.0, 1.0], True)  # wrong length: counted as a cycle, not scored
    totals = acc.totals(1.5, watchdog_trips=2)
    assert (totals.cycles, totals.scored_cycles, totals.cycles_not_ok, totals.watchdog_trips) == (3, 1, 1, 2)
    np.testing.assert_array_equal(totals.sum_squared_error, [0.1 * 0.1, 0.2 * 0.2, 0.0])
    window = totals.since(None)
    assert window.samples == 1 and window.start_s == -np.inf and window.end_s == 1.5


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"t0": np.nan}, "t0 must be finite"),
        ({"lookahead_s": -0.1}, "lookahead_s must be >= 0"),
        ({"approach_s": 0.0}, "approach_s must be positive"),
    ],
)
def test_a_run_rejects_bad_parameters(kwargs, match):
    with pytest.raises(SequencerError, match=match):
        TaskRun(DRINKING, **{"t0": T0, **kwargs})


def test_due_rejects_a_non_finite_clock():
    run = TaskRun(DRINKING, T0)
    with pytest.raises(SequencerError, match="now must be finite"):
        run.due(float("nan"))
    assert run.pending == len(list(DRINKING.segments())) + len(DRINKING.glove_events)


def test_find_task_prefers_the_users_copy(tmp_path):
    assert find_task("drinking", tmp_path) == task_path("drinking")
    assert find_task("drinking", "") == task_path("drinking")
    copy = tmp_path / "drinking.yaml"
    copy.write_text(task_path("drinking").read_text())
    (tmp_path / "mine.yaml").write_text(task_path("eating").read_text())
    assert find_task("drinking", tmp_path) == copy
    assert find_task("mine", tmp_path) == tmp_path / "mine.yaml"
    assert find_task(str(copy), None) == copy
    assert available_tasks(tmp_path) == ["drinking", "eating", "mine"]
    with pytest.raises(TaskError, match="unknown task 'nope'; available tasks: drinking, eating, mine"):
        find_task("nope", tmp_path)
    with pytest.raises(TaskError, match="empty task name"):
        find_task("  ", tmp_path)
    with pytest.raises(TaskError, match="task file not found"):
        find_task(tmp_path / "absent.yaml")


READY = dict(
    estop=None,
    controller_safety=("ok", ""),
    running_task=None,
    require_controller=True,
    controller_cycles=0,
    controller_age_s=5.0,
    controller_timeout_s=1.0,
)


def test_goal_refusal_is_empty_when_a_task_can_start():
    # A controller that has announced its totals but not cycled is waiting for its first state.
    assert goal_refusal(**READY) == ""
    assert goal_refusal(**{**READY, "controller_cycles": 500, "controller_age_s": 0.5}) == ""
    assert goal_refusal(**{**READY, "require_controller": False, "controller_cycles": None}) == ""


@pytest.mark.parametrize(
    "change, words",
    [
        ({"estop": "operator"}, "e-stop is active (operator)"),
        ({"controller_safety": ("fault", "velocity trip")}, "the controller is in fault (velocity trip)"),
        ({"controller_safety": ("estop", "")}, "the controller is in estop (no reason given)"),
        ({"running_task": "drinking"}, "task 'drinking' is running"),
        ({"controller_cycles": None}, "no tracking statistics from the joint controller yet"),
        ({"controller_cycles": 500, "controller_age_s": 1.5}, "1.50 s old"),
    ],
)
def test_goal_refusal_names_the_first_reason(change, words):
    assert words in goal_refusal(**{**READY, **change})


def test_goal_refusal_orders_its_reasons_e_stop_first():
    everything = {**READY, "estop": "operator", "controller_safety": ("fault", "x"), "running_task": "eating"}
    assert goal_refusal(**everything).startswith("e-stop is active")
    assert goal_refusal(**{**everything, "estop": None}).startswith("the controller is in fault")


# --- e-stop latch and controller loss (the node's policies, explicit times) ----------------


def test_an_estop_message_latches_until_the_controller_acknowledges_and_resets():
    latch = EStopLatch()
    assert latch.on_estop_message("/exo/estop", 10.0) and latch.reason == "/exo/estop"
    assert not latch.on_estop_message("/exo/estop", 10.5)  # already set: not fresh, time kept
    assert latch.set_at_s == 10.0
    # Totals in flight when the message came still say "ok": they do not clear it.
    assert latch.on_controller_safety("ok", "", 10.2, ack_timeout_s=1.0) is None and latch.reason == "/exo/estop"
    assert latch.on_controller_safety("estop", "topic", 10.3, ack_timeout_s=1.0) is None
    assert latch.acknowledged and latch.reason == "/exo/estop"  # the first source's reason stays
    # After the acknowledgement an "ok" is the reset, however soon.
    assert latch.on_controller_safety("ok", "", 10.35, ack_timeout_s=1.0) == "/exo/estop"
    assert latch.reason is None


def test_an_estop_the_controller_never_reports_clears_after_the_acknowledgement_timeout():
    latch = EStopLatch()
    latch.on_estop_message("/exo/estop", 5.0)
    assert latch.on_controller_safety("ok", "", 6.0, ack_timeout_s=1.0) is None  # exactly 1 s: not past it
    assert latch.on_controller_safety("ok", "", 6.01, ack_timeout_s=1.0) == "/exo/estop"


def test_the_controller_sets_the_latch_itself_and_a_fault_leaves_it_alone():
    latch = EStopLatch()
    assert latch.on_controller_safety("fault", "velocity trip", 1.0, ack_timeout_s=1.0) is None
    assert latch.reason is None  # a fault is refused through the controller's state, not latched here
    latch.on_controller_safety("estop", "", 2.0, ack_timeout_s=1.0)
    assert latch.reason == "controller: e-stop"
    assert latch.on_controller_safety("fault", "x", 2.5, ack_timeout_s=1.0) is None and latch.reason is not None
    assert latch.on_controller_safety("ok", "", 2.6, ack_timeout_s=1.0) == "controller: e-stop"


@pytest.mark.parametrize(
    ("states_seen", "silent_s", "timeout_s", "lost"),
    [
        (0, 5.0, 1.0, None),  # the run has not heard the controller yet: not a loss
        (3, None, 1.0, None),  # never heard at all
        (3, 1.0, 1.0, None),  # at the limit
        (3, 1.5, 1.0, 1.5),
        (3, 99.0, 0.0, None),  # 0: no limit
    ],
)
def test_controller_silence_is_a_loss_only_past_the_limit_of_a_run_that_heard_it(
    states_seen, silent_s, timeout_s, lost
):
    assert controller_silence(states_seen=states_seen, silent_s=silent_s, timeout_s=timeout_s) == lost
