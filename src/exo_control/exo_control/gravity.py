"""Gravity compensation of the exoskeleton and the human arm, eq. (23) (section V.A). ROS-free.

tau_g = sum_s p_s x (m_s g), projected on each actuated joint's axis, where p_s runs from the
joint to the centre of mass of segment s and g is the gravity vector of the robot model
(frame 0, m/s^2). Segments come from the shared robot model (exo_planning.robot_model):

* upper-arm segments (exoskeleton and human): centre of mass at com_m along frame 3's x axis
  from the shoulder (the origin of frames 0-2), i.e. on the line shoulder -> elbow;
* forearm segments: centre of mass at com_m along frame 4's x axis from the elbow (frame 3's
  origin) toward the hand (frame 4's origin, the grasp point).

Joint axes (classic DH, joint i turns about z_{i-1}): shoulder abduction about z_0 through
the shoulder, shoulder flexion about z_2 through the shoulder, elbow flexion about z_3
through the elbow. The shoulder joints carry every segment, the elbow only the forearm ones.

Sign: the returned tau_g is the torque the motors must supply to hold the arm still, i.e. the
gravity term of eq. (8) M qdd + C + tau_g = tau, so tau = +tau_g compensates gravity (eq. 24).
It equals dV/dq for the potential energy V(q) = -sum_s m_s g . p_s(q). Eq. (23)'s cross
product p x (m g) read literally is the moment gravity exerts about the joint, the opposite
sign; eq. (8)/(24) fix which sign the controller adds, so this module returns -(p x m g) . z.

Modes: "none" (zero), "partial" (exoskeleton segments only), "full" (exoskeleton + human
arm). The payload (bottle) is never included: the paper compensates neither it nor its
changing mass (section V.A).

Per-trial modes: for a batch q (B, 3), mode may also be a sequence of B mode names, one per
trial (the offline experiments run Table III's four methods in one batch). Each trial is
computed with its own mode's segment moments through the same elementwise arithmetic, so
its torque equals torque(q[i], mode[i]) bit for bit ("none" trials are exactly 0).

Units: q in rad (..., 3) over ACTUATED_JOINTS, torques in N m (..., 3).
"""

from __future__ import annotations

import numpy as np

from . import kernel
from .names import GRAVITY_MODES

#: Gravity compensation modes (section V.B).
_SEGMENT_SETS = {"partial": "exoskeleton", "full": "all"}


class GravityModeError(ValueError):
    """An unknown gravity compensation mode; the message names the allowed ones."""


def check_gravity_mode(mode) -> str:
    """Return mode if it is one of GRAVITY_MODES, else raise GravityModeError."""
    if mode not in GRAVITY_MODES:
        raise GravityModeError(f"unknown gravity compensation mode {mode!r}; choose from {', '.join(GRAVITY_MODES)}")
    return mode


def _mass_moments(model, mode):
    """(upper-arm mass, upper-arm first moment, forearm mass, forearm first moment), kg and kg m."""
    m_u = mom_u = m_f = mom_f = 0.0
    for segment, link in model.segments(_SEGMENT_SETS[mode]):
        if link == "upper_arm":
            m_u += segment.mass_kg
            mom_u += segment.mass_kg * segment.com_m
        else:
            m_f += segment.mass_kg
            mom_f += segment.mass_kg * segment.com_m
    return m_u, mom_u, m_f, mom_f


