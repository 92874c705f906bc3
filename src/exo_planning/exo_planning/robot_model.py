"""The robot description shared by planning, control and simulation (ROS-free).

One YAML file (``config/robot.yaml``) describes the exoskeleton of Teng, Gull and Bai
(2020): the DH rows of Table I, the link lengths and masses of Table IV, the
centre-of-mass fractions, joint, velocity and torque limits, the base frame's gravity
vector and the actuator's command gain. A user profile (``config/users/<name>.yaml``)
overrides the ``human`` block (upper-arm and forearm length and mass), so a different
user is one small file.

Units: lengths m, masses kg, angles rad, velocities rad/s, torques N m.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
_INSTALLED_SHARE = Path(__file__).resolve().parents[4] / "share" / "exo_planning" / "config"

JOINT_NAMES = ("shoulder_abduction", "shoulder_rotation", "shoulder_flexion", "elbow_flexion")
ACTUATED_JOINTS = ("shoulder_abduction", "shoulder_flexion", "elbow_flexion")
#: Index of each actuated joint in the four DH joints.
ACTUATED_INDEX = (0, 2, 3)


class RobotModelError(ValueError):
    """A robot description or user profile is malformed; the message says where."""


class JointOrderError(ValueError):
    """Joint names given with values do not name the joints asked for; the message says how."""


def joint_order(names, joints=ACTUATED_JOINTS, *, exact: bool = False) -> list[int]:
    """Index into ``names`` of each of ``joints``, in the order of ``joints``.

    ``[values[i] for i in joint_order(names)]`` reorders values given per name (a JointState,
    a JointCommand, a trajectory) to ``joints``. exact: ``names`` must be ``joints`` in some
    order, each once (a command or trajectory for the arm); otherwise ``names`` may name
    other joints too (a state read from a larger robot). JointOrderError names what is wrong.
    """
    names = list(names)
    joints = list(joints)
    if names == joints:
        return list(range(len(joints)))
    if exact:
        if sorted(names) != sorted(joints):
            raise JointOrderError(f"joint names {names} are not {joints}")
    else:
        missing = [j for j in joints if j not in names]
        if missing:
            raise JointOrderError(f"joint names {names} lack {missing}")
    return [names.index(j) for j in joints]


class JointCountError(JointOrderError):
    """The joint names are right, but there is not one value per name."""


def values_in_joint_order(names, values, joints=ACTUATED_JOINTS, quantity: str = "values") -> np.ndarray:
    """Values given one per name (a JointCommand's efforts, a request's positions) as a float
    array in the order of ``joints``; ``names`` must be ``joints`` in some order, each once.

    JointOrderError for wrong names, JointCountError for a count that is not one per name; the
    message counts the ``quantity``. Finiteness is the caller's rule.
    """
    order = joint_order(names, joints, exact=True)
    if len(values) != len(order):
        raise JointCountError(f"{len(values)} {quantity} for {len(order)} joints")
    return np.array([values[i] for i in order], dtype=float)


def config_dir() -> Path:
    """The folder holding robot.yaml, users/ and tasks/ (source tree or install share)."""
    if (CONFIG_DIR / "robot.yaml").exists():
        return CONFIG_DIR
    if (_INSTALLED_SHARE / "robot.yaml").exists():
        return _INSTALLED_SHARE
    try:  # a full ROS install, package found through the ament index
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("exo_planning")) / "config"
    except Exception as exc:  # pragma: no cover - only without any config at all
        raise RobotModelError("cannot find exo_planning/config/robot.yaml") from exc


@dataclass(frozen=True)
class Segment:
    """One rigid segment carried by a joint: length (m), mass (kg), COM fraction."""

    name: str
    length_m: float
    mass_kg: float
    com_fraction: float

    @property
    def com_m(self) -> float:
        """Distance of the centre of mass from the proximal joint, m."""
        return self.length_m * self.com_fraction


@dataclass(frozen=True)
class RobotModel:
    """Parsed robot description. Arrays over actuated joints follow ACTUATED_JOINTS."""

    name: str
    dh_alpha_rad: np.ndarray  # (4,)
    dh_d_m: np.ndarray  # (4,)
    dh_a_source: tuple  # (4,) "upper_arm", "forearm" or a float (m)
    shoulder_rotation_rad: float
    gravity_m_s2: np.ndarray  # (3,) in frame 0
    exo_upper_arm: Segment
    exo_forearm: Segment
    human_upper_arm: Segment
    human_forearm: Segment
    axial_radius_of_gyration_m: float
    payload_mass_range_kg: tuple
    position_limits_rad: np.ndarray  # (3, 2) lower, upper
    velocity_limits_rad_s: np.ndarray  # (3,)
    torque_limits_nm: np.ndarray  # (3,)
    soft_margin_rad: float
    command_gain_nm_per_unit: np.ndarray  # (3,)
    reference_velocity_limits_rad_s: np.ndarray  # (3,) trajectory admission
    reference_acceleration_limits_rad_s2: np.ndarray  # (3,) trajectory admission
    reference_jump_rad: float  # trajectory admission: largest step at a segment's start
    anatomical_offset_rad: np.ndarray  # (3,) anatomical angle = DH angle + offset
    user: str = "default"

    @property
    def link_lengths(self) -> tuple:
        """(L_u, L_f) in m: upper arm (shoulder to elbow) and forearm (elbow to grasp)."""
        return (self.human_upper_arm.length_m, self.human_forearm.length_m)

    def dh_a_m(self) -> np.ndarray:
        """The DH a_i column in m, with L_u and L_f substituted."""
        lengths = {"upper_arm": self.link_lengths[0], "forearm": self.link_lengths[1]}
        return np.array([lengths[a] if isinstance(a, str) else float(a) for a in self.dh_a_source])

    def full_joint_angles(self, actuated_q) -> np.ndarray:
        """Insert the fixed joint 2 into actuated angles (..., 3) -> (..., 4), rad."""
        actuated_q = np.asarray(actuated_q, dtype=float)
        fixed = np.full(actuated_q.shape[:-1] + (1,), self.shoulder_rotation_rad)
        return np.concatenate([actuated_q[..., :1], fixed, actuated_q[..., 1:]], axis=-1)

    def segments(self, which: str) -> list:
        """Segments carried by the arm for gravity: 'exoskeleton', 'human' or 'all'.

        Returns (segment, link) pairs with link 'upper_arm' or 'forearm'.
        """
        exo = [(self.exo_upper_arm, "upper_arm"), (self.exo_forearm, "forearm")]
        human = [(self.human_upper_arm, "upper_arm"), (self.human_forearm, "forearm")]
        if which == "exoskeleton":
            return exo
        if which == "human":
            return human
        if which == "all":
            return exo + human
        raise RobotModelError(f"unknown segment set {which!r}")

    def with_human(self, **changes) -> RobotModel:
        """A copy with human segment fields replaced (for perturbed simulator plants).

        Keys: upper_arm_length_m, upper_arm_mass_kg, forearm_length_m, forearm_mass_kg.
        """
        from dataclasses import replace

        ua, fa = self.human_upper_arm, self.human_forearm
        ua = replace(
            ua,
            length_m=changes.get("upper_arm_length_m", ua.length_m),
            mass_kg=changes.get("upper_arm_mass_kg", ua.mass_kg),
        )
        fa = replace(
            fa,
            length_m=changes.get("forearm_length_m", fa.length_m),
            mass_kg=changes.get("forearm_mass_kg", fa.mass_kg),
        )
        return replace(self, human_upper_arm=ua, human_forearm=fa)


def _finite(value: Any, where: str, positive: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise RobotModelError(f"{where}: expected a number, got {value!r}") from None
    if not math.isfinite(number) or (positive and number <= 0.0):
        raise RobotModelError(f"{where}: expected a {'positive ' if positive else ''}finite number, got {value!r}")
    return number


def _positive(value: Any, where: str) -> float:
    return _finite(value, where, positive=True)


def _segment(block: Mapping, name: str, where: str) -> Segment:
    if not isinstance(block, Mapping):
        raise RobotModelError(f"{where}: expected a mapping with length_m, mass_kg, com_fraction")
    frac = float(block.get("com_fraction", 0.5))
    if not 0.0 <= frac <= 1.0:
        raise RobotModelError(f"{where}.com_fraction: must lie in [0, 1], got {frac}")
    return Segment(
        name=name,
        length_m=_positive(block.get("length_m"), f"{where}.length_m"),
        mass_kg=_positive(block.get("mass_kg"), f"{where}.mass_kg"),
        com_fraction=frac,
    )


def _per_joint(block: Mapping, where: str) -> list:
    if not isinstance(block, Mapping):
        raise RobotModelError(f"{where}: expected a mapping keyed by joint name")
    missing = [j for j in ACTUATED_JOINTS if j not in block]
    if missing:
        raise RobotModelError(f"{where}: missing joints {missing}")
    return [block[j] for j in ACTUATED_JOINTS]


def _merge(base: dict, override: Mapping) -> dict:
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_robot_model(data: Mapping, user_profile: Mapping | None = None, user: str = "default") -> RobotModel:
    """Build a RobotModel from parsed YAML, optionally overriding the human block."""
    if user_profile:
        unknown = set(user_profile) - {"human", "name", "description"}
        if unknown:
            raise RobotModelError(f"user profile {user!r}: unknown keys {sorted(unknown)}")
        data = _merge(dict(data), {"human": user_profile.get("human", {})})
    try:
        if tuple(data["joint_names"]) != JOINT_NAMES:
            raise RobotModelError(f"joint_names must be {list(JOINT_NAMES)}")
        dh = data["dh"]
        if len(dh) != 4:
            raise RobotModelError("dh: expected 4 rows (Table I)")
        limits = data["limits"]
        pos = np.array([[float(v) for v in lim] for lim in _per_joint(limits["position_rad"], "limits.position_rad")])
        if pos.shape != (3, 2) or np.any(pos[:, 0] >= pos[:, 1]):
            raise RobotModelError("limits.position_rad: each joint needs [lower, upper] with lower < upper")
        model = RobotModel(
            name=str(data.get("name", "exoskeleton")),
            dh_alpha_rad=np.array([float(r["alpha_rad"]) for r in dh]),
            dh_d_m=np.array([float(r["d_m"]) for r in dh]),
            dh_a_source=tuple(r["a"] if isinstance(r["a"], str) else float(r["a"]) for r in dh),
            shoulder_rotation_rad=float(data["fixed_joints"]["shoulder_rotation"]),
            gravity_m_s2=np.array([float(g) for g in data["gravity_m_s2"]]),
            exo_upper_arm=_segment(data["exoskeleton"]["upper_arm"], "exo_upper_arm", "exoskeleton.upper_arm"),
            exo_forearm=_segment(data["exoskeleton"]["forearm"], "exo_forearm", "exoskeleton.forearm"),
            human_upper_arm=_segment(data["human"]["upper_arm"], "human_upper_arm", "human.upper_arm"),
            human_forearm=_segment(data["human"]["forearm"], "human_forearm", "human.forearm"),
            axial_radius_of_gyration_m=_positive(
                data["inertia"]["axial_radius_of_gyration_m"], "inertia.axial_radius_of_gyration_m"
            ),
            payload_mass_range_kg=tuple(float(m) for m in data["payload"]["mass_range_kg"]),
            position_limits_rad=pos,
            velocity_limits_rad_s=np.array(
                [
                    _positive(v, "limits.velocity_rad_s")
                    for v in _per_joint(limits["velocity_rad_s"], "limits.velocity_rad_s")
                ]
            ),
            torque_limits_nm=np.array(
                [_positive(v, "limits.torque_nm") for v in _per_joint(limits["torque_nm"], "limits.torque_nm")]
            ),
            soft_margin_rad=float(limits["soft_margin_rad"]),
            command_gain_nm_per_unit=np.array(
                [
                    _positive(v, "actuator.command_gain_nm_per_unit")
                    for v in _per_joint(
                        data["actuator"]["command_gain_nm_per_unit"], "actuator.command_gain_nm_per_unit"
                    )
                ]
            ),
            reference_velocity_limits_rad_s=np.array(
                [
                    _positive(v, "limits.reference_velocity_rad_s")
                    for v in _per_joint(limits["reference_velocity_rad_s"], "limits.reference_velocity_rad_s")
                ]
            ),
            reference_acceleration_limits_rad_s2=np.array(
                [
                    _positive(v, "limits.reference_acceleration_rad_s2")
                    for v in _per_joint(limits["reference_acceleration_rad_s2"], "limits.reference_acceleration_rad_s2")
                ]
            ),
            reference_jump_rad=_positive(limits["reference_jump_rad"], "limits.reference_jump_rad"),
            anatomical_offset_rad=np.array(
                [
                    _finite(v, "anatomical_offset_rad")
                    for v in _per_joint(data["anatomical_offset_rad"], "anatomical_offset_rad")
                ]
            ),
            user=user,
        )
    except KeyError as exc:
        raise RobotModelError(f"robot description: missing key {exc.args[0]!r}") from None
    for a in model.dh_a_source:
        if isinstance(a, str) and a not in ("upper_arm", "forearm"):
            raise RobotModelError(f"dh.a: unknown link name {a!r} (use upper_arm, forearm or metres)")
    return model


def load_robot_model(path: str | Path | None = None, user: str | Path | None = None) -> RobotModel:
    """Load robot.yaml (default: the package's) and an optional user profile.

    ``user`` is a profile name in config/users/ or a path to a profile YAML file.
    """
    path = Path(path) if path else config_dir() / "robot.yaml"
    with open(path, encoding="utf-8") as stream:
        data = yaml.safe_load(stream)
    profile = None
    name = "default"
    if user:
        user_path = Path(user)
        if not user_path.suffix:
            user_path = config_dir() / "users" / f"{user}.yaml"
        if not user_path.exists():
            raise RobotModelError(f"user profile {str(user)!r} not found at {user_path}")
        with open(user_path, encoding="utf-8") as stream:
            profile = yaml.safe_load(stream) or {}
        name = str(profile.get("name", user_path.stem))
    return parse_robot_model(data, profile, user=name)
