"""Realism models (exo_sim.realism): configuration, per-trial draws and each effect."""

import math
from dataclasses import replace

import numpy as np
import pytest
import yaml

from exo_planning.robot_model import load_robot_model
from exo_sim.realism import (
    GLOVE_CLOSED,
    GLOVE_CLOSING,
    GLOVE_OPEN,
    GLOVE_OPENING,
    Actuator,
    ActuatorConfig,
    BandLimitedDisturbance,
    BottleModel,
    Encoder,
    EncoderConfig,
    FrictionConfig,
    GloveModel,
    PayloadConfig,
    RealismError,
    UncertaintyConfig,
    draw_trial,
    draw_trials,
    friction_torque,
    human_segments,
    load_sim_yaml,
    load_uncertainty_config,
)


def test_sim_yaml_equals_documented_defaults():
    """config/sim.yaml and the dataclass defaults (and so the README table) agree."""
    assert load_uncertainty_config() == UncertaintyConfig()
    assert UncertaintyConfig.from_mapping(UncertaintyConfig().to_mapping()) == UncertaintyConfig()


def test_config_rejects_unknown_keys_and_bad_values(tmp_path):
    with pytest.raises(RealismError, match="unknown keys"):
        UncertaintyConfig.from_mapping({"friction": {"coulomb": [1, 2, 3]}})
    with pytest.raises(RealismError, match="payload.mass_range_kg"):
        UncertaintyConfig.from_mapping({"payload": {"mass_range_kg": [0.7, 0.4]}})
    with pytest.raises(RealismError, match="true or false"):
        UncertaintyConfig.from_mapping({"encoder": {"enabled": "yes"}})
    with pytest.raises(RealismError, match="integer"):
        UncertaintyConfig.from_mapping({"actuator": {"delay_samples": 1.5}})
    with pytest.raises(RealismError, match="sign_function"):
        UncertaintyConfig.from_mapping({"friction": {"sign_function": "sigmoid"}})
    with pytest.raises(RealismError, match="empty_mass_kg"):
        UncertaintyConfig.from_mapping({"payload": {"empty_mass_kg": 0.7}})  # above the full bottle
    bad = tmp_path / "sim.yaml"
    bad.write_text(yaml.safe_dump({"simulator": {}, "uncertanity": {}}))
    with pytest.raises(RealismError, match="unknown top-level"):
        load_sim_yaml(bad)


def test_calibration_knobs_change_only_their_fields():
    base = UncertaintyConfig()
    cal = base.calibrated(
        disturbance_scale=2.0, actuator_gain_error=0.2, payload_mass_range_kg=(0.5, 0.6), human_perturbation=0.05
    )
    assert cal.disturbance.rms_nm == pytest.approx(tuple(2.0 * v for v in base.disturbance.rms_nm))
    assert cal.actuator.gain_error == 0.2
    assert cal.payload.mass_range_kg == (0.5, 0.6)
    assert (cal.human.mass_perturbation, cal.human.com_perturbation) == (0.05, 0.05)
    assert cal.friction == base.friction and cal.encoder == base.encoder
    with pytest.raises(RealismError, match="gain_error"):
        base.calibrated(actuator_gain_error=1.5)


def test_draws_are_seeded_within_ranges_and_independent_of_batch_size():
    cfg = UncertaintyConfig()
    a = draw_trials(cfg, seed=7, n_trials=12)
    b = draw_trials(cfg, seed=7, n_trials=3)
    for name in ("payload_full_kg", "human_mass_scale", "actuator_gain_ratio", "disturbance_phase_rad"):
        np.testing.assert_array_equal(getattr(a, name)[:3], getattr(b, name))
    assert not np.array_equal(draw_trials(cfg, seed=8, n_trials=3).payload_full_kg, b.payload_full_kg)
    assert np.all((a.payload_full_kg >= 0.4) & (a.payload_full_kg <= 0.65))
    rate_bounds = np.array([0.10, 0.25]) / 15.0
    assert np.all((a.payload_drink_rate_kg_s >= rate_bounds[0]) & (a.payload_drink_rate_kg_s <= rate_bounds[1]))
    assert np.all(np.abs(a.human_mass_scale - 1.0) <= 0.15) and np.all(np.abs(a.human_com_scale - 1.0) <= 0.15)
    assert np.all(np.abs(a.actuator_gain_ratio - 1.0) <= 0.10)
    assert a.human_mass_scale.std() > 0.02  # really random


