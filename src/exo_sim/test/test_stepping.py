"""exo_sim.stepping: the simulator's freshness rule, stale-command policy and real-time
schedule, driven with explicit times (no ROS)."""

import numpy as np
import pytest

from exo_sim.stepping import MAX_CATCH_UP_STEPS, CommandPolicy, RealTimeSchedule

MS = 1_000_000  # ns
TAU = np.array([1.0, -2.0, 0.5])


def test_lockstep_takes_only_the_answer_to_the_newest_state_once():
    policy = CommandPolicy(lockstep=True, stale_limit_ns=50 * MS)
    assert not policy.offer(0, TAU)  # nothing published yet
    policy.published(10 * MS)
    assert not policy.offer(8 * MS, TAU)  # answers an older state
    assert not policy.answered
    assert policy.offer(10 * MS, TAU) and policy.answered
    assert not policy.offer(10 * MS, 2 * TAU)  # a second answer (a repeated command)
    np.testing.assert_array_equal(policy.last_valid_command, TAU)
    assert policy.counts["stale_commands"] == 3


def test_realtime_takes_the_newest_valid_command_late_or_not():
    policy = CommandPolicy(lockstep=False, stale_limit_ns=50 * MS)
    policy.published(2 * MS)
    policy.published(4 * MS)  # the answer to 2 ms has not come yet
    assert policy.offer(2 * MS, TAU) and not policy.answered  # late, but the newest valid one
    assert not policy.offer(2 * MS, 2 * TAU)  # not newer than the one in force
    assert not policy.offer(6 * MS, 2 * TAU)  # answers a state not yet published
    assert policy.offer(4 * MS, 3 * TAU) and policy.answered
    np.testing.assert_array_equal(policy.last_valid_command, 3 * TAU)
    assert policy.counts["stale_commands"] == 2


def test_a_command_stays_in_force_for_the_stale_limit_then_the_driver_goes_limp():
    policy = CommandPolicy(lockstep=False, stale_limit_ns=50 * MS)
    policy.published(100 * MS)
    policy.offer(100 * MS, TAU)
    np.testing.assert_array_equal(policy.in_force(150 * MS), TAU)  # exactly the limit: still in force
    np.testing.assert_array_equal(policy.in_force(151 * MS), np.zeros(3))
    assert policy.counts["limp_steps"] == 1


def test_a_reset_makes_every_earlier_command_stale():
    policy = CommandPolicy(lockstep=False, stale_limit_ns=50 * MS)
    policy.published(100 * MS)
    policy.offer(100 * MS, TAU)
    policy.discard(102 * MS)
    np.testing.assert_array_equal(policy.in_force(102 * MS), np.zeros(3))
    policy.published(104 * MS)
    assert not policy.offer(100 * MS, TAU)  # computed before the reset
    assert policy.offer(104 * MS, 2 * TAU)


def test_real_time_schedule_catches_up_then_skips_beyond_the_bound():
    schedule = RealTimeSchedule(0.002)
    schedule.start(10.0)
    assert schedule.due(10.0) == 0
    assert schedule.due(10.0021) == 1
    assert schedule.due(10.0021) == 0  # the period is accounted for
    assert schedule.due(10.0101) == 4  # a late tick takes every step that is due
    # A stall of 1 s: at most MAX_CATCH_UP_STEPS steps; the rest is skipped as overruns.
    before = schedule.periods
    assert schedule.due(11.0101) == MAX_CATCH_UP_STEPS
    assert schedule.overruns == 500 - MAX_CATCH_UP_STEPS
    assert schedule.periods == before + 500  # sim time stays on the wall clock


def test_resting_and_a_reset_keep_the_period_count_on_the_clock():
    schedule = RealTimeSchedule(0.002)
    schedule.start(0.0)
    assert schedule.advance_to(0.0011) is None
    assert schedule.advance_to(0.0501) == 25  # resting: periods accounted for without steps
    assert schedule.due(0.0521) == 1
    schedule.skip()  # a reset's state took the next period
    assert schedule.due(0.0541) == 0
    assert schedule.due(0.0561) == 1


def test_schedule_refuses_a_period_that_is_not_positive():
    with pytest.raises(ValueError, match="period_s"):
        RealTimeSchedule(0.0)
