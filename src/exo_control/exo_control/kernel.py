"""The compiled control step: the paper's equations as numba kernels. ROS-free.

Every equation of the controller's cycle is written here once, as a scalar function
compiled with exo_planning.compiled.kernel; the array functions of exo_control.laws and
exo_control.gravity, the safety supervisor's torque limit and the JointController's
one-call step (control_step) are loops over them. The same kernel runs one trial
(the controller node, M = 1 row) and B trials (the offline runner, M = B rows), so a
trial's numbers do not depend on the batch it runs in.

Bit equality with numpy: no fastmath (IEEE arithmetic, no reassociation, no fused
multiply-add) and every expression in the order the numpy formulation wrote it, so sums,
products and quotients round as numpy's do. exp, sin and cos come from the C library.

Array conventions: (M, 3) float64 C-contiguous arrays, one row per trial, joints in
ACTUATED_JOINTS order (the law kernels take any number n of joints). Per-row parameter
tables have 1 or M rows; row i of the state uses parameter row i % rows (broadcasting of
one row over the batch, or one row per trial).

warm() calls every kernel with the argument types the controller node and the offline
runner use, so that the set-up (tools/warm_kernels.py) fills the cache under
NUMBA_CACHE_DIR and a process that starts later loads machine code instead of compiling.
"""

from __future__ import annotations

import math

import numpy as np

from exo_planning.compiled import kernel

#: Controller kinds as the kernels number them (laws.CONTROLLER_KINDS order).
PD, SMC, FSMC = 0, 1, 2

# Rows of the output block of control_step, (N_ROWS, M, 3).
EFFORT = 0
REFERENCE_POSITION = 1
REFERENCE_VELOCITY = 2
POSITION = 3
VELOCITY = 4
ERROR = 5
ERROR_RATE = 6
ERROR_INTEGRAL = 7
SLIDING_SURFACE = 8
MEMBERSHIP = 9
EQUIVALENT_NM = 10
SWITCHING_NM = 11
GRAVITY = 12
U_EQ = 13
U_S = 14
U = 15
N_ROWS = 16

# Rows of the per-joint constant table of control_step, (N_JOINT_ROWS, 3).
JOINT_COMMAND_GAIN = 0
JOINT_VELOCITY_LIMIT = 1
JOINT_SOFT_LOW = 2
JOINT_SOFT_HIGH = 3
JOINT_TORQUE_LIMIT = 4
N_JOINT_ROWS = 5

# Bits of control_step's flags argument and of its returned code.
FAST = 1  # flags: check the inputs, limit the torque (all trials "ok"); else tau only
DIFFERENCE = 2  # flags: de = (e(k) - e(k-1)) / T_s; else de = dq_d - dq
RAMP = 4  # flags: crossfade from ramp_from with weight ramp_weight
ABNORMAL = 1  # code: a non-finite value or a velocity trip; nothing was written
SOFT_LIMITED = 2  # code: a soft position limit removed a torque component
SATURATED = 4  # code: a torque was clipped to its limit


# --------------------------------------------------------------------------- equations
@kernel
def crossfade_weight(t, start_s, transfer_s):
    """The bumpless transfer's weight a = (t - t_switch) / transfer_time_s (exo_control.controller):
    (running, a clipped to >= 0). running is False once a >= 1: the crossfade has ended."""
    a = (t - start_s) / transfer_s
    if a < 1.0:
        return True, 0.0 if 0.0 > a else a
    return False, 1.0


@kernel
def surface(error, error_rate, error_integral, k1, k2):
    """Eq. (10): S = de/dt + k1 int(e) + k2 e (rad/s)."""
    return error_rate + k1 * error_integral + k2 * error


@kernel
def equivalent(error, error_rate, k1, k2):
    """Eq. (13): u_eq = k1 e + k2 de/dt (driver units)."""
    return k1 * error + k2 * error_rate


@kernel
def memberships(s, lam):
    """Eq. (19): (mu1, mu2) = (1 / (1 + exp(-lambda S)), 1 / (1 + exp(lambda S))).

    Through z = exp(-|lambda S|), which never overflows: the membership of the rule the sign
    of S favours is 1 / (1 + z), the other z / (1 + z). A NaN S gives NaN memberships.
    """
    x = lam * s
    z = math.exp(-abs(x))
    big = 1.0 / (1.0 + z)
    small = z * big
    if x >= 0.0:
        return big, small
    return small, big


@kernel
def rules(u_eq, rho):
    """Rules (17)-(18): (u1, u2) = (u_eq + rho, u_eq - rho), the outputs for S positive / negative."""
    return u_eq + rho, u_eq - rho


