"""Table III experiment: JSON contents, statistics, and per-trial batching = separate runs.

The runs are the real drinking task compressed in time (time_scale 0.02: 1.4 s instead of
68 s), which is enough for exact comparisons; the numbers themselves are not Table III's.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from exo_bringup.experiments import table3
from exo_bringup.experiments.offline import RECORDED, run_task_offline
from exo_control.controller import JointController, ModeError
from exo_control.gains import GainError, load_gains
from exo_control.gravity import GravityCompensator
from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model

SCALE = 0.02
MODEL = load_robot_model()


def test_table3_main_writes_json_figure_and_numpy_statistics(tmp_path, capsys):
    assert table3.main(["--trials", "2", "--time-scale", str(SCALE), "--out", str(tmp_path), "--quiet"]) == 0
    doc = json.loads((tmp_path / "table3.json").read_text())
    assert (tmp_path / "fig8_rmse.png").stat().st_size > 10_000
    for method in table3.METHOD_NAMES:
        assert set(doc[method]) == set(ACTUATED_JOINTS)
        for joint in ACTUATED_JOINTS:
            values = np.array(doc["per_trial_rmse_rad"][method][joint])
            assert values.shape == (2,) and np.all(values > 0.0)
            stats = doc[method][joint]
            # An independent computation from the per-trial RMSEs.
            assert stats["min"] == values.min() and stats["max"] == values.max()
            assert stats["mean"] == pytest.approx(values.mean(), rel=1e-15)
            assert stats["variance"] == pytest.approx(
                ((values - values.mean()) ** 2).sum() / (values.size - 1), rel=1e-12
            )
            assert stats["range"] == pytest.approx(values.max() - values.min(), abs=1e-18)
            paper = doc["paper"][method][joint]
            # Table III's "variance" column is max - min in every row (docs/design-decisions.md).
            assert paper["range"] == pytest.approx(paper["variance_column"], abs=1e-9)
    assert doc["paper"]["pd_full_gc"]["shoulder_flexion"]["mean"] == 0.0448
    assert doc["settings"]["seeds"] == [0, 1] and doc["settings"]["batch"]["trials"] == 8
    assert doc["settings"]["time_scale"] == SCALE
    assert doc["timing"]["wall_time_s"] > 0.0
    out = capsys.readouterr().out
    assert "pd_full_gc" in out and "wall time" in out


def test_table3_refuses_bad_settings_before_running():
    with pytest.raises(table3.Table3Error, match="trials"):
        table3.run_table3(trials=0)
    with pytest.raises(table3.Table3Error, match="unknown methods"):
        table3.run_table3(trials=1, methods=("asmc",))
    with pytest.raises(table3.Table3Error, match="time_scale"):
        table3.run_table3(trials=1, time_scale=float("nan"))


def test_jobs_split_the_trials_over_processes_with_the_same_numbers():
    one = table3.run_table3(trials=2, time_scale=SCALE, jobs=1)
    three = table3.run_table3(trials=2, time_scale=SCALE, jobs=3)  # chunks of 3, 2 and 3 trials
    assert three.settings["batch"]["jobs"] == 3 and one.settings["batch"]["jobs"] == 1
    for method in table3.METHOD_NAMES:
        assert np.array_equal(one.rmse[method], three.rmse[method]), method
        assert one.safety[method] == three.safety[method]
    with pytest.raises(table3.Table3Error, match="jobs"):
        table3.run_table3(trials=1, jobs=0)


def test_batched_methods_equal_separate_runs_bit_for_bit():
    """One batch with per-trial rho and gravity = four separate runs, every recorded field."""
    gains = load_gains()
    seeds = (5,)
    kind, gravity, rho, all_seeds = table3.batch_layout(table3.METHOD_NAMES, seeds, gains)
    assert kind == "fsmc" and gravity == ("full", "none", "partial", "full")
    assert np.all(rho[0] == 0.0) and np.all(rho[1] == gains.rho)
    batch = run_task_offline(
        "drinking", kind, gravity, seeds=all_seeds, trial_gains={"rho": rho}, time_scale=SCALE, model=MODEL
    )
    for i, method in enumerate(table3.METHOD_NAMES):
        spec = table3.METHODS[method]
        alone = run_task_offline(
            "drinking", spec["controller"], spec["gravity"], seeds=seeds, time_scale=SCALE, model=MODEL
        )
        for name in RECORDED:
            assert np.array_equal(alone.fields[name][:, 0], batch.fields[name][:, i]), (method, name)


def _synthetic_states(rng, steps, batch):
    """A smooth random joint state sequence (rad, rad/s) shared by every controller."""
    base = np.array([0.2, -1.0, 1.2])
    t = np.arange(steps)[:, None, None] * 0.002
    phase = rng.uniform(0, 2 * np.pi, (1, batch, 3))
    q = base + 0.2 * np.sin(2.0 * t + phase)
    return q, 0.4 * np.cos(2.0 * t + phase)


class _Sine:
    def sample(self, t):
        q = np.array([0.25, -0.95, 1.25]) + 0.1 * np.sin([t, 1.3 * t, 0.7 * t])
        return q, np.zeros(3), np.zeros(3)


def test_controller_per_trial_gains_and_gravity_equal_separate_controllers():
    gains = load_gains()
    rng = np.random.default_rng(4)
    configs = [("pd", "full", np.zeros(3)), ("fsmc", "none", gains.rho), ("fsmc", "partial", 0.5 * gains.rho)]
    q, dq = _synthetic_states(rng, 400, len(configs))
    batched = JointController(
        MODEL,
        gains,
        controller="fsmc",
        gravity=tuple(c[1] for c in configs),
        batch_shape=(len(configs),),
        trial_gains={"rho": np.array([c[2] for c in configs])},
    )
    singles = []
    for kind, mode, rho in configs:
        singles.append(JointController(MODEL, gains.with_all(rho=rho), controller=kind, gravity=mode, batch_shape=(1,)))
    for c in [batched, *singles]:
        c.set_reference(_Sine())
    for k in range(q.shape[0]):
        out = batched.compute(k * 0.002, q[k], dq[k])
        for i, single in enumerate(singles):
            ref = single.compute(k * 0.002, q[k, i : i + 1], dq[k, i : i + 1])
            for name in ("effort_nm", "sliding_surface", "switching_control", "gravity_torque", "error_integral"):
                assert np.array_equal(getattr(out, name)[i], getattr(ref, name)[0]), (k, i, name)
    assert out.gravity_mode == "per_trial" and batched.gravity_mode == ("full", "none", "partial")


def test_per_trial_gravity_torque_equals_single_mode():
    comp = GravityCompensator(MODEL)
    rng = np.random.default_rng(0)
    q = rng.uniform([-0.3, -2.0, 0.0], [1.5, 1.0, 2.5], (6, 3))
    modes = ("none", "partial", "full", "full", "none", "partial")
    tau = comp.torque(q, modes)
    for i, mode in enumerate(modes):
        assert np.array_equal(tau[i], comp.torque(q[i], mode))
    assert np.all(tau[[0, 4]] == 0.0) and np.any(tau[2] != 0.0)
    with pytest.raises(ValueError, match="per-trial modes"):
        comp.torque(q[:2], modes)


def test_per_trial_configuration_is_validated_and_changes_nothing():
    gains = load_gains()
    with pytest.raises(ModeError, match="batch_shape"):
        JointController(MODEL, gains, gravity=("full", "none"), batch_shape=(3,))
    with pytest.raises(ModeError, match="unknown gravity"):
        JointController(MODEL, gains, gravity=("full", "half"), batch_shape=(2,))
    with pytest.raises(GainError, match=r"expected shape \(2, 3\)"):
        JointController(MODEL, gains, batch_shape=(2,), trial_gains={"rho": np.zeros((3, 3))})
    with pytest.raises(GainError, match="rho"):
        JointController(MODEL, gains, batch_shape=(2,), trial_gains={"rho": -np.ones((2, 3))})
    with pytest.raises(GainError, match="batched controller"):
        JointController(MODEL, gains, trial_gains={"rho": np.zeros(3)})
    ctrl = JointController(
        MODEL, gains, gravity=("full", "none"), batch_shape=(2,), trial_gains={"k1": np.ones((2, 3))}
    )
    with pytest.raises(ModeError):
        ctrl.set_mode(gravity=("full",))
    assert ctrl.gravity_mode == ("full", "none") and set(ctrl.trial_gains) == {"k1"}
    ctrl.set_gain_set(gains)  # one gain set for every trial ends the per-trial gains
    assert ctrl.trial_gains == {}
