"""PD, sliding mode and PD-based fuzzy sliding mode control laws (paper section III). ROS-free.

Teng, Gull, Bai (2020), eqs. (9)-(20) and the algorithm box "Fuzzy Sliding Mode Control for
Each Joint". Every function broadcasts over arrays shaped (..., n): n joints last, any leading
batch dimensions (trials) first; gains are (n,) arrays or scalars.

Units: angles rad, rates rad/s, integrals rad s, time s. The law output u, the equivalent
control u_eq, the switching control u_s and the amplitude rho are in the paper's (unstated)
unit of u, read by this project as motor-driver command units ("driver units"); the joint
torque is command_gain_nm_per_unit * u (see exo_control.controller). k1 is in units/rad,
k2 in units s/rad, lambda in 1/(unit of S).

Choices the paper leaves open (also in the package README):

* Error sign: e = q_d - q, as in the algorithm box (eq. (9) prints e = q - q_d). With
  u = k1 e + k2 de applied as a torque, only this sign drives q toward q_d.
* Sliding surface and equivalent control: eqs. (10) and (13), S = de + k1 int(e) + k2 e and
  u_eq = k1 e + k2 de. The algorithm box swaps k1 and k2 in both lines; (10)/(13) are the
  pair the Lyapunov argument (14)-(15) uses, and Table II's k1 = kp, k2 = kd matches (13).
* Discretisation: the algorithm box's integral sum(e) * T_s (the current sample included)
  and backward-difference derivative (e(k) - e(k-1)) / T_s with the nominal T_s.
* Start and reset: the box initialises e(0) = 0, which makes the first derivative
  e(1)/T_s (a "derivative kick" of k2 e(1) / T_s). Here reset() sets the previous error to
  the current one, so the first derivative is 0, and clears the integral.
* Derivative source "velocity" (optional): de = dq_d - dq from the measured joint velocity,
  for when a velocity measurement better than the backward difference exists.
* sgn(0) = 0 in the classical SMC (eq. 16), as numpy.sign.
* "pd" is rho = 0 (the paper's tuning step 1, "FSMC can be regarded as PD control if rho
  is selected as 0"): u = u_eq, u_s = 0. The FSMC blend is evaluated so that with rho = 0
  it returns u_eq bit for bit (see fuzzy_switching_blend), so "pd" and "fsmc" with rho = 0
  give identical output.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Control laws this module implements (ASMC lives in exo_control.adaptive).
CONTROLLER_KINDS = ("pd", "smc", "fsmc")
#: Where the error rate comes from.
DERIVATIVE_SOURCES = ("difference", "velocity")


class LawError(ValueError):
    """Invalid law configuration, gains or input shapes; the law's state is unchanged."""


def sliding_surface(error, error_rate, error_integral, k1, k2):
    """Eq. (10): S = de/dt + k1 * int(e) + k2 * e.

    error (rad), error_rate (rad/s), error_integral (rad s), arrays (..., n); k1 (units/rad),
    k2 (units s/rad) broadcast over the last axis. Returns S (rad/s), shape (..., n).
    """
    return error_rate + k1 * error_integral + k2 * error


def equivalent_control(error, error_rate, k1, k2):
    """Eq. (13): u_eq = k1 * e + k2 * de/dt (the PD part), in driver units, shape (..., n)."""
    return k1 * error + k2 * error_rate


def fuzzy_memberships(S, lam):
    """Eq. (19): mu1 = 1 / (1 + exp(-lambda S)), mu2 = 1 / (1 + exp(lambda S)).

    Returns (mu1, mu2), each shaped like lambda * S, in [0, 1]. Evaluated through
    exp(-|lambda S|), which never overflows, so any finite or infinite S is safe and raises
    no floating-point warning: mu1 -> 1 as lambda S -> +inf, mu1 -> 0 as lambda S -> -inf.
    A NaN in S gives NaN memberships (caught downstream by the safety supervisor).
    """
    with np.errstate(over="ignore"):
        x = np.multiply(lam, S)
    z = np.exp(-np.abs(x))
    big = 1.0 / (1.0 + z)  # the membership of the rule the sign of S favours
    small = z * big  # = 1 / (1 + exp(|lambda S|))
    positive = x >= 0.0
    return np.where(positive, big, small), np.where(positive, small, big)


def fuzzy_rule_outputs(u_eq, rho):
    """Rules (17)-(18): if S is positive, u1 = u_eq + rho; if S is negative, u2 = u_eq - rho."""
    return u_eq + rho, u_eq - rho


