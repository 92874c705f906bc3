"""Kinematics of the 4-DOF exoskeleton (paper section II.B, Table I, Appendix I). ROS-free.

Angles in rad, lengths in m. Joint angles are (theta1, theta2, theta3, theta4) =
(shoulder_abduction, shoulder_rotation, shoulder_flexion, elbow_flexion); theta2 is fixed
at pi/2 on the real arm. Frames follow the classic DH convention of Table I:
T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i). The product of the four rows is
exactly Appendix I's T_{0,5} (the paper prints eq. (1) in the modified form; see
docs/design-decisions.md).

Inverse kinematics (eqs. 3-7 with theta2 = pi/2), the hand Jacobian and helpers between
the four DH angles and the three actuated ones (theta1, theta3, theta4) are below
forward_kinematics; the branch choice is documented in inverse_kinematics and in the
package README.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

#: Table I, alpha_i in rad.
DH_ALPHA = np.array([-np.pi / 2, np.pi / 2, 0.0, 0.0])


def dh_transform(theta, alpha, a, d=0.0) -> np.ndarray:
    """Classic DH homogeneous transform T_{i-1,i}; broadcasts over theta (..., 4, 4)."""
    theta = np.asarray(theta, dtype=float)
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    out = np.zeros(theta.shape + (4, 4))
    out[..., 0, 0] = ct
    out[..., 0, 1] = -st * ca
    out[..., 0, 2] = st * sa
    out[..., 0, 3] = a * ct
    out[..., 1, 0] = st
    out[..., 1, 1] = ct * ca
    out[..., 1, 2] = -ct * sa
    out[..., 1, 3] = a * st
    out[..., 2, 1] = sa
    out[..., 2, 2] = ca
    out[..., 2, 3] = d
    out[..., 3, 3] = 1.0
    return out


def link_transforms(joint_angles, link_lengths) -> np.ndarray:
    """Cumulative transforms T_{0,1}, T_{0,2}, T_{0,3}, T_{0,4}: shape (..., 4, 4, 4).

    joint_angles: (..., 4) rad; link_lengths: (L_u, L_f) in m. T_{0,3} has its origin at
    the elbow, T_{0,4} at the hand's grasp point (the paper's T_{0,5}).
    """
    q = np.asarray(joint_angles, dtype=float)
    upper, fore = link_lengths
    a = (0.0, 0.0, upper, fore)
    out = np.empty(q.shape[:-1] + (4, 4, 4))
    current = None
    for i in range(4):
        step = dh_transform(q[..., i], DH_ALPHA[i], a[i])
        current = step if current is None else current @ step
        out[..., i, :, :] = current
    return out


def forward_kinematics(joint_angles, link_lengths) -> np.ndarray:
    """T_{0,5} of Appendix I (eq. 2): the 4x4 pose of the hand in frame 0.

    joint_angles: (theta1..theta4) in rad, or a batch (..., 4); link_lengths: (L_u, L_f) m.
    """
    return link_transforms(joint_angles, link_lengths)[..., 3, :, :]


# ---------------------------------------------------------------------------------------
# Inverse kinematics (eqs. 3-7), Jacobian and helpers for the three actuated joints.
# ---------------------------------------------------------------------------------------

#: Joint 2 (shoulder internal/external rotation) is passive and fixed at 90 deg (II.A).
THETA2_FIXED_RAD = np.pi / 2
#: Index of the actuated joints (theta1, theta3, theta4) in the four DH joints.
_ACTUATED = (0, 2, 3)
_ACTUATED_NAMES = ("shoulder_abduction", "shoulder_flexion", "elbow_flexion")
#: A branch that leaves a limit by less than this (rad) counts as inside and is clipped
#: onto the limit: FK of a pose exactly on a limit comes back off it by rounding only.
LIMIT_TOLERANCE_RAD = 1e-9


class KinematicsError(ValueError):
    """Malformed input to a kinematics function (shape, NaN, non-positive length)."""


class UnreachableError(KinematicsError):
    """The hand target has no inverse-kinematics solution the arm can take.

    Either the distance from the shoulder lies outside the annulus |L_u - L_f| .. L_u + L_f,
    or every branch of eqs. (4)-(5) puts an actuated joint outside its limits (the message
    names the target, the reason and the violated joints).
    """


def actuated_angles(joint_angles) -> np.ndarray:
    """The actuated joints (theta1, theta3, theta4) of DH angles (..., 4) -> (..., 3), rad."""
    q = np.asarray(joint_angles, dtype=float)
    if q.shape[-1:] != (4,):
        raise KinematicsError(f"expected 4 DH joint angles in the last axis, got shape {q.shape}")
    return q[..., _ACTUATED]


def full_angles(actuated, theta2: float = THETA2_FIXED_RAD) -> np.ndarray:
    """Insert the fixed theta2 into actuated angles (..., 3) -> DH angles (..., 4), rad."""
    q = np.asarray(actuated, dtype=float)
    if q.shape[-1:] != (3,):
        raise KinematicsError(f"expected 3 actuated joint angles in the last axis, got shape {q.shape}")
    fixed = np.full(q.shape[:-1] + (1,), float(theta2))
    return np.concatenate([q[..., :1], fixed, q[..., 1:]], axis=-1)


def _as_four(joint_angles) -> np.ndarray:
    q = np.asarray(joint_angles, dtype=float)
    if q.shape[-1:] == (3,):
        return full_angles(q)
    if q.shape[-1:] == (4,):
        return q
    raise KinematicsError(f"expected 3 actuated or 4 DH joint angles in the last axis, got shape {q.shape}")


def _lengths(link_lengths) -> tuple:
    try:
        upper, fore = (float(v) for v in link_lengths)
    except (TypeError, ValueError):
        raise KinematicsError(f"link_lengths must be (L_u, L_f) in m, got {link_lengths!r}") from None
    if not (np.isfinite(upper) and np.isfinite(fore) and upper > 0.0 and fore > 0.0):
        raise KinematicsError(f"link_lengths must be positive and finite, got ({upper}, {fore})")
    return upper, fore


def hand_position(joint_angles, link_lengths) -> np.ndarray:
    """Hand (grasp point) position in frame 0, m: (n14, n24, n34) of Appendix I.

    joint_angles: (..., 4) DH angles or (..., 3) actuated angles (theta2 = pi/2 inserted).
    """
    return forward_kinematics(_as_four(joint_angles), _lengths(link_lengths))[..., :3, 3]


def hand_jacobian(joint_angles, link_lengths) -> np.ndarray:
    """Jacobian d(hand position)/d(theta1..theta4) in frame 0: shape (..., 3, 4), m/rad.

    Geometric form for revolute joints: column i is z_{i-1} x (p - o_{i-1}), with z_{i-1}
    and o_{i-1} the axis and origin of DH frame i-1 (classic convention, joint i turns about
    z_{i-1}). Valid at any theta2; the column of theta2 is the sensitivity to the passive
    joint (useful to see what a slack joint 2 does to the hand).
    """
    q = _as_four(joint_angles)
    frames = link_transforms(q, _lengths(link_lengths))  # T_{0,1..4}
    p = frames[..., 3, :3, 3]
    batch = q.shape[:-1]
    origins = np.concatenate([np.zeros(batch + (1, 3)), frames[..., :3, :3, 3]], axis=-2)
    axes = np.concatenate([np.broadcast_to([[0.0, 0.0, 1.0]], batch + (1, 3)), frames[..., :3, :3, 2]], axis=-2)
    columns = np.cross(axes, p[..., None, :] - origins)  # (..., 4 joints, 3)
    return np.swapaxes(columns, -1, -2)


def actuated_jacobian(actuated, link_lengths) -> np.ndarray:
    """Jacobian of the hand position w.r.t. (theta1, theta3, theta4) at theta2 = pi/2: (..., 3, 3)."""
    return hand_jacobian(full_angles(actuated), link_lengths)[..., _ACTUATED]


@lru_cache(maxsize=1)
def _default_limits() -> np.ndarray:
    from .robot_model import load_robot_model

    limits = load_robot_model().position_limits_rad.copy()
    limits.setflags(write=False)
    return limits


def _check_limits(limits) -> np.ndarray:
    if limits is None:
        return _default_limits()
    lim = np.asarray(limits, dtype=float)
    if lim.shape != (3, 2) or np.any(np.isnan(lim)) or np.any(lim[:, 0] > lim[:, 1]):
        raise KinematicsError(
            f"limits must be a (3, 2) array of [lower, upper] rad per actuated joint, got {np.asarray(limits)!r}"
        )
    return lim


def inverse_kinematics(position, link_lengths, current=None, limits=None) -> np.ndarray:
    """Joint angles (theta1, theta2 = pi/2, theta3, theta4) that put the hand at ``position``.

    Eqs. (3)-(7) with theta2 fixed at 90 deg (rad, m throughout):

    - eq. (3) is not solved: theta2 = pi/2 is the fixed passive joint.
    - eq. (4) with cot(theta2) = 0 reduces to n14 cos(t1) + n24 sin(t1) = 0, whose two
      branches are t1 = atan2(-n14, n24) and t1 + pi. If n14 = n24 = 0 the hand lies on
      the axis z0 of joint 1 and theta1 is free: it keeps the reference value (``current``,
      else 0 clipped into the limits).
    - eq. (7): M1 = n34 / sin(theta2) = n34, M2 = n14 sin(t1) - n24 cos(t1).
    - eq. (5) is a cos(t3) + b sin(t3) = c with a = 2 M1 L_u, b = 2 M2 L_u,
      c = -(L_u^2 - L_f^2 + M1^2 + M2^2): t3 = atan2(b, a) +- atan2(sqrt(a^2 + b^2 - c^2), c).
      a^2 + b^2 - c^2 is evaluated in the factored form ((L_u + L_f)^2 - d^2)(d^2 - (L_u - L_f)^2)
      (d^2 = M1^2 + M2^2), which keeps full precision near the workspace boundary.
    - eq. (6): t4 = atan2((M2 + L_u s3) / -L_f, (M1 + L_u c3) / -L_f) - t3.

    Of the (up to) four branches, those with every actuated joint inside ``limits`` are
    kept (within LIMIT_TOLERANCE_RAD, then clipped onto the limit); each angle is taken
    modulo 2 pi to the representative inside its limits. The branch closest (Euclidean,
    actuated joints) to ``current`` is returned; without ``current``, the one closest to
    the middle of the limits.

    position: (..., 3) hand position in frame 0, m (batches are solved vectorised).
    link_lengths: (L_u, L_f), m. current: (..., 4) DH or (..., 3) actuated angles, rad.
    limits: (3, 2) [lower, upper] rad for (theta1, theta3, theta4); default: robot.yaml.
    Returns (..., 4) rad. Raises UnreachableError (distance outside the annulus, or no
    branch within the limits, naming the joints) and KinematicsError for malformed input.
    """
    p = np.asarray(position, dtype=float)
    if p.shape[-1:] != (3,):
        raise KinematicsError(f"position must have 3 coordinates (m) in the last axis, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise KinematicsError(f"position must be finite, got {p!r}")
    upper, fore = _lengths(link_lengths)
    lim = _check_limits(limits)
    batch = p.shape[:-1]
    if current is None:
        with np.errstate(invalid="ignore"):
            middle = lim.mean(axis=1)
        middle = np.where(np.isfinite(middle), middle, np.clip(0.0, lim[:, 0], lim[:, 1]))
        ref = np.broadcast_to(middle, batch + (3,))
        ref_theta1 = np.broadcast_to(np.clip(0.0, lim[0, 0], lim[0, 1]), batch)
    else:
        cur = np.asarray(current, dtype=float)
        cur = actuated_angles(cur) if cur.shape[-1:] == (4,) else cur
        if cur.shape[-1:] != (3,) or not np.all(np.isfinite(cur)):
            raise KinematicsError(f"current must be finite 3 actuated or 4 DH angles (rad), got {current!r}")
        try:
            ref = np.broadcast_to(cur, batch + (3,))
        except ValueError:
            raise KinematicsError(f"current of shape {cur.shape} does not match positions {p.shape}") from None
        ref_theta1 = np.clip(ref[..., 0], lim[0, 0], lim[0, 1])

    n14, n24, n34 = p[..., 0], p[..., 1], p[..., 2]
    distance = np.sqrt(n14**2 + n24**2 + n34**2)
    inner, outer = abs(upper - fore), upper + fore
    slack = 1e-12 * outer
    bad = (distance > outer + slack) | (distance < inner - slack)
    if np.any(bad):
        index = tuple(int(i) for i in np.argwhere(bad)[0]) if batch else ()
        raise UnreachableError(
            f"target {np.round(p[index], 6).tolist()} m{f' (batch index {index})' if index else ''} is "
            f"{distance[index]:.6f} m from the shoulder, outside the reachable annulus "
            f"|L_u - L_f| = {inner:.6f} m .. L_u + L_f = {outer:.6f} m"
        )

    # eq. (4), theta2 = pi/2: two branches, or free theta1 on the axis z0.
    radial = np.hypot(n14, n24)
    on_axis = radial <= 1e-12 * outer
    t1 = np.where(on_axis, ref_theta1, np.arctan2(-n14, n24))
    theta1 = np.stack([t1, t1 + np.pi], axis=-1)  # (..., 2)
    s1, c1 = np.sin(theta1), np.cos(theta1)
    # eq. (7)
    m1 = np.broadcast_to(n34[..., None] / np.sin(THETA2_FIXED_RAD), theta1.shape)
    m2 = n14[..., None] * s1 - n24[..., None] * c1
    # eq. (5): a cos t3 + b sin t3 = c
    a, b = 2.0 * m1 * upper, 2.0 * m2 * upper
    d2 = m1**2 + m2**2
    d = np.sqrt(d2)
    c = -(upper**2 - fore**2 + d2)
    disc = np.sqrt(np.clip((outer - d) * (outer + d) * (d2 - inner**2), 0.0, None))
    base = np.arctan2(b, a)
    half = np.arctan2(disc, c)
    theta3 = np.stack([base + half, base - half], axis=-1)  # (..., 2 t1, 2 t3)
    m1e, m2e = m1[..., None], m2[..., None]
    # eq. (6)
    theta4 = np.arctan2((m2e + upper * np.sin(theta3)) / -fore, (m1e + upper * np.cos(theta3)) / -fore) - theta3
    theta1e = np.broadcast_to(theta1[..., None], theta3.shape)
    cands = np.stack([theta1e, theta3, theta4], axis=-1).reshape(batch + (4, 3))  # (..., branch, joint)

    # Representative modulo 2 pi: inside the limits if possible, else nearest to them.
    refc = ref[..., None, :]
    wrapped = (cands + np.pi) % (2.0 * np.pi) - np.pi
    shifts = wrapped[..., None] + 2.0 * np.pi * np.array([-2.0, -1.0, 0.0, 1.0, 2.0])
    lo, hi = lim[:, 0][:, None], lim[:, 1][:, None]
    outside = np.maximum(lo - shifts, 0.0) + np.maximum(shifts - hi, 0.0)
    score = np.where(outside > LIMIT_TOLERANCE_RAD, 1e3 + outside, 0.0) + 1e-3 * np.abs(shifts - refc[..., None])
    pick = np.argmin(score, axis=-1)
    cands = np.take_along_axis(shifts, pick[..., None], axis=-1)[..., 0]
    violation = np.take_along_axis(outside, pick[..., None], axis=-1)[..., 0]  # (..., branch, joint)
    inside = np.all(violation <= LIMIT_TOLERANCE_RAD, axis=-1)  # (..., branch)
    if not np.all(np.any(inside, axis=-1)):
        index = tuple(int(i) for i in np.argwhere(~np.any(inside, axis=-1))[0]) if batch else ()
        raise UnreachableError(_no_branch_message(p[index], cands[index], violation[index], lim, index))
    cands = np.clip(cands, lim[:, 0], lim[:, 1])
    dist = np.sum((cands - refc) ** 2, axis=-1) + np.where(inside, 0.0, np.inf)
    best = np.argmin(dist, axis=-1)
    chosen = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return full_angles(chosen)


def _no_branch_message(target, cands, violation, lim, index) -> str:
    parts = []
    seen = []
    for branch, (angles, viol) in enumerate(zip(cands, violation, strict=True)):
        if any(np.allclose(angles, other, atol=1e-12) for other in seen):
            continue
        seen.append(angles)
        names = [
            f"{_ACTUATED_NAMES[j]} = {angles[j]:.4f} rad not in [{lim[j, 0]:.4f}, {lim[j, 1]:.4f}]"
            for j in range(3)
            if viol[j] > LIMIT_TOLERANCE_RAD
        ]
        parts.append(f"branch {branch + 1}: " + "; ".join(names))
    where = f" (batch index {index})" if index else ""
    return (
        f"target {np.round(target, 6).tolist()} m{where} is within reach but no inverse-kinematics branch "
        f"lies inside the joint limits: " + " | ".join(parts)
    )
