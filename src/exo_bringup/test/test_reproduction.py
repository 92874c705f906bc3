"""REPRODUCTION.md generation, the claim checks, the gravity-load summary, the tuning run and
the calibration helpers, on small inputs (short task time scales, one or two trials)."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from exo_bringup.experiments import calibration, reproduction, table3
from exo_bringup.experiments.offline import run_task_offline
from exo_bringup.experiments.tuning_run import (
    TaskEvaluator,
    encoder_resolution_rad,
    run_tuning,
    shrink_trace,
    step_experiment,
)
from exo_control.gains import load_gains
from exo_control.tuning import analyse_oscillation
from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model
from exo_sim.dynamics import ArmDynamics, PlantParameters
from exo_sim.simulator import load_sim_config

SCALE = 0.02


def _paper_as_sim() -> dict:
    """A table3.json whose simulated statistics are the paper's own numbers."""
    doc = {"paper": table3.paper_statistics()}
    for m in table3.METHOD_NAMES:
        doc[m] = {j: dict(doc["paper"][m][j], variance=0.0) for j in ACTUATED_JOINTS}
    return doc


def test_claim_checks_on_the_paper_numbers_agree_with_the_paper():
    checks = reproduction.claim_checks(_paper_as_sim())
    assert len(checks) == 5
    for c in checks:
        if isinstance(c["paper"], bool):
            assert c["simulation"] == c["paper"], c["claim"]
    # FSMC + partial does not improve joint 4 in the paper (0.0093 -> 0.0095).
    partial = next(c for c in checks if "partial compensation improves" in c["claim"])
    assert partial["simulation"] is False and "joints 1, 3" in partial["paper"]
    # Swap PD and FSMC: the first claim must now fail on every joint.
    doc = _paper_as_sim()
    doc["pd_full_gc"], doc["fsmc"] = copy.deepcopy(doc["fsmc"]), copy.deepcopy(doc["pd_full_gc"])
    first = reproduction.claim_checks(doc)[0]
    assert first["simulation"] is False and "holds in the simulation: none" in first["detail"]


def test_gravity_load_summary_matches_the_plant_without_the_bottle():
    model = load_robot_model()
    summary = reproduction.gravity_load_summary(model, bottle_kg=0.65)
    for name, row in summary["poses"].items():
        q = np.asarray(row["none"])  # holding torque of arm + bottle
        pose = reproduction_pose(model, name)
        empty = ArmDynamics(PlantParameters.from_model(model, 1)).gravity_torques(pose[None, :])[0]
        with_bottle = ArmDynamics(PlantParameters.from_model(model, 1, payload_kg=row["payload_kg"]))
        assert np.allclose(q, with_bottle.gravity_torques(pose[None, :])[0], atol=1e-12)
        # Full compensation (exo_control, eq. 23) leaves exactly the bottle's torque (exo_sim).
        assert np.allclose(row["full"], q - empty, atol=1e-9)
    assert np.all(summary["none"] >= summary["partial"] - 1e-12)
    assert summary["none"][1] > 3.0  # shoulder flexion carries several N m


def reproduction_pose(model, name):
    from exo_planning.tasks import load_task

    return np.asarray(load_task("drinking", model).poses[name], dtype=float)


def test_report_is_generated_from_small_inputs(tmp_path):
    work = tmp_path / "work"
    res = table3.run_table3(trials=1, time_scale=SCALE)
    doc = table3.table3_json(res)
    (work / "table3").mkdir(parents=True)
    (work / "table3" / "table3.json").write_text(json.dumps(doc))
    (work / "table3_g10").mkdir()
    (work / "table3_g10" / "table3.json").write_text(json.dumps(_paper_as_sim() | {"settings": doc["settings"]}))
    bench = {
        "pd": {
            "no_disturbance": {
                "amplitude_rad": [0.041, 0.02],
                "rmse_rad": [0.03, 0.01],
                "torque_total_variation": [200.0, 150.0],
                "diverged": False,
            },
            "disturbance": {
                "amplitude_rad": [0.088, 0.05],
                "rmse_rad": [0.06, 0.04],
                "torque_total_variation": [500.0, 400.0],
                "diverged": False,
            },
        },
        "paper": {
            "pd": {"no_disturbance": {"amplitude_rad": [0.04, 0.04]}, "disturbance": {"amplitude_rad": [0.09, 0.09]}}
        },
        "settings": {"control_period_s": 5e-4, "integration_step_s": 1e-4, "duration_s": 10.0, "metrics_start_s": 1.0},
    }
    (work / "benchmark").mkdir()
    (work / "benchmark" / "results.json").write_text(json.dumps(bench))
    out = tmp_path / "REPRODUCTION.md"
    assert reproduction.main(["--out", str(out), "--work", str(work), "--reuse", "--skip-tuning", "--quiet"]) == 0
    text = out.read_text()
    for number in ("0.0333", "0.0448", "0.0389", "0.0104", "0.0267", "0.0093", "0.0082", "0.0102", "0.0105"):
        assert number in text
    for m in table3.METHOD_NAMES:
        for j in ACTUATED_JOINTS:
            assert _fmt(doc[m][j]["mean"]) in text and _fmt(doc[m][j]["range"]) in text
    assert "0.0410 / 0.0200" in text and "0.0880 / 0.0500" in text  # the benchmark's PD amplitudes
    assert "it is the range" in text
    assert "What the hardware would have to be like" in text
    assert "u read as 10 N m per unit" in text and "5 of 5 qualitative claims" not in text
    g = load_robot_model().command_gain_nm_per_unit
    assert " / ".join(f"{v:.3g}" for v in g) in text


