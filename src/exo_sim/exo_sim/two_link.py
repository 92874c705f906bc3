"""The 2-DOF benchmark plant of the paper's Section IV / Appendix II (ROS-free).

The plant is the planar two-link arm of Slotine and Li, *Applied Nonlinear Control*
(1991), Example 9.1/9.2, which the paper adopts from its reference [15]. Eq. (21):

    tau = M(q) qdd + C(q, qd) qd + F(qd) + d(t)

with, for the inertial parameters a = (a1, a2, a3, a4) (kg m^2)

    a1 = I1 + m1 lc1^2 + Ie + me lce^2 + me l1^2
    a2 = Ie + me lce^2
    a3 = me l1 lce cos(delta_e)
    a4 = me l1 lce sin(delta_e)

    M11 = a1 + 2 a3 cos q2 + 2 a4 sin q2     (textbook; see "misprints" below)
    M12 = M21 = a2 + a3 cos q2 + a4 sin q2
    M22 = a2
    h   = a3 sin q2 - a4 cos q2
    C   = [[-h qd2, -h (qd1 + qd2)],
           [ h qd1,  0           ]]            (textbook; see "misprints" below)

Appendix II's physical parameters with delta_e = 30 deg and lce = 0.25 m reproduce the
printed a1..a4 = (2.745, 0.375, 0.433, 0.25) kg m^2 (a3 = 0.25 sqrt(3) = 0.4330).

Misprints in the paper (both kept selectable with ``form="printed"`` so a test can show
what is wrong with them):

* M11 is printed as a1 + 2 a3 cos q2 - 2 a4 sin q2. The textbook has + 2 a4 sin q2, and
  only that form makes dM/dt - 2C skew-symmetric (dM11/dt = -2 h qd2 needs it).
* C12 is printed as -h (qd1 - qd2). The textbook has -h (qd1 + qd2); with the printed
  entry the Coriolis torque does work (kinetic energy of the unforced, frictionless arm
  is not conserved) and dM/dt - 2C is not skew-symmetric.

Friction (eq. 21 prints ``diag(Fc) qd + sgn(qd) + diag(v) qd``): the default reading is
``"coulomb_viscous"``: F = Fc sgn(qd) + v qd (Coulomb level Fc = 5 N m, viscous v in
N m s/rad), the usual model and the one Appendix II's units (Fc in N m) support. The
literal reading ``"literal"``: F = Fc qd + sgn(qd) + v qd is selectable. ``sgn`` is the
exact sign function by default (sgn(0) = 0); ``friction_smoothing_rad_s = eps`` replaces it
by tanh(qd / eps), a smooth approximation for integrators that dislike discontinuities.

Disturbance: d(t) = 100 sin(1.6 pi t) N m on both joints (Section IV), entering eq. (21)
on the load side like friction.

Reference, eq. (22): q_ref = pi/6 (1 - cos 1.5 pi t + sin pi t, 1 - cos 2 pi t + sin 1.5 pi t)
rad with its analytic first and second derivatives.

Integration: the plant is continuous; :func:`simulate_closed_loop` integrates it with
classical RK4 at ``integration_step_s`` (default 0.1 ms) while the controller is sampled
every ``control_period_s`` (default 0.5 ms) and its output held (zero-order hold). The
control period matters: with kd = 400 N m s/rad and joint 2's effective inertia
det(M)/M11 = 0.19 kg m^2 at q2 = 0, a 1 ms period gives kd T_s / m_eff = 2.06 > 2 and
destabilises joint 2 even with the true velocity; 0.5 ms is stable.

Units: angles rad, velocities rad/s, torques N m, inertias kg m^2, time s. Arrays over
the two joints are the last axis (..., 2); leading batch axes broadcast.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

#: Inertial parameters a1..a4 (kg m^2) as printed in Appendix II.
PAPER_INERTIAL_PARAMETERS = (2.745, 0.375, 0.433, 0.25)
#: Disturbance of Section IV: amplitude (N m) and angular frequency (rad/s), both joints.
DISTURBANCE_AMPLITUDE_NM = 100.0
DISTURBANCE_OMEGA_RAD_S = 1.6 * math.pi

FRICTION_READINGS = ("coulomb_viscous", "literal")
MODEL_FORMS = ("textbook", "printed")


class TwoLinkError(ValueError):
    """Invalid input to the 2-DOF benchmark plant (shape, value or option); the message says which."""


@dataclass(frozen=True)
class TwoLinkParameters:
    """Physical parameters of Appendix II (Fig. 9), SI units.

    m1, me (kg): link 1 and the end link (link 2 with its load); l1 (m): link 1 length;
    lc1, lce (m): centre-of-mass distances; delta_e (rad): angle of the end link's centre
    of mass from the link axis (not printed in the paper; 30 deg reproduces a3, a4);
    I1, Ie (kg m^2): centroidal inertias; coulomb_nm (N m) and viscous_nm_s_rad
    (N m s/rad) per joint.
    """

    m1: float = 1.0
    me: float = 2.0
    l1: float = 1.0
    lc1: float = 0.5
    lce: float = 0.25
    delta_e_rad: float = math.radians(30.0)
    I1: float = 0.12
    Ie: float = 0.25
    coulomb_nm: tuple = (5.0, 5.0)
    viscous_nm_s_rad: tuple = (5.5, 2.7)

    def __post_init__(self) -> None:
        for name in ("m1", "me", "l1", "lc1", "lce", "I1", "Ie"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise TwoLinkError(f"TwoLinkParameters.{name} must be a positive finite number, got {value!r}")
        if not math.isfinite(self.delta_e_rad):
            raise TwoLinkError(f"TwoLinkParameters.delta_e_rad must be finite, got {self.delta_e_rad!r}")
        for name in ("coulomb_nm", "viscous_nm_s_rad"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (2,) or not np.all(np.isfinite(value)) or np.any(value < 0.0):
                raise TwoLinkError(f"TwoLinkParameters.{name} must be two non-negative numbers, got {value!r}")

    def inertial_parameters(self) -> np.ndarray:
        """a = (a1, a2, a3, a4) in kg m^2 (Slotine and Li Example 9.1)."""
        a1 = self.I1 + self.m1 * self.lc1**2 + self.Ie + self.me * self.lce**2 + self.me * self.l1**2
        a2 = self.Ie + self.me * self.lce**2
        a3 = self.me * self.l1 * self.lce * math.cos(self.delta_e_rad)
        a4 = self.me * self.l1 * self.lce * math.sin(self.delta_e_rad)
        return np.array([a1, a2, a3, a4])


def _joint_array(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim < 1 or arr.shape[-1] != 2:
        raise TwoLinkError(f"{name} must have shape (..., 2), got {arr.shape}")
    return arr


def _inertial(a) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise TwoLinkError(f"inertial parameters a must be 4 finite numbers (a1..a4, kg m^2), got {a!r}")
    return arr


def _form(form: str) -> str:
    if form not in MODEL_FORMS:
        raise TwoLinkError(f"form must be one of {MODEL_FORMS}, got {form!r}")
    return form


def mass_matrix(a, q, form: str = "textbook") -> np.ndarray:
    """Inertia matrix M(q) of eq. (21), (..., 2, 2) in kg m^2.

    ``form="textbook"``: M11 = a1 + 2 a3 cos q2 + 2 a4 sin q2 (used everywhere);
    ``form="printed"``: the paper's misprinted M11 = a1 + 2 a3 cos q2 - 2 a4 sin q2.
    """
    a1, a2, a3, a4 = _inertial(a)
    q = _joint_array(q, "q")
    c, s = np.cos(q[..., 1]), np.sin(q[..., 1])
    sign = 1.0 if _form(form) == "textbook" else -1.0
    m11 = a1 + 2.0 * a3 * c + sign * 2.0 * a4 * s
    m12 = a2 + a3 * c + a4 * s
    m22 = np.full_like(m11, a2)
    return np.stack([np.stack([m11, m12], axis=-1), np.stack([m12, m22], axis=-1)], axis=-2)


def coriolis_matrix(a, q, dq, form: str = "textbook") -> np.ndarray:
    """Coriolis/centrifugal matrix C(q, qd) of eq. (21), (..., 2, 2) in kg m^2/s.

    ``form="textbook"``: C12 = -h (qd1 + qd2); ``form="printed"``: C12 = -h (qd1 - qd2).
    """
    _, _, a3, a4 = _inertial(a)
    q = _joint_array(q, "q")
    dq = _joint_array(dq, "dq")
    h = a3 * np.sin(q[..., 1]) - a4 * np.cos(q[..., 1])
    h, d1, d2 = np.broadcast_arrays(h, dq[..., 0], dq[..., 1])
    c12 = -h * (d1 + d2) if _form(form) == "textbook" else -h * (d1 - d2)
    return np.stack([np.stack([-h * d2, c12], axis=-1), np.stack([h * d1, np.zeros_like(h)], axis=-1)], axis=-2)


def regressor(q, dq, dqr, ddqr) -> np.ndarray:
    """Slotine-Li regressor Y (..., 2, 4) with M(q) ddqr + C(q, dq) dqr = Y(q, dq, dqr, ddqr) a.

    a = (a1, a2, a3, a4) kg m^2; q rad, dq and dqr rad/s, ddqr rad/s^2 (all (..., 2));
    textbook M and C. Y has units rad/s^2 so that Y a is a torque in N m.
    """
    q, dq, dqr, ddqr = (_joint_array(x, n) for x, n in ((q, "q"), (dq, "dq"), (dqr, "dqr"), (ddqr, "ddqr")))
    q, dq, dqr, ddqr = np.broadcast_arrays(q, dq, dqr, ddqr)
    c, s = np.cos(q[..., 1]), np.sin(q[..., 1])
    d1, d2 = dq[..., 0], dq[..., 1]
    r1, r2 = dqr[..., 0], dqr[..., 1]
    rr1, rr2 = ddqr[..., 0], ddqr[..., 1]
    zero = np.zeros_like(c)
    row1 = [
        rr1,
        rr2,
        2.0 * c * rr1 + c * rr2 - s * d2 * r1 - s * (d1 + d2) * r2,
        2.0 * s * rr1 + s * rr2 + c * d2 * r1 + c * (d1 + d2) * r2,
    ]
    row2 = [zero, rr1 + rr2, c * rr1 + s * d1 * r1, s * rr1 - c * d1 * r1]
    return np.stack([np.stack(row1, axis=-1), np.stack(row2, axis=-1)], axis=-2)


def friction_torque(
    dq,
    coulomb_nm=(5.0, 5.0),
    viscous_nm_s_rad=(5.5, 2.7),
    reading: str = "coulomb_viscous",
    smoothing_rad_s: float | None = None,
) -> np.ndarray:
    """Joint friction F(qd) of eq. (21), (..., 2) in N m.

    ``"coulomb_viscous"`` (default): Fc sgn(qd) + v qd. ``"literal"``: Fc qd + sgn(qd) + v qd,
    the formula exactly as printed. sgn is exact unless ``smoothing_rad_s`` (rad/s) is given,
    in which case sgn(x) is replaced by tanh(x / smoothing_rad_s).
    """
    dq = _joint_array(dq, "dq")
    if reading not in FRICTION_READINGS:
        raise TwoLinkError(f"friction reading must be one of {FRICTION_READINGS}, got {reading!r}")
    if smoothing_rad_s is None:
        sgn = np.sign(dq)
    else:
        if not (math.isfinite(smoothing_rad_s) and smoothing_rad_s > 0.0):
            raise TwoLinkError(f"friction smoothing must be a positive velocity in rad/s, got {smoothing_rad_s!r}")
        sgn = np.tanh(dq / smoothing_rad_s)
    fc = np.asarray(coulomb_nm, dtype=float)
    v = np.asarray(viscous_nm_s_rad, dtype=float)
    if reading == "coulomb_viscous":
        return fc * sgn + v * dq
    return fc * dq + sgn + v * dq


def disturbance(t, amplitude_nm=DISTURBANCE_AMPLITUDE_NM, omega_rad_s: float = DISTURBANCE_OMEGA_RAD_S) -> np.ndarray:
    """Section IV's disturbance d(t) = amplitude sin(omega t) on both joints, (..., 2) in N m.

    ``amplitude_nm`` may be an array broadcasting against t (e.g. 0 or 100 per batch row).
    """
    t = np.asarray(t, dtype=float)
    value = np.asarray(amplitude_nm, dtype=float) * np.sin(omega_rad_s * t)
    return np.repeat(np.asarray(value)[..., None], 2, axis=-1)


def reference_trajectory(t):
    """Reference of eq. (22) and its analytic derivatives at times t (s).

    Returns (q_ref rad, dq_ref rad/s, ddq_ref rad/s^2), each of shape t.shape + (2,).
    """
    k = math.pi / 6.0
    w11, w12 = 1.5 * math.pi, math.pi  # joint 1: 1 - cos(1.5 pi t) + sin(pi t)
    w21, w22 = 2.0 * math.pi, 1.5 * math.pi  # joint 2: 1 - cos(2 pi t) + sin(1.5 pi t)
    if isinstance(t, (float, int, np.floating, np.integer)):  # scalar fast path (one call per sample)
        t = float(t)
        c11, s11, c12, s12 = math.cos(w11 * t), math.sin(w11 * t), math.cos(w12 * t), math.sin(w12 * t)
        c21, s21, c22, s22 = math.cos(w21 * t), math.sin(w21 * t), math.cos(w22 * t), math.sin(w22 * t)
        return (
            np.array([k * (1.0 - c11 + s12), k * (1.0 - c21 + s22)]),
            np.array([k * (w11 * s11 + w12 * c12), k * (w21 * s21 + w22 * c22)]),
            np.array([k * (w11 * w11 * c11 - w12 * w12 * s12), k * (w21 * w21 * c21 - w22 * w22 * s22)]),
        )
    t = np.asarray(t, dtype=float)
    q = np.stack([1.0 - np.cos(w11 * t) + np.sin(w12 * t), 1.0 - np.cos(w21 * t) + np.sin(w22 * t)], axis=-1)
    dq = np.stack(
        [w11 * np.sin(w11 * t) + w12 * np.cos(w12 * t), w21 * np.sin(w21 * t) + w22 * np.cos(w22 * t)], axis=-1
    )
    ddq = np.stack(
        [
            w11**2 * np.cos(w11 * t) - w12**2 * np.sin(w12 * t),
            w21**2 * np.cos(w21 * t) - w22**2 * np.sin(w22 * t),
        ],
        axis=-1,
    )
    return k * q, k * dq, k * ddq


@dataclass
class TwoLinkArm:
    """The plant of eq. (21) with Appendix II's parameters.

    ``friction``: "coulomb_viscous" (default) or "literal" (see module doc); ``None`` or
    ``"none"`` removes friction. ``friction_smoothing_rad_s``: None (exact sgn) or the tanh
    velocity scale. ``disturbance_amplitude_nm``: 0 (default, no disturbance) or 100 for
    Section IV's disturbed case; an array of shape (B, 1) gives one amplitude per batch
    row. ``form``: "textbook" (default, physically consistent) or "printed" (the paper's
    misprinted M11 and C12, for demonstration only).
    """

    params: TwoLinkParameters = field(default_factory=TwoLinkParameters)
    friction: str | None = "coulomb_viscous"
    friction_smoothing_rad_s: float | None = None
    disturbance_amplitude_nm: float | np.ndarray = 0.0
    disturbance_omega_rad_s: float = DISTURBANCE_OMEGA_RAD_S
    form: str = "textbook"

    def __post_init__(self) -> None:
        if self.friction == "none":
            self.friction = None
        if self.friction is not None and self.friction not in FRICTION_READINGS:
            raise TwoLinkError(f"friction must be one of {FRICTION_READINGS} or None, got {self.friction!r}")
        _form(self.form)
        amp = np.asarray(self.disturbance_amplitude_nm, dtype=float)
        if not np.all(np.isfinite(amp)):
            raise TwoLinkError(f"disturbance amplitude must be finite, got {self.disturbance_amplitude_nm!r}")
        if self.friction_smoothing_rad_s is not None and not (
            math.isfinite(self.friction_smoothing_rad_s) and self.friction_smoothing_rad_s > 0.0
        ):
            raise TwoLinkError(
                f"friction smoothing must be a positive velocity in rad/s, got {self.friction_smoothing_rad_s!r}"
            )
        self.a = self.params.inertial_parameters()
        self._fc = np.asarray(self.params.coulomb_nm, dtype=float)
        self._v = np.asarray(self.params.viscous_nm_s_rad, dtype=float)
        self._amp = amp
        self._a_float = tuple(float(x) for x in self.a)
        self._has_disturbance = bool(np.any(amp != 0.0))

    # --- terms of eq. (21) -------------------------------------------------------------
    def mass_matrix(self, q) -> np.ndarray:
        """M(q), (..., 2, 2) kg m^2."""
        return mass_matrix(self.a, q, self.form)

    def coriolis_matrix(self, q, dq) -> np.ndarray:
        """C(q, qd), (..., 2, 2) kg m^2/s."""
        return coriolis_matrix(self.a, q, dq, self.form)

    def friction_torque(self, dq) -> np.ndarray:
        """F(qd), (..., 2) N m (zero when friction is None)."""
        if self.friction is None:
            return np.zeros_like(_joint_array(dq, "dq"))
        return friction_torque(dq, self._fc, self._v, self.friction, self.friction_smoothing_rad_s)

    def disturbance(self, t) -> np.ndarray:
        """d(t), (..., 2) N m (amplitude per batch row broadcasts)."""
        return disturbance(t, self._amp, self.disturbance_omega_rad_s)

    def kinetic_energy(self, q, dq) -> np.ndarray:
        """1/2 qd^T M(q) qd, (...,) in J."""
        dq = _joint_array(dq, "dq")
        return 0.5 * np.einsum("...i,...ij,...j->...", dq, self.mass_matrix(q), dq)

    def inverse_dynamics(self, t, q, dq, ddq) -> np.ndarray:
        """tau of eq. (21) for given motion, (..., 2) N m."""
        ddq = _joint_array(ddq, "ddq")
        m = self.mass_matrix(q)
        c = self.coriolis_matrix(q, dq)
        return (
            np.einsum("...ij,...j->...i", m, ddq)
            + np.einsum("...ij,...j->...i", c, _joint_array(dq, "dq"))
            + self.friction_torque(dq)
            + self.disturbance(t)
        )

    def forward_dynamics(self, t, q, dq, tau) -> np.ndarray:
        """qdd = M^-1 (tau - C qd - F(qd) - d(t)), (..., 2) rad/s^2 (closed-form 2x2 solve); t scalar, s."""
        q, dq, tau = np.broadcast_arrays(_joint_array(q, "q"), _joint_array(dq, "dq"), _joint_array(tau, "tau"))
        return self._accel(t, q, dq, tau)

    def _state_derivative(self, t, x, tau) -> np.ndarray:
        # d/dt (q, qd) for the packed state x = (q1, q2, qd1, qd2), (..., 4).
        out = np.empty_like(x)
        out[..., :2] = x[..., 2:]
        out[..., 2:] = self._accel(t, x[..., :2], x[..., 2:], tau)
        return out

    def _accel(self, t, q, dq, tau) -> np.ndarray:
        # Hot path of the integrator (about 40 % of a benchmark run): no validation, one
        # ufunc per scalar operation on the batch, closed-form 2x2 solve (Cramer's rule).
        a1, a2, a3, a4 = self._a_float
        q2 = q[..., 1]
        c, s = np.cos(q2), np.sin(q2)
        d1, d2 = dq[..., 0], dq[..., 1]
        m12 = a3 * c + a4 * s + a2
        if self.form == "textbook":
            m11 = 2.0 * (m12 - a2) + a1
            cor1 = d2 * (2.0 * d1 + d2)  # -(C qd)_1 / h
        else:
            m11 = (2.0 * a3) * c - (2.0 * a4) * s + a1
            cor1 = d2 * (2.0 * d1 - d2)  # printed C12 = -h (qd1 - qd2)
        h = a3 * s - a4 * c
        rhs = tau
        if self.friction is not None:
            eps = self.friction_smoothing_rad_s
            sgn = np.sign(dq) if eps is None else np.tanh(dq / eps)
            if self.friction == "coulomb_viscous":
                rhs = rhs - (self._fc * sgn + self._v * dq)
            else:
                rhs = rhs - ((self._fc + self._v) * dq + sgn)
        if self._has_disturbance:
            rhs = rhs - self._amp * math.sin(self.disturbance_omega_rad_s * float(t))
        r1 = rhs[..., 0] + h * cor1
        r2 = rhs[..., 1] - h * d1 * d1
        inv_det = 1.0 / (a2 * m11 - m12 * m12)
        out = np.empty_like(rhs)
        out[..., 0] = (a2 * r1 - m12 * r2) * inv_det
        out[..., 1] = (m11 * r2 - m12 * r1) * inv_det
        return out


@dataclass
class SimulationResult:
    """Closed-loop run sampled at the controller's instants.

    t (N,) s; q, dq (N, ..., 2) rad, rad/s: the state the controller saw at t[k];
    tau (N, ..., 2) N m: the command held on [t[k], t[k+1]). ``diverged`` (batch shape,
    bool): rows whose state left ``divergence_bound`` (their later samples are NaN);
    ``control_period_s``, ``integration_step_s``: the two time steps used.
    """

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    diverged: np.ndarray
    control_period_s: float
    integration_step_s: float


def simulate_closed_loop(
    arm: TwoLinkArm,
    policy: Callable[[float, np.ndarray, np.ndarray], np.ndarray],
    duration_s: float,
    control_period_s: float = 5e-4,
    integration_step_s: float = 1e-4,
    q0=None,
    dq0=None,
    divergence_bound: float = 1e4,
) -> SimulationResult:
    """Integrate eq. (21) under a sampled controller (zero-order hold).

    ``policy(t, q, dq) -> tau`` (N m) is called at t_k = k * control_period_s with the exact
    state (batch shape of q0 kept); tau is held while RK4 integrates the plant with
    ``integration_step_s``, which must divide the control period. q0, dq0 default to rest
    at the origin (q_ref(0) = 0; the reference starts moving, dq_ref(0) != 0).
    A row whose |q| or |dq| exceeds ``divergence_bound`` (rad, rad/s) or becomes non-finite is
    flagged in ``diverged``, frozen, and recorded as NaN from then on; a policy returning a
    non-finite torque for a live row raises TwoLinkError (NaN never becomes a torque).
    """
    for name, value in (("duration_s", duration_s), ("control_period_s", control_period_s)):
        if not (math.isfinite(value) and value > 0.0):
            raise TwoLinkError(f"{name} must be a positive finite time in s, got {value!r}")
    if not (math.isfinite(integration_step_s) and 0.0 < integration_step_s <= control_period_s):
        raise TwoLinkError(
            f"integration_step_s must be positive and at most the control period, got {integration_step_s!r}"
        )
    substeps = round(control_period_s / integration_step_s)
    if abs(substeps * integration_step_s - control_period_s) > 1e-9 * control_period_s:
        raise TwoLinkError(
            f"integration_step_s ({integration_step_s}) must divide control_period_s ({control_period_s})"
        )
    h = control_period_s / substeps
    q = np.zeros(2) if q0 is None else _joint_array(q0, "q0").copy()
    dq = np.zeros_like(q) if dq0 is None else np.broadcast_to(_joint_array(dq0, "dq0"), q.shape).astype(float)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
        raise TwoLinkError("initial state must be finite")
    n = int(round(duration_s / control_period_s))
    batch = q.shape[:-1]
    ts = np.arange(n + 1) * control_period_s
    qs = np.full((n + 1,) + q.shape, np.nan)
    dqs = np.full_like(qs, np.nan)
    taus = np.full_like(qs, np.nan)
    diverged = np.zeros(batch, dtype=bool)
    x = np.concatenate([q, dq], axis=-1)  # packed state (q1, q2, qd1, qd2)
    for k in range(n + 1):
        t = float(ts[k])
        bad = ~np.all(np.isfinite(x), axis=-1) | np.any(np.abs(x) > divergence_bound, axis=-1)
        if np.any(bad & ~diverged):
            diverged = diverged | bad
            # Freeze diverged rows at a harmless state so the rest of the batch continues.
            x = np.where(diverged[..., None], 0.0, x)
        if np.all(diverged):
            break
        any_diverged = bool(np.any(diverged))
        live = ~diverged[..., None]
        q, dq = x[..., :2], x[..., 2:]
        tau = np.broadcast_to(np.asarray(policy(t, q.copy(), dq.copy()), dtype=float), q.shape)
        if not np.all(np.isfinite(tau[~diverged])):
            raise TwoLinkError(f"policy returned a non-finite torque at t = {t:.6f} s")
        if any_diverged:
            tau = np.where(live, tau, 0.0)
            qs[k] = np.where(live, q, np.nan)
            dqs[k] = np.where(live, dq, np.nan)
            taus[k] = np.where(live, tau, np.nan)
        else:
            qs[k], dqs[k], taus[k] = q, dq, tau
        if k == n:
            break
        for j in range(substeps):
            ti = t + j * h
            k1 = arm._state_derivative(ti, x, tau)
            k2 = arm._state_derivative(ti + 0.5 * h, x + (0.5 * h) * k1, tau)
            k3 = arm._state_derivative(ti + 0.5 * h, x + (0.5 * h) * k2, tau)
            k4 = arm._state_derivative(ti + h, x + h * k3, tau)
            x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        if any_diverged:
            x = np.where(live, x, 0.0)
    return SimulationResult(ts, qs, dqs, taus, diverged, control_period_s, h)
