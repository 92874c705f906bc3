"""Unit conversions between the wire's integers and SI joint quantities (ROS-free).

The link carries integers only (doc/protocol.md section 3): encoder counts, counts/s and
driver counts. This module converts them, per actuated joint (ACTUATED_JOINTS order:
shoulder_abduction, shoulder_flexion, elbow_flexion), using config/bridge.yaml and the
robot model's actuator gain (src/exo_planning/config/robot.yaml):

    q [rad]        = offset_rad + encoder_direction * 2 pi * counts / counts_per_rev
    dq [rad/s]     = encoder_direction * 2 pi * counts_per_s / counts_per_rev
    driver counts  = motor_direction * round(tau [N m] / torque_nm_per_count)
    u [driver unit] = tau [N m] / command_gain_nm_per_unit     (docs/design-decisions.md, "Unit of u")

One driver count on the wire is a fixed joint torque (torque_nm_per_count, 0.01 N m by
default), deliberately independent of robot.yaml's command gain: that gain is the
calibration of the paper's controller unit (docs/calibration.md) and may change without
touching the firmware, whose torque limits stay 4000/4000/2000 counts = 40/40/20 N m. The
paper gives none of these numbers; bridge.yaml says why each was chosen.

Also loads the link and device settings of bridge.yaml (load_bridge_config).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from exo_hw_bridge.protocol import PARAM_RANGE_BY_NAME
from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
_INSTALLED_SHARE = Path(__file__).resolve().parents[4] / "share" / "exo_hw_bridge" / "config"

INT16_MAX = 32767
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


class CalibrationError(ValueError):
    """A calibration or bridge configuration value is malformed, or a value cannot be converted."""


def config_path() -> Path:
    """config/bridge.yaml in the source tree, else in the installed share folder."""
    for folder in (CONFIG_DIR, _INSTALLED_SHARE):
        if (folder / "bridge.yaml").exists():
            return folder / "bridge.yaml"
    try:  # a full ROS install, found through the ament index
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("exo_hw_bridge")) / "config" / "bridge.yaml"
    except Exception as exc:  # pragma: no cover - only without any config at all
        raise CalibrationError("cannot find exo_hw_bridge/config/bridge.yaml") from exc


@dataclass(frozen=True)
class JointCalibration:
    """Encoder and driver calibration of one actuated joint."""

    name: str
    counts_per_rev: int  # encoder counts per joint revolution
    encoder_direction: int  # +1 / -1: sign of d(counts)/d(DH angle)
    motor_direction: int  # +1 / -1: sign of DH torque per positive driver count
    offset_rad: float  # DH angle at encoder count 0, rad


def _array(values: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{name}: expected 3 numbers (ACTUATED_JOINTS order), got {values!r}") from None
    if arr.shape != (3,):
        raise CalibrationError(f"{name}: expected shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name}: non-finite value in {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class Calibration:
    """Counts <-> SI conversions for the three actuated joints (ACTUATED_JOINTS order).

    Arrays are (..., 3) with the joint index last; every method refuses NaN/inf with
    CalibrationError, so NaN never becomes a driver command.
    """

    joints: tuple  # 3 x JointCalibration
    command_gain_nm_per_unit: np.ndarray  # (3,) N m per driver unit (robot.yaml actuator)
    torque_nm_per_count: float  # joint torque of one TORQUE_CMD count, N m

    def __post_init__(self) -> None:
        if len(self.joints) != 3 or tuple(j.name for j in self.joints) != ACTUATED_JOINTS:
            raise CalibrationError(f"joints must be {ACTUATED_JOINTS} in this order")
        gain = _array(self.command_gain_nm_per_unit, "command_gain_nm_per_unit")
        if np.any(gain <= 0):
            raise CalibrationError(f"command_gain_nm_per_unit must be > 0, got {gain.tolist()}")
        object.__setattr__(self, "command_gain_nm_per_unit", gain)
        if not (math.isfinite(self.torque_nm_per_count) and self.torque_nm_per_count > 0):
            raise CalibrationError(f"torque_nm_per_count must be > 0, got {self.torque_nm_per_count!r}")

    # -- per-joint constants ------------------------------------------------------------
    @property
    def rad_per_count(self) -> np.ndarray:
        """(3,) rad per encoder count, signed by encoder_direction."""
        return np.array([j.encoder_direction * 2.0 * math.pi / j.counts_per_rev for j in self.joints])

    @property
    def offset_rad(self) -> np.ndarray:
        """(3,) DH angle at encoder count 0, rad."""
        return np.array([j.offset_rad for j in self.joints])

    @property
    def nm_per_count(self) -> np.ndarray:
        """(3,) joint torque per driver count, N m, signed by motor_direction."""
        sign = np.array([j.motor_direction for j in self.joints], dtype=float)
        return sign * self.torque_nm_per_count

    # -- encoder ------------------------------------------------------------------------
    def counts_to_rad(self, counts) -> np.ndarray:
        """Encoder counts (..., 3) -> DH joint angles, rad."""
        c = self._finite(counts, "counts")
        return self.offset_rad + c * self.rad_per_count

    def rad_to_counts(self, q_rad) -> np.ndarray:
        """DH joint angles (..., 3), rad -> nearest encoder counts (int64), within int32."""
        q = self._finite(q_rad, "q_rad")
        counts = np.rint((q - self.offset_rad) / self.rad_per_count)
        if np.any(counts < INT32_MIN) or np.any(counts > INT32_MAX):
            raise CalibrationError(f"q_rad {q.tolist()} is outside the int32 encoder range")
        return counts.astype(np.int64)

    def counts_per_s_to_rad_s(self, counts_per_s) -> np.ndarray:
        """JOINT_STATE velocity, counts/s (..., 3) -> rad/s."""
        return self._finite(counts_per_s, "counts_per_s") * self.rad_per_count

    # -- driver command -----------------------------------------------------------------
    def torque_to_units(self, tau_nm) -> np.ndarray:
        """Joint torque (..., 3), N m -> driver units u (the paper's controller output)."""
        return self._finite(tau_nm, "tau_nm") / self.command_gain_nm_per_unit

    def units_to_torque(self, u) -> np.ndarray:
        """Driver units (..., 3) -> joint torque, N m."""
        return self._finite(u, "u") * self.command_gain_nm_per_unit

    def torque_to_counts(self, tau_nm) -> np.ndarray:
        """Joint torque (..., 3), N m -> TORQUE_CMD driver counts (int64, rounded).

        Saturates at the int16 wire range +-32767 (+-327 N m with the defaults; the device
        clamps further to its torque limits). NaN or inf raise CalibrationError.
        """
        counts = np.rint(self._finite(tau_nm, "tau_nm") / self.nm_per_count)
        return np.clip(counts, -INT16_MAX, INT16_MAX).astype(np.int64)

    def counts_to_torque(self, counts) -> np.ndarray:
        """Driver counts (..., 3) (e.g. JOINT_STATE.applied_counts) -> joint torque, N m."""
        return self._finite(counts, "counts") * self.nm_per_count

    @staticmethod
    def _finite(values, name: str) -> np.ndarray:
        try:
            arr = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            raise CalibrationError(f"{name}: expected numbers, got {values!r}") from None
        if arr.shape[-1:] != (3,):
            raise CalibrationError(f"{name}: expected shape (..., 3), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise CalibrationError(f"{name}: non-finite value in {arr.tolist()}")
        return arr


@dataclass(frozen=True)
class LinkSettings:
    """bridge.yaml ``link``: serial port and host-side timing."""

    port: str
    baudrate: int
    reconnect_interval_s: float
    stale_timeout_s: float


@dataclass(frozen=True)
class DeviceSettings:
    """bridge.yaml ``device``: what the host configures on the device (PARAM_SET) and expects."""

    control_period_us: int
    watchdog_timeout_ms: int
    state_decimation: int
    glove_min_switch_ms: int
    glove_off_on_estop: bool
    heartbeat_period_s: float
    torque_limit_counts: tuple  # (3,) from robot.yaml torque_limits_nm through the calibration


@dataclass(frozen=True)
class BridgeConfig:
    """All of bridge.yaml, with the robot model's gains and limits applied."""

    link: LinkSettings
    device: DeviceSettings
    calibration: Calibration


def _get(block: Mapping, key: str, where: str) -> Any:
    if not isinstance(block, Mapping) or key not in block:
        raise CalibrationError(f"{where}: missing key {key!r}")
    return block[key]


def _number(value: Any, where: str, low: float, high: float, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CalibrationError(f"{where}: expected a number, got {value!r}")
    if integer and value != int(value):
        raise CalibrationError(f"{where}: expected an integer, got {value!r}")
    if not low <= value <= high:
        raise CalibrationError(f"{where}: {value} outside [{low}, {high}]")
    return int(value) if integer else float(value)


def _device_param(block: Mapping, name: str) -> int:
    """An integer device parameter of bridge.yaml's ``device`` block, in the range PARAM_SET
    accepts (protocol.PARAM_RANGES)."""
    r = PARAM_RANGE_BY_NAME[name]
    return int(_number(_get(block, name, "device"), f"device.{name}", r.low, r.high, True))


def parse_calibration(block: Mapping, command_gain_nm_per_unit) -> Calibration:
    """Calibration from bridge.yaml's ``calibration`` block and the robot model's gains."""
    where = "calibration"
    joints_block = _get(block, "joints", where)
    joints = []
    for name in ACTUATED_JOINTS:
        jb = _get(joints_block, name, f"{where}.joints")
        jw = f"{where}.joints.{name}"
        directions = {}
        for key in ("encoder_direction", "motor_direction"):
            d = _get(jb, key, jw)
            if isinstance(d, bool) or d not in (1, -1):
                raise CalibrationError(f"{jw}.{key}: must be 1 or -1, got {d!r}")
            directions[key] = int(d)
        joints.append(
            JointCalibration(
                name=name,
                counts_per_rev=int(_number(_get(jb, "counts_per_rev", jw), f"{jw}.counts_per_rev", 1, 2**31, True)),
                offset_rad=_number(_get(jb, "offset_rad", jw), f"{jw}.offset_rad", -2 * math.pi, 2 * math.pi),
                **directions,
            )
        )
    extra = set(joints_block) - set(ACTUATED_JOINTS)
    if extra:
        raise CalibrationError(f"{where}.joints: unknown joints {sorted(extra)} (actuated: {ACTUATED_JOINTS})")
    per_count = _number(_get(block, "torque_nm_per_count", where), f"{where}.torque_nm_per_count", 1e-6, 10.0)
    return Calibration(tuple(joints), np.asarray(command_gain_nm_per_unit, dtype=float), per_count)


def parse_bridge_config(data: Mapping, robot_model=None) -> BridgeConfig:
    """BridgeConfig from parsed bridge.yaml content; robot_model defaults to robot.yaml."""
    model = robot_model if robot_model is not None else load_robot_model()
    calibration = parse_calibration(_get(data, "calibration", "bridge.yaml"), model.command_gain_nm_per_unit)
    lb = _get(data, "link", "bridge.yaml")
    port = _get(lb, "port", "link")
    if not isinstance(port, str) or not port:
        raise CalibrationError(f"link.port: expected a path, got {port!r}")
    link = LinkSettings(
        port=port,
        baudrate=int(_number(_get(lb, "baudrate", "link"), "link.baudrate", 1200, 12_000_000, True)),
        reconnect_interval_s=_number(_get(lb, "reconnect_interval_s", "link"), "link.reconnect_interval_s", 0.01, 60),
        stale_timeout_s=_number(_get(lb, "stale_timeout_s", "link"), "link.stale_timeout_s", 0.001, 10),
    )
    db = _get(data, "device", "bridge.yaml")
    glove_off = _get(db, "glove_off_on_estop", "device")
    if not isinstance(glove_off, bool):
        raise CalibrationError(f"device.glove_off_on_estop: expected true/false, got {glove_off!r}")
    limits = calibration.torque_to_counts(model.torque_limits_nm)
    device = DeviceSettings(
        control_period_us=int(
            _number(_get(db, "control_period_us", "device"), "device.control_period_us", 100, 10**6, True)
        ),
        watchdog_timeout_ms=_device_param(db, "watchdog_timeout_ms"),
        state_decimation=_device_param(db, "state_decimation"),
        glove_min_switch_ms=_device_param(db, "glove_min_switch_ms"),
        glove_off_on_estop=glove_off,
        heartbeat_period_s=_number(_get(db, "heartbeat_period_s", "device"), "device.heartbeat_period_s", 0.001, 1.0),
        torque_limit_counts=tuple(int(abs(v)) for v in limits),
    )
    if device.heartbeat_period_s * 1000 >= device.watchdog_timeout_ms:
        raise CalibrationError(
            f"device.heartbeat_period_s ({device.heartbeat_period_s} s) must be shorter than "
            f"watchdog_timeout_ms ({device.watchdog_timeout_ms} ms), or an idle link trips the watchdog"
        )
    return BridgeConfig(link=link, device=device, calibration=calibration)


def load_bridge_config(path: str | Path | None = None, robot_model=None) -> BridgeConfig:
    """Read bridge.yaml (default: the package's config/bridge.yaml)."""
    path = Path(path) if path is not None else config_path()
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationError(f"cannot read {path}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{path}: not valid YAML: {exc}") from exc
    return parse_bridge_config(data, robot_model)


def load_calibration(path: str | Path | None = None, robot_model=None) -> Calibration:
    """The Calibration of bridge.yaml (default: the package's config/bridge.yaml)."""
    return load_bridge_config(path, robot_model).calibration
