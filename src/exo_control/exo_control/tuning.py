"""The paper's tuning procedure as an algorithm (end of section III). ROS-free.

"1: Select PD control strategy, i.e., let rho = 0, and tune PD control using classical
Nichols-Ziegler method, upon which control gains k1 and k2 are obtained. 2: Select the FSMC
control strategy, i.e., let rho > 0, and use the same gains k1 and k2 acquired from the above
PD control. Then increase rho gradually from a smaller value in tuning until an optimum
trajectory tracking is achieved."

The plant is abstract: evaluate(gains: GainSet) -> Response runs one closed-loop experiment
with those gains (the simulator, plugged in later; a toy plant in the tests) and returns the
tracking error trace per joint. Stage 1 needs the trace (oscillation analysis); stage 2 only
the per-joint RMSE, so evaluate may also return a plain (n,) array of RMSE (rad) there.

Stage 1, per joint (the others keep their current k1, k2; rho = 0 on every joint):
  * ultimate gain search: kd = k2 = 0, kp = k1 raised geometrically (x kp_factor) from
    kp_start until the oscillation no longer decays (growth per period >= 1);
  * refinement: bisection in log kp between the last decaying and the first sustained/growing
    gain until they are within rel_tol; Ku is interpolated where the growth per period
    crosses 1 (log-linear), Tu is the mean oscillation period of the two bracketing trials (s);
  * classic Ziegler-Nichols PD rule: kp = 0.8 Ku, kd = kp Tu / 8 (k1 = kp, k2 = kd, eq. 13).
Stage 2, per joint: rho = rho_start, rho_start + rho_step, ... while the joint's RMSE improves
by more than min_improvement (relative); stop after `patience` steps without improvement or at
rho_max; keep the best rho. lambda is not tuned (the paper does not say how; Table II uses 2).

Oscillation detection (analyse_oscillation): the trace's offset (mean of its second half) is
removed; zero crossings are located by linear interpolation; the amplitude of each half-cycle
is its largest |e| between crossings; the growth per period is exp(2 * slope) of a
least-squares line through log amplitude against half-cycle index (first half-cycle, the
transient, dropped). A trace with fewer than min_crossings crossings does not oscillate
(growth 0); a non-finite trace counts as growing without bound (growth inf).

Safety: the ultimate-gain search drives the loop to sustained oscillation; run it against the
simulator, never on a person.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .gains import GainSet


class TuningError(RuntimeError):
    """The procedure cannot continue (no oscillation below kp_max, unusable evaluate output)."""


@dataclass(frozen=True)
class Response:
    """One closed-loop experiment: time_s (T,) s and tracking error e = q_d - q (T, n) rad."""

    time_s: np.ndarray
    error: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.time_s, dtype=float)
        e = np.asarray(self.error, dtype=float)
        if e.ndim == 1:
            e = e[:, None]
        if t.ndim != 1 or e.ndim != 2 or e.shape[0] != t.shape[0]:
            raise TuningError(f"Response: time_s (T,) and error (T, n) expected, got {t.shape} and {e.shape}")
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "error", e)

    @property
    def rmse(self) -> np.ndarray:
        """Root mean square error per joint (rad); inf where the trace is not finite."""
        with np.errstate(over="ignore", invalid="ignore"):
            value = np.sqrt(np.mean(self.error**2, axis=0))
        return np.where(np.isfinite(value), value, np.inf)


@dataclass(frozen=True)
class Oscillation:
    """Result of analyse_oscillation: crossings count, period (s), growth per period."""

    zero_crossings: int
    period_s: float
    growth_per_period: float

    @property
    def sustained(self) -> bool:
        """Sustained or growing: growth per period >= 0.99 (the amplitude estimate's resolution).

        The ultimate-gain bisection itself brackets growth = 1 exactly (see decays).
        """
        return self.growth_per_period >= 0.99

    @property
    def decays(self) -> bool:
        """True when the oscillation (if any) dies out: growth per period < 1."""
        return self.growth_per_period < 1.0


@dataclass(frozen=True)
class TuningStep:
    """One experiment of the procedure, recorded in order.

    stage: "ultimate_gain_search", "ultimate_gain_bisection", "ziegler_nichols" or
    "rho_search"; joint: its name; gains: what was run; rmse: per joint (rad);
    oscillation: for stage 1 trials; note: a human-readable summary.
    """

    stage: str
    joint: str
    gains: GainSet
    rmse: np.ndarray
    oscillation: Oscillation | None
    note: str


@dataclass(frozen=True)
class TuningResult:
    """Final gains, every step, and Ku (units/rad) / Tu (s) per tuned joint."""

    gains: GainSet
    steps: tuple
    ultimate_gain: dict = field(default_factory=dict)
    ultimate_period_s: dict = field(default_factory=dict)


def analyse_oscillation(time_s, error, min_crossings: int = 4) -> Oscillation:
    """Zero crossings, period (s) and growth per period of one joint's error trace (T,)."""
    t = np.asarray(time_s, dtype=float)
    e = np.asarray(error, dtype=float)
    if e.shape != t.shape or e.ndim != 1:
        raise TuningError(f"analyse_oscillation: time_s and error must be (T,), got {t.shape}, {e.shape}")
    if not np.all(np.isfinite(e)):
        return Oscillation(0, math.nan, math.inf)
    x = e - np.mean(e[e.shape[0] // 2 :])
    scale = np.max(np.abs(x)) if x.size else 0.0
    if scale == 0.0:
        return Oscillation(0, math.nan, 0.0)
    sign = np.signbit(x)
    idx = np.nonzero(sign[1:] != sign[:-1])[0]  # crossing between idx and idx + 1
    if idx.size < min_crossings:
        return Oscillation(int(idx.size), math.nan, 0.0)
    frac = x[idx] / (x[idx] - x[idx + 1])
    crossings = t[idx] + frac * (t[idx + 1] - t[idx])
    period = 2.0 * float(np.mean(np.diff(crossings)))
    amplitudes = np.array([np.max(np.abs(x[a + 1 : b + 1])) for a, b in zip(idx[:-1], idx[1:], strict=True)])
    amplitudes = amplitudes[1:]  # drop the first half-cycle (the transient of the excitation)
    keep = amplitudes > 1e-12 * scale  # below this the crossings are rounding noise
    amplitudes = amplitudes[keep]
    if amplitudes.size < 2:
        return Oscillation(int(idx.size), period, 0.0)
    n = np.arange(amplitudes.size, dtype=float)
    slope = np.polyfit(n, np.log(amplitudes), 1)[0]  # log amplitude per half-cycle
    return Oscillation(int(idx.size), period, float(np.exp(2.0 * slope)))


def ziegler_nichols_pd(ultimate_gain: float, ultimate_period_s: float) -> tuple:
    """Classic Ziegler-Nichols PD rule: kp = 0.8 Ku, kd = kp Tu / 8. Returns (kp, kd)."""
    kp = 0.8 * float(ultimate_gain)
    return kp, kp * float(ultimate_period_s) / 8.0


def _run(evaluate, gains, need_trace):
    out = evaluate(gains)
    if isinstance(out, Response):
        return out, out.rmse
    if need_trace:
        raise TuningError("the ultimate-gain search needs evaluate() to return a Response (time_s, error trace)")
    rmse = np.asarray(out, dtype=float)
    if rmse.shape != (len(gains.joint_names),):
        raise TuningError(f"evaluate() must return a Response or ({len(gains.joint_names)},) RMSE, got {rmse.shape}")
    return None, np.where(np.isfinite(rmse), rmse, np.inf)


def find_ultimate_gain(
    evaluate: Callable,
    gains: GainSet,
    joint,
    kp_start: float = 1.0,
    kp_factor: float = 1.5,
    kp_max: float | None = None,
    rel_tol: float = 0.01,
    min_crossings: int = 4,
    record: list | None = None,
) -> tuple:
    """Stage 1a: the ultimate gain Ku (units/rad) and period Tu (s) of one joint.

    gains: the other joints' gains (rho is forced to 0 on all joints, k2 to 0 on this one).
    Raises TuningError if no sustained oscillation appears up to kp_max (default: the
    gain bounds' k1_max). Every experiment is appended to record (TuningStep).
    """
    index = gains.joint_index(joint)
    name = gains.joint_names[index]
    kp_max = gains.bounds.k1_max if kp_max is None else float(kp_max)
    if not (kp_start > 0.0 and kp_factor > 1.0 and kp_max >= kp_start and 0.0 < rel_tol < 1.0):
        raise TuningError("need kp_start > 0, kp_factor > 1, kp_max >= kp_start, 0 < rel_tol < 1")
    base = gains.with_all(rho=np.zeros(len(gains.joint_names)))
    record = [] if record is None else record

    def trial(kp, stage):
        g = base.with_joint(index, k1=kp, k2=0.0)
        response, rmse = _run(evaluate, g, need_trace=True)
        osc = analyse_oscillation(response.time_s, response.error[:, index], min_crossings)
        record.append(
            TuningStep(
                stage,
                name,
                g,
                rmse,
                osc,
                f"kp = {kp:.6g}: growth/period {osc.growth_per_period:.4g}, period {osc.period_s:.4g} s",
            )
        )
        return osc

    lo = None  # (kp, oscillation) decaying
    hi = None  # (kp, oscillation) sustained or growing
    kp = float(kp_start)
    while True:
        osc = trial(kp, "ultimate_gain_search")
        if not osc.decays:
            hi = (kp, osc)
            break
        lo = (kp, osc)
        if kp >= kp_max:
            raise TuningError(f"{name}: no sustained oscillation up to kp = {kp_max:g}; cannot find Ku")
        kp = min(kp * kp_factor, kp_max)
    if lo is None:
        raise TuningError(f"{name}: already oscillating at kp_start = {kp_start:g}; start lower")
    while hi[0] / lo[0] - 1.0 > rel_tol:
        mid = math.sqrt(lo[0] * hi[0])
        osc = trial(mid, "ultimate_gain_bisection")
        if not osc.decays:
            hi = (mid, osc)
        else:
            lo = (mid, osc)
    # Interpolate where log(growth) crosses 0, when both ends oscillate measurably.
    g_lo, g_hi = lo[1].growth_per_period, hi[1].growth_per_period
    ku = hi[0]
    if 0.0 < g_lo < 1.0 <= g_hi < math.inf:
        w = -math.log(g_lo) / (math.log(g_hi) - math.log(g_lo))
        ku = math.exp(math.log(lo[0]) + w * (math.log(hi[0]) - math.log(lo[0])))
    periods = [o.period_s for _, o in (lo, hi) if math.isfinite(o.period_s)]
    if not periods:
        raise TuningError(f"{name}: no oscillation period measured near Ku = {ku:g}")
    return ku, float(np.mean(periods))


def tune_rho(
    evaluate: Callable,
    gains: GainSet,
    joint,
    rho_start: float = 0.0,
    rho_step: float = 0.1,
    rho_max: float | None = None,
    min_improvement: float = 0.01,
    patience: int = 2,
    record: list | None = None,
) -> GainSet:
    """Stage 2 for one joint: raise rho by rho_step while its RMSE keeps improving.

    Stops after `patience` consecutive steps that do not lower the best RMSE by more than
    min_improvement (relative), or at rho_max (default: the bounds' rho_max). Returns gains
    with the best rho found on that joint.
    """
    index = gains.joint_index(joint)
    name = gains.joint_names[index]
    rho_max = gains.bounds.rho_max if rho_max is None else float(rho_max)
    if not (rho_start >= 0.0 and rho_step > 0.0 and rho_max >= rho_start and patience >= 1):
        raise TuningError("need rho_start >= 0, rho_step > 0, rho_max >= rho_start, patience >= 1")
    record = [] if record is None else record
    best_rho, best_rmse = None, math.inf
    stale = 0
    k = 0
    while True:
        rho = rho_start + k * rho_step
        if rho > rho_max + 1e-12 * max(1.0, rho_max):
            break
        rho = min(rho, rho_max)
        g = gains.with_joint(index, rho=rho)
        _, rmse = _run(evaluate, g, need_trace=False)
        value = float(rmse[index])
        improved = value < best_rmse * (1.0 - min_improvement)
        record.append(
            TuningStep(
                "rho_search",
                name,
                g,
                rmse,
                None,
                f"rho = {rho:.6g}: RMSE {value:.6g} rad" + (" (best)" if improved else ""),
            )
        )
        if improved:
            best_rho, best_rmse, stale = rho, value, 0
        else:
            if value < best_rmse:  # a marginal gain still counts as the best point
                best_rho, best_rmse = rho, value
            stale += 1
            if stale >= patience:
                break
        k += 1
    if best_rho is None:
        raise TuningError(f"{name}: every rho gave a non-finite RMSE")
    return gains.with_joint(index, rho=best_rho)


def tune_gains(
    evaluate: Callable,
    initial: GainSet,
    joints=None,
    kp_start: float = 1.0,
    kp_factor: float = 1.5,
    kp_max: float | None = None,
    rel_tol: float = 0.01,
    rho_start: float = 0.0,
    rho_step: float = 0.1,
    rho_max: float | None = None,
    min_improvement: float = 0.01,
    patience: int = 2,
) -> TuningResult:
    """The whole procedure: ZN PD on each joint (rho = 0), then the rho search on each joint.

    initial: starting gains (the joints not yet tuned keep their k1, k2 while another is
    tuned); joints: names or indices to tune (default all). Returns a TuningResult with
    every experiment in order.
    """
    steps: list = []
    names = initial.joint_names if joints is None else [initial.joint_names[initial.joint_index(j)] for j in joints]
    gains = initial.with_all(rho=np.zeros(len(initial.joint_names)))
    ku_all, tu_all = {}, {}
    for name in names:
        ku, tu = find_ultimate_gain(evaluate, gains, name, kp_start, kp_factor, kp_max, rel_tol, record=steps)
        kp, kd = ziegler_nichols_pd(ku, tu)
        gains = gains.with_joint(name, k1=kp, k2=kd)
        ku_all[name], tu_all[name] = ku, tu
        _, rmse = _run(evaluate, gains, need_trace=False)
        steps.append(
            TuningStep(
                "ziegler_nichols",
                name,
                gains,
                rmse,
                None,
                f"Ku = {ku:.6g}, Tu = {tu:.6g} s -> kp = 0.8 Ku = {kp:.6g}, kd = kp Tu / 8 = {kd:.6g}",
            )
        )
    for name in names:
        gains = tune_rho(evaluate, gains, name, rho_start, rho_step, rho_max, min_improvement, patience, record=steps)
    return TuningResult(gains, tuple(steps), ku_all, tu_all)
