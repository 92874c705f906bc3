"""Tests of the Slotine-Li adaptive sliding controller (the ASMC stand-in) on the exact two-link plant."""

import numpy as np
import pytest

from exo_control.adaptive import (
    DEFAULT_GAMMA,
    AdaptiveControlError,
    AdaptiveSlidingModeController,
)
from exo_sim.two_link import TwoLinkArm, reference_trajectory, regressor, simulate_closed_loop

ARM = TwoLinkArm(friction=None)  # exact plant: no friction, no disturbance
A_TRUE = ARM.a


def _integrate_continuous(ctrl, x0, duration_s, h=5e-4):
    """RK4 on the joint state (q, dq, a_hat): controller and plant integrated together.

    Returns t, e (N, 2) rad, V (N,) J and the power s^T K_D s (N,) W.
    """
    gamma_inv = np.linalg.inv(ctrl.Gamma)

    def f(t, x):
        q, dq, a_hat = x[:2], x[2:4], x[4:]
        qd, dqd, ddqd = reference_trajectory(t)
        out = ctrl.law(q, dq, qd, dqd, ddqd, a_hat)
        return np.concatenate([dq, ARM.forward_dynamics(t, q, dq, out.tau), out.a_hat_dot]), out

    n = int(round(duration_s / h))
    x, ts, es, vs, ps = np.array(x0, dtype=float), [], [], [], []
    for k in range(n + 1):
        t = k * h
        k1, out = f(t, x)
        a_err = x[4:] - A_TRUE
        ts.append(t)
        es.append(out.e)
        vs.append(0.5 * out.s @ ARM.mass_matrix(x[:2]) @ out.s + 0.5 * a_err @ gamma_inv @ a_err)
        ps.append(out.s @ ctrl.KD @ out.s)
        if k == n:
            break
        k2 = f(t + h / 2, x + h / 2 * k1)[0]
        k3 = f(t + h / 2, x + h / 2 * k2)[0]
        k4 = f(t + h, x + h * k3)[0]
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.array(ts), np.abs(np.array(es)), np.array(vs), np.array(ps)


@pytest.fixture(scope="module")
def continuous_run():
    ctrl = AdaptiveSlidingModeController(regressor)  # recalled textbook gains, a_hat(0) = 0
    return ctrl, _integrate_continuous(ctrl, np.zeros(8), 1.0)


def test_lyapunov_function_is_non_increasing_and_matches_the_dissipation(continuous_run):
    _, (t, e, v, power) = continuous_run
    # dV/dt = -s^T K_D s <= 0 (continuous time, exact plant).
    assert np.max(np.diff(v)) <= 1e-9 * v[0]
    assert v[-1] < 0.9 * v[0]
    dissipated = float(np.sum(0.5 * (power[1:] + power[:-1]) * np.diff(t)))
    assert v[0] - v[-1] == pytest.approx(dissipated, rel=1e-2)
    # The tracking error converges: second half-second well below the first.
    first, second = e[t < 0.5].max(axis=0), e[t >= 0.5].max(axis=0)
    assert np.all(second < 0.5 * first), (first, second)


def test_true_parameters_and_matched_start_track_exactly():
    ctrl = AdaptiveSlidingModeController(regressor, a_hat0=A_TRUE)
    _, dq0, _ = reference_trajectory(0.0)
    x0 = np.concatenate([[0.0, 0.0], dq0, A_TRUE])
    _, e, v, _ = _integrate_continuous(ctrl, x0, 0.3)
    # s(0) = 0 and a~ = 0: tau = M qdd_d + C qd_d (computed torque), so e stays at zero.
    assert np.max(e) < 1e-8
    assert np.max(v) < 1e-12


def _sampled_run(ctrl, duration_s):
    def policy(t, q, dq):
        qd, dqd, ddqd = reference_trajectory(t)
        return ctrl.step(t, q, dq, qd, dqd, ddqd)

    res = simulate_closed_loop(ARM, policy, duration_s, 5e-4, 5e-4)
    qd, _, _ = reference_trajectory(res.t)
    return res.t, np.abs(qd - res.q)


def test_sampled_controller_follows_the_continuous_time_one(continuous_run):
    _, (t_c, e_c, _, _) = continuous_run
    ctrl = AdaptiveSlidingModeController(regressor, T_s=5e-4)
    t, e = _sampled_run(ctrl, 1.0)
    np.testing.assert_allclose(t, t_c, atol=1e-12)
    assert np.max(np.abs(e - e_c)) < 0.05 * np.max(e_c)
    assert not np.allclose(ctrl.a_hat, 0.0)  # it adapted


