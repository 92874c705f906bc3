"""Tests of exo_control.tuning against a toy plant whose ultimate gain is known in closed form.

Toy joint: inertia J, viscous damping b, motor lag tau_a (first order), i.e. the plant
G(s) = 1 / (s (J s + b) (tau_a s + 1)) from command to position. Under P control u = kp e
the characteristic polynomial is J tau_a s^3 + (J + b tau_a) s^2 + b s + kp; Routh gives the
ultimate gain Ku = b (J + b tau_a) / (J tau_a) and the oscillation frequency
w_u = sqrt(b / (J tau_a)), Tu = 2 pi / w_u. The controller is the real SlidingModeLaw sampled
at T_s with zero-order hold; the plant is discretised exactly (matrix exponential).
"""

import math

import numpy as np
import pytest

from exo_control.gains import GainBounds, GainSet
from exo_control.laws import SlidingModeLaw
from exo_control.tuning import (
    Response,
    TuningError,
    analyse_oscillation,
    find_ultimate_gain,
    tune_gains,
    tune_rho,
    ziegler_nichols_pd,
)

TS = 0.002
HORIZON = 4.0
STEP = 0.1  # rad, reference step at t = 0
J = np.array([0.5, 0.2, 0.1])
B = np.array([1.0, 1.0, 0.5])
TAU = np.array([0.05, 0.1, 0.05])
KU = B * (J + B * TAU) / (J * TAU)  # 22, 15, 12.5
TU = 2.0 * np.pi / np.sqrt(B / (J * TAU))  # 0.993, 0.889, 0.628 s
BOUNDS = GainBounds(k1_max=100.0, k2_max=20.0, rho_max=3.0, lam_max=200.0)
JOINTS = ("a", "b", "c")


def expm(a):
    """Matrix exponential by scaling and squaring with a Taylor series (small matrices)."""
    norm = np.max(np.sum(np.abs(a), axis=1))
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    a = a / 2**squarings
    out, term = np.eye(a.shape[0]), np.eye(a.shape[0])
    for k in range(1, 20):
        term = term @ a / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def discretised(j, b, tau):
    """ZOH discretisation of x = (q, v, torque): q' = v, v' = (T - b v + d) / J, T' = (u - T) / tau."""
    a = np.zeros((5, 5))
    a[0, 1] = 1.0
    a[1, 1], a[1, 2], a[1, 4] = -b / j, 1.0 / j, 1.0 / j  # column 4: constant load d
    a[2, 2], a[2, 3] = -1.0 / tau, 1.0 / tau  # column 3: command u
    e = expm(a * TS)
    return e[:3, :3], e[:3, 3], e[:3, 4]


PLANTS = [discretised(J[i], B[i], TAU[i]) for i in range(3)]
AD = np.stack([p[0] for p in PLANTS])  # (3, 3, 3)
BU = np.stack([p[1] for p in PLANTS])
BD = np.stack([p[2] for p in PLANTS])


class ToyEvaluate:
    """evaluate(gains) -> Response: a 0.1 rad step with the real FSMC law on three joints."""

    def __init__(self, load=(0.0, 0.0, 0.0)):
        self.load = np.asarray(load)
        self.calls = 0

    def __call__(self, gains):
        self.calls += 1
        law = SlidingModeLaw("fsmc", gains.k1, gains.k2, gains.rho, gains.lam, TS)
        steps = int(HORIZON / TS)
        x = np.zeros((3, 3))
        ref = np.full(3, STEP)
        errors = np.empty((steps, 3))
        for k in range(steps):
            out = law.step(ref, x[:, 0])
            errors[k] = out.error
            x = (AD @ x[:, :, None])[:, :, 0] + BU * out.u[:, None] + BD * self.load[:, None]
            if k % 100 == 0 and not np.max(np.abs(x)) < 1e6:  # unstable: stop early
                errors[k + 1 :] = np.nan
                break
        return Response(np.arange(steps) * TS, errors)


def initial_gains():
    return GainSet(
        JOINTS,
        k1=[1.0, 1.0, 1.0],
        k2=[0.2, 0.2, 0.2],
        rho=[0.0, 0.0, 0.0],
        lam=[2.0, 2.0, 2.0],
        sampling_time_s=TS,
        bounds=BOUNDS,
    )


def discrete_ultimate_gain(i):
    """Ku of the sampled loop from its eigenvalues (bisection on spectral radius = 1)."""
    ad, bu = AD[i], BU[i]
    lo, hi = 1.0, 100.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        closed = ad - np.outer(bu, [mid, 0.0, 0.0])
        if np.max(np.abs(np.linalg.eigvals(closed))) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def test_analyse_oscillation_measures_growth_and_period():
    t = np.arange(0.0, 10.0, 0.001)
    for sigma in (-0.3, 0.0, 0.2):
        osc = analyse_oscillation(t, 0.5 + np.exp(sigma * t) * np.sin(2 * np.pi * t / 0.8))
        assert osc.period_s == pytest.approx(0.8, rel=5e-3)
        assert osc.growth_per_period == pytest.approx(math.exp(sigma * 0.8), rel=0.02)
        assert osc.sustained == (sigma >= 0.0)
    decaying = analyse_oscillation(t, np.exp(-t))
    assert decaying.growth_per_period == 0.0 and not decaying.sustained
    blown = analyse_oscillation(t, np.where(t > 5, np.nan, t))
    assert blown.growth_per_period == math.inf and blown.sustained