def _fmt(x):
    return f"{x:.4f}"


def test_step_experiment_oscillation_grows_only_at_high_gain():
    """Elbow, P only: decaying at kp = 80, growing at 150 units/rad; the +-1-count encoder
    limit cycle at low gain is removed by the dead band (raw, it has many crossings)."""
    gains = load_gains().with_all(rho=np.zeros(3))
    band = 1.5 * encoder_resolution_rad()
    out = {}
    for kp in (30.0, 80.0, 150.0):
        r = step_experiment(gains.with_joint(2, k1=kp, k2=0.0), 2, duration_s=0.8)
        out[kp] = (
            analyse_oscillation(r.time_s, r.error[:, 2]),
            analyse_oscillation(r.time_s, shrink_trace(r.error[:, 2], band)),
        )
    assert out[30.0][0].zero_crossings > 20 and out[30.0][1].zero_crossings < 4  # count-level chatter
    assert out[80.0][1].decays and not out[150.0][1].decays
    assert 0.05 < out[150.0][1].period_s < 0.2
    assert np.array_equal(shrink_trace([0.3, -0.3, 0.0, 0.0], 0.5), [0.0, 0.0, 0.0, 0.0])
    assert np.allclose(shrink_trace([2.0, -1.0, 0.0, 0.0], 0.5), [1.5, -0.5, 0.0, 0.0])
    assert not np.signbit(shrink_trace([-0.1, 0.1], 0.5)).any()


def test_task_evaluator_look_ahead_equals_direct_runs():
    gains = load_gains().with_all(rho=np.zeros(3))
    ev = TaskEvaluator((0,), SCALE, "full", (0.0, 0.2, 0.4), lookahead=3)
    ev.joint = 1
    first = ev(gains)
    assert ev.runs == 1 and ev.trials_run == 3  # rho = 0, 0.2, 0.4 on joint 3 in one batch
    cached = ev(gains.with_joint(1, rho=0.4))
    assert ev.runs == 1
    direct = run_task_offline(
        "drinking", "fsmc", "full", seeds=(0,), time_scale=SCALE, gains=gains.with_joint(1, rho=0.4)
    ).rmse()[0]
    assert np.array_equal(cached, direct)
    assert np.array_equal(first, run_task_offline("drinking", "pd", "full", seeds=(0,), time_scale=SCALE).rmse()[0])


def test_run_tuning_follows_ziegler_nichols_on_one_joint():
    doc = run_tuning(
        seeds=(0,),
        time_scale=SCALE,
        kp_start=20.0,
        kp_factor=2.0,
        rel_tol=0.2,
        duration_s=0.5,
        rho_step=0.5,
        rho_max=1.0,
        joints=("elbow_flexion",),
    )
    ku, tu = doc["ultimate_gain_units_per_rad"]["elbow_flexion"], doc["ultimate_period_s"]["elbow_flexion"]
    g = doc["gains"]["elbow_flexion"]
    assert g["k1"] == pytest.approx(0.8 * ku) and g["k2"] == pytest.approx(0.8 * ku * tu / 8.0)
    stages = [s["stage"] for s in doc["steps"]]
    assert stages[0] == "ultimate_gain_search" and "rho_search" in stages
    assert g["rho"] in (0.0, 0.5, 1.0)
    assert doc["gains"]["shoulder_flexion"]["k1"] == 18.0  # untouched joints keep Table II
    json.dumps(doc)  # serialisable as tuning.json


