"""The 2-DOF benchmark of Section IV (Figs. 4 and 5): PD, SMC, FSMC and ASMC on the Slotine-Li arm.

    exo experiment benchmark-2dof --out DIR
    python -m exo_bringup.experiments.benchmark_2dof --out DIR [--duration 10] ...

Writes DIR/results.json and one figure per case (DIR/fig4_no_disturbance.png,
DIR/fig5_disturbance.png) with the tracking error and the torque of each joint.

Methods (the paper's Section IV gains, both joints):

* ``pd``: u = kp e + kd de with kp = 600, kd = 400, i.e. eq. (13) u_eq with k1 = kp, k2 = kd.
* ``smc``: u = u_eq + rho sgn(S) (Theorem 1, eq. 16), rho = 5.
* ``fsmc``: rules (17)-(18) blended by the memberships (19) as in eq. (20), rho = 5,
  lambda = 200. S is eq. (10), S = de + k1 int(e) + k2 e, with the integral weighted by
  k1 = 600 (eq. 10, not the algorithm box's swapped gains).
* ``asmc``: the Slotine-Li adaptive sliding controller (exo_control.adaptive), the
  documented stand-in for the paper's unidentified reference [15], with the recalled
  textbook gains Lambda = 20 I, K_D = 100 I, Gamma = diag(0.03, 0.05, 0.1, 0.3), a_hat(0) = 0.

The PD/SMC/FSMC laws are evaluated only through exo_control.laws (sliding_surface,
equivalent_control, fuzzy_memberships, sign_switching_control); see :func:`law_output`.
u is applied directly as joint torque in N m (the paper's simulation has no driver gain).

Choices (also in docs/benchmark-2dof.md):

* Error e = q_d - q for PD/SMC/FSMC (algorithm box); the ASMC uses the textbook's q - q_d.
* The controller is sampled every T_s = 0.5 ms and held (zero-order hold); the plant is
  integrated with RK4 at 0.1 ms (exo_sim.two_link.simulate_closed_loop). T_s = 1 ms
  destabilises joint 2 with kd = 400 (kd T_s / m_eff = 2.06 > 2).
* de is the exact error rate dq_d - dq from the simulated velocity by default (the paper's
  simulation is continuous-time); ``--derivative difference`` uses the algorithm box's
  backward difference (e(k) - e(k-1)) / T_s instead.
* The integral is the algorithm box's sum e(k) T_s (current sample included), starting at 0.
* The arm starts at rest at q = 0 = q_ref(0) (dq_ref(0) != 0, so there is a start transient).
* Metrics use t >= 1 s (after the start transient; the paper discounts ASMC's first
  0.5 s): amplitude = max |e|, RMSE, and torque total variation = sum |u(k) - u(k-1)|
  divided by the time span (N m/s), a chattering measure.
* Friction reading "coulomb_viscous" (Fc sgn(dq) + v dq) by default, exact sgn.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from exo_control.adaptive import DEFAULT_GAMMA, DEFAULT_KD, DEFAULT_LAMBDA, AdaptiveSlidingModeController
from exo_control.names import CONTROLLERS
from exo_sim.two_link import (
    DISTURBANCE_AMPLITUDE_NM,
    FRICTION_READINGS,
    TwoLinkArm,
    reference_trajectory,
    regressor,
    simulate_closed_loop,
)

#: The benchmark runs every controller of the paper: here ASMC has the regressor it needs.
METHODS = CONTROLLERS
CASES = ("no_disturbance", "disturbance")
DERIVATIVES = ("velocity", "difference")

#: Section IV's gains, both joints: kp = k1 (N m/rad), kd = k2 (N m s/rad), rho (N m), lambda (s/rad).
PAPER_GAINS = {"k1": 600.0, "k2": 400.0, "rho": 5.0, "lam": 200.0}

#: What Section IV reports (error amplitudes read from the text, rad, [joint 1, joint 2]).
PAPER_RESULTS = {
    "pd": {"no_disturbance": {"amplitude_rad": [0.04, 0.04]}, "disturbance": {"amplitude_rad": [0.09, 0.09]}},
    "asmc": {
        "no_disturbance": {"amplitude_rad": [0.0023, 0.0048]},
        "disturbance": {"amplitude_rad": [0.0061, 0.01]},
        "note": "after severe oscillations in the first 0.5 s",
    },
    "fsmc": {
        "note": "tracking errors 'significantly reduced' compared with PD and ASMC; no number given; smooth torque"
    },
    "smc": {"note": "not simulated in the paper (Theorem 1 baseline added here)"},
}


class BenchmarkError(ValueError):
    """Invalid benchmark settings (method, duration, time steps, friction or derivative option)."""


@dataclass(frozen=True)
class BenchmarkSettings:
    """Everything that defines one benchmark run (units: s, N m, rad)."""

    duration_s: float = 10.0
    control_period_s: float = 5e-4
    integration_step_s: float = 1e-4
    friction: str = "coulomb_viscous"
    friction_smoothing_rad_s: float | None = None
    derivative: str = "velocity"
    metrics_start_s: float = 1.0
    disturbance_amplitude_nm: float = DISTURBANCE_AMPLITUDE_NM
    gains: dict = field(default_factory=lambda: dict(PAPER_GAINS))
    asmc_lambda: tuple = DEFAULT_LAMBDA
    asmc_kd: tuple = DEFAULT_KD
    asmc_gamma: tuple = DEFAULT_GAMMA
    asmc_a_hat0: tuple = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("duration_s", "control_period_s", "integration_step_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise BenchmarkError(f"{name} must be a positive time in s, got {value!r}")
        if not 0.0 <= self.metrics_start_s < self.duration_s:
            raise BenchmarkError(
                f"metrics_start_s ({self.metrics_start_s}) must lie in [0, duration_s = {self.duration_s})"
            )
        if self.friction not in FRICTION_READINGS + ("none",):
            raise BenchmarkError(f"friction must be one of {FRICTION_READINGS + ('none',)}, got {self.friction!r}")
        if self.derivative not in DERIVATIVES:
            raise BenchmarkError(f"derivative must be one of {DERIVATIVES}, got {self.derivative!r}")
        missing = {"k1", "k2", "rho", "lam"} - set(self.gains)
        if missing:
            raise BenchmarkError(f"gains lack {sorted(missing)}")
        for name in ("k1", "k2", "rho", "lam"):
            value = self.gains[name]
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise BenchmarkError(f"gain {name} must be a non-negative number, got {value!r}")
        if self.gains["lam"] <= 0.0:
            raise BenchmarkError("gain lam (lambda) must be positive")


# --------------------------------------------------------------------------- the laws
def _laws():
    """exo_control.laws, imported on first use (the module is owned by the control package)."""
    from exo_control import laws

    return laws


def law_output(method: str, error, error_rate, error_integral, k1, k2, rho, lam) -> np.ndarray:
    """u for "pd", "smc" or "fsmc" from the laws of exo_control.laws (N m here), shape (..., n).

    pd: eq. (13) u_eq = k1 e + k2 de. smc: u_eq + rho sgn(S) (eq. 16). fsmc: eq. (20),
    mu1 (u_eq + rho) + mu2 (u_eq - rho) with the memberships of eq. (19), S from eq. (10).
    """
    laws = _laws()
    u_eq = laws.equivalent_control(error, error_rate, k1, k2)
    if method == "pd":
        return u_eq
    s = laws.sliding_surface(error, error_rate, error_integral, k1, k2)
    if method == "smc":
        return u_eq + laws.sign_switching_control(s, rho)
    if method == "fsmc":
        mu1, mu2 = laws.fuzzy_memberships(s, lam)
        return mu1 * (u_eq + rho) + mu2 * (u_eq - rho)
    raise BenchmarkError(f"law_output handles pd, smc and fsmc, got {method!r}")


class SlidingLawPolicy:
    """Sampled PD / SMC / FSMC controller of the algorithm box for a batch of runs.

    Called once per T_s with (t, q, dq) (..., 2); keeps sum(e) T_s and the previous error.
    """

    def __init__(self, method: str, gains: dict, control_period_s: float, derivative: str = "velocity") -> None:
        if method not in _laws().CONTROLLER_KINDS:
            raise BenchmarkError(f"SlidingLawPolicy handles pd, smc and fsmc, got {method!r}")
        if derivative not in DERIVATIVES:
            raise BenchmarkError(f"derivative must be one of {DERIVATIVES}, got {derivative!r}")
        self.method = method
        self.k1, self.k2 = float(gains["k1"]), float(gains["k2"])
        self.rho, self.lam = float(gains["rho"]), float(gains["lam"])
        self.T_s = float(control_period_s)
        self.derivative = derivative
        self._integral = None
        self._prev_error = None

    def __call__(self, t, q, dq) -> np.ndarray:
        qd, dqd, _ = reference_trajectory(t)
        error = qd - q
        if self._integral is None:
            self._integral = np.zeros_like(error)
            self._prev_error = error  # no derivative kick at the first sample
        if self.derivative == "velocity":
            error_rate = dqd - dq
        else:
            error_rate = (error - self._prev_error) / self.T_s
        self._integral = self._integral + error * self.T_s
        self._prev_error = error
        return law_output(self.method, error, error_rate, self._integral, self.k1, self.k2, self.rho, self.lam)


class AdaptivePolicy:
    """The ASMC stand-in sampled every T_s (exo_control.adaptive) on the plant's regressor."""

    def __init__(self, settings: BenchmarkSettings, batch: int) -> None:
        a_hat0 = np.broadcast_to(np.asarray(settings.asmc_a_hat0, dtype=float), (batch, 4)).copy()
        self.controller = AdaptiveSlidingModeController(
            regressor,
            Lambda=settings.asmc_lambda,
            KD=settings.asmc_kd,
            Gamma=settings.asmc_gamma,
            a_hat0=a_hat0,
            T_s=settings.control_period_s,
        )

    def __call__(self, t, q, dq) -> np.ndarray:
        qd, dqd, ddqd = reference_trajectory(t)
        shape = q.shape
        return self.controller.step(
            t, q, dq, np.broadcast_to(qd, shape), np.broadcast_to(dqd, shape), np.broadcast_to(ddqd, shape)
        )