class GravityCompensator:
    """Eq. (23) for one robot model, with the segment mass moments precomputed per mode.

    torque(q, mode) is gravity_torque(q, model, mode) without re-reading the model every call
    (the controller's hot path).

    Closed form (chosen for speed: it runs in every control step; the frames are those of
    exo_planning.kinematics, Table I: alpha = -pi/2, pi/2, 0, 0, a = 0, 0, L_u, L_f, d = 0).
    The shoulder joints' axes all pass through the origin, and R_{0,2} = Rz(theta1) Rx(-pi/2)
    Rz(theta2) Rx(pi/2) has the columns

        r0 = (c1 c2, s1 c2, -s2),  r1 = (-s1, c1, 0),  r2 = z_2 = z_3 = (c1 s2, s1 s2, c2),

    so x_3 = c3 r0 + s3 r1 and x_4 = c34 r0 + s34 r1. With A = sum m_u com_u + L_u sum m_f
    (the first moment about the shoulder of everything, along x_3) and B = sum m_f com_f (the
    forearm's about the elbow, along x_4), the first moment about the shoulder is
    P = a0 r0 + a1 r1 with a0 = A c3 + B c34, a1 = A s3 + B s34, and the holding torques
    -z . (P x g) = -P . (g x z) reduce, with g_r0 = g . r0 and g_r1 = g . r1, to

        tau_1 = a1 (gx c1 + gy s1) - c2 a0 g_r1            (z_0 = (0, 0, 1))
        tau_3 = a1 g_r0 - a0 g_r1                           (z_2; r0 . (g x r2) = g . r1)
        tau_4 = B (s34 g_r0 - c34 g_r1)                     (z_3 = z_2, forearm only)

    It is much cheaper than chaining the four DH transforms (docs/benchmarks.md) and agrees
    with the gradient of the potential energy built from link_transforms
    (src/exo_control/test/test_control_gravity.py). The closed form is evaluated by the
    compiled kernel exo_control.kernel.gravity, per row of q.
    """

    def __init__(self, model):
        self._model = model
        self._moments = {mode: self._about_joints(model, mode) for mode in _SEGMENT_SETS}
        self._trial_cache: tuple | None = None  # (modes, moment_table) of the last per-trial modes
        self._single: dict = {}
        self._g = tuple(float(v) for v in np.asarray(model.gravity_m_s2, dtype=float))
        theta2 = float(model.shoulder_rotation_rad)
        self._c2, self._s2 = float(np.cos(theta2)), float(np.sin(theta2))

    @staticmethod
    def _about_joints(model, mode) -> tuple:
        """(A, B) in kg m: the shoulder's first moment along x_3, the elbow's along x_4."""
        _, mom_u, m_f, mom_f = _mass_moments(model, mode)  # the upper arm's mass acts at its centre
        return mom_u + m_f * model.link_lengths[0], mom_f

    @property
    def model(self):
        return self._model

    @property
    def constants(self) -> tuple:
        """(gx, gy, gz, c2, s2): the gravity vector (m/s^2) and the fixed shoulder rotation's
        cosine and sine, as the kernels take them."""
        return self._g + (self._c2, self._s2)

    def moment_table(self, mode, rows: int | None = None) -> np.ndarray:
        """The kernels' per-trial gravity table (H, 3): first_u, first_f (kg m), "none" flag.

        mode: one of GRAVITY_MODES (H = 1, every trial), or a sequence of `rows` of them
        (H = rows, one per trial; GravityModeError / ValueError when invalid).
        """
        if isinstance(mode, str):
            check_gravity_mode(mode)
            cached = self._single.get(mode)
            if cached is None:
                cached = self._single[mode] = self._row_table((mode,))
            return cached
        modes = tuple(mode)
        if rows is None or len(modes) != rows:
            raise ValueError(
                f"gravity_torque: {len(modes)} per-trial modes need q of shape ({len(modes)}, 3), got {rows} rows"
            )
        cached = self._trial_cache
        if cached is None or cached[0] != modes:
            for m in modes:
                check_gravity_mode(m)
            cached = self._trial_cache = (modes, self._row_table(modes))
        return cached[1]

    def _row_table(self, modes) -> np.ndarray:
        return np.array([(0.0, 0.0, 1.0) if m == "none" else (*self._moments[m], 0.0) for m in modes], dtype=float)

    def torque(self, q, mode="full") -> np.ndarray:
        """Holding torque tau_g (N m), (..., 3), for actuated angles q (..., 3) rad.

        mode: one of GRAVITY_MODES, or for q (B, 3) a sequence of B of them (one per trial).
        Compiled: exo_control.kernel.gravity (the closed form above).
        """
        if isinstance(mode, str):
            check_gravity_mode(mode)
        q = np.asarray(q, dtype=float)
        if q.ndim == 0 or q.shape[-1] != 3:
            raise ValueError(f"gravity_torque: q must have shape (..., 3) (actuated joints), got {q.shape}")
        if isinstance(mode, str):
            table = self.moment_table(mode)
        else:
            if q.ndim != 2:
                raise ValueError(
                    f"gravity_torque: {len(tuple(mode))} per-trial modes need q of shape ({len(tuple(mode))}, 3), got {q.shape}"
                )
            table = self.moment_table(mode, q.shape[0])
        rows = np.array(q, order="C").reshape(-1, 3)
        return kernel.gravity_rows(rows, table, *self.constants).reshape(q.shape)


def gravity_torque(q, model, mode="full") -> np.ndarray:
    """Eq. (23): holding torque tau_g (N m) for actuated angles q (..., 3) rad.

    model: exo_planning.robot_model.RobotModel. mode: "none", "partial" or "full" (or, for
    q (B, 3), a sequence of B of them, one per trial). Returns (..., 3) N m over (shoulder_abduction, shoulder_flexion, elbow_flexion);
    tau = +tau_g holds the arm against gravity (eq. 24). Vectorised over leading axes.
    """
    return GravityCompensator(model).torque(q, mode)
