"""Closed-form arm dynamics (exo_sim.dynamics) against independent computations.

References used: the textbook COM-Jacobian construction from exo_planning's link_transforms,
finite differences of the potential energy and of the mass matrix (Christoffel symbols),
hand-computed Table IV numbers, exo_planning's forward kinematics and exo_control's
gravity compensation (eq. 23). MuJoCo is checked in test_mujoco_crosscheck.py.
"""

import dataclasses
import timeit

import numpy as np
import pytest

from exo_planning.kinematics import forward_kinematics
from exo_planning.robot_model import load_robot_model
from exo_sim.dynamics import ArmDynamics, DynamicsError, PlantParameters, check_model_structure

G = 9.81


@pytest.fixture(scope="module")
def model():
    return load_robot_model()


def perturbed(model, n, seed):
    """A batch of n trials with different COMs, masses, payloads and armatures."""
    rng = np.random.default_rng(seed)
    p = PlantParameters.from_model(
        model, n, payload_kg=rng.uniform(0.0, 0.7, n), armature_kg_m2=rng.uniform(0.0, 0.03, (n, 3))
    )
    return p.replace(
        segment_com_m=p.segment_com_m * rng.uniform(0.8, 1.2, (n, 4)),
        segment_mass_kg=p.segment_mass_kg * rng.uniform(0.8, 1.2, (n, 4)),
    )


def random_state(n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, (n, 3)), rng.uniform(-3.0, 3.0, (n, 3))


def test_mass_matrix_equals_com_jacobian_construction(model):
    dyn = ArmDynamics(perturbed(model, 16, 1))
    q, _ = random_state(16, 2)
    np.testing.assert_allclose(dyn.mass_matrix(q), dyn.jacobian_mass_matrix(q), atol=1e-13)


def test_mass_matrix_symmetric_positive_definite_everywhere(model):
    # Includes the pose where the straight arm lies on the abduction axis (theta3 = theta4 = 0),
    # the smallest M11, without any armature.
    dyn = ArmDynamics(PlantParameters.from_model(model, 1))
    q, _ = random_state(500, 3)
    q = np.vstack([q, [[0.0, 0.0, 0.0], [1.0, 0.0, np.pi], [0.0, -np.pi / 2, 0.0]]])
    m = dyn.mass_matrix(q)
    np.testing.assert_array_equal(m, np.swapaxes(m, -1, -2))
    eig = np.linalg.eigvalsh(m)
    assert eig.min() > 0.0
    # M11 at the straight arm along z0 is only the axial inertia sum m r^2 (r = 0.03 m).
    axial = sum(s.mass_kg for s in (model.exo_upper_arm, model.exo_forearm, model.human_upper_arm, model.human_forearm))
    assert m[-3, 0, 0] == pytest.approx(axial * 0.03**2, rel=1e-12)


