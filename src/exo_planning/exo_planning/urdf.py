"""A URDF of the exoskeleton arm generated from the robot model (for RViz / Foxglove). ROS-free.

The URDF is derived from the same robot.yaml (and user profile) that planning, control and
simulation read, so the displayed arm is the modelled arm: Table I's DH rows (classic
convention) with L_u and L_f of the loaded user, the joint limits, and inertials from the
Table IV masses and the configured centres of mass.

Frames. Each URDF link frame is the DH frame i-1 turned by theta_i about z_{i-1}: joint i
turns about its own z axis, and the constant rest of DH row i-1, Tz(d) Tx(a) Rx(alpha),
is the origin of joint i. ``base_link`` follows REP-103 (x forward, y left, z up) with its
origin at the shoulder; the fixed joint ``shoulder_mount`` puts the DH frame 0
(``shoulder_frame0``: x0 lateral right, y0 up, z0 backward) under it, so the arm stands
upright in a viewer whose fixed frame is base_link. ``hand_link`` is the grasp point
(the paper's frame 5). Lengths m, masses kg, inertias kg m^2, angles rad.
"""

from __future__ import annotations

import math
from xml.sax.saxutils import quoteattr

import numpy as np

from .robot_model import ACTUATED_JOINTS, JOINT_NAMES, RobotModel, RobotModelError, load_robot_model

LINK_NAMES = (
    "base_link",
    "shoulder_frame0",
    "shoulder_abduction_link",
    "shoulder_rotation_link",
    "upper_arm_link",
    "forearm_link",
    "hand_link",
)
#: Rotation of DH frame 0 in base_link (REP-103): x0 = -y (right), y0 = +z (up), z0 = -x (back).
FRAME0_IN_BASE = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_to_rpy(rotation) -> tuple:
    """URDF roll, pitch, yaw (rad) of a rotation matrix, R = Rz(yaw) Ry(pitch) Rx(roll).

    At pitch = +-pi/2 (gimbal lock) yaw is set to 0 and roll carries the whole rotation.
    """
    r = np.asarray(rotation, dtype=float)
    cos_pitch = math.hypot(r[0, 0], r[1, 0])
    pitch = math.atan2(-r[2, 0], cos_pitch)
    if cos_pitch > 1e-12:
        return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])
    if r[2, 0] < 0.0:  # pitch = +pi/2: R01 = sin(roll - yaw), R02 = cos(roll - yaw)
        return math.atan2(r[0, 1], r[0, 2]), math.pi / 2, 0.0
    return math.atan2(-r[0, 1], -r[0, 2]), -math.pi / 2, 0.0  # pitch = -pi/2


def _num(value: float) -> str:
    text = f"{float(value):.17g}"
    return "0" if text in ("-0", "0") else text


def _origin(xyz, rotation) -> str:
    rpy = rotation_to_rpy(rotation)
    return f'<origin xyz="{" ".join(_num(v) for v in xyz)}" rpy="{" ".join(_num(v) for v in rpy)}"/>'


def _combined_inertial(segments, radius_of_gyration: float) -> tuple:
    """Mass (kg), COM x (m) and principal inertia (Ixx, Iyy, Izz) about the COM (kg m^2) of
    segments lying along the link's x axis from its proximal joint.

    Each segment is a slender rod: m L^2 / 12 about its transverse axes (y, z) and m k^2
    about its axis (x, k = axial radius of gyration), shifted to the common COM with the
    parallel-axis theorem (the same inertia convention as robot.yaml's ``inertia`` block).
    """
    mass = sum(s.mass_kg for s in segments)
    com = sum(s.mass_kg * s.com_m for s in segments) / mass
    axial = sum(s.mass_kg * radius_of_gyration**2 for s in segments)
    transverse = sum(s.mass_kg * s.length_m**2 / 12.0 + s.mass_kg * (s.com_m - com) ** 2 for s in segments)
    return mass, com, (axial, transverse, transverse)


def _inertial_xml(mass, com, inertia) -> str:
    ixx, iyy, izz = inertia
    return (
        "    <inertial>\n"
        f'      <origin xyz="{_num(com)} 0 0" rpy="0 0 0"/>\n'
        f'      <mass value="{_num(mass)}"/>\n'
        f'      <inertia ixx="{_num(ixx)}" ixy="0" ixz="0" iyy="{_num(iyy)}" iyz="0" izz="{_num(izz)}"/>\n'
        "    </inertial>\n"
    )


def _bar_visual(length: float, radius: float, material: str) -> str:
    return (
        "    <visual>\n"
        f'      <origin xyz="{_num(length / 2)} 0 0" rpy="0 {_num(math.pi / 2)} 0"/>\n'
        f'      <geometry><cylinder radius="{_num(radius)}" length="{_num(length)}"/></geometry>\n'
        f'      <material name="{material}"/>\n'
        "    </visual>\n"
    )