@kernel
def blend(mu1, mu2, u1, u2):
    """Eq. (20): u = mu1 u1 + mu2 u2 as the weighted mean u2 + mu1 / (mu1 + mu2) (u1 - u2).

    Equal rule outputs blend to exactly themselves, so FSMC with rho = 0 is PD bit for bit.
    """
    return u2 + (mu1 / (mu1 + mu2)) * (u1 - u2)


@kernel
def sign_switching(s, rho):
    """Eq. (16): u_s = rho sgn(S), sgn(0) = 0, sgn(NaN) = NaN (as numpy.sign)."""
    if s > 0.0:
        return rho
    if s < 0.0:
        return rho * -1.0
    if s == 0.0:
        return rho * 0.0
    return rho * s


@kernel
def law(kind, error, error_rate, error_integral, k1, k2, rho, lam):
    """One joint of one law step: (S, mu1, u_eq, u_s, u) for kind PD, SMC or FSMC.

    PD: u = u_eq (eq. 13), u_s = 0. SMC: u = u_eq + rho sgn(S) (eqs. 11, 16). FSMC: rules
    (17)-(18) u1,2 = u_eq +- rho, memberships (19), blend (20), u_s = u - u_eq.
    """
    s = surface(error, error_rate, error_integral, k1, k2)
    u_eq = equivalent(error, error_rate, k1, k2)
    mu1, mu2 = memberships(s, lam)
    if kind == SMC:
        u_s = sign_switching(s, rho)
        u = u_eq + u_s
    elif kind == FSMC:
        u1, u2 = rules(u_eq, rho)
        u = blend(mu1, mu2, u1, u2)
        u_s = u - u_eq
    else:
        u_s = 0.0
        u = u_eq
    return s, mu1, u_eq, u_s, u


@kernel
def gravity(q1, q3, q4, first_u, first_f, gx, gy, gz, c2, s2):
    """Eq. (23) in closed form (exo_control.gravity): holding torques (N m) of the three joints.

    q1, q3, q4: shoulder abduction, shoulder flexion, elbow flexion (rad); first_u, first_f:
    the first mass moments about the shoulder along x_3 and about the elbow along x_4
    (kg m); g = (gx, gy, gz) (m/s^2); c2, s2: cos and sin of the fixed shoulder rotation.
    """
    q34 = q3 + q4
    c1 = math.cos(q1)
    s1 = math.sin(q1)
    c34 = math.cos(q34)
    s34 = math.sin(q34)
    a0 = first_u * math.cos(q3) + first_f * c34
    a1 = first_u * math.sin(q3) + first_f * s34
    g_r1 = gy * c1 - gx * s1
    g_planar = gx * c1 + gy * s1
    g_r0 = c2 * g_planar - gz * s2
    return (
        a1 * g_planar - c2 * a0 * g_r1,
        a1 * g_r0 - a0 * g_r1,
        first_f * (s34 * g_r0 - c34 * g_r1),
    )


@kernel
def limit(tau, q, soft_low, soft_high, torque_limit):
    """The supervisor's output limit of one joint: (torque N m, soft-limited, saturated).

    Non-finite -> 0; inside the soft margin of a position limit the component driving
    further toward it -> 0; then saturation to +-torque_limit.
    """
    if not math.isfinite(tau):
        tau = 0.0
    blocked = (q <= soft_low and tau < 0.0) or (q >= soft_high and tau > 0.0)
    if blocked:
        tau = 0.0
    saturated = abs(tau) > torque_limit
    if saturated:
        if tau > torque_limit:
            tau = torque_limit
        else:
            tau = -torque_limit
    return tau, blocked, saturated


# --------------------------------------------------------------------------- array kernels
@kernel
def surface_array(error, error_rate, error_integral, k1, k2):
    """Eq. (10) over flat (K,) arrays."""
    out = np.empty(error.size)
    for i in range(error.size):
        out[i] = surface(error[i], error_rate[i], error_integral[i], k1[i], k2[i])
    return out


@kernel
def equivalent_array(error, error_rate, k1, k2):
    """Eq. (13) over flat (K,) arrays."""
    out = np.empty(error.size)
    for i in range(error.size):
        out[i] = equivalent(error[i], error_rate[i], k1[i], k2[i])
    return out


@kernel
def memberships_array(s, lam):
    """Eq. (19) over flat (K,) arrays: (2, K) = (mu1, mu2)."""
    out = np.empty((2, s.size))
    for i in range(s.size):
        out[0, i], out[1, i] = memberships(s[i], lam[i])
    return out