def test_sampled_controller_with_true_parameters_converges_from_rest():
    ctrl = AdaptiveSlidingModeController(regressor, a_hat0=A_TRUE, T_s=5e-4)
    t, e = _sampled_run(ctrl, 2.0)
    # Starts at rest while the reference moves (|e| reaches a few 0.01 rad), then tracks.
    first = np.max(e[t < 0.5])
    assert first > 0.01
    assert np.max(e[t >= 1.5]) < 0.05 * first
    assert np.all(np.abs(ctrl.a_hat - A_TRUE) < 0.2)


def test_step_applies_the_law_then_one_euler_update_and_reset_restores():
    ctrl = AdaptiveSlidingModeController(regressor, T_s=1e-3)
    q, dq = np.array([0.1, -0.2]), np.array([0.5, 0.3])
    qd, dqd, ddqd = reference_trajectory(0.4)
    expected = ctrl.law(q, dq, qd, dqd, ddqd, np.zeros(4))
    tau = ctrl.step(0.4, q, dq, qd, dqd, ddqd)
    np.testing.assert_allclose(tau, expected.tau)
    np.testing.assert_allclose(ctrl.a_hat, 1e-3 * expected.a_hat_dot)
    # Textbook sign: e = q - q_d, s = de + Lambda e, tau = Y a_hat - K_D s (a_hat = 0 here).
    np.testing.assert_allclose(expected.e, q - qd)
    np.testing.assert_allclose(expected.s, (dq - dqd) + 20.0 * (q - qd))
    np.testing.assert_allclose(expected.tau, -100.0 * expected.s)
    y = regressor(q, dq, dqd - 20.0 * (q - qd), ddqd - 20.0 * (dq - dqd))
    np.testing.assert_allclose(expected.a_hat_dot, -np.array(DEFAULT_GAMMA) * (y.T @ expected.s))
    ctrl.reset()
    np.testing.assert_allclose(ctrl.a_hat, np.zeros(4))


def test_batched_controllers_adapt_independently():
    ctrl = AdaptiveSlidingModeController(regressor, a_hat0=np.zeros((2, 4)))
    qd, dqd, ddqd = reference_trajectory(0.2)
    q = np.array([[0.0, 0.0], [0.1, 0.1]])
    ctrl.step(
        0.0,
        q,
        np.zeros((2, 2)),
        np.broadcast_to(qd, (2, 2)),
        np.broadcast_to(dqd, (2, 2)),
        np.broadcast_to(ddqd, (2, 2)),
    )
    single = AdaptiveSlidingModeController(regressor)
    single.step(0.0, q[1], np.zeros(2), qd, dqd, ddqd)
    np.testing.assert_allclose(ctrl.a_hat[1], single.a_hat)
    assert not np.allclose(ctrl.a_hat[0], ctrl.a_hat[1])


def test_bad_input_raises_and_changes_no_state():
    ctrl = AdaptiveSlidingModeController(regressor)
    qd, dqd, ddqd = reference_trajectory(0.1)
    ctrl.step(0.1, np.zeros(2), np.zeros(2), qd, dqd, ddqd)
    before = ctrl.a_hat
    with pytest.raises(AdaptiveControlError, match="non-finite"):
        ctrl.step(0.2, np.array([np.nan, 0.0]), np.zeros(2), qd, dqd, ddqd)
    with pytest.raises(AdaptiveControlError, match=r"shape \(\.\.\., 2\)"):
        ctrl.step(0.2, np.zeros(3), np.zeros(3), qd, dqd, ddqd)
    with pytest.raises(AdaptiveControlError, match="backwards"):
        ctrl.step(0.05, np.zeros(2), np.zeros(2), qd, dqd, ddqd)
    np.testing.assert_array_equal(ctrl.a_hat, before)
    with pytest.raises(AdaptiveControlError, match="positive definite"):
        AdaptiveSlidingModeController(regressor, KD=(100.0, -1.0))
    with pytest.raises(AdaptiveControlError, match="Gamma"):
        AdaptiveSlidingModeController(regressor, Gamma=(0.1, 0.1, 0.1))
    with pytest.raises(AdaptiveControlError, match="T_s"):
        AdaptiveSlidingModeController(regressor, T_s=0.0)
    with pytest.raises(AdaptiveControlError, match="callable"):
        AdaptiveSlidingModeController(None)