def fuzzy_switching_blend(mu1, mu2, u1, u2):
    """Eq. (20): u = mu1(S) u1 + mu2(S) u2, the T-S blend of the two rule outputs.

    Evaluated as the membership-weighted mean u2 + w1 (u1 - u2), w1 = mu1 / (mu1 + mu2),
    which is eq. (20) exactly since mu1 + mu2 = 1 (eq. 19), and has the property a mean must
    have in floating point too: equal rule outputs (rho = 0) blend to exactly themselves, so
    FSMC with rho = 0 is PD bit for bit. (mu1 u1 + mu2 u2 evaluated literally is off by one
    rounding in about a third of the cases.) Algebraically the result is
    u_eq + rho * tanh(lambda S / 2): a boundary-layer sliding mode controller with slope
    rho * lambda / 2 at S = 0; computed here in the paper's rule form, not through tanh.
    """
    return u2 + (mu1 / (mu1 + mu2)) * (u1 - u2)


def sign_switching_control(S, rho):
    """Eq. (16): u_s = rho * sgn(S), the classical (chattering) switching control; sgn(0) = 0."""
    return rho * np.sign(S)


@dataclass(frozen=True, slots=True)
class LawOutput:
    """One step of a law; every array has the state's shape (..., n).

    error (rad), error_rate (rad/s), error_integral (rad s), sliding_surface (rad/s);
    equivalent_control, switching_control and u in driver units (u = u_eq + u_s);
    mu1: membership of rule (17) (reported for every kind; it weights u only in "fsmc").
    """

    error: np.ndarray
    error_rate: np.ndarray
    error_integral: np.ndarray
    sliding_surface: np.ndarray
    equivalent_control: np.ndarray
    switching_control: np.ndarray
    mu1: np.ndarray
    u: np.ndarray


