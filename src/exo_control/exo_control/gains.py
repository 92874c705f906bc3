"""Controller gains: Table II defaults, the sampling time, a validated loader. ROS-free.

Units: k1 in driver units/rad, k2 in driver units s/rad, rho in driver units, lam (lambda of
eq. 19) in 1/(rad/s), sampling_time_s in s (see exo_control.laws for the unit of u).

Table II (Teng, Gull, Bai 2020), per actuated joint (paper joints 1, 3, 4): the PD rows
(kp, kd) and the FSMC rows (k1, k2) carry the same numbers, as eq. (13) u_eq = k1 e + k2 de
says they should (k1 = kp, k2 = kd).

T_s is not given by the paper; DEFAULT_SAMPLING_TIME_S = 0.002 s (500 Hz) is this project's
choice, kept in config/gains.yaml with its reason (an Arduino Due loop with encoder reads,
FK/IK and trajectory sampling fits in 2 ms; the discrete derivative term stays far from its
stability bound, kd_torque * T_s / J_eff ~ 0.12 at the elbow against a bound of 2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .names import GAIN_PARAMETERS

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
_INSTALLED_SHARE = Path(__file__).resolve().parents[4] / "share" / "exo_control" / "config"

#: Actuated joints of the exoskeleton, in the order every (3,) array uses.
EXO_JOINTS = ("shoulder_abduction", "shoulder_flexion", "elbow_flexion")
#: Documented default sampling time (s): 500 Hz, not given in the paper.
DEFAULT_SAMPLING_TIME_S = 0.002
#: Table II, FSMC rows (the PD rows are k1, k2 with rho = 0).
TABLE_II = {
    "shoulder_abduction": {"k1": 11.0, "k2": 0.44, "rho": 0.8, "lam": 2.0},
    "shoulder_flexion": {"k1": 18.0, "k2": 1.08, "rho": 0.8, "lam": 2.0},
    "elbow_flexion": {"k1": 11.0, "k2": 0.22, "rho": 0.3, "lam": 2.0},
}
#: The gains' names as the control laws' arguments (names.GAIN_PARAMETERS gives the ROS names).
GAIN_NAMES = tuple(GAIN_PARAMETERS.values())


class GainError(ValueError):
    """Gains refused (non-finite, negative, out of bounds, unknown joint); nothing changed."""


@dataclass(frozen=True)
class GainBounds:
    """Upper bounds for gains set at run time; k1, k2, rho >= 0 and lam > 0 always hold."""

    k1_max: float = 200.0
    k2_max: float = 20.0
    rho_max: float = 10.0
    lam_max: float = 200.0

    def check(self, name: str, value: float, where: str) -> float:
        """Validate one gain value; return it as float or raise GainError."""
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise GainError(f"{where}.{name}: expected a number, got {value!r}") from None
        if not math.isfinite(number):
            raise GainError(f"{where}.{name}: must be finite, got {value!r}")
        upper = getattr(self, f"{name}_max")
        if name == "lam":
            if not 0.0 < number <= upper:
                raise GainError(f"{where}.lam: must lie in (0, {upper}], got {number}")
        elif not 0.0 <= number <= upper:
            raise GainError(f"{where}.{name}: must lie in [0, {upper}], got {number}")
        return number


def _readonly(values) -> np.ndarray:
    arr = np.array(values, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class GainSet:
    """Per-joint gains (n,) arrays, the sampling time (s) and the bounds they were checked with."""

    joint_names: tuple
    k1: np.ndarray
    k2: np.ndarray
    rho: np.ndarray
    lam: np.ndarray
    sampling_time_s: float = DEFAULT_SAMPLING_TIME_S
    bounds: GainBounds = field(default_factory=GainBounds)

    def __post_init__(self):
        n = len(self.joint_names)
        if n == 0 or len(set(self.joint_names)) != n:
            raise GainError(f"joint_names must be distinct and non-empty, got {self.joint_names!r}")
        ts = self.sampling_time_s
        if not isinstance(ts, (int, float)) or not math.isfinite(ts) or ts <= 0.0:
            raise GainError(f"sampling_time_s: must be a positive finite number, got {ts!r}")
        for name in GAIN_NAMES:
            raw = getattr(self, name)
            try:
                arr = np.array(raw, dtype=float)
            except (TypeError, ValueError):
                raise GainError(f"{name}: expected {n} numbers, got {raw!r}") from None
            if arr.shape != (n,):
                raise GainError(f"{name}: expected {n} values (one per joint), got shape {arr.shape}")
            for joint, value in zip(self.joint_names, arr, strict=True):
                self.bounds.check(name, value, joint)
            object.__setattr__(self, name, _readonly(arr))
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "sampling_time_s", float(ts))

    def joint_index(self, joint) -> int:
        """Index of a joint given by name or index; GainError if unknown."""
        if isinstance(joint, (int, np.integer)) and not isinstance(joint, bool):
            if 0 <= int(joint) < len(self.joint_names):
                return int(joint)
        elif joint in self.joint_names:
            return self.joint_names.index(joint)
        raise GainError(f"unknown joint {joint!r}; choose from {', '.join(self.joint_names)} or an index")

    def with_joint(self, joint, **changes) -> GainSet:
        """A copy with some of k1, k2, rho, lam replaced on one joint (validated)."""
        unknown = set(changes) - set(GAIN_NAMES)
        if unknown:
            raise GainError(f"unknown gain names {sorted(unknown)}; use {', '.join(GAIN_NAMES)}")
        index = self.joint_index(joint)
        arrays = {}
        for name in GAIN_NAMES:
            arr = np.array(getattr(self, name))
            value = changes.get(name)
            if value is not None:
                arr[index] = self.bounds.check(name, value, self.joint_names[index])
            arrays[name] = arr
        return GainSet(self.joint_names, sampling_time_s=self.sampling_time_s, bounds=self.bounds, **arrays)

    def with_all(self, **arrays) -> GainSet:
        """A copy with whole (n,) gain arrays replaced (validated)."""
        unknown = set(arrays) - set(GAIN_NAMES)
        if unknown:
            raise GainError(f"unknown gain names {sorted(unknown)}; use {', '.join(GAIN_NAMES)}")
        current = {name: getattr(self, name) for name in GAIN_NAMES}
        current.update({k: v for k, v in arrays.items() if v is not None})
        return GainSet(self.joint_names, sampling_time_s=self.sampling_time_s, bounds=self.bounds, **current)

    def as_dict(self) -> dict:
        """{joint: {k1, k2, rho, lam}} with plain floats (for YAML, parameters, logs)."""
        return {
            joint: {name: float(getattr(self, name)[i]) for name in GAIN_NAMES}
            for i, joint in enumerate(self.joint_names)
        }


def trial_gain_arrays(gains: GainSet, batch_shape: tuple, overrides: Mapping | None) -> dict:
    """The law's gain arrays with some replaced per trial (batched offline experiments).

    gains: the GainSet every trial starts from; batch_shape: (B,); overrides: {name: array
    batch_shape + (n,)} for some of GAIN_NAMES (e.g. {"rho": rows of 0 for PD trials}). Each
    value is checked against gains.bounds like a single gain. Returns {name: array}, (n,)
    for the names not overridden and batch_shape + (n,) for the others, all read-only.
    Raises GainError (nothing changes) for unknown names, wrong shapes or bad values.
    """
    overrides = dict(overrides or {})
    unknown = set(overrides) - set(GAIN_NAMES)
    if unknown:
        raise GainError(f"per-trial gains: unknown names {sorted(unknown)}; use {', '.join(GAIN_NAMES)}")
    shape = tuple(int(b) for b in batch_shape) + (len(gains.joint_names),)
    if len(shape) < 2 and overrides:
        raise GainError("per-trial gains need a batched controller (batch_shape=(B,))")
    out = {}
    for name in GAIN_NAMES:
        if name not in overrides:
            out[name] = getattr(gains, name)
            continue
        try:
            arr = np.array(overrides[name], dtype=float)
        except (TypeError, ValueError):
            raise GainError(f"per-trial {name}: expected numbers, got {overrides[name]!r}") from None
        if arr.shape != shape:
            raise GainError(f"per-trial {name}: expected shape {shape}, got {arr.shape}")
        for index in np.ndindex(arr.shape):
            gains.bounds.check(name, arr[index], f"trial {index[:-1]} {gains.joint_names[index[-1]]}")
        out[name] = _readonly(arr)
    return out


def table_ii_gains(sampling_time_s: float = DEFAULT_SAMPLING_TIME_S) -> GainSet:
    """Table II's gains for the three actuated joints (FSMC rows)."""
    return GainSet(
        EXO_JOINTS,
        **{name: [TABLE_II[j][name] for j in EXO_JOINTS] for name in GAIN_NAMES},
        sampling_time_s=sampling_time_s,
        bounds=GainBounds(),
    )


