"""Tests of the Section IV 2-DOF benchmark (PD, SMC, FSMC, ASMC on the Slotine-Li arm)."""

import json
import math

import numpy as np
import pytest

from exo_bringup.experiments import benchmark_2dof as bm
from exo_control import laws

# RK4 at 0.25 ms (2 steps per 0.5 ms sample) keeps the suite fast; the plant tests show
# halving the step changes amplitudes by far less than 1 % (the CLI default is 0.1 ms).
FAST = {"integration_step_s": 2.5e-4}
TOL = 0.25  # relative tolerance against the paper's "about" numbers


@pytest.fixture(scope="module")
def five_seconds():
    """All four methods, both cases, 5 s (the error maxima of the 10 s run occur before 5 s)."""
    settings = bm.BenchmarkSettings(duration_s=5.0, **FAST)
    runs = bm.simulate(bm.METHODS, bm.CASES, settings)
    return runs, {
        m: {c: bm.metrics(r["t"], r["error"], r["tau"], 1.0) for c, r in bc.items()} for m, bc in runs.items()
    }


def test_pd_reproduces_the_papers_joint_1_amplitudes(five_seconds):
    _, res = five_seconds
    # Paper: "about 0.04 rad" without and "about 0.09 rad" with the disturbance.
    assert res["pd"]["no_disturbance"]["amplitude_rad"][0] == pytest.approx(0.04, rel=TOL)
    assert res["pd"]["disturbance"]["amplitude_rad"][0] == pytest.approx(0.09, rel=TOL)
    # Measured 0.0399 and 0.0846 rad; much tighter than the tolerance (a regression check).
    assert res["pd"]["no_disturbance"]["amplitude_rad"][0] == pytest.approx(0.0399, abs=1e-3)
    assert res["pd"]["disturbance"]["amplitude_rad"][0] == pytest.approx(0.0846, abs=2e-3)


def test_pd_joint_2_comes_out_smaller_than_the_paper_says(five_seconds):
    _, res = five_seconds
    # Honest report: joint 2 gives about 0.018 / 0.065 rad, not the paper's 0.04 / 0.09.
    j2_clean = res["pd"]["no_disturbance"]["amplitude_rad"][1]
    j2_dist = res["pd"]["disturbance"]["amplitude_rad"][1]
    assert 0.012 < j2_clean < 0.025
    assert 0.05 < j2_dist < 0.08
    assert j2_clean < 0.75 * 0.04 and j2_dist < 0.9 * 0.09


def test_fsmc_with_the_papers_gains_is_not_significantly_better_than_pd(five_seconds):
    _, res = five_seconds
    # rho = 5 N m bounds the switching term against 100 N m of disturbance and ~50 N m of
    # inertial torque: the faithful FSMC stays within 5 % of PD (paper: "significantly" smaller).
    for case in bm.CASES:
        pd_amp = np.array(res["pd"][case]["amplitude_rad"])
        fsmc_amp = np.array(res["fsmc"][case]["amplitude_rad"])
        assert np.all(np.abs(fsmc_amp / pd_amp - 1.0) < 0.05), (case, pd_amp, fsmc_amp)
        assert res["fsmc"][case]["diverged"] is False


def test_asmc_stand_in_beats_pd_without_disturbance_but_not_the_papers_numbers(five_seconds):
    _, res = five_seconds
    asmc, pd = res["asmc"]["no_disturbance"]["amplitude_rad"], res["pd"]["no_disturbance"]["amplitude_rad"]
    assert asmc[0] < 0.7 * pd[0] and asmc[1] < pd[1]
    # The paper's ASMC reaches 0.0023 / 0.0048 rad; the recalled textbook gains do not.
    assert asmc[0] > 3 * 0.0023


def test_smc_chatters_and_fsmc_chatters_only_when_sampled_too_slowly(five_seconds):
    runs, _ = five_seconds

    def tv(run, lo=2.5, hi=3.0):
        m = (run["t"] >= lo) & (run["t"] < hi)
        return np.abs(np.diff(run["tau"][m], axis=0)).sum(axis=0) / (hi - lo)

    pd_tv = tv(runs["pd"]["no_disturbance"])
    # At T_s = 0.5 ms the boundary layer of FSMC (slope rho lambda / 2 = 500 N m s/rad on
    # S, which contains de) adds to kd = 400: (400 + 500) T_s / m_eff > 2 -> a +-5 N m limit cycle.
    assert tv(runs["fsmc"]["no_disturbance"])[1] > 20 * pd_tv[1]
    assert tv(runs["smc"]["no_disturbance"])[1] > 20 * pd_tv[1]
    # At T_s = 0.2 ms the same FSMC is smooth (close to the paper's continuous-time claim).
    fine = bm.simulate(
        ("pd", "fsmc"),
        ("no_disturbance",),
        bm.BenchmarkSettings(duration_s=3.0, control_period_s=2e-4, integration_step_s=2e-4),
    )
    fine_pd, fine_fsmc = tv(fine["pd"]["no_disturbance"]), tv(fine["fsmc"]["no_disturbance"])
    assert np.all(fine_fsmc < 1.5 * fine_pd), (fine_pd, fine_fsmc)


