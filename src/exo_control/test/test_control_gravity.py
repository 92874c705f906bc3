"""Tests of exo_control.gravity: eq. (23) against the potential energy and anatomy."""

import numpy as np
import pytest

from exo_control.gravity import GRAVITY_MODES, GravityCompensator, GravityModeError, gravity_torque
from exo_planning.kinematics import link_transforms
from exo_planning.robot_model import load_robot_model

MODEL = load_robot_model()
G = 9.81


def potential_energy(q, model, segment_set):
    """V(q) = -sum_s m_s g . p_s(q) (J), from the segment COM positions (independent of eq. 23)."""
    frames = link_transforms(model.full_joint_angles(q), model.link_lengths)
    shoulder, elbow = frames[..., 1, :3, 3], frames[..., 2, :3, 3]
    x3, x4 = frames[..., 2, :3, 0], frames[..., 3, :3, 0]
    v = np.zeros(np.shape(q)[:-1])
    for segment, link in model.segments(segment_set):
        p = shoulder + segment.com_m * x3 if link == "upper_arm" else elbow + segment.com_m * x4
        v = v - segment.mass_kg * (p @ model.gravity_m_s2)
    return v


def numerical_gradient(q, model, segment_set, h=1e-6):
    grad = np.zeros(3)
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        grad[j] = (potential_energy(q + dq, model, segment_set) - potential_energy(q - dq, model, segment_set)) / (
            2 * h
        )
    return grad


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    low, high = MODEL.position_limits_rad[:, 0], MODEL.position_limits_rad[:, 1]
    return rng.uniform(low - 0.3, high + 0.3, size=(n, 3))


def moments(model, segment_set):
    """(sum m com over upper-arm segments, forearm mass, sum m com over forearm segments)."""
    up = sum(s.mass_kg * s.com_m for s, link in model.segments(segment_set) if link == "upper_arm")
    fm = sum(s.mass_kg for s, link in model.segments(segment_set) if link == "forearm")
    fc = sum(s.mass_kg * s.com_m for s, link in model.segments(segment_set) if link == "forearm")
    return up, fm, fc


@pytest.mark.parametrize("mode, segment_set", [("partial", "exoskeleton"), ("full", "all")])
def test_torque_is_the_gradient_of_the_potential_energy(mode, segment_set):
    poses = random_poses(25, seed=1)
    tau = gravity_torque(poses, MODEL, mode)
    for q, t in zip(poses, tau, strict=True):
        np.testing.assert_allclose(t, numerical_gradient(q, MODEL, segment_set), atol=1e-7)


def test_closed_form_holds_for_another_fixed_rotation_and_a_tilted_gravity():
    # The closed form keeps theta2 and every gravity component: a wheelchair on a slope
    # tilts g in frame 0; a different passive shoulder rotation changes c2, s2.
    import dataclasses

    tilted = dataclasses.replace(MODEL, shoulder_rotation_rad=0.7, gravity_m_s2=np.array([1.2, -9.6, 1.5]))
    poses = random_poses(25, seed=3)
    tau = gravity_torque(poses, tilted, "full")
    for q, t in zip(poses, tau, strict=True):
        np.testing.assert_allclose(t, numerical_gradient(q, tilted, "all"), atol=1e-7)


def test_arm_hanging_needs_no_torque():
    for mode in GRAVITY_MODES:
        np.testing.assert_allclose(gravity_torque([0.0, -np.pi / 2, 0.0], MODEL, mode), 0.0, atol=1e-12)


def test_arm_forward_horizontal_needs_positive_flexion_torque_g_sum_m_com():
    up, fm, fc = moments(MODEL, "all")
    l_u = MODEL.link_lengths[0]
    tau = gravity_torque([0.0, 0.0, 0.0], MODEL, "full")
    np.testing.assert_allclose(tau[1], G * (up + fm * l_u + fc), rtol=1e-12)
    np.testing.assert_allclose(tau[1], 9.7071, atol=1e-4)  # 0.98952 kg m * 9.81 m/s^2 (Table IV)
    np.testing.assert_allclose(tau[2], G * fc, rtol=1e-12)  # the forearm is horizontal too
    assert abs(tau[0]) < 1e-12  # the arm points along the abduction axis


def test_abducted_arm_needs_positive_abduction_torque():
    up, fm, fc = moments(MODEL, "all")
    l_u = MODEL.link_lengths[0]
    for angle in (0.2, 0.6, 1.2):
        tau = gravity_torque([angle, -np.pi / 2, 0.0], MODEL, "full")
        assert tau[0] > 0.0
        np.testing.assert_allclose(tau[0], G * np.sin(angle) * (up + fm * l_u + fc), rtol=1e-12)
    assert gravity_torque([-0.2, -np.pi / 2, 0.0], MODEL, "full")[0] < 0.0  # adducted: pushes back out


def test_elbow_flexed_90_from_hanging_needs_positive_elbow_torque():
    _, _, fc = moments(MODEL, "all")
    tau = gravity_torque([0.0, -np.pi / 2, np.pi / 2], MODEL, "full")
    np.testing.assert_allclose(tau[2], G * fc, rtol=1e-12)
    np.testing.assert_allclose(tau[1], G * fc, rtol=1e-12)  # the shoulder carries the forearm moment
    assert tau[2] > 1.0


def test_partial_is_exoskeleton_only_and_payload_is_never_included():
    poses = random_poses(10, seed=2)
    full = gravity_torque(poses, MODEL, "full")
    partial = gravity_torque(poses, MODEL, "partial")
    human = np.array([numerical_gradient(q, MODEL, "human") for q in poses])
    # full = exoskeleton + human arm and nothing else (no payload term).
    np.testing.assert_allclose(full - partial, human, atol=1e-7)
    # Heavier human arm changes "full" but not "partial".
    heavy = MODEL.with_human(forearm_mass_kg=2.0)
    np.testing.assert_array_equal(gravity_torque(poses, heavy, "partial"), partial)
    assert np.all(
        gravity_torque([0.0, 0.0, 0.0], heavy, "full")[1:] > gravity_torque([0.0, 0.0, 0.0], MODEL, "full")[1:]
    )


def test_vectorised_over_poses():
    poses = random_poses(12, seed=3).reshape(3, 4, 3)
    tau = gravity_torque(poses, MODEL, "full")
    assert tau.shape == (3, 4, 3)
    np.testing.assert_array_equal(tau[1, 2], gravity_torque(poses[1, 2], MODEL, "full"))
    np.testing.assert_array_equal(
        GravityCompensator(MODEL).torque(poses, "partial"), gravity_torque(poses, MODEL, "partial")
    )


def test_none_mode_and_unknown_mode():
    np.testing.assert_array_equal(gravity_torque(np.ones((2, 3)), MODEL, "none"), np.zeros((2, 3)))
    with pytest.raises(GravityModeError, match="none, partial, full"):
        gravity_torque(np.zeros(3), MODEL, "payload")
    with pytest.raises(ValueError, match="shape"):
        gravity_torque(np.zeros(4), MODEL, "full")