def test_gravity_torques_are_gradient_of_potential_energy(model):
    p = perturbed(model, 8, 4)
    dyn = ArmDynamics(p)
    q, _ = random_state(8, 5)
    masses = np.concatenate([p.segment_mass_kg, p.payload_kg[:, None]], axis=1)

    def potential(qq):  # V = -sum m g . p_com from the link_transforms COM positions
        return -np.einsum("bs,bsk,k->b", masses, dyn.com_positions(qq), p.gravity_m_s2)

    eps = 1e-6
    grad = np.stack([(potential(q + eps * e) - potential(q - eps * e)) / (2 * eps) for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(dyn.gravity_torques(q), grad, atol=1e-8)
    np.testing.assert_allclose(dyn.gravity_torques(q), dyn.jacobian_gravity_torques(q), atol=1e-12)
    np.testing.assert_allclose(dyn.potential_energy(q), potential(q), atol=1e-12)


def test_bias_torques_equal_christoffel_symbols_of_reference_mass_matrix(model):
    dyn = ArmDynamics(perturbed(model, 8, 6))
    q, dq = random_state(8, 7)
    eps = 1e-6
    dm = np.stack(
        [
            (dyn.jacobian_mass_matrix(q + eps * e) - dyn.jacobian_mass_matrix(q - eps * e)) / (2 * eps)
            for e in np.eye(3)
        ],
        axis=1,
    )  # (B, k, i, j) = dM_ij / dq_k
    # C(q, dq) dq = Mdot dq - 1/2 d/dq (dq^T M dq)
    expected = np.einsum("bkij,bk,bj->bi", dm, dq, dq) - 0.5 * np.einsum("bkij,bi,bj->bk", dm, dq, dq)
    np.testing.assert_allclose(dyn.bias_torques(q, dq), expected, atol=1e-8)


def test_forward_dynamics_fast_path_inverts_inverse_dynamics(model):
    dyn = ArmDynamics(perturbed(model, 12, 8))
    q, dq = random_state(12, 9)
    tau = np.random.default_rng(10).normal(0.0, 5.0, (12, 3))
    ddq = dyn.forward_dynamics(q, dq, tau)
    solved = np.linalg.solve(dyn.mass_matrix(q), (tau - dyn.bias_torques(q, dq) - dyn.gravity_torques(q))[..., None])[
        ..., 0
    ]
    np.testing.assert_allclose(ddq, solved, atol=1e-11)
    np.testing.assert_allclose(dyn.inverse_dynamics(q, dq, ddq), tau, atol=1e-11)
    # The payload-affine coefficient table follows set_payload_kg.
    dyn.set_payload_kg(0.25)
    solved = np.linalg.solve(dyn.mass_matrix(q), (tau - dyn.bias_torques(q, dq) - dyn.gravity_torques(q))[..., None])[
        ..., 0
    ]
    np.testing.assert_allclose(dyn.forward_dynamics(q, dq, tau), solved, atol=1e-11)


def test_table_iv_holding_torque_arm_forward_horizontal(model):
    """theta3 = 0: upper arm forward, horizontal; elbow straight. Hand-computed from Table IV."""
    dyn = ArmDynamics(PlantParameters.from_model(model, 1, payload_kg=0.5))
    lu, lf = 0.33, 0.37
    upper = 1.39 * 0.33 * 0.5 + 1.386 * 0.33 * 0.436  # first moments about the shoulder, kg m
    fore = 0.307 * 0.17 * 0.5 + 0.886 * 0.37 * 0.430 + 0.5 * lf  # about the elbow (with the bottle)
    fore_mass = 0.307 + 0.886 + 0.5
    g = dyn.gravity_torques([[0.0, 0.0, 0.0]])[0]
    # Flexion and elbow must push up (positive) to hold; abduction carries nothing here
    # because the arm lies on its axis (docs/design-decisions.md, "Base frame and gravity").
    assert g[1] == pytest.approx(G * (upper + fore_mass * lu + fore), rel=1e-12)
    assert g[2] == pytest.approx(G * fore, rel=1e-12)
    assert g[0] == pytest.approx(0.0, abs=1e-12)


def test_anatomical_gravity_signs(model):
    dyn = ArmDynamics(PlantParameters.from_model(model, 1))
    hanging = dyn.gravity_torques([[0.0, -np.pi / 2, 0.0]])[0]
    np.testing.assert_allclose(hanging, 0.0, atol=1e-12)  # the hanging arm is in equilibrium
    abducted = dyn.gravity_torques([[0.5, -np.pi / 2, 0.0]])[0]
    assert abducted[0] > 1.0  # holding an abducted arm needs positive (abduction) torque
    flexed_elbow = dyn.gravity_torques([[0.0, -np.pi / 2, np.pi / 2]])[0]
    assert flexed_elbow[2] > 0.5  # forearm horizontal: the elbow must push up


def test_hand_position_equals_forward_kinematics(model):
    dyn = ArmDynamics(PlantParameters.from_model(model, 1))
    q, _ = random_state(50, 11)
    fk = forward_kinematics(model.full_joint_angles(q), model.link_lengths)[..., :3, 3]
    np.testing.assert_allclose(dyn.hand_position(q), fk, atol=1e-14)


@pytest.mark.parametrize("mode", ["full", "partial"])
def test_plant_gravity_matches_exo_control_compensation(model, mode):
    """The controller's eq. (23) and the plant agree for the nominal (unperturbed) arm."""
    from exo_control.gravity import gravity_torque

    p = PlantParameters.from_model(model, 1, armature_kg_m2=0.02)
    if mode == "partial":  # exoskeleton only: the plant without the human segments
        masses = p.segment_mass_kg.copy()
        masses[:, 2:] = 0.0
        p = p.replace(segment_mass_kg=masses)
    dyn = ArmDynamics(p)
    q, _ = random_state(40, 12)
    np.testing.assert_allclose(dyn.gravity_torques(q), gravity_torque(q, model, mode), atol=1e-12)


def test_payload_adds_its_own_gravity_only(model):
    dyn = ArmDynamics(PlantParameters.from_model(model, 1))
    q, _ = random_state(20, 13)
    g0 = dyn.gravity_torques(q)
    dyn.set_payload_kg(0.6)
    # The bottle's holding torque is J_hand^T (-m g): check it on the flexion joint by the
    # derivative of its potential energy m |g| y_hand.
    eps = 1e-6
    dy = (dyn.hand_position(q + [0, eps, 0])[:, 1] - dyn.hand_position(q - [0, eps, 0])[:, 1]) / (2 * eps)
    np.testing.assert_allclose(dyn.gravity_torques(q)[:, 1] - g0[:, 1], 0.6 * G * dy, atol=1e-7)


def test_energy_terms_consistent_with_mass_matrix(model):
    dyn = ArmDynamics(perturbed(model, 5, 14))
    q, dq = random_state(5, 15)
    ke = 0.5 * np.einsum("bi,bij,bj->b", dq, dyn.jacobian_mass_matrix(q), dq)
    np.testing.assert_allclose(dyn.kinetic_energy(q, dq), ke, rtol=1e-12)


def test_bad_parameters_rejected(model):
    p = PlantParameters.from_model(model, 2)
    with pytest.raises(DynamicsError, match="segment_mass_kg"):
        p.replace(segment_mass_kg=-p.segment_mass_kg)
    with pytest.raises(DynamicsError, match="shape"):
        p.replace(payload_kg=np.zeros(3))
    with pytest.raises(DynamicsError, match="NaN"):
        p.replace(forearm_length_m=np.array([0.37, np.nan]))
    dyn = ArmDynamics(p)
    with pytest.raises(DynamicsError, match="payload"):
        dyn.set_payload_kg(-0.1)
    np.testing.assert_array_equal(dyn.payload_kg, 0.0)  # unchanged by the rejected call
    with pytest.raises(DynamicsError, match="shape"):
        dyn.mass_matrix(np.zeros((2, 4)))


def test_model_structure_checked(model):
    check_model_structure(model)
    with pytest.raises(DynamicsError, match="Table I"):
        PlantParameters.from_model(dataclasses.replace(model, shoulder_rotation_rad=0.0))


def test_forward_dynamics_is_vectorised_over_trials(model):
    """One call for 48 trials costs a few single-trial calls, not 48 (no Python loop)."""
    timings = {}
    for n in (1, 48):
        dyn = ArmDynamics(PlantParameters.from_model(model, n, payload_kg=0.5, armature_kg_m2=0.02))
        q, dq = random_state(n, 16)
        tau = np.zeros((n, 3))
        call = lambda d=dyn, a=q, b=dq, t=tau: d.forward_dynamics(a, b, t)  # noqa: E731
        timings[n] = min(timeit.repeat(call, number=200, repeat=5)) / 200
    print(f"forward_dynamics: B=1 {timings[1] * 1e6:.1f} us, B=48 {timings[48] * 1e6:.1f} us per call")
    assert timings[48] < 8.0 * timings[1]
