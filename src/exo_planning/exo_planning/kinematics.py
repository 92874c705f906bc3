"""Kinematics of the 4-DOF exoskeleton (paper section II.B, Table I, Appendix I). ROS-free.

Angles in rad, lengths in m. Joint angles are (theta1, theta2, theta3, theta4) =
(shoulder_abduction, shoulder_rotation, shoulder_flexion, elbow_flexion); theta2 is fixed
at pi/2 on the real arm. Frames follow the classic DH convention of Table I:
T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i). The product of the four rows is
exactly Appendix I's T_{0,5} (the paper prints eq. (1) in the modified form; see
docs/design-decisions.md).
"""

from __future__ import annotations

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