def make_policy(method: str, settings: BenchmarkSettings, batch: int):
    """The sampled controller for one method over ``batch`` runs."""
    if method == "asmc":
        return AdaptivePolicy(settings, batch)
    if method in _laws().CONTROLLER_KINDS:
        return SlidingLawPolicy(method, settings.gains, settings.control_period_s, settings.derivative)
    raise BenchmarkError(f"unknown method {method!r}; choose from {METHODS}")


# --------------------------------------------------------------------------- simulation
def simulate(methods=METHODS, cases=CASES, settings: BenchmarkSettings | None = None) -> dict:
    """Run every (method, case) pair in one batched closed-loop simulation.

    Returns {method: {case: {"t", "q", "dq", "tau", "q_ref", "error", "diverged"}}} with
    arrays over the controller samples (error = q_ref - q, rad; tau N m).
    """
    settings = settings or BenchmarkSettings()
    methods, cases = tuple(methods), tuple(cases)
    for m in methods:
        if m not in METHODS:
            raise BenchmarkError(f"unknown method {m!r}; choose from {METHODS}")
    for c in cases:
        if c not in CASES:
            raise BenchmarkError(f"unknown case {c!r}; choose from {CASES}")
    if not methods or not cases:
        raise BenchmarkError("need at least one method and one case")
    nc = len(cases)
    amp = np.array([settings.disturbance_amplitude_nm if c == "disturbance" else 0.0 for c in cases] * len(methods))
    arm = TwoLinkArm(
        friction=None if settings.friction == "none" else settings.friction,
        friction_smoothing_rad_s=settings.friction_smoothing_rad_s,
        disturbance_amplitude_nm=amp[:, None],
    )
    policies = [make_policy(m, settings, nc) for m in methods]

    def policy(t, q, dq):
        return np.concatenate(
            [p(t, q[i * nc : (i + 1) * nc], dq[i * nc : (i + 1) * nc]) for i, p in enumerate(policies)]
        )

    rows = len(methods) * nc
    result = simulate_closed_loop(
        arm,
        policy,
        settings.duration_s,
        settings.control_period_s,
        settings.integration_step_s,
        q0=np.zeros((rows, 2)),
        dq0=np.zeros((rows, 2)),
    )
    q_ref, _, _ = reference_trajectory(result.t)
    out = {}
    for i, m in enumerate(methods):
        out[m] = {}
        for j, c in enumerate(cases):
            r = i * nc + j
            q = result.q[:, r]
            out[m][c] = {
                "t": result.t,
                "q": q,
                "dq": result.dq[:, r],
                "tau": result.tau[:, r],
                "q_ref": q_ref,
                "error": q_ref - q,
                "diverged": bool(result.diverged[r]),
            }
    return out


