"""Tests of the Slotine-Li two-link benchmark plant (paper Section IV / Appendix II)."""

import math

import numpy as np
import pytest

from exo_sim.two_link import (
    PAPER_INERTIAL_PARAMETERS,
    TwoLinkArm,
    TwoLinkError,
    TwoLinkParameters,
    coriolis_matrix,
    disturbance,
    friction_torque,
    mass_matrix,
    reference_trajectory,
    regressor,
    simulate_closed_loop,
)

A = TwoLinkParameters().inertial_parameters()
RNG = np.random.default_rng(7)


def test_appendix_ii_physical_parameters_reproduce_printed_a1_to_a4():
    # delta_e = 30 deg and lce = 0.25 m are the values that give the printed numbers.
    np.testing.assert_allclose(A, PAPER_INERTIAL_PARAMETERS, atol=5e-4)
    assert A[0] == pytest.approx(2.745, abs=1e-12)
    assert A[2] == pytest.approx(0.25 * math.sqrt(3.0), abs=1e-12)
    # A different offset angle does not reproduce them (the test can fail).
    other = TwoLinkParameters(delta_e_rad=math.radians(20.0)).inertial_parameters()
    assert abs(other[2] - 0.433) > 0.01


def test_mass_matrix_entries_at_known_angles():
    m = mass_matrix(A, np.array([0.0, math.pi / 2]))
    # q2 = 90 deg: cos = 0, sin = 1 -> M11 = a1 + 2 a4, M12 = a2 + a4, M22 = a2.
    np.testing.assert_allclose(m, [[A[0] + 2 * A[3], A[1] + A[3]], [A[1] + A[3], A[1]]], atol=1e-12)
    printed = mass_matrix(A, np.array([0.0, math.pi / 2]), form="printed")
    assert printed[0, 0] == pytest.approx(A[0] - 2 * A[3])


def test_mass_matrix_symmetric_positive_definite_over_a_grid():
    q2 = np.linspace(-math.pi, math.pi, 73)
    q = np.stack([np.zeros_like(q2), q2], axis=-1)
    m = mass_matrix(A, q)
    np.testing.assert_allclose(m, np.swapaxes(m, -1, -2))
    assert np.min(np.linalg.eigvalsh(m)) > 0.05


def _skew_defect(form):
    """max |sym(dM/dt - 2C)| over random states, dM/dt by central difference along dq."""
    worst = 0.0
    for _ in range(20):
        q, dq = RNG.uniform(-3, 3, 2), RNG.uniform(-4, 4, 2)
        eps = 1e-6
        mdot = (mass_matrix(A, q + eps * dq, form) - mass_matrix(A, q - eps * dq, form)) / (2 * eps)
        n = mdot - 2.0 * coriolis_matrix(A, q, dq, form)
        worst = max(worst, float(np.max(np.abs(n + n.T))))
    return worst


def test_textbook_form_is_skew_symmetric_and_printed_form_is_not():
    assert _skew_defect("textbook") < 1e-6
    assert _skew_defect("printed") > 0.1


def test_regressor_reproduces_m_ddqr_plus_c_dqr_batched():
    q, dq, dqr, ddqr = (RNG.uniform(-3, 3, (5, 3, 2)) for _ in range(4))
    y = regressor(q, dq, dqr, ddqr)
    assert y.shape == (5, 3, 2, 4)
    direct = np.einsum("...ij,...j->...i", mass_matrix(A, q), ddqr) + np.einsum(
        "...ij,...j->...i", coriolis_matrix(A, q, dq), dqr
    )
    np.testing.assert_allclose(y @ A, direct, rtol=1e-12, atol=1e-12)
    # Linear in a: a different parameter vector gives a different torque through the same Y.
    other = TwoLinkParameters(me=3.0).inertial_parameters()
    assert not np.allclose(y @ other, direct)


def test_forward_dynamics_inverts_inverse_dynamics_with_friction_and_disturbance():
    arm = TwoLinkArm(disturbance_amplitude_nm=100.0)
    q, dq, ddq = RNG.uniform(-2, 2, (3, 4, 2))
    t = 0.37
    tau = arm.inverse_dynamics(t, q, dq, ddq)
    np.testing.assert_allclose(arm.forward_dynamics(t, q, dq, tau), ddq, rtol=1e-10, atol=1e-10)
    # And against a generic linear solve of eq. (21).
    rhs = tau - np.einsum("...ij,...j->...i", arm.coriolis_matrix(q, dq), dq) - arm.friction_torque(dq)
    rhs = rhs - arm.disturbance(t)
    np.testing.assert_allclose(np.linalg.solve(arm.mass_matrix(q), rhs[..., None])[..., 0], ddq, atol=1e-10)


def test_friction_readings():
    dq = np.array([2.0, -1.0])
    np.testing.assert_allclose(friction_torque(dq), [5 * 1 + 5.5 * 2, -5 - 2.7])
    np.testing.assert_allclose(friction_torque(dq, reading="literal"), [5 * 2 + 1 + 5.5 * 2, 5 * -1 - 1 + 2.7 * -1])
    smooth = friction_torque(np.array([0.01, 0.0]), smoothing_rad_s=0.01)
    np.testing.assert_allclose(smooth, [5 * math.tanh(1.0) + 5.5 * 0.01, 0.0])
    assert np.all(friction_torque(np.zeros(2)) == 0.0)  # sgn(0) = 0
    with pytest.raises(TwoLinkError, match="reading"):
        friction_torque(dq, reading="coulomb")
    with pytest.raises(TwoLinkError, match="smoothing"):
        friction_torque(dq, smoothing_rad_s=0.0)