def test_ziegler_nichols_pd_rule():
    kp, kd = ziegler_nichols_pd(20.0, 0.5)
    assert kp == pytest.approx(16.0) and kd == pytest.approx(16.0 * 0.5 / 8.0)


@pytest.fixture(scope="module")
def tuned():
    evaluate = ToyEvaluate(load=(0.6, 0.4, 0.2))
    result = tune_gains(evaluate, initial_gains(), kp_start=8.0, kp_factor=1.6, rel_tol=0.02, rho_step=0.5, patience=1)
    return result, evaluate


def test_ultimate_gain_and_period_match_the_closed_form(tuned):
    result, _ = tuned
    for i, name in enumerate(JOINTS):
        # Routh's continuous-time value; sampling with zero-order hold (half a sample of delay)
        # lowers the true Ku of the loop by 1.5-3 % at T_s = 2 ms ...
        assert result.ultimate_gain[name] == pytest.approx(KU[i], rel=0.04)
        assert result.ultimate_gain[name] < KU[i]
        # ... and the sampled loop's exact Ku (from its eigenvalues) is matched within 1 %.
        assert result.ultimate_gain[name] == pytest.approx(discrete_ultimate_gain(i), rel=0.01)
        assert result.ultimate_period_s[name] == pytest.approx(TU[i], rel=0.03)


def test_ziegler_nichols_gains_and_the_record(tuned):
    result, evaluate = tuned
    steps = result.steps
    assert len(steps) == evaluate.calls  # every experiment is recorded
    stages = [s.stage for s in steps]
    first_rho = stages.index("rho_search")
    assert all(st != "rho_search" for st in stages[:first_rho])
    assert all(st == "rho_search" for st in stages[first_rho:])
    for name in JOINTS:
        zn = [s for s in steps if s.stage == "ziegler_nichols" and s.joint == name]
        assert len(zn) == 1
        i = JOINTS.index(name)
        kp, kd = ziegler_nichols_pd(result.ultimate_gain[name], result.ultimate_period_s[name])
        assert zn[0].gains.k1[i] == pytest.approx(kp) and zn[0].gains.k2[i] == pytest.approx(kd)
        assert result.gains.k1[i] == pytest.approx(kp) and result.gains.k2[i] == pytest.approx(kd)
        # While searching Ku on a joint: kd = 0 there and rho = 0 everywhere.
        for s in steps:
            if s.joint == name and s.stage.startswith("ultimate"):
                assert s.gains.k2[i] == 0.0 and np.all(s.gains.rho == 0.0)


def test_rho_search_improves_on_pd_and_keeps_the_best(tuned):
    result, _ = tuned
    for i, name in enumerate(JOINTS):
        trials = [s for s in result.steps if s.stage == "rho_search" and s.joint == name]
        rhos = [s.gains.rho[i] for s in trials]
        rmse = np.array([s.rmse[i] for s in trials])
        assert rhos == sorted(rhos) and rhos[0] == 0.0
        assert np.all(np.diff(rhos) == pytest.approx(0.5))
        best = int(np.argmin(rmse))
        assert result.gains.rho[i] == rhos[best]
        assert rmse[best] < 0.95 * rmse[0]  # FSMC's integral action beats PD under the load
        # It stopped because tracking stopped improving (patience 1) or rho reached its bound.
        assert len(trials) - 1 - best <= 1 or rhos[-1] == BOUNDS.rho_max
        if rhos[-1] != BOUNDS.rho_max:
            assert rmse[-1] >= (1 - 0.01) * rmse[:-1].min()  # the last step did not improve by 1 %


def test_tune_rho_on_a_known_optimum_stops_after_patience():
    seen = []

    def evaluate(gains):
        seen.append(gains.rho[1])
        return np.array([1.0, (gains.rho[1] - 0.7) ** 2 + 0.01, 1.0])

    record = []
    out = tune_rho(evaluate, initial_gains(), "b", rho_step=0.1, patience=3, min_improvement=0.0, record=record)
    assert out.rho[1] == pytest.approx(0.7)
    assert seen == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
    assert len(record) == len(seen) and "(best)" in record[7].note


def test_no_oscillation_below_kp_max_is_an_error():
    def overdamped(gains):  # first-order error decay: never oscillates
        t = np.arange(0.0, 2.0, 0.01)
        return Response(t, np.exp(-np.outer(t, gains.k1)))

    with pytest.raises(TuningError, match="no sustained oscillation up to kp = 50"):
        find_ultimate_gain(overdamped, initial_gains(), "a", kp_start=1.0, kp_max=50.0)
    with pytest.raises(TuningError, match="needs evaluate"):
        find_ultimate_gain(lambda g: np.ones(3), initial_gains(), "a")
