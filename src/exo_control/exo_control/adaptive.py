"""Adaptive sliding controller of Slotine and Li: the documented stand-in for the paper's ASMC (ROS-free).

The paper (Section IV) compares its FSMC with an "adaptive sliding mode control" from
its reference [15], which the text does not identify beyond "equivalent control + PID +
adaptive control, relying on the dynamic model, parameters as in [15]". The stand-in is
the adaptive sliding controller of Slotine and Li, *Applied Nonlinear Control* (1991),
Section 9.2 (Example 9.2 on the same two-link arm as the benchmark plant):

    e      = q - q_d                      (NOTE: opposite sign to the FSMC's e = q_d - q)
    s      = de/dt + Lambda e             (rad/s)
    qr_dot = qd_dot - Lambda e            (reference velocity, rad/s)
    qr_ddot = qd_ddot - Lambda de/dt      (rad/s^2)
    tau    = Y(q, qd, qr_dot, qr_ddot) a_hat - K_D s          (N m)
    a_hat_dot = -Gamma Y^T s                                   (parameter units / s)

where Y is the plant's regressor, M(q) qr_ddot + C(q, qd) qr_dot = Y a. With
V = 1/2 s^T M s + 1/2 a~^T Gamma^-1 a~ (a~ = a_hat - a) the continuous-time closed loop
on the exact plant gives dV/dt = -s^T K_D s <= 0 (uses skew-symmetry of dM/dt - 2C).

Sign convention: this module keeps the textbook's e = q - q_d (so that s, the regressor
and the adaptation law read exactly as in the book); the FSMC laws of laws.py use the
paper's algorithm-box sign e = q_d - q. Both produce a joint torque that drives q to q_d.

Gains: the textbook example's values are recalled (not verified against the book) as
Lambda = 20 I (1/s), K_D = 100 I (N m s/rad), Gamma = diag(0.03, 0.05, 0.1, 0.3), a_hat(0) = 0.
They are the defaults here (DEFAULT_LAMBDA, DEFAULT_KD, DEFAULT_GAMMA); any change made
for the benchmark is recorded in docs/benchmark-2dof.md.

Discretisation: :meth:`AdaptiveSlidingModeController.step` is called once per sampling
period T_s (s). It computes tau with the current a_hat and then advances a_hat by one
explicit Euler step, a_hat <- a_hat + T_s a_hat_dot (tau is held by the caller for T_s).
:meth:`AdaptiveSlidingModeController.law` is the pure continuous-time law (tau and
a_hat_dot for a given a_hat) for integrating controller and plant together.

Arrays: joint vectors (..., n), a_hat (..., p) with the same leading (batch) shape, the
regressor (..., n, p). Units: rad, rad/s, rad/s^2, N m.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: Recalled textbook gains (Slotine and Li Example 9.2; not verified): Lambda (1/s) per joint.
DEFAULT_LAMBDA = (20.0, 20.0)
#: K_D (N m s/rad) per joint.
DEFAULT_KD = (100.0, 100.0)
#: Adaptation gains Gamma, diagonal, for a = (a1, a2, a3, a4).
DEFAULT_GAMMA = (0.03, 0.05, 0.1, 0.3)


class AdaptiveControlError(ValueError):
    """Invalid gains, shapes or non-finite measurements given to the adaptive controller."""


@dataclass(frozen=True)
class AdaptiveLawOutput:
    """One evaluation of the law: tau (..., n) N m, a_hat_dot (..., p), s (..., n) rad/s, e (..., n) rad."""

    tau: np.ndarray
    a_hat_dot: np.ndarray
    s: np.ndarray
    e: np.ndarray


def _gain_matrix(value, size: int, name: str, positive_definite: bool = True) -> np.ndarray:
    """A scalar, a length-`size` diagonal or a (size, size) symmetric matrix -> (size, size)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = arr * np.eye(size)
    elif arr.shape == (size,):
        arr = np.diag(arr)
    if arr.shape != (size, size):
        raise AdaptiveControlError(
            f"{name} must be a scalar, {size} diagonal entries or a {size}x{size} matrix, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise AdaptiveControlError(f"{name} must be finite, got {arr.tolist()}")
    if not np.allclose(arr, arr.T):
        raise AdaptiveControlError(f"{name} must be symmetric, got {arr.tolist()}")
    if positive_definite and np.min(np.linalg.eigvalsh(arr)) <= 0.0:
        raise AdaptiveControlError(f"{name} must be positive definite, got {arr.tolist()}")
    return arr


class AdaptiveSlidingModeController:
    """Slotine-Li adaptive sliding controller (stand-in for the paper's ASMC [15]).

    regressor: callable Y(q, dq, dqr, ddqr) -> (..., n, p) with M ddqr + C dqr = Y a.
    Lambda (1/s), KD (N m s/rad): n-by-n positive definite (scalar or diagonal accepted).
    Gamma: p-by-p positive definite adaptation gain. a_hat0: initial estimate (p,) or
    (..., p) for a batch of independent controllers. T_s: sampling period in s. The
    number of joints n comes from Lambda (or KD); if both are scalars, n = 2.
    """

    def __init__(
        self,
        regressor: Callable[..., np.ndarray],
        Lambda=DEFAULT_LAMBDA,
        KD=DEFAULT_KD,
        Gamma=DEFAULT_GAMMA,
        a_hat0=(0.0, 0.0, 0.0, 0.0),
        T_s: float = 5e-4,
    ) -> None:
        if not callable(regressor):
            raise AdaptiveControlError("regressor must be a callable Y(q, dq, dqr, ddqr)")
        a_hat0 = np.array(a_hat0, dtype=float)
        if a_hat0.ndim < 1 or not np.all(np.isfinite(a_hat0)):
            raise AdaptiveControlError(f"a_hat0 must be a finite vector (p,) or batch (..., p), got {a_hat0!r}")
        try:
            T_s = float(T_s)
        except (TypeError, ValueError):
            raise AdaptiveControlError(f"T_s must be a number of seconds, got {T_s!r}") from None
        if not (math.isfinite(T_s) and T_s > 0.0):
            raise AdaptiveControlError(f"T_s must be a positive finite time in s, got {T_s!r}")
        # Number of joints from Lambda or KD; both scalar -> 2 (the benchmark arm).
        n = np.asarray(Lambda).shape[0] if np.ndim(Lambda) else np.asarray(KD).shape[0] if np.ndim(KD) else 2
        self.regressor = regressor
        self.Lambda = _gain_matrix(Lambda, n, "Lambda")
        self.KD = _gain_matrix(KD, n, "KD")
        self.Gamma = _gain_matrix(Gamma, a_hat0.shape[-1], "Gamma")
        self.n_joints = n
        self.n_params = a_hat0.shape[-1]
        self.T_s = T_s
        self._a_hat0 = a_hat0.copy()
        self._a_hat = a_hat0.copy()
        self._last_t: float | None = None

    # --- state -------------------------------------------------------------------------
    @property
    def a_hat(self) -> np.ndarray:
        """Current parameter estimate (copy), (..., p)."""
        return self._a_hat.copy()

    def reset(self, a_hat0=None) -> None:
        """Back to the initial estimate (or a new one of the same shape)."""
        if a_hat0 is not None:
            a_hat0 = np.array(a_hat0, dtype=float)
            if a_hat0.shape != self._a_hat0.shape or not np.all(np.isfinite(a_hat0)):
                raise AdaptiveControlError(f"a_hat0 must be finite with shape {self._a_hat0.shape}, got {a_hat0!r}")
            self._a_hat0 = a_hat0.copy()
        self._a_hat = self._a_hat0.copy()
        self._last_t = None

    # --- the law -----------------------------------------------------------------------
    def _joint(self, x, name: str) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.ndim < 1 or arr.shape[-1] != self.n_joints:
            raise AdaptiveControlError(f"{name} must have shape (..., {self.n_joints}), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise AdaptiveControlError(f"{name} contains non-finite values: {arr.tolist()}")
        return arr

    def law(self, q, dq, qd, dqd, ddqd, a_hat) -> AdaptiveLawOutput:
        """Continuous-time law: tau = Y a_hat - K_D s and a_hat_dot = -Gamma Y^T s (pure, no state change).

        q, qd rad; dq, dqd rad/s; ddqd rad/s^2 (all (..., n)); a_hat (..., p).
        """
        q, dq, qd, dqd, ddqd = (
            self._joint(x, name) for x, name in ((q, "q"), (dq, "dq"), (qd, "qd"), (dqd, "dqd"), (ddqd, "ddqd"))
        )
        a_hat = np.asarray(a_hat, dtype=float)
        if a_hat.ndim < 1 or a_hat.shape[-1] != self.n_params or not np.all(np.isfinite(a_hat)):
            raise AdaptiveControlError(f"a_hat must be finite with shape (..., {self.n_params}), got {a_hat.shape}")
        e = q - qd  # textbook sign (see module doc)
        de = dq - dqd
        s = de + e @ self.Lambda.T
        dqr = dqd - e @ self.Lambda.T
        ddqr = ddqd - de @ self.Lambda.T
        Y = np.asarray(self.regressor(q, dq, dqr, ddqr), dtype=float)
        if Y.shape[-2:] != (self.n_joints, self.n_params):
            raise AdaptiveControlError(
                f"regressor returned shape {Y.shape}, expected (..., {self.n_joints}, {self.n_params})"
            )
        tau = np.einsum("...ij,...j->...i", Y, a_hat) - s @ self.KD.T
        a_hat_dot = -np.einsum("ij,...kj,...k->...i", self.Gamma, Y, s)
        if not (np.all(np.isfinite(tau)) and np.all(np.isfinite(a_hat_dot))):
            raise AdaptiveControlError("adaptive law produced a non-finite torque or update")
        return AdaptiveLawOutput(tau=tau, a_hat_dot=a_hat_dot, s=s, e=e)

    def step(self, t, q, dq, qd, dqd, ddqd) -> np.ndarray:
        """One sampling period: tau (..., n) N m from the current a_hat, then a_hat += T_s a_hat_dot.

        t (s) must not decrease between calls (raises AdaptiveControlError and changes
        nothing otherwise, as for any invalid input).
        """
        t = float(t)
        if not math.isfinite(t):
            raise AdaptiveControlError(f"t must be finite, got {t!r}")
        if self._last_t is not None and t < self._last_t:
            raise AdaptiveControlError(f"time went backwards: t = {t} s after {self._last_t} s (call reset() first)")
        out = self.law(q, dq, qd, dqd, ddqd, self._a_hat)
        new_a_hat = self._a_hat + self.T_s * out.a_hat_dot
        if new_a_hat.shape != self._a_hat.shape:
            raise AdaptiveControlError(
                f"batch shape of the measurements {out.tau.shape[:-1]} does not match a_hat0 {self._a_hat.shape[:-1]}"
            )
        self._a_hat = new_a_hat
        self._last_t = t
        return out.tau