@kernel
def rules_array(u_eq, rho):
    """Rules (17)-(18) over flat (K,) arrays: (2, K) = (u1, u2)."""
    out = np.empty((2, u_eq.size))
    for i in range(u_eq.size):
        out[0, i], out[1, i] = rules(u_eq[i], rho[i])
    return out


@kernel
def blend_array(mu1, mu2, u1, u2):
    """Eq. (20) over flat (K,) arrays."""
    out = np.empty(mu1.size)
    for i in range(mu1.size):
        out[i] = blend(mu1[i], mu2[i], u1[i], u2[i])
    return out


@kernel
def sign_switching_array(s, rho):
    """Eq. (16) over flat (K,) arrays."""
    out = np.empty(s.size)
    for i in range(s.size):
        out[i] = sign_switching(s[i], rho[i])
    return out


# Rows of law_step's output block, (N_LAW_ROWS, M, n).
LAW_ERROR_RATE, LAW_INTEGRAL, LAW_SURFACE, LAW_MU1, LAW_U_EQ, LAW_U_S, LAW_U = range(7)
N_LAW_ROWS = 7


@kernel
def law_step(kind, difference, ts, error, error_rate, prev_error, integral, gains):
    """One step of the algorithm box over (M, n) rows (exo_control.laws.SlidingModeLaw).

    error = q_d - q (rad); error_rate (rad/s) is used when difference is False, else
    de = (e - e_prev) / T_s; integral (rad s) is the previous sum(e) T_s. gains
    (4, G, n): k1, k2, rho, lam, row i % G for state row i. Returns (7, M, n): error rate,
    new integral, S, mu1, u_eq, u_s, u (rows LAW_*).
    """
    m, n = error.shape
    rows = gains.shape[1]
    out = np.empty((N_LAW_ROWS, m, n))
    for i in range(m):
        g = i % rows
        for j in range(n):
            e = error[i, j]
            if difference:
                de = (e - prev_error[i, j]) / ts
            else:
                de = error_rate[i, j]
            ie = integral[i, j] + e * ts
            s, mu1, u_eq, u_s, u = law(kind, e, de, ie, gains[0, g, j], gains[1, g, j], gains[2, g, j], gains[3, g, j])
            out[LAW_ERROR_RATE, i, j] = de
            out[LAW_INTEGRAL, i, j] = ie
            out[LAW_SURFACE, i, j] = s
            out[LAW_MU1, i, j] = mu1
            out[LAW_U_EQ, i, j] = u_eq
            out[LAW_U_S, i, j] = u_s
            out[LAW_U, i, j] = u
    return out


@kernel
def gravity_rows(q, moments, gx, gy, gz, c2, s2):
    """Eq. (23) over (M, 3) angles (rad) -> (M, 3) holding torques (N m).

    moments (H, 3): first_u, first_f (kg m) and a "none" flag (1.0: exactly zero torque),
    row i % H for angle row i.
    """
    m = q.shape[0]
    rows = moments.shape[0]
    out = np.empty((m, 3))
    for i in range(m):
        h = i % rows
        if moments[h, 2] != 0.0:
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            out[i, 2] = 0.0
        else:
            out[i, 0], out[i, 1], out[i, 2] = gravity(
                q[i, 0], q[i, 1], q[i, 2], moments[h, 0], moments[h, 1], gx, gy, gz, c2, s2
            )
    return out


@kernel
def limit_rows(tau, q, joint):
    """The supervisor's limit over (M, 3) torques with the pose q (M, 3) it applies to.

    joint: the (N_JOINT_ROWS, 3) table (soft low / high, torque limit rows used). Returns
    (torque (M, 3), any soft-limited, any saturated).
    """
    m = tau.shape[0]
    out = np.empty((m, 3))
    soft = False
    sat = False
    for i in range(m):
        for j in range(3):
            value, blocked, saturated = limit(
                tau[i, j], q[i, j], joint[JOINT_SOFT_LOW, j], joint[JOINT_SOFT_HIGH, j], joint[JOINT_TORQUE_LIMIT, j]
            )
            out[i, j] = value
            soft = soft or blocked
            sat = sat or saturated
    return out, soft, sat


