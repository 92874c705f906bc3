"""calibration.py: counts <-> rad, N m <-> driver counts, bridge.yaml parsing."""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from exo_hw_bridge import calibration as c
from exo_hw_bridge.device import DeviceParams
from exo_planning.robot_model import load_robot_model

FIRMWARE_CORE = Path(__file__).resolve().parents[3] / "firmware" / "core" / "exo_core.c"


@pytest.fixture(scope="module")
def raw_config() -> dict:
    return yaml.safe_load(c.config_path().read_text())


@pytest.fixture(scope="module")
def cal() -> c.Calibration:
    return c.load_calibration()


def test_encoder_conversion_against_hand_values(cal):
    # 204800 counts per revolution: a quarter turn is 51200 counts; flexion is -pi/2 at count 0
    q = cal.counts_to_rad([0, 0, 51200])
    assert q == pytest.approx([0.0, -math.pi / 2, math.pi / 2], abs=1e-12)
    assert cal.rad_per_count == pytest.approx([2 * math.pi / 204800] * 3)
    # hanging arm (the power-up pose) reads zero counts
    assert cal.rad_to_counts([0.0, -math.pi / 2, 0.0]).tolist() == [0, 0, 0]
    assert cal.counts_per_s_to_rad_s([204800, -102400, 0]) == pytest.approx([2 * math.pi, -math.pi, 0.0])


def test_encoder_round_trip_and_batch(cal):
    rng = np.random.default_rng(3)
    counts = rng.integers(-(2**31), 2**31, size=(50, 3))
    assert np.array_equal(cal.rad_to_counts(cal.counts_to_rad(counts)), counts)
    q = rng.uniform(-3, 3, size=(50, 3))
    err = cal.counts_to_rad(cal.rad_to_counts(q)) - q
    assert np.max(np.abs(err)) <= 0.5 * (2 * math.pi / 204800) + 1e-15  # half a count


def test_torque_scale_matches_the_firmware_defaults(cal):
    """robot.yaml limits 40/40/20 N m -> 4000/4000/2000 counts = the limits in exo_core.c and DeviceParams."""
    model = load_robot_model()
    limits = cal.torque_to_counts(model.torque_limits_nm)
    assert limits.tolist() == [4000, 4000, 2000]
    src = FIRMWARE_CORE.read_text()
    fw = [int(m) for m in re.findall(r"p->torque_limit\[\d\] = (\d+);", src)]
    assert fw == limits.tolist() == list(DeviceParams().torque_limit_counts)
    assert (
        int(re.search(r"p->watchdog_timeout_ms = (\d+)u;", src).group(1))
        == c.load_bridge_config().device.watchdog_timeout_ms
    )
    assert c.load_bridge_config().device.torque_limit_counts == (4000, 4000, 2000)
    # 1 count = bridge.yaml's torque_nm_per_count = 0.01 N m, whatever the controller's unit
    assert cal.nm_per_count == pytest.approx([0.01, 0.01, 0.01])
    gain = np.asarray(cal.command_gain_nm_per_unit)
    assert cal.torque_to_units([11.0, -4.4, 0.0]) == pytest.approx(np.array([11.0, -4.4, 0.0]) / gain)
    assert cal.units_to_torque([1.1, -0.44, 0.0]) == pytest.approx(np.array([1.1, -0.44, 0.0]) * gain)


def test_torque_rounding_saturation_and_nan(cal):
    assert cal.torque_to_counts([0.004, 0.006, -0.006]).tolist() == [0, 1, -1]
    assert cal.torque_to_counts([1e6, -1e6, 0]).tolist() == [32767, -32767, 0]
    tau = np.random.default_rng(5).uniform(-300, 300, size=(100, 3))
    assert np.max(np.abs(cal.counts_to_torque(cal.torque_to_counts(tau)) - tau)) <= 0.005 + 1e-12
    for bad in ([np.nan, 0, 0], [0, np.inf, 0]):
        with pytest.raises(c.CalibrationError, match="non-finite"):
            cal.torque_to_counts(bad)
    with pytest.raises(c.CalibrationError, match="shape"):
        cal.torque_to_counts([1.0, 2.0])
    with pytest.raises(c.CalibrationError, match="int32"):
        cal.rad_to_counts([1e9, 0, 0])


def test_directions_flip_signs(raw_config):
    data = copy.deepcopy(raw_config)
    data["calibration"]["joints"]["elbow_flexion"].update(encoder_direction=-1, motor_direction=-1)
    cal = c.parse_bridge_config(data).calibration
    assert cal.counts_to_rad([0, 0, 51200])[2] == pytest.approx(-math.pi / 2)
    assert cal.torque_to_counts([0, 0, 5.0]).tolist() == [0, 0, -500]
    assert cal.counts_to_torque([0, 0, -500])[2] == pytest.approx(5.0)
    # the limit sent to the device is a magnitude whatever the motor direction
    assert c.parse_bridge_config(data).device.torque_limit_counts == (4000, 4000, 2000)


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("calibration", "joints", "shoulder_flexion", "encoder_direction"), 2, "must be 1 or -1"),
        (("calibration", "joints", "shoulder_flexion", "counts_per_rev"), 0, "counts_per_rev"),
        (("calibration", "joints", "elbow_flexion", "offset_rad"), float("nan"), "expected a number"),
        (("calibration", "torque_nm_per_count"), -1, "torque_nm_per_count"),
        (("link", "port"), "", "link.port"),
        (("device", "watchdog_timeout_ms"), 2, "watchdog_timeout_ms"),
        (("device", "glove_off_on_estop"), "yes", "glove_off_on_estop"),
        (("device", "heartbeat_period_s"), 0.06, "shorter than"),
    ],
)
def test_bad_config_values_are_refused_with_their_place(raw_config, path, value, message):
    data = copy.deepcopy(raw_config)
    block = data
    for key in path[:-1]:
        block = block[key]
    block[path[-1]] = value
    with pytest.raises(c.CalibrationError, match=message):
        c.parse_bridge_config(data)


def test_missing_and_unknown_joints(raw_config, tmp_path):
    data = copy.deepcopy(raw_config)
    del data["calibration"]["joints"]["elbow_flexion"]
    with pytest.raises(c.CalibrationError, match="missing key 'elbow_flexion'"):
        c.parse_bridge_config(data)
    data = copy.deepcopy(raw_config)
    data["calibration"]["joints"]["shoulder_rotation"] = data["calibration"]["joints"]["elbow_flexion"]
    with pytest.raises(c.CalibrationError, match="unknown joints"):
        c.parse_bridge_config(data)
    bad = tmp_path / "bridge.yaml"
    bad.write_text("link: [unclosed")
    with pytest.raises(c.CalibrationError, match="not valid YAML"):
        c.load_bridge_config(bad)
    with pytest.raises(c.CalibrationError, match="cannot read"):
        c.load_bridge_config(tmp_path / "missing.yaml")