def metrics(t, error, tau, start_s: float = 1.0) -> dict:
    """Per-joint amplitude max|e| (rad), RMSE (rad) and torque total variation (N m/s) for t >= start_s.

    A run that diverged (NaN samples) gets None entries and "diverged": True.
    """
    t = np.asarray(t)
    mask = t >= start_s - 1e-12
    e, u = np.asarray(error)[mask], np.asarray(tau)[mask]
    if e.shape[0] < 2:
        raise BenchmarkError(f"fewer than two samples after t = {start_s} s")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(u))):
        return {
            "amplitude_rad": [None, None],
            "rmse_rad": [None, None],
            "torque_total_variation": [None, None],
            "diverged": True,
        }
    span = t[mask][-1] - t[mask][0]
    return {
        "amplitude_rad": np.max(np.abs(e), axis=0).tolist(),
        "rmse_rad": np.sqrt(np.mean(e**2, axis=0)).tolist(),
        "torque_total_variation": (np.sum(np.abs(np.diff(u, axis=0)), axis=0) / span).tolist(),
        "diverged": False,
    }


# --------------------------------------------------------------------------- figures
_COLOURS = {"pd": "tab:blue", "smc": "tab:gray", "fsmc": "tab:red", "asmc": "tab:green"}
_ZORDER = {"smc": 1, "pd": 2, "asmc": 3, "fsmc": 4}
_LABELS = {"pd": "PD", "smc": "SMC (sgn)", "fsmc": "FSMC", "asmc": "ASMC (Slotine-Li)"}


