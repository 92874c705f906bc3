"""Tests of exo_control.laws: eqs. (10), (13), (16)-(20) and the algorithm box."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_control.laws import (
    LawError,
    SlidingModeLaw,
    equivalent_control,
    fuzzy_memberships,
    fuzzy_rule_outputs,
    fuzzy_switching_blend,
    sign_switching_control,
    sliding_surface,
)

EPS = np.finfo(float).eps
SUBNORMAL = np.finfo(float).smallest_subnormal  # 5e-324
K1 = np.array([11.0, 18.0, 11.0])  # Table II
K2 = np.array([0.44, 1.08, 0.22])
RHO = np.array([0.8, 0.8, 0.3])
LAM = np.array([2.0, 2.0, 2.0])
TS = 0.002


def make_law(kind="fsmc", derivative="difference", rho=RHO):
    return SlidingModeLaw(kind, K1, K2, rho, LAM, TS, derivative)


def random_walk(rng, steps, shape=(3,), scale=0.05):
    """A reference and a measured trajectory that differ by a random error."""
    q_d = np.cumsum(rng.normal(scale=scale, size=(steps,) + shape), axis=0)
    q = q_d + rng.normal(scale=scale, size=(steps,) + shape)
    return q_d, q


def test_surface_and_equivalent_control_follow_eqs_10_and_13_not_the_box():
    e, de, ie = np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -1.0]), np.array([0.01, 0.02, -0.03])
    s = sliding_surface(e, de, ie, K1, K2)
    u = equivalent_control(e, de, K1, K2)
    # eq. (10): S = de + k1 int(e) + k2 e; eq. (13): u_eq = k1 e + k2 de
    np.testing.assert_allclose(
        s, [1.0 + 11 * 0.01 + 0.44 * 0.1, 2.0 + 18 * 0.02 - 1.08 * 0.2, -1.0 - 11 * 0.03 + 0.22 * 0.3]
    )
    np.testing.assert_allclose(u, [11 * 0.1 + 0.44 * 1.0, -18 * 0.2 + 1.08 * 2.0, 11 * 0.3 - 0.22 * 1.0])
    # The algorithm box's swapped version would give a different u_eq here.
    assert not np.allclose(u, K1 * de + K2 * e)


def test_functions_broadcast_over_a_batch_of_trials():
    rng = np.random.default_rng(1)
    e, de, ie = rng.normal(size=(3, 5, 4, 3))
    s = sliding_surface(e, de, ie, K1, K2)
    assert s.shape == (5, 4, 3)
    np.testing.assert_array_equal(s[2, 1], sliding_surface(e[2, 1], de[2, 1], ie[2, 1], K1, K2))


def test_memberships_values_and_complement():
    s = np.linspace(-3.0, 3.0, 61)
    mu1, mu2 = fuzzy_memberships(s, 2.0)
    np.testing.assert_allclose(mu1, 1.0 / (1.0 + np.exp(-2.0 * s)), rtol=1e-15, atol=0)
    np.testing.assert_allclose(mu2, 1.0 / (1.0 + np.exp(2.0 * s)), rtol=1e-15, atol=0)
    np.testing.assert_allclose(mu1 + mu2, 1.0, atol=2 * EPS)
    assert fuzzy_memberships(0.0, 5.0)[0] == 0.5
    mirrored, _ = fuzzy_memberships(-s, 2.0)
    np.testing.assert_array_equal(mu2, mirrored)  # mu2(S) = mu1(-S)


def test_memberships_stable_for_huge_arguments_without_warnings():
    s = np.array([1e308, -1e308, np.inf, -np.inf, 800.0, -800.0, 1e-300])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mu1, mu2 = fuzzy_memberships(s, np.full(7, 1e10))
        rule = fuzzy_rule_outputs(np.zeros(7), 1.0)
        u = fuzzy_switching_blend(mu1, mu2, *rule)
    np.testing.assert_array_equal(mu1, [1, 0, 1, 0, 1, 0, 1 / (1 + np.exp(-1e-290))])
    np.testing.assert_array_equal(mu2, 1.0 - mu1)
    np.testing.assert_array_equal(u[:6], [1, -1, 1, -1, 1, -1])


def test_sign_switching_control_eq_16():
    np.testing.assert_array_equal(sign_switching_control(np.array([-2.0, 0.0, 3.0]), RHO), [-0.8, 0.0, 0.3])


@settings(max_examples=300, deadline=None)
@given(
    s=st.floats(-1e6, 1e6),
    u_eq=st.floats(-1e4, 1e4),
    rho=st.floats(0, 100),
    lam=st.floats(1e-3, 1e3),
)
def test_rule_blend_equals_tanh_boundary_layer(s, u_eq, rho, lam):
    mu1, mu2 = fuzzy_memberships(s, lam)
    u = fuzzy_switching_blend(mu1, mu2, *fuzzy_rule_outputs(u_eq, rho))
    expected = u_eq + rho * np.tanh(lam * s / 2.0)
    # Relative to the operands, plus a few subnormal steps: the references themselves round
    # to zero when their terms underflow (u_eq = 5e-324, rho = 0: 0.5 * 5e-324 -> 0.0).
    tolerance = 8 * EPS * (abs(u_eq) + rho) + 4 * SUBNORMAL
    assert abs(u - expected) <= tolerance
    literal = mu1 * (u_eq + rho) + mu2 * (u_eq - rho)  # eq. (20) as printed
    assert abs(u - literal) <= tolerance


def test_fsmc_law_equals_u_eq_plus_rho_tanh_over_random_inputs():
    rng = np.random.default_rng(7)
    rho = rng.uniform(0.0, 2.0, size=3)
    lam = rng.uniform(0.1, 50.0, size=3)
    law = SlidingModeLaw("fsmc", K1, K2, rho, lam, TS)
    q_d, q = random_walk(rng, 400, shape=(8, 3))
    worst = 0.0
    for k in range(q.shape[0]):
        out = law.step(q_d[k], q[k])
        expected = out.equivalent_control + rho * np.tanh(lam * out.sliding_surface / 2.0)
        scale = np.abs(out.equivalent_control) + rho
        worst = max(worst, float(np.max(np.abs(out.u - expected) / scale)))
        np.testing.assert_allclose(out.u, out.equivalent_control + out.switching_control, rtol=2 * EPS, atol=0)
    assert worst <= 8 * EPS


def test_rho_zero_fsmc_is_pd_exactly():
    rng = np.random.default_rng(3)
    q_d, q = random_walk(rng, 300, shape=(4, 3))
    pd = make_law("pd")
    fsmc = make_law("fsmc", rho=np.zeros(3))
    for k in range(q.shape[0]):
        a, b = pd.step(q_d[k], q[k]), fsmc.step(q_d[k], q[k])
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.sliding_surface, b.sliding_surface)
        np.testing.assert_array_equal(b.switching_control, 0.0)
        np.testing.assert_array_equal(a.u, K1 * a.error + K2 * a.error_rate)  # eq. (13)


def test_smc_law_is_u_eq_plus_rho_sign():
    rng = np.random.default_rng(4)
    q_d, q = random_walk(rng, 50)
    law = make_law("smc")
    for k in range(50):
        out = law.step(q_d[k], q[k])
        np.testing.assert_array_equal(out.u, out.equivalent_control + RHO * np.sign(out.sliding_surface))


def test_algorithm_box_discretisation_and_no_derivative_kick():
    rng = np.random.default_rng(5)
    q_d, q = random_walk(rng, 40)
    e = q_d - q
    law = make_law("fsmc")
    outs = [law.step(q_d[k], q[k]) for k in range(40)]
    rate = np.array([o.error_rate for o in outs])
    integral = np.array([o.error_integral for o in outs])
    np.testing.assert_array_equal(rate[0], 0.0)  # e(0) := e(1): no kick k2 e(1) / T_s
    np.testing.assert_allclose(rate[1:], np.diff(e, axis=0) / TS, rtol=1e-12)
    np.testing.assert_allclose(integral, np.cumsum(e, axis=0) * TS, rtol=1e-12, atol=1e-15)
    s = np.array([o.sliding_surface for o in outs])
    np.testing.assert_allclose(s, rate + K1 * integral + K2 * e, rtol=1e-12, atol=1e-12)


def test_reset_clears_integral_and_sets_previous_error():
    law = make_law()
    for k in range(10):
        law.step(np.full(3, 0.3), np.full(3, 0.1 * k))
    law.reset(np.array([1.0, 1.0, 1.0]), np.array([0.5, 0.2, 0.0]))
    out = law.step(np.array([1.0, 1.0, 1.0]), np.array([0.5, 0.2, 0.0]))
    np.testing.assert_array_equal(out.error_rate, 0.0)
    np.testing.assert_allclose(out.error_integral, np.array([0.5, 0.8, 1.0]) * TS)


def test_velocity_derivative_source():
    law = make_law(derivative="velocity")
    out = law.step(np.zeros(3), np.array([0.1, 0.0, -0.1]), np.array([0.2, 0.0, 0.0]), np.array([0.0, 0.5, 1.0]))
    np.testing.assert_array_equal(out.error_rate, [0.2, -0.5, -1.0])
    with pytest.raises(LawError, match="dq_measured"):
        law.step(np.zeros(3), np.zeros(3))


def test_error_sign_drives_a_mass_toward_the_reference():
    # q'' = u (unit inertia): with e = q_d - q the PD law must converge (with e = q - q_d of
    # eq. (9) it would push q away and diverge).
    law = SlidingModeLaw("pd", [20.0], [6.0], [0.5], [2.0], 0.001)
    q, v = np.array([0.0]), np.array([0.0])
    for _ in range(8000):
        u = law.step(np.array([1.0]), q).u
        v = v + 0.001 * u
        q = q + 0.001 * v
    assert abs(q[0] - 1.0) < 1e-3


def test_seed_integral_makes_surface_zero():
    law = make_law("pd")
    for k in range(5):
        law.step(np.full(3, 0.2), np.full(3, 0.01 * k))
    law.seed_integral_for_zero_surface()
    last = law.last_output
    s = sliding_surface(last.error, last.error_rate, law.error_integral, K1, K2)
    np.testing.assert_allclose(s, 0.0, atol=1e-15)


def test_batched_state_equals_per_trial_loops_exactly():
    rng = np.random.default_rng(6)
    q_d, q = random_walk(rng, 60, shape=(5, 3))
    batched = make_law()
    singles = [make_law() for _ in range(5)]
    for k in range(60):
        out = batched.step(q_d[k], q[k])
        for b in range(5):
            np.testing.assert_array_equal(out.u[b], singles[b].step(q_d[k, b], q[k, b]).u)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"k1": [-1.0, 1.0, 1.0]}, "k1"),
        ({"k2": [0.1, np.nan, 0.1]}, "finite"),
        ({"rho": [-0.1, 0.0, 0.0]}, "rho"),
        ({"lam": [2.0, 0.0, 2.0]}, "lam"),
        ({"lam": [2.0, 2.0]}, "3 values"),
    ],
)
def test_invalid_gains_are_refused_and_change_nothing(kwargs, message):
    law = make_law()
    before = {k: v.copy() for k, v in law.gains.items()}
    with pytest.raises(LawError, match=message):
        law.set_gains(**kwargs)
    for k, v in law.gains.items():
        np.testing.assert_array_equal(v, before[k])


def test_invalid_configuration_and_shapes():
    with pytest.raises(LawError, match="kind"):
        SlidingModeLaw("asmc", K1, K2, RHO, LAM, TS)
    with pytest.raises(LawError, match="derivative"):
        SlidingModeLaw("pd", K1, K2, RHO, LAM, TS, "central")
    with pytest.raises(LawError, match="sampling_time_s"):
        SlidingModeLaw("pd", K1, K2, RHO, LAM, 0.0)
    law = make_law()
    law.step(np.zeros(3), np.zeros(3))
    with pytest.raises(LawError, match="shape"):
        law.step(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(LawError, match="finite"):
        law.reset(np.zeros(3), np.array([0.0, np.nan, 0.0]))