def _gain_vector(value, name: str, n: int | None) -> np.ndarray:
    """A gain as an (n,) array over joints, or (..., n) per trial (leading batch axes)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise LawError(f"{name}: expected numbers, got {value!r}") from None
    if n is not None:
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        elif arr.shape[-1] != n:
            raise LawError(f"{name}: expected {n} values (one per joint) on the last axis, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise LawError(f"{name}: every value must be finite, got {arr.tolist()}")
    return np.atleast_1d(arr)


class SlidingModeLaw:
    """Stateful discrete controller of the algorithm box, per joint and vectorised over trials.

    kind: "pd" (rho = 0, u = u_eq, eq. 13), "smc" (u = u_eq + rho sgn(S), eqs. 11, 16) or
    "fsmc" (rules 17-18, memberships 19, blend 20). Gains k1 (units/rad), k2 (units s/rad),
    rho (units) and lam (lambda, 1/(rad/s)) are per joint, shape (n,). sampling_time_s is the
    algorithm box's T_s (s). derivative: "difference" (default, the algorithm box:
    de = (e(k) - e(k-1)) / T_s) or "velocity" (de = dq_d - dq, needs dq_measured in step()).

    State: the previous error and the error integral, shaped like the first step's error
    (..., n) (a leading batch of trials is allowed).

    Per-trial gains: k1, k2, rho and lam may also be (B, n) arrays (k1's last axis sets n),
    one row per trial of a (B, n) state, so one batched law runs trials with different
    gains (e.g. PD as rho = 0 beside FSMC). Every operation is elementwise, so a
    trial's numbers are those of a law built with that trial's (n,) row alone (tested).
    The arrays must broadcast against the state; set_gains accepts the same shapes.
    """

    def __init__(self, kind, k1, k2, rho, lam, sampling_time_s, derivative="difference"):
        if kind not in CONTROLLER_KINDS:
            raise LawError(f"unknown controller kind {kind!r}; choose from {', '.join(CONTROLLER_KINDS)}")
        if derivative not in DERIVATIVE_SOURCES:
            raise LawError(f"unknown derivative source {derivative!r}; choose from {', '.join(DERIVATIVE_SOURCES)}")
        try:
            ts = float(sampling_time_s)
        except (TypeError, ValueError):
            raise LawError(f"sampling_time_s: expected a number, got {sampling_time_s!r}") from None
        if not np.isfinite(ts) or ts <= 0.0:
            raise LawError(f"sampling_time_s: must be positive and finite, got {sampling_time_s!r}")
        n = _gain_vector(k1, "k1", None).shape[-1]
        gains = self._validated(n, k1, k2, rho, lam)
        self._kind = kind
        self._derivative = derivative
        self._ts = ts
        self._n = n
        self._k1, self._k2, self._rho, self._lam = gains
        self._prev_error: np.ndarray | None = None
        self._integral: np.ndarray | None = None
        self._last: LawOutput | None = None

    # ----------------------------------------------------------------- configuration
    @staticmethod
    def _validated(n, k1, k2, rho, lam):
        out = []
        for name, value in (("k1", k1), ("k2", k2), ("rho", rho), ("lam", lam)):
            arr = _gain_vector(value, name, n)
            if name == "lam":
                if np.any(arr <= 0.0):
                    raise LawError(f"lam: must be > 0 on every joint, got {arr.tolist()}")
            elif np.any(arr < 0.0):
                raise LawError(f"{name}: must be >= 0 on every joint, got {arr.tolist()}")
            arr.setflags(write=False)
            out.append(arr)
        return tuple(out)

    @property
    def kind(self) -> str:
        return self._kind

    @kind.setter
    def kind(self, value: str) -> None:
        if value not in CONTROLLER_KINDS:
            raise LawError(f"unknown controller kind {value!r}; choose from {', '.join(CONTROLLER_KINDS)}")
        self._kind = value

    @property
    def derivative(self) -> str:
        return self._derivative

    @property
    def sampling_time_s(self) -> float:
        return self._ts

    @property
    def n_joints(self) -> int:
        return self._n

    @property
    def gains(self) -> dict:
        """Current gains {"k1", "k2", "rho", "lam"} as read-only (n,) arrays."""
        return {"k1": self._k1, "k2": self._k2, "rho": self._rho, "lam": self._lam}

    def set_gains(self, k1=None, k2=None, rho=None, lam=None) -> None:
        """Replace some gains (each (n,) or scalar); all are validated before any is applied."""
        new = self._validated(
            self._n,
            self._k1 if k1 is None else k1,
            self._k2 if k2 is None else k2,
            self._rho if rho is None else rho,
            self._lam if lam is None else lam,
        )
        self._k1, self._k2, self._rho, self._lam = new

    # ----------------------------------------------------------------- state
    @property
    def error_integral(self) -> np.ndarray | None:
        """sum(e) * T_s (rad s), or None before the first step/reset."""
        return None if self._integral is None else self._integral.copy()

    @property
    def last_output(self) -> LawOutput | None:
        return self._last

    def reset(self, q_desired, q_measured) -> None:
        """Clear the integral and set the previous error to the current one (no derivative kick)."""
        error = np.asarray(q_desired, dtype=float) - np.asarray(q_measured, dtype=float)
        if error.ndim == 0 or error.shape[-1] != self._n:
            raise LawError(f"reset: expected arrays (..., {self._n}), got shape {error.shape}")
        if not np.all(np.isfinite(error)):
            raise LawError("reset: q_desired and q_measured must be finite")
        self._prev_error = error
        self._integral = np.zeros_like(error)
        self._last = None

    def seed_integral_for_zero_surface(self) -> None:
        """Set the integral so that S = 0 at the last step (bumpless start of a switching law).

        With S = 0 the switching term of "smc"/"fsmc" vanishes, so the next output equals
        the PD output u_eq. Where k1 = 0 the integral cannot move S and is cleared instead.
        """
        if self._last is None:
            return
        last = self._last
        k1 = self._k1
        with np.errstate(divide="ignore", invalid="ignore"):
            seeded = -(last.error_rate + self._k2 * last.error) / k1
        self._integral = np.where(k1 > 0.0, seeded, 0.0)

    def step(self, q_desired, q_measured, dq_desired=None, dq_measured=None) -> LawOutput:
        """One sample k of the algorithm box; returns the LawOutput (driver units for u).

        q_desired, q_measured: (..., n) rad. dq_desired, dq_measured (rad/s) are used only
        with derivative="velocity" (dq_desired defaults to 0). The first call after
        construction performs reset(q_desired, q_measured) implicitly.
        """
        error = np.asarray(q_desired, dtype=float) - np.asarray(q_measured, dtype=float)
        if error.ndim == 0 or error.shape[-1] != self._n:
            raise LawError(f"step: expected arrays (..., {self._n}), got shape {error.shape}")
        if self._prev_error is None:
            self._prev_error = error
            self._integral = np.zeros_like(error)
        elif error.shape != self._prev_error.shape:
            raise LawError(
                f"step: shape {error.shape} differs from the state's {self._prev_error.shape}; reset() first"
            )
        if self._derivative == "difference":
            error_rate = (error - self._prev_error) / self._ts
        else:
            if dq_measured is None:
                raise LawError('step: derivative="velocity" needs dq_measured')
            dq_d = 0.0 if dq_desired is None else np.asarray(dq_desired, dtype=float)
            error_rate = np.broadcast_to(dq_d - np.asarray(dq_measured, dtype=float), error.shape)
        integral = self._integral + error * self._ts
        s = sliding_surface(error, error_rate, integral, self._k1, self._k2)
        u_eq = equivalent_control(error, error_rate, self._k1, self._k2)
        mu1, mu2 = fuzzy_memberships(s, self._lam)
        if self._kind == "smc":
            u_s = sign_switching_control(s, self._rho)
            u = u_eq + u_s
        elif self._kind == "fsmc":
            u1, u2 = fuzzy_rule_outputs(u_eq, self._rho)
            u = fuzzy_switching_blend(mu1, mu2, u1, u2)
            u_s = u - u_eq
        else:
            u_s = np.zeros_like(u_eq)
            u = u_eq
        self._prev_error = error
        self._integral = integral
        out = LawOutput(error, error_rate, integral, s, u_eq, u_s, mu1, u)
        self._last = out
        return out
