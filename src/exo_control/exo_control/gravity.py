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

from exo_planning.kinematics import link_transforms

#: Gravity compensation modes (section V.B).
GRAVITY_MODES = ("none", "partial", "full")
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


def _gravity_cross_matrix(g) -> np.ndarray:
    """K with K @ z = g x z, so that z . (r x (m g)) = m r . (K @ z) (scalar triple product)."""
    return np.array([[0.0, -g[2], g[1]], [g[2], 0.0, -g[0]], [-g[1], g[0], 0.0]])


class GravityCompensator:
    """Eq. (23) for one robot model, with the segment mass moments precomputed per mode.

    torque(q, mode) is gravity_torque(q, model, mode) without re-reading the model every call
    (the controller's hot path).
    """

    def __init__(self, model):
        self._model = model
        self._moments = {mode: _mass_moments(model, mode) for mode in _SEGMENT_SETS}
        self._trial_cache: tuple | None = None  # (modes, moments (B, 1) arrays, "none" mask)
        self._k = _gravity_cross_matrix(np.asarray(model.gravity_m_s2, dtype=float))
        self._k_z0 = self._k[:, 2].copy()
        self._k_t = self._k.T.copy()

    @property
    def model(self):
        return self._model

    def _per_trial(self, modes, shape):
        """Per-trial (m_u, mom_u, m_f, mom_f) as (B, 1) arrays and the (B,) mask of "none"."""
        modes = tuple(modes)
        if len(shape) != 2 or len(modes) != shape[0]:
            raise ValueError(
                f"gravity_torque: {len(modes)} per-trial modes need q of shape ({len(modes)}, 3), got {shape}"
            )
        cached = self._trial_cache
        if cached is not None and cached[0] == modes:
            return cached[1], cached[2]
        for mode in modes:
            check_gravity_mode(mode)
        zero = (0.0, 0.0, 0.0, 0.0)
        table = np.array([zero if m == "none" else self._moments[m] for m in modes], dtype=float)
        moments = tuple(table[:, i : i + 1].copy() for i in range(4))
        none = np.array([m == "none" for m in modes])
        self._trial_cache = (modes, moments, none)
        return moments, none

    def torque(self, q, mode="full") -> np.ndarray:
        """Holding torque tau_g (N m), (..., 3), for actuated angles q (..., 3) rad.

        mode: one of GRAVITY_MODES, or for q (B, 3) a sequence of B of them (one per trial).
        """
        per_trial = not isinstance(mode, str)
        if not per_trial:
            check_gravity_mode(mode)
        q = np.asarray(q, dtype=float)
        if q.ndim == 0 or q.shape[-1] != 3:
            raise ValueError(f"gravity_torque: q must have shape (..., 3) (actuated joints), got {q.shape}")
        none = None
        if per_trial:
            (m_u, mom_u, m_f, mom_f), none = self._per_trial(mode, q.shape)
            if none.all():
                return np.zeros(q.shape)
        elif mode == "none":
            return np.zeros(q.shape)
        else:
            m_u, mom_u, m_f, mom_f = self._moments[mode]
        model = self._model
        frames = link_transforms(model.full_joint_angles(q), model.link_lengths)  # (..., 4, 4, 4)
        shoulder = frames[..., 1, :3, 3]  # origin of frame 2 (= frames 0, 1 for Table I)
        elbow = frames[..., 2, :3, 3]  # origin of frame 3
        x3 = frames[..., 2, :3, 0]  # upper-arm direction
        x4 = frames[..., 3, :3, 0]  # forearm direction
        z2 = frames[..., 1, :3, 2]  # shoulder flexion axis
        z3 = frames[..., 2, :3, 2]  # elbow flexion axis
        # First moments sum_s m_s (p_s - o_joint) (kg m) about each joint's axis point: frame
        # 0's origin (joint 1), frame 2's origin (joint 3, the shoulder), the elbow (joint 4).
        forearm_about_elbow = mom_f * x4
        about_origin = mom_u * x3 + m_u * shoulder + m_f * elbow + forearm_about_elbow
        about_shoulder = about_origin - (m_u + m_f) * shoulder
        # Holding torque = -z . sum_s (p_s x m_s g) = -(sum_s m_s p_s) . (g x z).
        out = np.empty(q.shape)
        out[..., 0] = -(about_origin @ self._k_z0)  # z_0 = (0, 0, 1)
        out[..., 1] = -(about_shoulder * (z2 @ self._k_t)).sum(axis=-1)
        out[..., 2] = -(forearm_about_elbow * (z3 @ self._k_t)).sum(axis=-1)
        if none is not None and none.any():
            out[none] = 0.0
        return out


def gravity_torque(q, model, mode="full") -> np.ndarray:
    """Eq. (23): holding torque tau_g (N m) for actuated angles q (..., 3) rad.

    model: exo_planning.robot_model.RobotModel. mode: "none", "partial" or "full" (or, for
    q (B, 3), a sequence of B of them, one per trial). Returns (..., 3) N m over (shoulder_abduction, shoulder_flexion, elbow_flexion);
    tau = +tau_g holds the arm against gravity (eq. 24). Vectorised over leading axes.
    """
    return GravityCompensator(model).torque(q, mode)
