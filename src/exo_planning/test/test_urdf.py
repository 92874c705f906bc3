"""The generated URDF: well-formed, joint names and limits, geometry equal to the DH forward kinematics."""

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from exo_planning.kinematics import forward_kinematics
from exo_planning.robot_model import ACTUATED_JOINTS, JOINT_NAMES, load_robot_model
from exo_planning.urdf import robot_urdf, rotation_to_rpy

MODEL = load_robot_model()


def rpy_matrix(roll, pitch, yaw):
    """URDF convention, written out independently: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def origin_matrix(joint):
    origin = joint.find("origin")
    xyz = [float(v) for v in origin.get("xyz").split()]
    rpy = [float(v) for v in origin.get("rpy").split()]
    out = np.eye(4)
    out[:3, :3] = rpy_matrix(*rpy)
    out[:3, 3] = xyz
    return out


def chain_transform(root, q_by_joint, start, end):
    """Walk the URDF from link ``start`` to ``end`` applying origin * Rot(axis, q)."""
    joints = {j.find("parent").get("link"): j for j in root.findall("joint")}
    out, link = np.eye(4), start
    while link != end:
        joint = joints[link]
        step = origin_matrix(joint)
        if joint.get("type") == "revolute":
            axis = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
            assert np.allclose(axis, [0, 0, 1])
            q = q_by_joint[joint.get("name")]
            rot = np.eye(4)
            rot[:2, :2] = [[math.cos(q), -math.sin(q)], [math.sin(q), math.cos(q)]]
            step = step @ rot
        out = out @ step
        link = joint.find("child").get("link")
    return out


POSES = [[0.0, -np.pi / 2, 0.0], [0.3, -1.2, 1.4], [1.2, 0.5, 2.3], [-0.3, -2.0, 0.1]]


@pytest.mark.parametrize("user", [None, "example_tall"])
@pytest.mark.parametrize("fixed", [True, False])
def test_urdf_chain_equals_forward_kinematics(user, fixed):
    model = load_robot_model(user=user)
    root = ET.fromstring(robot_urdf(model, fixed_shoulder_rotation=fixed))
    for q3 in POSES:
        q4 = model.full_joint_angles(q3)
        named = dict(zip(JOINT_NAMES, q4, strict=True))
        urdf_t = chain_transform(root, named, "shoulder_frame0", "hand_link")
        np.testing.assert_allclose(urdf_t, forward_kinematics(q4, model.link_lengths), atol=1e-12)


def test_urdf_joints_links_and_limits():
    root = ET.fromstring(robot_urdf(MODEL))
    assert root.tag == "robot" and root.get("name") == MODEL.name
    joints = {j.get("name"): j for j in root.findall("joint")}
    assert set(JOINT_NAMES) <= set(joints)
    assert joints["shoulder_rotation"].get("type") == "fixed"
    for i, name in enumerate(ACTUATED_JOINTS):
        limit = joints[name].find("limit")
        assert joints[name].get("type") == "revolute"
        assert float(limit.get("lower")) == MODEL.position_limits_rad[i, 0]
        assert float(limit.get("upper")) == MODEL.position_limits_rad[i, 1]
        assert float(limit.get("effort")) == MODEL.torque_limits_nm[i]
        assert float(limit.get("velocity")) == MODEL.velocity_limits_rad_s[i]
    links = {link.get("name") for link in root.findall("link")}
    for joint in root.findall("joint"):  # a single tree: every parent/child is a declared link
        assert joint.find("parent").get("link") in links and joint.find("child").get("link") in links
    revolute = ET.fromstring(robot_urdf(MODEL, fixed_shoulder_rotation=False))
    rot = {j.get("name"): j for j in revolute.findall("joint")}["shoulder_rotation"]
    assert rot.get("type") == "revolute"
    assert float(rot.find("limit").get("lower")) == float(rot.find("limit").get("upper")) == pytest.approx(np.pi / 2)


def test_base_link_is_rep103_upright():
    root = ET.fromstring(robot_urdf(MODEL))
    hanging = dict(zip(JOINT_NAMES, MODEL.full_joint_angles([0.0, -np.pi / 2, 0.0]), strict=True))
    forward = dict(zip(JOINT_NAMES, MODEL.full_joint_angles([0.0, 0.0, 0.0]), strict=True))
    reach = sum(MODEL.link_lengths)
    np.testing.assert_allclose(
        chain_transform(root, hanging, "base_link", "hand_link")[:3, 3], [0, 0, -reach], atol=1e-12
    )
    np.testing.assert_allclose(
        chain_transform(root, forward, "base_link", "hand_link")[:3, 3], [reach, 0, 0], atol=1e-12
    )


def test_inertials_are_exoskeleton_plus_human_segments():
    root = ET.fromstring(robot_urdf(MODEL))
    links = {link.get("name"): link for link in root.findall("link")}
    upper = links["upper_arm_link"].find("inertial")
    mass = MODEL.exo_upper_arm.mass_kg + MODEL.human_upper_arm.mass_kg
    assert float(upper.find("mass").get("value")) == pytest.approx(mass)
    com = (
        MODEL.exo_upper_arm.mass_kg * MODEL.exo_upper_arm.com_m
        + MODEL.human_upper_arm.mass_kg * MODEL.human_upper_arm.com_m
    ) / mass
    assert float(upper.find("origin").get("xyz").split()[0]) == pytest.approx(com)
    # transverse inertia: rods (m L^2 / 12) moved to the common COM (parallel axes)
    iyy = sum(
        s.mass_kg * (s.length_m**2 / 12 + (s.com_m - com) ** 2) for s in (MODEL.exo_upper_arm, MODEL.human_upper_arm)
    )
    assert float(upper.find("inertia").get("iyy")) == pytest.approx(iyy)
    exo_only = ET.fromstring(robot_urdf(MODEL, include_human=False))
    fore = {link.get("name"): link for link in exo_only.findall("link")}["forearm_link"]
    assert float(fore.find("inertial/mass").get("value")) == pytest.approx(MODEL.exo_forearm.mass_kg)


def test_rotation_to_rpy_round_trip_including_gimbal_lock():
    rng = np.random.default_rng(0)
    angles = [tuple(rng.uniform(-3, 3, 3)) for _ in range(50)] + [(0.3, np.pi / 2, -0.4), (-1.0, -np.pi / 2, 0.7)]
    for rpy in angles:
        r = rpy_matrix(*rpy)
        np.testing.assert_allclose(rpy_matrix(*rotation_to_rpy(r)), r, atol=1e-12)