def test_disturbance_and_reference():
    t_peak = 1.0 / 3.2  # 1.6 pi t = pi / 2
    np.testing.assert_allclose(disturbance(t_peak), [100.0, 100.0])
    np.testing.assert_allclose(disturbance(np.array([0.0, 1.25])), np.zeros((2, 2)), atol=1e-12)
    q, dq, ddq = reference_trajectory(np.array([0.0, 1.0]))
    np.testing.assert_allclose(q[0], [0.0, 0.0], atol=1e-15)
    # t = 1: joint 1 pi/6 (1 - cos 1.5 pi + sin pi) = pi/6; joint 2 pi/6 (1 - 1 + sin 1.5 pi) = -pi/6.
    np.testing.assert_allclose(q[1], [math.pi / 6, -math.pi / 6], atol=1e-12)
    t = np.linspace(0.0, 4.0, 41)
    h = 1e-5
    qp, dqp, _ = reference_trajectory(t + h)
    qm, dqm, _ = reference_trajectory(t - h)
    _, dq, ddq = reference_trajectory(t)
    np.testing.assert_allclose((qp - qm) / (2 * h), dq, atol=1e-6)
    np.testing.assert_allclose((dqp - dqm) / (2 * h), ddq, atol=1e-4)


def _zero(t, q, dq):
    return np.zeros_like(q)


def test_unforced_frictionless_arm_conserves_energy_only_in_textbook_form():
    drift = {}
    for form in ("textbook", "printed"):
        arm = TwoLinkArm(friction=None, form=form)
        q0, dq0 = np.array([0.3, -0.5]), np.array([2.0, -3.0])
        res = simulate_closed_loop(arm, _zero, 2.0, 1e-3, 1e-3, q0=q0, dq0=dq0)
        energy = arm.kinetic_energy(res.q, res.dq)
        drift[form] = float(np.max(np.abs(energy / energy[0] - 1.0)))
    assert drift["textbook"] < 1e-6
    assert drift["printed"] > 1e-2


def _pd(t, q, dq):
    # A plain PD test policy (kp 600, kd 400 as in Section IV) to exercise the plant.
    qd, dqd, _ = reference_trajectory(t)
    return 600.0 * (qd - q) + 400.0 * (dqd - dq)


def test_halving_the_integration_step_changes_amplitudes_by_under_one_percent():
    arm = TwoLinkArm(disturbance_amplitude_nm=np.array([[0.0], [100.0]]))
    amps = []
    for h in (2.5e-4, 1.25e-4):
        res = simulate_closed_loop(arm, _pd, 2.0, 5e-4, h, q0=np.zeros((2, 2)))
        qd, _, _ = reference_trajectory(res.t)
        err = np.abs(qd[:, None, :] - res.q)[res.t >= 1.0]
        amps.append(err.max(axis=0))
    rel = np.abs(amps[1] / amps[0] - 1.0)
    assert np.all(rel < 0.01), rel
    # Sanity: the disturbed row really differs from the undisturbed one.
    assert amps[0][1, 0] > 1.5 * amps[0][0, 0]


def test_batched_rows_equal_separate_runs():
    arm2 = TwoLinkArm(disturbance_amplitude_nm=np.array([[0.0], [100.0]]))
    both = simulate_closed_loop(arm2, _pd, 0.1, 5e-4, 2.5e-4, q0=np.zeros((2, 2)))
    one = simulate_closed_loop(TwoLinkArm(disturbance_amplitude_nm=100.0), _pd, 0.1, 5e-4, 2.5e-4)
    np.testing.assert_allclose(both.q[:, 1], one.q, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(both.tau[:, 1], one.tau, rtol=1e-13, atol=1e-12)
    assert both.t.shape == (201,) and both.q.shape == (201, 2, 2)


def test_diverging_row_is_flagged_frozen_and_others_continue():
    def policy(t, q, dq):
        tau = 600.0 * (reference_trajectory(t)[0] - q)
        tau[1] = 50.0 * dq[1] + 50.0  # negative damping: runs away
        return tau

    res = simulate_closed_loop(TwoLinkArm(), policy, 2.0, 1e-3, 5e-4, q0=np.zeros((2, 2)), divergence_bound=50.0)
    assert res.diverged.tolist() == [False, True]
    assert np.all(np.isfinite(res.q[:, 0]))
    assert np.isnan(res.q[-1, 1]).all() and np.isfinite(res.q[0, 1]).all()


def test_non_finite_torque_and_bad_settings_raise():
    with pytest.raises(TwoLinkError, match="non-finite torque"):
        simulate_closed_loop(TwoLinkArm(), lambda t, q, dq: np.full(2, np.nan), 0.01)
    with pytest.raises(TwoLinkError, match="divide"):
        simulate_closed_loop(TwoLinkArm(), _zero, 0.01, 5e-4, 3e-4)
    with pytest.raises(TwoLinkError, match="duration_s"):
        simulate_closed_loop(TwoLinkArm(), _zero, -1.0)
    with pytest.raises(TwoLinkError, match=r"\(\.\.\., 2\)"):
        mass_matrix(A, np.zeros(3))
    with pytest.raises(TwoLinkError, match="friction"):
        TwoLinkArm(friction="stribeck")
    with pytest.raises(TwoLinkError, match="form"):
        TwoLinkArm(form="misprinted")
    with pytest.raises(TwoLinkError, match="m1"):
        TwoLinkParameters(m1=-1.0)


def test_reference_scalar_path_equals_array_path():
    ts = np.array([0.0, 0.123, 1.7, 3.99])
    q, dq, ddq = reference_trajectory(ts)
    for i, t in enumerate(ts):
        for got, want in zip(reference_trajectory(float(t)), (q[i], dq[i], ddq[i]), strict=True):
            assert got.shape == (2,)
            np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)