@kernel
def control_step(
    flags, kind, ts, ramp_weight, gx, gy, gz, c2, s2, q, dq, qd, dqd, prev_error, integral, gains, moments, joint, ramp
):
    """One cycle of JointController.compute over M trials (eqs. 10-20, 23, 24).

    q, dq (M, 3) measured (rad, rad/s); qd, dqd (R, 3) reference (R = 1: one row for every
    trial); prev_error, integral (M, 3) the law's state; gains (4, G, 3) k1, k2, rho, lam;
    moments (H, 3) of gravity_rows; joint (N_JOINT_ROWS, 3) per-joint constants; ramp
    (M, 3) the torque the crossfade starts from (N m), weighted by ramp_weight in [0, 1].

    Per joint: e = q_d - q, de (difference or velocity), int(e) += e T_s, the law (kind),
    tau_g (eq. 23), tau = command_gain u + tau_g (eq. 24), the crossfade
    tau_from + a (tau - tau_from). With FAST in flags the inputs are checked first (every
    q, dq, q_d, dq_d and tau finite, |dq| within the velocity limit; otherwise the code is
    ABNORMAL and the caller takes its supervised path) and the effort row is the limited
    torque (the supervisor's output when every trial is "ok"); without FAST it is tau.
    Returns (code, block (N_ROWS, M, 3)).
    """
    fast = (flags & FAST) != 0
    difference = (flags & DIFFERENCE) != 0
    ramping = (flags & RAMP) != 0
    m = q.shape[0]
    ref_rows = qd.shape[0]
    gain_rows = gains.shape[1]
    moment_rows = moments.shape[0]
    code = 0
    if fast:
        for i in range(m):
            for j in range(3):
                if not (math.isfinite(q[i, j]) and math.isfinite(dq[i, j])):
                    return ABNORMAL, np.empty((0, m, 3))
                if abs(dq[i, j]) > joint[JOINT_VELOCITY_LIMIT, j]:
                    return ABNORMAL, np.empty((0, m, 3))
        for r in range(ref_rows):
            for j in range(3):
                if not (math.isfinite(qd[r, j]) and math.isfinite(dqd[r, j])):
                    return ABNORMAL, np.empty((0, m, 3))
    out = np.empty((N_ROWS, m, 3))
    for i in range(m):
        r = i % ref_rows
        g = i % gain_rows
        h = i % moment_rows
        if moments[h, 2] != 0.0:
            tg0 = 0.0
            tg1 = 0.0
            tg2 = 0.0
        else:
            tg0, tg1, tg2 = gravity(q[i, 0], q[i, 1], q[i, 2], moments[h, 0], moments[h, 1], gx, gy, gz, c2, s2)
        out[GRAVITY, i, 0] = tg0
        out[GRAVITY, i, 1] = tg1
        out[GRAVITY, i, 2] = tg2
        for j in range(3):
            e = qd[r, j] - q[i, j]
            if difference:
                de = (e - prev_error[i, j]) / ts
            else:
                de = dqd[r, j] - dq[i, j]
            ie = integral[i, j] + e * ts
            s, mu1, u_eq, u_s, u = law(kind, e, de, ie, gains[0, g, j], gains[1, g, j], gains[2, g, j], gains[3, g, j])
            command_gain = joint[JOINT_COMMAND_GAIN, j]
            tau = command_gain * u + out[GRAVITY, i, j]
            if ramping:
                tau = ramp[i, j] + ramp_weight * (tau - ramp[i, j])
            if fast:
                if not math.isfinite(tau):
                    return ABNORMAL, np.empty((0, m, 3))
                tau, blocked, saturated = limit(
                    tau, q[i, j], joint[JOINT_SOFT_LOW, j], joint[JOINT_SOFT_HIGH, j], joint[JOINT_TORQUE_LIMIT, j]
                )
                if blocked:
                    code |= SOFT_LIMITED
                if saturated:
                    code |= SATURATED
            out[EFFORT, i, j] = tau
            out[REFERENCE_POSITION, i, j] = qd[r, j]
            out[REFERENCE_VELOCITY, i, j] = dqd[r, j]
            out[POSITION, i, j] = q[i, j]
            out[VELOCITY, i, j] = dq[i, j]
            out[ERROR, i, j] = e
            out[ERROR_RATE, i, j] = de
            out[ERROR_INTEGRAL, i, j] = ie
            out[SLIDING_SURFACE, i, j] = s
            out[MEMBERSHIP, i, j] = mu1
            out[EQUIVALENT_NM, i, j] = command_gain * u_eq
            out[SWITCHING_NM, i, j] = command_gain * u_s
            out[U_EQ, i, j] = u_eq
            out[U_S, i, j] = u_s
            out[U, i, j] = u
    return code, out


# --------------------------------------------------------------------------- warm-up
_loaded = False


