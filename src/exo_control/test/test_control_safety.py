"""Tests of exo_control.safety: saturation, soft limits, trips, watchdog, e-stop latch."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from exo_control.safety import SafetyError, SafetySupervisor
from exo_planning.robot_model import load_robot_model

MODEL = load_robot_model()
LIMIT = MODEL.torque_limits_nm
LOW, HIGH = MODEL.position_limits_rad[:, 0], MODEL.position_limits_rad[:, 1]
MID = 0.5 * (LOW + HIGH)
Z = np.zeros(3)
HOLD_VALUE = np.array([1.0, 2.0, 3.0])


def hold(hold_pose, q, dq):
    """A recognisable hold torque: a constant plus 10 N m/rad toward the hold pose."""
    return HOLD_VALUE + 10.0 * (np.nan_to_num(hold_pose - q))


def supervisor(**kwargs):
    kwargs.setdefault("hold_torque", hold)
    return SafetySupervisor(MODEL, **kwargs)


def step(sup, t, q, dq=Z, tau=Z, q_ref=None, dq_ref=Z):
    sup.check_state(t, q, dq)
    return sup.filter_torque(q, dq, q if q_ref is None else q_ref, dq_ref, tau)


def test_saturation_to_the_model_limits():
    sup = supervisor()
    out = step(sup, 0.0, MID, tau=np.array([100.0, -100.0, 5.0]))
    np.testing.assert_array_equal(out, [LIMIT[0], -LIMIT[1], 5.0])
    assert sup.status.state == "ok" and sup.status.counters["saturated_steps"] == 1


def test_soft_limits_remove_only_the_component_toward_the_limit():
    sup = supervisor()
    margin = MODEL.soft_margin_rad
    near_low = MID.copy()
    near_low[2] = LOW[2] + 0.5 * margin
    out = step(sup, 0.0, near_low, tau=np.array([1.0, -1.0, -2.0]))
    np.testing.assert_array_equal(out, [1.0, -1.0, 0.0])  # elbow: -2 N m toward the limit removed
    out = step(sup, 0.01, near_low, tau=np.array([1.0, -1.0, 2.0]))
    np.testing.assert_array_equal(out, [1.0, -1.0, 2.0])  # away from the limit passes
    beyond_high = MID.copy()
    beyond_high[0] = HIGH[0] + 0.2
    out = step(sup, 0.02, beyond_high, tau=np.array([3.0, 1.0, 1.0]))
    np.testing.assert_array_equal(out, [0.0, 1.0, 1.0])
    out = step(sup, 0.03, beyond_high, tau=np.array([-3.0, 1.0, 1.0]))
    np.testing.assert_array_equal(out, [-3.0, 1.0, 1.0])
    just_outside_margin = MID.copy()
    just_outside_margin[1] = LOW[1] + margin + 1e-3
    np.testing.assert_array_equal(step(sup, 0.04, just_outside_margin, tau=-np.ones(3)), -np.ones(3))


def test_velocity_trip_latches_a_fault_and_holds_the_trip_pose():
    sup = supervisor()
    step(sup, 0.0, MID)
    fast = np.array([0.0, 0.0, MODEL.velocity_limits_rad_s[2] + 0.1])
    out = step(sup, 0.01, MID, dq=fast, tau=np.array([5.0, 5.0, 5.0]))
    status = sup.status
    assert status.state == "fault"
    assert "velocity trip: elbow_flexion" in status.reason and "2.600 rad/s > 2.500" in status.reason
    np.testing.assert_array_equal(out, HOLD_VALUE)
    # Latched: a slow state later still gets the hold output, pulling back to the trip pose.
    moved = MID + np.array([0.0, 0.0, 0.1])
    out = step(sup, 0.02, moved, tau=np.array([5.0, 5.0, 5.0]))
    np.testing.assert_allclose(out, HOLD_VALUE + [0.0, 0.0, -1.0])
    assert sup.status.state == "fault"
    assert not sup.check_watchdog(0.03)  # states still arrive: the cycle itself sends the hold
    sup.reset()
    assert sup.consume_rebase() and not sup.consume_rebase()
    np.testing.assert_array_equal(step(sup, 0.03, moved, tau=np.array([5.0, 5.0, 5.0])), [5.0, 5.0, 5.0])
    assert sup.status.state == "ok" and sup.status.counters["velocity_trips"] == 1


@pytest.mark.parametrize("where", ["q", "dq", "q_ref", "dq_ref", "tau"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_is_a_fault_never_a_torque(where, bad):
    sup = supervisor(safe_state="zero")
    step(sup, 0.0, MID)
    values = {"q": MID.copy(), "dq": Z.copy(), "q_ref": MID.copy(), "dq_ref": Z.copy(), "tau": np.full(3, 2.0)}
    values[where][1] = bad
    out = step(sup, 0.01, values["q"], values["dq"], values["tau"], values["q_ref"], values["dq_ref"])
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, Z)
    assert sup.status.state == "fault"
    assert "non-finite input" in sup.status.reason and "shoulder_flexion" in sup.status.reason


def test_non_finite_time_stamp_is_a_fault():
    sup = supervisor()
    step(sup, np.nan, MID)
    assert sup.status.state == "fault" and "time stamp" in sup.status.reason


def test_watchdog_trips_holds_and_recovers_with_a_rebase_request():
    sup = supervisor(watchdog_timeout_s=0.05)
    assert not sup.check_watchdog(100.0)  # not armed before the first state
    step(sup, 1.0, MID)
    assert not sup.check_watchdog(1.04)
    assert sup.check_watchdog(1.06)
    assert sup.status.state == "watchdog" and "no joint state" in sup.status.reason
    np.testing.assert_array_equal(sup.safe_output(), HOLD_VALUE)
    out = step(sup, 1.07, MID, tau=np.full(3, 4.0))  # a state arrives again
    assert sup.status.state == "ok"
    assert sup.consume_rebase()
    np.testing.assert_array_equal(out, np.full(3, 4.0))
    counters = sup.status.counters
    assert counters["watchdog_trips"] == 1 and counters["watchdog_recoveries"] == 1


def test_watchdog_zero_safe_state():
    sup = supervisor(watchdog_timeout_s=0.05, safe_state="zero", hold_torque=None)
    step(sup, 0.0, MID, tau=np.full(3, 4.0))
    assert sup.check_watchdog(0.2)
    np.testing.assert_array_equal(sup.safe_output(), Z)


def test_estop_is_zero_torque_latched_until_reset():
    sup = supervisor()
    step(sup, 0.0, MID)
    sup.estop("red button")
    for k in range(3):
        np.testing.assert_array_equal(step(sup, 0.01 * (k + 1), MID, tau=np.full(3, 9.0)), Z)
    assert sup.status.state == "estop" and sup.status.reason == "red button"
    # A later fault does not lower the e-stop, and a watchdog trip does not replace it.
    step(sup, 0.05, MID, dq=np.full(3, 10.0))
    assert sup.check_watchdog(5.0)
    assert sup.status.state == "estop"
    sup.reset()
    np.testing.assert_array_equal(step(sup, 0.06, MID, tau=np.full(3, 9.0)), np.full(3, 9.0))


def test_batch_latches_per_trial():
    sup = supervisor(batch_shape=(3,), safe_state="zero", hold_torque=None)
    q = np.tile(MID, (3, 1))
    dq = np.zeros((3, 3))
    dq[1, 0] = 5.0
    sup.check_state(0.0, q, dq)
    out = sup.filter_torque(q, dq, q, np.zeros((3, 3)), np.full((3, 3), 2.0))
    np.testing.assert_array_equal(out, [[2, 2, 2], [0, 0, 0], [2, 2, 2]])
    assert sup.status.trial_states == ("ok", "fault", "ok") and sup.status.state == "fault"


def test_hold_torque_errors_fall_back_to_zero():
    def broken(hold_pose, q, dq):
        raise RuntimeError("model unavailable")

    sup = supervisor(hold_torque=broken)
    step(sup, 0.0, MID)
    out = step(sup, 0.01, MID, dq=np.full(3, 9.0), tau=np.full(3, 2.0))
    np.testing.assert_array_equal(out, Z)
    assert sup.status.counters["hold_torque_errors"] == 1


def test_invalid_configuration_and_shapes():
    with pytest.raises(SafetyError, match="safe state"):
        SafetySupervisor(MODEL, safe_state="brake")
    with pytest.raises(SafetyError, match="hold_torque"):
        SafetySupervisor(MODEL, safe_state="hold")
    with pytest.raises(SafetyError, match="watchdog_timeout_s"):
        supervisor(watchdog_timeout_s=0.0)
    with pytest.raises(SafetyError, match="shape"):
        supervisor().check_state(0.0, np.zeros(4), np.zeros(4))


wild = st.floats(allow_nan=True, allow_infinity=True, width=64)
vec = arrays(np.float64, (3,), elements=wild)


@settings(max_examples=200, deadline=None)
@given(
    states=st.lists(st.tuples(vec, vec, vec, vec, vec, wild), min_size=1, max_size=6),
    safe_state=st.sampled_from(["hold", "zero"]),
    estop_at=st.integers(-1, 6),
)
def test_any_input_gives_a_finite_torque_within_limits(states, safe_state, estop_at):
    def wild_hold(hold_pose, q, dq):
        return 1e300 * (hold_pose - q) + dq  # may overflow to inf or give NaN

    sup = SafetySupervisor(MODEL, safe_state=safe_state, hold_torque=wild_hold if safe_state == "hold" else None)
    for k, (q, dq, q_ref, dq_ref, tau, t) in enumerate(states):
        if k == estop_at:
            sup.estop()
        with np.errstate(all="ignore"):
            sup.check_state(t, q, dq)
            out = sup.filter_torque(q, dq, q_ref, dq_ref, tau)
            watchdog_out = sup.safe_output()
        for torque in (out, watchdog_out):
            assert torque.shape == (3,)
            assert np.all(np.isfinite(torque))
            assert np.all(np.abs(torque) <= LIMIT)
        bad = not (np.all(np.isfinite(np.concatenate([q, dq, q_ref, dq_ref, tau]))) and np.isfinite(t))
        if bad:
            assert sup.status.state in ("fault", "estop")