def test_switching_one_effect_off_leaves_the_other_draws_unchanged():
    cfg = UncertaintyConfig()
    off = replace(cfg, disturbance=replace(cfg.disturbance, enabled=False), human=replace(cfg.human, enabled=False))
    a = draw_trial(cfg, np.random.default_rng(3))
    b = draw_trial(off, np.random.default_rng(3))
    assert a.payload_full_kg == b.payload_full_kg
    np.testing.assert_array_equal(a.actuator_gain_ratio, b.actuator_gain_ratio)
    np.testing.assert_array_equal(a.friction_coulomb_nm, b.friction_coulomb_nm)
    np.testing.assert_array_equal(b.disturbance_amplitude_nm, 0.0)
    np.testing.assert_array_equal(b.human_mass_scale, 1.0)


def test_human_segments_apply_scales_and_clip_com():
    model = load_robot_model()
    trials = draw_trials(UncertaintyConfig(), seed=1, n_trials=4)
    mass, com = human_segments(model, trials)
    np.testing.assert_allclose(mass[:, 0], model.human_upper_arm.mass_kg * trials.human_mass_scale[:, 0])
    np.testing.assert_allclose(com[:, 1], model.human_forearm.com_m * trials.human_com_scale[:, 1])
    big = replace(trials, human_com_scale=np.full((4, 2), 3.0))
    _mass, com = human_segments(model, big)
    np.testing.assert_allclose(com, [[0.33, 0.37]] * 4)  # clipped to the segment length


def test_friction_forms():
    cfg = FrictionConfig()
    fc, fv = np.array([0.4, 0.4, 0.2]), np.array([0.3, 0.3, 0.15])
    v = np.array([[1.0, -2.0, 0.0]])
    tau = friction_torque(v, fc, fv, cfg)
    np.testing.assert_allclose(tau[0, :2], [-(0.4 * math.tanh(20.0) + 0.3), 0.4 * math.tanh(40.0) + 0.6])
    assert tau[0, 2] == 0.0  # smooth: no torque at rest
    vs = np.random.default_rng(2).normal(0.0, 0.5, (100, 3))
    assert np.all(friction_torque(vs, fc, fv, cfg) * vs <= 0.0)  # friction never does positive work
    sign = friction_torque(np.array([[1e-9, -1e-9, 0.0]]), fc, fv, replace(cfg, sign_function="sign"))
    np.testing.assert_allclose(sign[0], [-0.4, 0.4, 0.0], atol=1e-9)  # textbook sgn: full Fc at any speed
    literal = friction_torque(
        np.array([[2.0, 0.0, -1.0]]), fc, fv, replace(cfg, form="paper_literal", sign_function="sign")
    )
    np.testing.assert_allclose(literal[0], [-(0.7 * 2.0 + 1.0), 0.0, 0.35 + 1.0])  # (Fc + b) v + sgn(v)
    np.testing.assert_array_equal(friction_torque(v, fc, fv, replace(cfg, enabled=False)), 0.0)


def test_actuator_delay_saturation_and_gain():
    limits = np.array([40.0, 40.0, 20.0])
    act = Actuator(ActuatorConfig(delay_samples=1), [[1.1, 0.9, 1.0]], limits, 1)
    c1, c2 = np.array([[10.0, -50.0, 25.0]]), np.array([[1.0, 2.0, 3.0]])
    applied, torque = act.apply(c1)
    np.testing.assert_array_equal(applied, 0.0)  # nothing has come through the delay yet
    applied, torque = act.apply(c2)
    np.testing.assert_array_equal(applied, [[10.0, -40.0, 20.0]])  # c1, saturated
    np.testing.assert_allclose(torque, [[11.0, -36.0, 20.0]])  # gain_true / gain_nominal
    act3 = Actuator(ActuatorConfig(delay_samples=3, saturate=False), 1.0, limits, 1)
    outs = [act3.apply(np.array([[float(k), 0.0, 0.0]]))[0][0, 0] for k in range(1, 7)]
    assert outs == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]
    off = Actuator(ActuatorConfig(enabled=False), 1.0, limits, 1)
    np.testing.assert_array_equal(off.apply(c2)[0], c2)  # no delay when disabled