def load() -> None:
    """Load (or, with an empty cache, compile) the kernels of the controller's cycle, once
    per process: control_step, law_step, gravity_rows, limit_rows and the quintic sampler.

    Each of them has one signature (C-ordered float64 rows whatever B, kind or mode), so one
    call with small arrays covers every configuration. JointController calls it when it is
    built, so that a node's first cycle never waits for machine code.
    """
    global _loaded
    if _loaded:
        return
    from exo_planning.trajectory import JointTrajectorySpline

    rows = np.zeros((1, 3))
    table = np.zeros((N_JOINT_ROWS, 3))
    gains = np.ones((4, 1, 3))
    gravity_constants = (0.0, 0.0, -9.81, 1.0, 0.0)
    control_step(FAST, PD, 0.002, 0.0, *gravity_constants, rows, rows, rows, rows, rows, rows, gains, rows, table, rows)
    law_step(PD, True, 0.002, rows, rows, rows, rows, gains)
    gravity_rows(rows, rows, *gravity_constants)
    limit_rows(rows, rows, table)
    spline = JointTrajectorySpline([0.0, 1.0], np.zeros((2, 3)))
    spline.sample(0.5)
    spline.sample(np.array([0.5]))
    _loaded = True


def warm() -> None:
    """Call every kernel once with the argument types of the node and the offline runner.

    B = 1 and B > 1 rows, every controller kind, both derivative sources, every gravity
    mode (one mode for all trials and one per trial), fast and supervised paths, the
    quintic sampler at a scalar time and at an array of times. Fills the on-disk cache
    (numba compiles each signature once; every later process loads it).
    """
    from exo_planning.trajectory import JointTrajectorySpline

    from .controller import JointController
    from .gravity import GRAVITY_MODES, GravityCompensator
    from .laws import (
        CONTROLLER_KINDS,
        DERIVATIVE_SOURCES,
        SlidingModeLaw,
        equivalent_control,
        fuzzy_memberships,
        fuzzy_rule_outputs,
        fuzzy_switching_blend,
        sign_switching_control,
        sliding_surface,
    )
    from .reference import ReferenceQueue

    x = np.linspace(-1.0, 1.0, 6).reshape(2, 3)
    sliding_surface(x, x, x, 1.0, 1.0)
    equivalent_control(x, x, 1.0, 1.0)
    mu1, mu2 = fuzzy_memberships(x, 2.0)
    fuzzy_rule_outputs(x, 1.0)
    fuzzy_switching_blend(mu1, mu2, x, x)
    sign_switching_control(x, 1.0)
    spline = JointTrajectorySpline([0.0, 0.5], [[0.1, -1.0, 1.2], [0.2, -0.9, 1.3]])
    spline.sample(0.25)
    spline.sample(np.array([0.1, 0.2]))
    JointTrajectorySpline([0.0], [[0.1, -1.0, 1.2]]).sample(0.25)
    for kind in CONTROLLER_KINDS:
        for derivative in DERIVATIVE_SOURCES:
            for state in (x[0], x):
                law_model = SlidingModeLaw(kind, [1.0] * 3, [0.1] * 3, [0.5] * 3, [2.0] * 3, 0.002, derivative)
                law_model.step(state, state, state, state)
    q0 = np.array([0.1, -1.0, 1.2])
    for batch in ((), (1,), (4,)):
        modes = list(GRAVITY_MODES)
        if batch:
            modes.append(tuple(GRAVITY_MODES[i % len(GRAVITY_MODES)] for i in range(batch[0])))
        for mode in modes:
            for kind in CONTROLLER_KINDS:
                for derivative in DERIVATIVE_SOURCES:
                    ctrl = JointController(controller=kind, gravity=mode, derivative=derivative, batch_shape=batch)
                    q = np.broadcast_to(q0, batch + (3,)).copy()
                    ctrl.set_reference(ReferenceQueue(q0))
                    for k in range(3):  # start-up, crossfade, plain cycle
                        ctrl.compute(0.002 * k, q, np.zeros_like(q))
                    ctrl.set_reference(None)
                    ctrl.compute(0.5, q, np.zeros_like(q))  # holding a pose
                    bad = q.copy()
                    bad[..., 0] = np.nan
                    ctrl.compute(0.502, bad, np.zeros_like(q))  # the supervised path and the hold torque
                    GravityCompensator(ctrl.model).torque(q, mode)


__all__ = [
    "FSMC",
    "PD",
    "SMC",
    "blend",
    "control_step",
    "equivalent",
    "gravity",
    "gravity_rows",
    "law",
    "law_step",
    "limit",
    "load",
    "limit_rows",
    "memberships",
    "rules",
    "sign_switching",
    "surface",
    "warm",
]