def robot_urdf(model: RobotModel, include_human: bool = True, fixed_shoulder_rotation: bool = True) -> str:
    """URDF text of the arm described by ``model``.

    include_human: link inertials are exoskeleton + the user's arm segments (what the motors
    carry; the payload is never included), else the exoskeleton alone.
    fixed_shoulder_rotation: joint 2 (``shoulder_rotation``) is a fixed joint whose origin
    contains its 90 deg (a viewer then needs only the three actuated joints in
    /joint_states); False makes it revolute with lower = upper = 90 deg (the JointState
    must then carry it).
    Joint names are exactly JOINT_NAMES; the hand is attached by the fixed joint ``hand_joint``.
    """
    alpha = model.dh_alpha_rad
    d = model.dh_d_m
    a = model.dh_a_m()
    upper, fore = model.link_lengths

    def row_constant(i: int):
        """Tz(d_i) Tx(a_i) Rx(alpha_i) of DH row i: translation and rotation."""
        return (a[i], 0.0, d[i]), _rot_x(alpha[i])

    parts = [f'<?xml version="1.0"?>\n<robot name={quoteattr(model.name)}>\n']
    parts.append(
        '  <material name="exo_frame"><color rgba="0.55 0.58 0.62 1"/></material>\n'
        '  <material name="human_arm"><color rgba="0.93 0.76 0.62 1"/></material>\n'
        '  <material name="hand"><color rgba="0.2 0.45 0.8 1"/></material>\n'
    )
    parts.append(
        '  <link name="base_link">\n'
        "    <visual>\n"
        '      <geometry><sphere radius="0.045"/></geometry>\n'
        '      <material name="exo_frame"/>\n'
        "    </visual>\n"
        "  </link>\n"
        '  <link name="shoulder_frame0"/>\n'
        '  <joint name="shoulder_mount" type="fixed">\n'
        '    <parent link="base_link"/>\n'
        '    <child link="shoulder_frame0"/>\n'
        f"    {_origin((0.0, 0.0, 0.0), FRAME0_IN_BASE)}\n"
        "  </joint>\n"
    )
    segs_upper = [model.exo_upper_arm] + ([model.human_upper_arm] if include_human else [])
    segs_fore = [model.exo_forearm] + ([model.human_forearm] if include_human else [])
    k = model.axial_radius_of_gyration_m
    links = {
        "shoulder_abduction_link": "",
        "shoulder_rotation_link": "",
        "upper_arm_link": _inertial_xml(*_combined_inertial(segs_upper, k)) + _bar_visual(upper, 0.03, "exo_frame"),
        "forearm_link": _inertial_xml(*_combined_inertial(segs_fore, k)) + _bar_visual(fore, 0.025, "human_arm"),
    }
    for name, body in links.items():
        parts.append(f'  <link name="{name}">\n{body}  </link>\n' if body else f'  <link name="{name}"/>\n')
    parts.append(
        '  <link name="hand_link">\n'
        "    <visual>\n"
        '      <geometry><sphere radius="0.04"/></geometry>\n'
        '      <material name="hand"/>\n'
        "    </visual>\n"
        "  </link>\n"
    )
    chain = ("shoulder_frame0", "shoulder_abduction_link", "shoulder_rotation_link", "upper_arm_link", "forearm_link")
    for i, joint in enumerate(JOINT_NAMES):
        xyz, rot = ((0.0, 0.0, 0.0), np.eye(3)) if i == 0 else row_constant(i - 1)
        body = f'    <parent link="{chain[i]}"/>\n    <child link="{chain[i + 1]}"/>\n'
        if joint == "shoulder_rotation" and fixed_shoulder_rotation:
            rot = rot @ _rot_z(model.shoulder_rotation_rad)
            parts.append(f'  <joint name="{joint}" type="fixed">\n{body}    {_origin(xyz, rot)}\n  </joint>\n')
            continue
        if joint == "shoulder_rotation":
            lower = upper_lim = model.shoulder_rotation_rad
            effort = velocity = 0.0
        else:
            j = ACTUATED_JOINTS.index(joint)
            lower, upper_lim = model.position_limits_rad[j]
            effort, velocity = model.torque_limits_nm[j], model.velocity_limits_rad_s[j]
        parts.append(
            f'  <joint name="{joint}" type="revolute">\n{body}    {_origin(xyz, rot)}\n'
            '    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{_num(lower)}" upper="{_num(upper_lim)}" effort="{_num(effort)}" '
            f'velocity="{_num(velocity)}"/>\n'
            "  </joint>\n"
        )
    xyz, rot = row_constant(3)
    parts.append(
        '  <joint name="hand_joint" type="fixed">\n'
        '    <parent link="forearm_link"/>\n'
        '    <child link="hand_link"/>\n'
        f"    {_origin(xyz, rot)}\n"
        "  </joint>\n"
    )
    parts.append("</robot>\n")
    return "".join(parts)


def main(argv=None) -> int:
    """Console script ``robot_urdf``: print (or write with --out) the URDF of the user's arm.

    argv: the arguments without the program name (default sys.argv[1:]). Exit status 0,
    or 2 with the reason on stderr for an unknown/malformed user profile or unwritable file.
    """
    import argparse
    import sys
    from pathlib import Path

    parser = argparse.ArgumentParser(
        prog="robot_urdf", description="URDF of the exoskeleton arm from robot.yaml and a user profile."
    )
    parser.add_argument("--user", default=None, help="user profile name (config/users) or path; default: default")
    parser.add_argument("--out", default=None, help="write the URDF to this file instead of standard output")
    parser.add_argument("--exo-only", action="store_true", help="inertials of the exoskeleton alone (no human arm)")
    parser.add_argument(
        "--revolute-shoulder-rotation", action="store_true", help="joint 2 as a revolute joint locked at 90 deg"
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    try:
        model = load_robot_model(user=args.user)
    except (RobotModelError, OSError) as exc:
        print(f"robot_urdf: {exc}", file=sys.stderr)
        return 2
    text = robot_urdf(
        model, include_human=not args.exo_only, fixed_shoulder_rotation=not args.revolute_shoulder_rotation
    )
    if args.out is None:
        sys.stdout.write(text)
        return 0
    try:
        Path(args.out).expanduser().write_text(text, encoding="utf-8")
    except OSError as exc:
        print(f"robot_urdf: cannot write {args.out}: {exc}", file=sys.stderr)
        return 2
    print(
        f"robot_urdf: wrote {args.out} (user {model.user!r}, L_u = {model.link_lengths[0]} m, "
        f"L_f = {model.link_lengths[1]} m)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