def test_encoder_quantisation_and_velocity_estimate():
    dt = 0.002
    enc = Encoder(EncoderConfig(), dt)
    res = 2 * np.pi / 16384
    assert enc.resolution_rad == pytest.approx(res)
    q = np.random.default_rng(4).uniform(-2, 2, (50, 3))
    qm = enc.quantise(q)
    assert np.abs(qm - q).max() <= res / 2 + 1e-15
    np.testing.assert_allclose(qm / res, np.round(qm / res), atol=1e-9)  # whole counts
    # A constant 0.3 rad/s ramp: the filtered difference converges to 0.3 within one count per
    # sample's worth of quantisation noise attenuated by the 25 Hz filter.
    enc.reset(np.zeros((1, 3)), np.zeros((1, 3)))
    est = [enc.measure(np.full((1, 3), 0.3 * dt * k), None)[1][0, 0] for k in range(1, 501)]
    assert abs(np.mean(est[250:]) - 0.3) < 0.01
    assert np.std(est[250:]) < res / dt  # noise below one count per sample
    assert est[0] < 0.3 * 0.5  # the low-pass lags at the start (cutoff 25 Hz: tau = 6.4 ms)
    off = Encoder(EncoderConfig(enabled=False), dt)
    qa, va = off.measure(q, q * 2)
    np.testing.assert_array_equal(qa, q)
    np.testing.assert_array_equal(va, q * 2)


def test_disturbance_phasor_matches_formula_and_rms():
    trials = draw_trials(UncertaintyConfig(), seed=5, n_trials=2)
    dist = BandLimitedDisturbance(
        trials.disturbance_amplitude_nm, trials.disturbance_frequency_hz, trials.disturbance_phase_rad, 0.002
    )
    dist.reset(1.0)
    samples = np.array([dist.next() for _ in range(100_000)])  # 200 s
    np.testing.assert_allclose(samples[-1], dist.torque_at(1.0 + 0.002 * 99_999), atol=1e-9)
    rms = np.sqrt((samples**2).mean(axis=0))
    np.testing.assert_allclose(rms, [list(UncertaintyConfig().disturbance.rms_nm)] * 2, rtol=0.1)
    assert np.all(trials.disturbance_frequency_hz >= 0.1) and np.all(trials.disturbance_frequency_hz <= 2.0)
    # Band-limited: sample-to-sample change bounded by 2 pi f_max A_sum T_s.
    bound = 2 * np.pi * 2.0 * trials.disturbance_amplitude_nm.sum(axis=-1) * 0.002
    assert np.all(np.abs(np.diff(samples, axis=0)) <= bound + 1e-12)


def test_glove_state_sequence():
    glove = GloveModel(closing_time_s=2.0, opening_time_s=1.0)
    assert glove.state(0.0) == GLOVE_OPEN
    assert glove.command(True, 13.0)
    assert not glove.command(True, 14.0)  # repeating the command keeps the original time
    assert glove.state(14.9) == GLOVE_CLOSING
    assert glove.state(15.0) == GLOVE_CLOSED
    assert glove.command(False, 53.0)
    assert glove.state(53.5) == GLOVE_OPENING
    assert glove.state(54.0) == GLOVE_OPEN


def test_bottle_grasp_release_drink():
    cfg = PayloadConfig()
    bottle = BottleModel(cfg, full_mass_kg=[0.5, 0.6], drink_rate_kg_s=[0.01, 0.02], n_trials=2)
    bottle.set_position([0.3, -0.2, -0.3])
    hand = np.array([[0.31, -0.2, -0.3], [0.3, -0.2, -0.2]])  # trial 1 is 10 cm away
    bottle.grasp(hand)
    np.testing.assert_array_equal(bottle.held, [True, False])
    np.testing.assert_array_equal(bottle.missed, [False, True])
    np.testing.assert_allclose(bottle.payload_kg, [0.5, 0.0])
    for _ in range(100):
        bottle.drink(0.1, np.array([True, True]))
    assert bottle.payload_kg[0] == pytest.approx(0.4)  # 10 s x 0.01 kg/s
    for _ in range(1000):
        bottle.drink(0.1, np.array([True, True]))
    assert bottle.payload_kg[0] == pytest.approx(cfg.empty_mass_kg)  # floor: the empty bottle
    bottle.release(hand + 0.1)
    np.testing.assert_array_equal(bottle.payload_kg, 0.0)
    np.testing.assert_allclose(bottle.position_m[0], hand[0] + 0.1)  # left where the hand was
    with pytest.raises(RealismError, match="grasp position"):
        bottle.set_position([np.nan, 0.0, 0.0])
    with pytest.raises(RealismError, match="payload mass"):
        bottle.force(-1.0)
