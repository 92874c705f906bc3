"""MJCF (MuJoCo XML) of the simulated exoskeleton arm: the independent dynamics oracle.

``robot_mjcf(model, payload_kg)`` writes the same rigid bodies as ``exo_sim.dynamics``
(exoskeleton bars and human segments of Table IV, a point payload at the grasp point) so
that MuJoCo's own composite rigid-body and recursive Newton-Euler algorithms can check the
closed-form M(q), C(q, dq) dq and g(q) (test_mujoco_crosscheck.py). ROS-free; the string is
plain XML and needs no mujoco import to build.

Construction (classic DH, Table I). MuJoCo composes several joints of one body in order in
the body's frame, R = R_body R(a1, q1) R(a2, q2). Rows 1 and 2 of Table I have a = d = 0
and joint 2 is fixed, so T_{0,2}(q1) = Rz(q1) C with the constant C = Rx(alpha1)
Rz(theta2) Rx(alpha2), and Rz(q1) C Rz(q3) = C R(C^T z, q1) Rz(q3): the upper-arm body has
orientation C and carries two hinges, shoulder_abduction about C^T z and shoulder_flexion
about its own z, both at the shoulder. Its x axis is the upper arm (x3 of Table I). The
forearm body sits at (L_u, 0, 0) with the elbow hinge about z; its x axis is x4. Each
segment is a welded child body at (com, 0, 0) with diagonal inertia (m r^2, m L^2/12,
m L^2/12); the payload is a welded point mass at (L_f, 0, 0), where the site
``grasp_point`` marks the hand. No geoms, contacts
disabled, no joint limits, damping, friction loss or springs; armature only when given
(it must match the plant's). Units: m, kg, kg m^2, rad, s.
"""

from __future__ import annotations

import numpy as np

from exo_planning.robot_model import ACTUATED_JOINTS, RobotModel
from exo_sim.dynamics import SEGMENT_LINK, SEGMENT_NAMES, PlantParameters, check_model_structure


class MjcfError(ValueError):
    """The MJCF cannot be produced for these parameters; the message says why."""


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    t = np.trace(r)
    if t > 0.0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q / np.linalg.norm(q)


def _num(values) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(values))


def robot_mjcf(
    model: RobotModel,
    payload_kg: float = 0.0,
    *,
    params: PlantParameters | None = None,
    armature_kg_m2=(0.0, 0.0, 0.0),
    timestep_s: float = 0.001,
    integrator: str = "RK4",
) -> str:
    """MJCF string of the arm of ``model`` with a point payload (kg) at the grasp point.

    ``params`` (a PlantParameters of batch size 1) replaces the model's nominal segments,
    lengths, payload and armature, so a perturbed simulator trial can be checked too;
    otherwise the Table IV values of ``model`` are used with ``payload_kg`` and
    ``armature_kg_m2`` (per joint, kg m^2). Joint names are ACTUATED_JOINTS, in that order
    in qpos; gravity is model.gravity_m_s2.
    """
    check_model_structure(model)
    if params is None:
        params = PlantParameters.from_model(model, 1, payload_kg=payload_kg, armature_kg_m2=armature_kg_m2)
    elif params.batch_size != 1:
        raise MjcfError(f"params must describe one trial, got a batch of {params.batch_size}")
    if not (np.isfinite(timestep_s) and timestep_s > 0.0):
        raise MjcfError(f"timestep_s must be positive, got {timestep_s!r}")
    if integrator not in ("RK4", "Euler", "implicit", "implicitfast"):
        raise MjcfError(f"unknown MuJoCo integrator {integrator!r}")
    lu = float(params.upper_arm_length_m[0])
    lf = float(params.forearm_length_m[0])
    radius = float(params.axial_radius_m[0])
    armature = params.armature_kg_m2[0]
    alpha = model.dh_alpha_rad
    upper_rot = _rx(alpha[0]) @ _rz(model.shoulder_rotation_rad) @ _rx(alpha[1])
    abduction_axis = upper_rot.T @ np.array([0.0, 0.0, 1.0])

    def segments(link: int, indent: str) -> list:
        lines = []
        for i, name in enumerate(SEGMENT_NAMES):
            if SEGMENT_LINK[i] != link:
                continue
            m = float(params.segment_mass_kg[0, i])
            if m <= 0.0:
                continue
            c = float(params.segment_com_m[0, i])
            length = float(params.segment_length_m[0, i])
            transverse = m * length * length / 12.0
            inertia = [m * radius * radius, transverse, transverse]
            lines += [
                f'{indent}<body name="{name}" pos="{_num([c, 0.0, 0.0])}">',
                f'{indent}  <inertial pos="0 0 0" mass="{m!r}" diaginertia="{_num(inertia)}"/>',
                f"{indent}</body>",
            ]
        return lines

    def joint(name: str, axis, arm: float) -> str:
        return (
            f'<joint name="{name}" type="hinge" pos="0 0 0" axis="{_num(axis)}" limited="false" '
            f'damping="0" armature="{float(arm)!r}" frictionloss="0" stiffness="0"/>'
        )

    mp = float(params.payload_kg[0])
    payload = []
    if mp > 0.0:
        payload = [
            f'          <body name="payload" pos="{_num([lf, 0.0, 0.0])}">',
            f'            <inertial pos="0 0 0" mass="{mp!r}" diaginertia="0 0 0"/>',
            "          </body>",
        ]
    lines = [
        f'<mujoco model="{model.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option gravity="{_num(params.gravity_m_s2)}" timestep="{float(timestep_s)!r}" integrator="{integrator}">',
        '    <flag contact="disable"/>',
        "  </option>",
        "  <worldbody>",
        f'    <body name="upper_arm" pos="0 0 0" quat="{_num(_quat(upper_rot))}">',
        f"      {joint(ACTUATED_JOINTS[0], abduction_axis, armature[0])}",
        f"      {joint(ACTUATED_JOINTS[1], [0.0, 0.0, 1.0], armature[1])}",
        *segments(3, "      "),
        f'      <body name="forearm" pos="{_num([lu, 0.0, 0.0])}">',
        f"        {joint(ACTUATED_JOINTS[2], [0.0, 0.0, 1.0], armature[2])}",
        f'        <site name="grasp_point" pos="{_num([lf, 0.0, 0.0])}"/>',
        *segments(4, "        "),
        *[line[2:] for line in payload],
        "      </body>",
        "    </body>",
        "  </worldbody>",
        "</mujoco>",
    ]
    return "\n".join(lines) + "\n"
