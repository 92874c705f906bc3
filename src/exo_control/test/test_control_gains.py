"""Tests of exo_control.gains and config/gains.yaml (Table II)."""

import copy

import numpy as np
import pytest
import yaml

from exo_control.gains import (
    DEFAULT_SAMPLING_TIME_S,
    EXO_JOINTS,
    GainError,
    gains_config_path,
    load_gains,
    parse_gains,
    table_ii_gains,
)

with open(gains_config_path(), encoding="utf-8") as _stream:
    RAW = yaml.safe_load(_stream)


def test_yaml_defaults_are_table_ii():
    g = load_gains()
    assert g.joint_names == EXO_JOINTS
    np.testing.assert_array_equal(g.k1, [11.0, 18.0, 11.0])
    np.testing.assert_array_equal(g.k2, [0.44, 1.08, 0.22])
    np.testing.assert_array_equal(g.rho, [0.8, 0.8, 0.3])
    np.testing.assert_array_equal(g.lam, [2.0, 2.0, 2.0])
    assert g.sampling_time_s == DEFAULT_SAMPLING_TIME_S == 0.002
    ref = table_ii_gains()
    for name in ("k1", "k2", "rho", "lam"):
        np.testing.assert_array_equal(getattr(g, name), getattr(ref, name))


def test_benchmark_profile_is_section_iv():
    g = load_gains(profile="benchmark_2dof")
    assert g.joint_names == ("joint1", "joint2")
    np.testing.assert_array_equal(g.k1, [600.0, 600.0])
    np.testing.assert_array_equal(g.k2, [400.0, 400.0])
    np.testing.assert_array_equal(g.rho, [5.0, 5.0])
    np.testing.assert_array_equal(g.lam, [200.0, 200.0])
    assert g.sampling_time_s == 0.0005


def _mutated(path, value):
    data = copy.deepcopy(RAW)
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


@pytest.mark.parametrize(
    "path, value, message",
    [
        (("exoskeleton", "gains", "shoulder_flexion", "k1"), -1.0, r"shoulder_flexion\.k1: must lie in \[0, 200"),
        (("exoskeleton", "gains", "elbow_flexion", "k2"), float("nan"), "k2: must be finite"),
        (("exoskeleton", "gains", "elbow_flexion", "k2"), "fast", "expected a number"),
        (("exoskeleton", "gains", "elbow_flexion", "lam"), 0.0, r"lam: must lie in \(0"),
        (("exoskeleton", "gains", "shoulder_abduction", "rho"), 11.0, "rho: must lie in"),
        (("exoskeleton", "gains", "elbow_flexion"), KeyError, "missing joints"),
        (("exoskeleton", "gains", "shoulder_abduction", "kp"), 1.0, "exactly the keys"),
        (("exoskeleton", "sampling_time_s"), 0.0, "sampling_time_s"),
        (("exoskeleton", "bounds", "k1_min"), 1.0, "unknown keys"),
        (("exoskeleton", "controller"), "fsmc", "unknown keys"),
    ],
)
def test_invalid_files_are_refused_with_the_reason(path, value, message):
    with pytest.raises(GainError, match=message):
        parse_gains(_mutated(path, value))


def test_unknown_profile_and_unreadable_file(tmp_path):
    with pytest.raises(GainError, match="no profile 'robot'"):
        parse_gains(RAW, "robot")
    bad = tmp_path / "gains.yaml"
    bad.write_text("exoskeleton: [unclosed")
    with pytest.raises(GainError, match="not valid YAML"):
        load_gains(bad)
    with pytest.raises(GainError, match="cannot read"):
        load_gains(tmp_path / "missing.yaml")


def test_with_joint_validates_and_leaves_the_original():
    g = table_ii_gains()
    h = g.with_joint("elbow_flexion", k1=12.0, rho=0.5)
    np.testing.assert_array_equal(h.k1, [11.0, 18.0, 12.0])
    np.testing.assert_array_equal(h.rho, [0.8, 0.8, 0.5])
    np.testing.assert_array_equal(g.k1, [11.0, 18.0, 11.0])
    assert g.with_joint(1, k2=2.0).k2[1] == 2.0
    for bad in ({"k1": float("inf")}, {"k2": -0.1}, {"lam": 0.0}, {"k1": 201.0}, {"gamma": 1.0}):
        with pytest.raises(GainError):
            g.with_joint(0, **bad)
    with pytest.raises(GainError, match="unknown joint"):
        g.with_joint("shoulder_rotation", k1=1.0)
    with pytest.raises(GainError, match="unknown joint"):
        g.with_joint(3, k1=1.0)
    with pytest.raises(ValueError):
        g.k1[0] = 5.0  # read-only arrays: a GainSet cannot be changed behind the validation