def gains_config_path() -> Path:
    """config/gains.yaml in the source tree, the install share, or through the ament index."""
    for folder in (CONFIG_DIR, _INSTALLED_SHARE):
        if (folder / "gains.yaml").exists():
            return folder / "gains.yaml"
    try:  # a full ROS install
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("exo_control")) / "config" / "gains.yaml"
    except Exception as exc:  # pragma: no cover - only without any config at all
        raise GainError("cannot find exo_control/config/gains.yaml") from exc


def parse_gains(data: Mapping, profile: str = "exoskeleton", joints: tuple | None = None) -> GainSet:
    """Build a GainSet from parsed YAML (see config/gains.yaml).

    profile: top-level key ("exoskeleton" or "benchmark_2dof"). joints: expected joint
    names in order (default: EXO_JOINTS for "exoskeleton", the file's order otherwise).
    """
    if not isinstance(data, Mapping) or profile not in data:
        known = sorted(data) if isinstance(data, Mapping) else []
        raise GainError(f"gains file: no profile {profile!r} (found {known})")
    block = data[profile]
    if not isinstance(block, Mapping):
        raise GainError(f"{profile}: expected a mapping with sampling_time_s, gains, bounds")
    unknown = set(block) - {"sampling_time_s", "gains", "bounds"}
    if unknown:
        raise GainError(f"{profile}: unknown keys {sorted(unknown)}")
    bounds_block: Any = block.get("bounds", {}) or {}
    if not isinstance(bounds_block, Mapping):
        raise GainError(f"{profile}.bounds: expected a mapping")
    bad = set(bounds_block) - {f"{n}_max" for n in GAIN_NAMES}
    if bad:
        raise GainError(f"{profile}.bounds: unknown keys {sorted(bad)}")
    limits = {}
    for key, value in bounds_block.items():
        try:
            limits[key] = float(value)
        except (TypeError, ValueError):
            raise GainError(f"{profile}.bounds.{key}: expected a number, got {value!r}") from None
        if not math.isfinite(limits[key]) or limits[key] <= 0.0:
            raise GainError(f"{profile}.bounds.{key}: must be positive and finite, got {value!r}")
    bounds = GainBounds(**limits)
    gains_block = block.get("gains")
    if not isinstance(gains_block, Mapping) or not gains_block:
        raise GainError(f"{profile}.gains: expected a mapping {{joint: {{k1, k2, rho, lam}}}}")
    if joints is None:
        joints = EXO_JOINTS if profile == "exoskeleton" else tuple(gains_block)
    missing = [j for j in joints if j not in gains_block]
    extra = [j for j in gains_block if j not in joints]
    if missing or extra:
        raise GainError(f"{profile}.gains: missing joints {missing}, unexpected joints {extra}")
    columns = {name: [] for name in GAIN_NAMES}
    for joint in joints:
        entry = gains_block[joint]
        if not isinstance(entry, Mapping) or set(entry) != set(GAIN_NAMES):
            raise GainError(f"{profile}.gains.{joint}: expected exactly the keys {list(GAIN_NAMES)}, got {entry!r}")
        for name in GAIN_NAMES:
            columns[name].append(bounds.check(name, entry[name], f"{profile}.gains.{joint}"))
    ts = block.get("sampling_time_s", DEFAULT_SAMPLING_TIME_S)
    try:
        ts = float(ts)
    except (TypeError, ValueError):
        raise GainError(f"{profile}.sampling_time_s: expected a number, got {ts!r}") from None
    return GainSet(tuple(joints), sampling_time_s=ts, bounds=bounds, **columns)


def load_gains(path: str | Path | None = None, profile: str = "exoskeleton") -> GainSet:
    """Load and validate a gains YAML file (default: the package's config/gains.yaml)."""
    path = Path(path) if path else gains_config_path()
    try:
        with open(path, encoding="utf-8") as stream:
            data = yaml.safe_load(stream)
    except OSError as exc:
        raise GainError(f"cannot read gains file {path}: {exc}") from None
    except yaml.YAMLError as exc:
        raise GainError(f"gains file {path} is not valid YAML: {exc}") from None
    return parse_gains(data, profile)