def test_one_millisecond_sampling_destabilises_joint_2_while_half_a_millisecond_is_stable(five_seconds):
    _, res = five_seconds
    slow = bm.simulate(
        ("pd",),
        ("no_disturbance",),
        bm.BenchmarkSettings(duration_s=1.0, control_period_s=1e-3, metrics_start_s=0.0, **FAST),
    )
    err = np.abs(slow["pd"]["no_disturbance"]["error"])
    # kd T_s / m_eff = 400 * 1e-3 / 0.19 = 2.06 > 2 at q2 = 0: joint 2 oscillates to > 0.5 rad.
    assert np.max(err[:, 1]) > 0.5
    assert res["pd"]["no_disturbance"]["amplitude_rad"][1] < 0.03


def test_law_output_goes_through_the_laws_and_matches_independent_forms():
    rng = np.random.default_rng(3)
    e, de, ie = rng.normal(0, 1e-3, (3, 50, 2))
    k1, k2, rho, lam = 600.0, 400.0, 5.0, 200.0
    u_pd = bm.law_output("pd", e, de, ie, k1, k2, rho, lam)
    np.testing.assert_allclose(u_pd, k1 * e + k2 * de)
    s = de + k1 * ie + k2 * e  # eq. (10), integral weighted by k1
    np.testing.assert_allclose(bm.law_output("smc", e, de, ie, k1, k2, rho, lam), u_pd + rho * np.sign(s))
    # Eq. (20) equals u_eq + rho tanh(lambda S / 2).
    np.testing.assert_allclose(
        bm.law_output("fsmc", e, de, ie, k1, k2, rho, lam), u_pd + rho * np.tanh(lam * s / 2), atol=1e-9
    )
    np.testing.assert_allclose(laws.sliding_surface(e, de, ie, k1, k2), s)
    with pytest.raises(bm.BenchmarkError, match="pd, smc and fsmc"):
        bm.law_output("asmc", e, de, ie, k1, k2, rho, lam)


def test_run_benchmark_writes_results_json_and_figures(tmp_path):
    res = bm.run_benchmark(tmp_path, duration_s=1.2, metrics_start_s=1.0, **FAST)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data == json.loads(json.dumps(res))
    for method in ("pd", "smc", "fsmc", "asmc"):
        for case in ("no_disturbance", "disturbance"):
            entry = data[method][case]
            for key in ("amplitude_rad", "rmse_rad", "torque_total_variation"):
                assert len(entry[key]) == 2 and all(math.isfinite(v) and v > 0 for v in entry[key])
            assert entry["rmse_rad"][0] <= entry["amplitude_rad"][0]
    assert data["paper"]["pd"]["disturbance"]["amplitude_rad"] == [0.09, 0.09]
    assert data["paper"]["asmc"]["no_disturbance"]["amplitude_rad"] == [0.0023, 0.0048]
    settings = data["settings"]
    assert settings["control_period_s"] == 5e-4 and settings["integration_step_s"] == 2.5e-4
    assert settings["friction"] == "coulomb_viscous"
    for name in ("fig4_no_disturbance.png", "fig5_disturbance.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_main_and_bad_settings(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = bm.main(
        ["--out", str(out), "--duration", "1.1", "--integration-step", "2.5e-4", "--methods", "pd", "--no-figures"]
    )
    assert rc == 0
    data = json.loads((out / "results.json").read_text())
    assert set(data) == {"pd", "paper", "settings"}
    assert "pd" in capsys.readouterr().out
    assert bm.main(["--out", str(out), "--integration-step", "3e-4", "--duration", "1.1"]) == 2
    assert "divide" in capsys.readouterr().err
    with pytest.raises(bm.BenchmarkError, match="unknown method"):
        bm.simulate(("lqr",), bm.CASES)
    with pytest.raises(bm.BenchmarkError, match="metrics_start_s"):
        bm.BenchmarkSettings(duration_s=1.0, metrics_start_s=1.0)
    with pytest.raises(bm.BenchmarkError, match="lam"):
        bm.run_benchmark(tmp_path, duration_s=1.5, gains={"lam": 0.0})