def _limits(runs: dict, case: str, key: str, joint: int, after_s: float) -> tuple:
    values = np.concatenate([np.abs(bc[case][key][bc[case]["t"] >= after_s, joint]) for bc in runs.values()])
    finite = values[np.isfinite(values)]
    lim = float(finite.max()) if finite.size else 1.0
    return -1.15 * lim, 1.15 * lim


def plot_case(runs: dict, case: str, path: Path, title: str) -> None:
    """One figure like Fig. 4/5: tracking error and torque of both joints for every method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for method, by_case in runs.items():
        run = by_case[case]
        for j in range(2):
            kw = {"color": _COLOURS[method], "label": _LABELS[method], "lw": 0.8, "zorder": _ZORDER[method]}
            axes[0, j].plot(run["t"], run["error"][:, j], **kw)
            axes[1, j].plot(run["t"], run["tau"][:, j], **kw)
    for j in range(2):
        axes[0, j].set_title(f"joint {j + 1}")
        axes[0, j].set_ylabel("tracking error e = q_d - q (rad)")
        axes[1, j].set_ylabel("control torque (N m)")
        axes[1, j].set_xlabel("time (s)")
        # Axis limits from the data after the start (the first samples carry kd * dq_ref(0),
        # about 1000 N m, because the arm starts at rest); the clipped start is noted.
        axes[0, j].set_ylim(*_limits(runs, case, "error", j, 0.5))
        axes[1, j].set_ylim(*_limits(runs, case, "tau", j, 0.05))
        for ax in axes[:, j]:
            ax.grid(True, lw=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(title + " (axes clipped to t >= 0.5 s errors and t >= 0.05 s torques)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- entry points
def run_benchmark(
    out_dir,
    duration_s: float = 10.0,
    control_period_s: float = 5e-4,
    integration_step_s: float = 1e-4,
    friction: str = "coulomb_viscous",
    friction_smoothing_rad_s: float | None = None,
    derivative: str = "velocity",
    methods=METHODS,
    figures: bool = True,
    metrics_start_s: float = 1.0,
    gains: dict | None = None,
    asmc_kd=DEFAULT_KD,
    asmc_gamma=DEFAULT_GAMMA,
) -> dict:
    """Run the Section IV benchmark, write out_dir/results.json (and figures), return the results dict.

    results[method][case] = {amplitude_rad, rmse_rad, torque_total_variation, diverged}
    (per joint [j1, j2]; t >= metrics_start_s), plus "paper" (Section IV's numbers) and
    "settings" (time steps, friction reading, gains, wall time). ``gains`` overrides
    any of PAPER_GAINS (k1, k2, rho, lam); asmc_kd, asmc_gamma override the ASMC's
    recalled K_D and Gamma (defaults: the Section IV / textbook values).
    """
    merged = dict(PAPER_GAINS)
    unknown = set(gains or {}) - set(PAPER_GAINS)
    if unknown:
        raise BenchmarkError(f"unknown gains {sorted(unknown)}; allowed: {sorted(PAPER_GAINS)}")
    merged.update({k: float(v) for k, v in (gains or {}).items()})
    settings = BenchmarkSettings(
        gains=merged,
        asmc_kd=tuple(float(k) for k in np.broadcast_to(np.asarray(asmc_kd, dtype=float), (2,))),
        asmc_gamma=tuple(float(g) for g in asmc_gamma),
        duration_s=duration_s,
        control_period_s=control_period_s,
        integration_step_s=integration_step_s,
        friction=friction,
        friction_smoothing_rad_s=friction_smoothing_rad_s,
        derivative=derivative,
        metrics_start_s=metrics_start_s,
    )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    wall = time.perf_counter()
    runs = simulate(methods, CASES, settings)
    wall = time.perf_counter() - wall
    results: dict = {}
    for m, by_case in runs.items():
        results[m] = {c: metrics(r["t"], r["error"], r["tau"], settings.metrics_start_s) for c, r in by_case.items()}
    results["paper"] = PAPER_RESULTS
    results["settings"] = {
        **asdict(settings),
        "error_sign": "e = q_d - q (PD/SMC/FSMC); ASMC internally e = q - q_d",
        "initial_state": "q = 0, dq = 0 (rest at q_ref(0) = 0)",
        "integrator": "RK4 on the plant, controller sampled with zero-order hold",
        "model_form": "textbook (M11 = a1 + 2 a3 cos q2 + 2 a4 sin q2, C12 = -h (dq1 + dq2))",
        "torque_total_variation_unit": "N m/s (sum |u(k) - u(k-1)| over t >= metrics_start_s, divided by the span)",
        "wall_time_s": wall,
    }
    if figures:
        plot_case(
            runs,
            "no_disturbance",
            out_dir / "fig4_no_disturbance.png",
            "2-DOF benchmark without disturbance (cf. Fig. 4)",
        )
        plot_case(
            runs,
            "disturbance",
            out_dir / "fig5_disturbance.png",
            "2-DOF benchmark with d = 100 sin(1.6 pi t) N m (cf. Fig. 5)",
        )
    (out_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


def _format_table(results: dict) -> str:
    lines = [
        f"{'method':6s} {'case':15s} {'amp j1':>9s} {'amp j2':>9s} {'rmse j1':>9s} {'rmse j2':>9s} {'TV j1':>9s} {'TV j2':>9s}"
    ]
    for m in METHODS:
        if m not in results:
            continue
        for c in CASES:
            r = results[m][c]
            vals = r["amplitude_rad"] + r["rmse_rad"] + r["torque_total_variation"]
            cells = ["diverged".rjust(9) if v is None else f"{v:9.4f}" if abs(v) < 100 else f"{v:9.0f}" for v in vals]
            lines.append(f"{m:6s} {c:15s} " + " ".join(cells))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="exo experiment benchmark-2dof", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder (results.json and figures)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated time, s (default 10)")
    p.add_argument(
        "--control-period", type=float, default=5e-4, help="controller sampling period T_s, s (default 0.0005)"
    )
    p.add_argument("--integration-step", type=float, default=1e-4, help="RK4 step, s; must divide T_s (default 0.0001)")
    p.add_argument("--friction", choices=FRICTION_READINGS + ("none",), default="coulomb_viscous")
    p.add_argument(
        "--friction-smoothing", type=float, default=None, help="replace sgn(dq) by tanh(dq / EPS), EPS in rad/s"
    )
    p.add_argument("--derivative", choices=DERIVATIVES, default="velocity", help="error rate source")
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of " + ",".join(METHODS))
    p.add_argument(
        "--rho", type=float, default=PAPER_GAINS["rho"], help="SMC/FSMC switching amplitude, N m (default 5)"
    )
    p.add_argument("--lam", type=float, default=PAPER_GAINS["lam"], help="FSMC membership slope lambda (default 200)")
    p.add_argument(
        "--asmc-kd", type=float, default=DEFAULT_KD[0], help="ASMC K_D, N m s/rad, both joints (default 100)"
    )
    p.add_argument(
        "--asmc-gamma",
        default=",".join(str(g) for g in DEFAULT_GAMMA),
        help="ASMC Gamma diagonal, 4 comma-separated values",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    try:
        try:
            gamma = tuple(float(g) for g in args.asmc_gamma.split(","))
        except ValueError:
            raise BenchmarkError(f"--asmc-gamma: expected 4 comma-separated numbers, got {args.asmc_gamma!r}") from None
        results = run_benchmark(
            args.out,
            duration_s=args.duration,
            control_period_s=args.control_period,
            integration_step_s=args.integration_step,
            friction=args.friction,
            friction_smoothing_rad_s=args.friction_smoothing,
            derivative=args.derivative,
            methods=methods,
            figures=not args.no_figures,
            gains={"rho": args.rho, "lam": args.lam},
            asmc_kd=args.asmc_kd,
            asmc_gamma=gamma,
        )
    except (BenchmarkError, ValueError) as exc:
        print(f"benchmark-2dof: {exc}", file=sys.stderr)
        return 2
    print(_format_table(results))
    print(f"wrote {Path(args.out) / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