def test_calibration_knobs_change_only_their_own_draws():
    base = calibration.baseline_uncertainty()
    seeds = (0, 1, 2)
    ref = calibration.knob_trials(base, calibration.Knobs(), seeds)
    tp = calibration.knob_trials(base, calibration.Knobs(disturbance_scale=2.0, friction_scale=3.0), seeds)
    assert np.allclose(tp.disturbance_amplitude_nm, 2.0 * ref.disturbance_amplitude_nm)
    assert np.array_equal(tp.disturbance_frequency_hz, ref.disturbance_frequency_hz)
    assert np.allclose(tp.friction_coulomb_nm, 3.0 * ref.friction_coulomb_nm)
    assert np.array_equal(tp.payload_full_kg, ref.payload_full_kg)
    within = calibration.knob_trials(base, calibration.Knobs(**calibration.PAYLOAD_READINGS["within_trial"]), seeds)
    assert np.all((within.payload_full_kg >= 0.60) & (within.payload_full_kg <= 0.65))
    assert np.array_equal(within.human_mass_scale, ref.human_mass_scale)
    # The fit measure is 0 on the paper's own numbers and ln(2)^2 when everything is doubled.
    target = {j: dict(calibration.TARGET[j]) for j in ACTUATED_JOINTS}
    assert calibration.fit_loss(target) == 0.0
    doubled = {j: {k: 2 * v for k, v in target[j].items()} for j in ACTUATED_JOINTS}
    assert calibration.fit_loss(doubled) == pytest.approx(math.log(2) ** 2)
    assert calibration.fit_factor(calibration.fit_loss(doubled)) == pytest.approx(2.0)


def test_command_gain_scale_emulation_equals_changing_the_gain():
    """PD: per-trial c k1, c k2 with gain G equals gain c G (up to rounding)."""
    from dataclasses import replace

    base = calibration.baseline_uncertainty()
    scale = (0.2, 0.3, 0.25)
    r = calibration.evaluate_knobs([calibration.Knobs(command_gain_scale=scale)], (4,), SCALE, base=base)[0]
    model = calibration.baseline_model()
    model = replace(model, command_gain_nm_per_unit=model.command_gain_nm_per_unit * np.array(scale))
    direct = run_task_offline("drinking", "pd", "full", seeds=(4,), time_scale=SCALE, uncertainty=base, model=model)
    assert np.allclose(r["rmse"][0], direct.rmse()[0], rtol=1e-9)


def test_per_joint_gain_scale_interpolates_in_log_log():
    # mean RMSE = a / c per joint: the interpolation must recover c = a / paper mean exactly.
    a = np.array([0.01, 0.012, 0.008])
    results = []
    for c in (0.1, 0.2, 0.4):
        stats = {j: {"mean": a[i] / c} for i, j in enumerate(ACTUATED_JOINTS)}
        results.append({"knobs": {"command_gain_scale": c}, "stats": stats})
    got = calibration.per_joint_gain_scale(results)
    want = [a[i] / calibration.TARGET[j]["mean"] for i, j in enumerate(ACTUATED_JOINTS)]
    assert np.allclose(got, want, rtol=1e-12)


def test_calibrated_configuration_is_what_docs_say():
    """The values docs/calibration.md reports are the ones in robot.yaml and sim.yaml."""
    model = load_robot_model()
    unc = load_sim_config()[1]
    assert np.allclose(model.command_gain_nm_per_unit, [1.95, 1.66, 2.26])
    assert unc.payload.mass_range_kg == (0.60, 0.65) and unc.payload.drink_loss_range_kg == (0.17, 0.21)
    assert unc.human.mass_perturbation == 0.05 and unc.actuator.gain_error == 0.03
    assert unc.disturbance.rms_nm == (0.6, 0.6, 0.3)
    # The search's baseline is the configuration as it was before (re-running reproduces it).
    base = calibration.baseline_uncertainty()
    assert base.payload.mass_range_kg == (0.4, 0.65) and base.human.com_perturbation == 0.15
    assert base.actuator.gain_error == 0.10 and base.disturbance.rms_nm == (0.3, 0.3, 0.15)
    assert base.friction == unc.friction and base.encoder == unc.encoder
    assert np.all(calibration.baseline_model().command_gain_nm_per_unit == 10.0)
