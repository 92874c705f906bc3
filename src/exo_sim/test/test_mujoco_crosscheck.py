"""MuJoCo as the independent oracle of the closed-form plant (exo_sim.dynamics, exo_sim.mjcf).

MuJoCo computes M with its composite rigid-body algorithm and C dq + g (qfrc_bias) with
recursive Newton-Euler, from the MJCF bodies alone. Tolerances (absolute):
mass matrix 1e-12 kg m^2, bias and gravity torques 1e-10 N m, hand position 1e-12 m,
0.5 s of free motion under a fixed torque (RK4, 1 ms, both sides) 1e-9 rad and 1e-8 rad/s.
"""

import mujoco
import numpy as np
import pytest

from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model
from exo_sim.dynamics import ArmDynamics, PlantParameters
from exo_sim.mjcf import MjcfError, robot_mjcf
from exo_sim.simulator import rk4_step


@pytest.fixture(scope="module")
def model():
    return load_robot_model()


def full_mass_matrix(mj_model, mj_data):
    out = np.zeros((mj_model.nv, mj_model.nv))
    try:  # MuJoCo >= 3.3 / 4.x: mj_fullM(m, d, dst)
        mujoco.mj_fullM(mj_model, mj_data, out)
    except TypeError:  # older: mj_fullM(m, dst, qM)
        mujoco.mj_fullM(mj_model, out, mj_data.qM)
    return out


def cases(model):
    """(name, PlantParameters of one trial): nominal, bottle + armature, a perturbed human arm."""
    nominal = PlantParameters.from_model(model, 1)
    loaded = PlantParameters.from_model(model, 1, payload_kg=0.55, armature_kg_m2=[0.02, 0.015, 0.01])
    rng = np.random.default_rng(21)
    perturbed = loaded.replace(
        segment_mass_kg=loaded.segment_mass_kg * rng.uniform(0.85, 1.15, (1, 4)),
        segment_com_m=loaded.segment_com_m * rng.uniform(0.85, 1.15, (1, 4)),
        payload_kg=np.array([0.41]),
    )
    return [("nominal", nominal), ("bottle_armature", loaded), ("perturbed", perturbed)]


@pytest.mark.parametrize("case", [0, 1, 2])
def test_mass_matrix_bias_gravity_and_hand_match_mujoco(model, case):
    _name, params = cases(model)[case]
    mj_model = mujoco.MjModel.from_xml_string(robot_mjcf(model, params=params))
    mj_data = mujoco.MjData(mj_model)
    assert [mj_model.joint(i).name for i in range(mj_model.njnt)] == list(ACTUATED_JOINTS)
    dyn = ArmDynamics(params)
    rng = np.random.default_rng(100 + case)
    for _ in range(25):
        q = rng.uniform(-np.pi, np.pi, 3)
        dq = rng.uniform(-3.0, 3.0, 3)
        mj_data.qpos[:] = q
        mj_data.qvel[:] = dq
        mujoco.mj_forward(mj_model, mj_data)
        np.testing.assert_allclose(full_mass_matrix(mj_model, mj_data), dyn.mass_matrix(q[None])[0], atol=1e-12)
        expected_bias = dyn.bias_torques(q[None], dq[None])[0] + dyn.gravity_torques(q[None])[0]
        np.testing.assert_allclose(mj_data.qfrc_bias, expected_bias, atol=1e-10)
        np.testing.assert_allclose(mj_data.site("grasp_point").xpos, dyn.hand_position(q[None])[0], atol=1e-12)
        # At rest qfrc_bias is gravity alone: the torque the motors must supply (our sign).
        mj_data.qvel[:] = 0.0
        mujoco.mj_forward(mj_model, mj_data)
        np.testing.assert_allclose(mj_data.qfrc_bias, dyn.gravity_torques(q[None])[0], atol=1e-10)


def test_free_motion_trajectory_matches_mujoco_rk4(model):
    _name, params = cases(model)[2]
    dt = 0.001
    mj_model = mujoco.MjModel.from_xml_string(robot_mjcf(model, params=params, timestep_s=dt, integrator="RK4"))
    mj_data = mujoco.MjData(mj_model)
    q0 = np.array([0.3, -0.6, 0.9])
    dq0 = np.array([0.5, -1.0, 2.0])
    tau = np.array([1.5, 4.0, -0.7])  # fixed joint torque, N m
    mj_data.qpos[:] = q0
    mj_data.qvel[:] = dq0
    mj_data.qfrc_applied[:] = tau
    dyn = ArmDynamics(params)
    q, dq = q0[None].copy(), dq0[None].copy()

    def accel(qq, vv):
        return dyn.forward_dynamics(qq, vv, tau[None])

    travelled = 0.0
    for _ in range(500):
        mujoco.mj_step(mj_model, mj_data)
        q_new, dq = rk4_step(accel, q, dq, dt)
        travelled += np.abs(q_new - q).sum()
        q = q_new
    assert travelled > 1.0  # the arm really moved (falls and swings)
    np.testing.assert_allclose(mj_data.qpos, q[0], atol=1e-9)
    np.testing.assert_allclose(mj_data.qvel, dq[0], atol=1e-8)


def test_mjcf_rejects_bad_input(model):
    with pytest.raises(MjcfError, match="one trial"):
        robot_mjcf(model, params=PlantParameters.from_model(model, 2))
    with pytest.raises(MjcfError, match="timestep"):
        robot_mjcf(model, timestep_s=0.0)
    with pytest.raises(MjcfError, match="integrator"):
        robot_mjcf(model, integrator="leapfrog")
