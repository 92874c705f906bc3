"""Tests of exo_control.controller.JointController (eq. 24, modes, safety, batching)."""

import dataclasses

import numpy as np
import pytest

from exo_control.controller import (
    ASMC_REASON,
    ControllerInputError,
    GainError,
    JointController,
    ModeError,
)
from exo_control.gains import table_ii_gains
from exo_control.gravity import GravityCompensator, gravity_torque
from exo_control.reference import ReferenceQueue
from exo_planning.robot_model import load_robot_model
from exo_planning.trajectory import JointTrajectorySpline

MODEL = load_robot_model()
TRUE_GRAVITY = GravityCompensator(MODEL)
KC = MODEL.command_gain_nm_per_unit
TS = 0.002
POSE = np.array([0.3, -0.8, 0.9])  # inside every limit, gravity loads every joint


class Sine:
    """q_d(t) = center + amp sin(w t + phase), per joint (batch-capable)."""

    def __init__(self, center=POSE, amp=(0.05, 0.08, 0.1), w=(2.0, 3.0, 4.0), phase=0.0):
        self.center, self.amp, self.w, self.phase = np.asarray(center), np.asarray(amp), np.asarray(w), phase

    def sample(self, t):
        arg = self.w * t + self.phase
        return (
            self.center + self.amp * np.sin(arg),
            self.amp * self.w * np.cos(arg),
            -self.amp * self.w**2 * np.sin(arg),
        )


class Plant:
    """Decoupled joint inertias with the arm's true gravity and an unmodelled payload torque.

    J qdd = tau - tau_g_full(q) - b dq - payload(q); semi-implicit Euler at dt. (..., 3).
    """

    def __init__(self, q0, payload_nm=(0.0, 0.0, 0.0), inertia=(0.35, 0.35, 0.04), damping=0.5, dt=TS):
        self.q = np.array(q0, dtype=float)
        self.dq = np.zeros_like(self.q)
        self.payload = np.asarray(payload_nm)
        self.inertia, self.damping, self.dt = np.asarray(inertia), damping, dt

    def step(self, tau):
        acc = (tau - TRUE_GRAVITY.torque(self.q, "full") - self.damping * self.dq - self.payload) / self.inertia
        self.dq = self.dq + self.dt * acc
        self.q = self.q + self.dt * self.dq


def make(**kwargs):
    kwargs.setdefault("transfer_time_s", 0.0)
    return JointController(MODEL, table_ii_gains(), **kwargs)


def run(ctrl, plant, t0, steps, ref=None):
    outs = []
    for k in range(steps):
        out = ctrl.compute(t0 + k * TS, plant.q, plant.dq)
        plant.step(out.effort_nm)
        outs.append(out)
    return outs


def test_effort_is_command_gain_times_u_plus_gravity_eq_24():
    ctrl = make(controller="fsmc", gravity="full")
    ctrl.set_reference(Sine())
    for k in range(200):
        q = POSE + 0.03 * np.sin(5.0 * k * TS + np.array([0.0, 1.0, 2.0]))
        out = ctrl.compute(k * TS, q, np.zeros(3))
        law = ctrl._law.last_output
        np.testing.assert_array_equal(out.equivalent_control, KC * law.equivalent_control)
        np.testing.assert_array_equal(out.switching_control, KC * law.switching_control)
        np.testing.assert_array_equal(out.gravity_torque, gravity_torque(q, MODEL, "full"))
        np.testing.assert_allclose(out.effort_nm, KC * law.u + out.gravity_torque, rtol=1e-15)
        np.testing.assert_array_equal(out.error, out.reference_position - q)
        assert out.effort is out.effort_nm and out.safety_state == "ok"


def test_holds_the_measured_pose_without_a_reference_and_follows_a_spline():
    ctrl = make()
    plant = Plant(POSE)
    first = ctrl.compute(0.0, plant.q, plant.dq)
    np.testing.assert_array_equal(first.reference_position, POSE)
    np.testing.assert_array_equal(first.error, 0.0)
    np.testing.assert_array_equal(first.effort_nm, gravity_torque(POSE, MODEL, "full"))  # u = 0: no kick
    target = POSE + np.array([0.2, 0.3, -0.3])
    ctrl.set_reference(JointTrajectorySpline([0.0, 1.5], [POSE, target], start_time_s=0.1))
    outs = run(ctrl, plant, TS, 1500)
    np.testing.assert_allclose(outs[-1].reference_position, target, atol=1e-12)  # held after the end
    assert np.max(np.abs(outs[-1].error)) < 0.02


def test_fsmc_removes_the_payload_error_pd_leaves():
    # N m the compensation does not know about: half of what the switching term can hold
    # (|u_s| <= rho in driver units, rho * command gain in N m), so FSMC can remove it.
    payload = 0.5 * table_ii_gains().rho * KC
    final = {}
    for kind in ("pd", "fsmc"):
        ctrl = make(controller=kind, gravity="full")
        plant = Plant(POSE, payload_nm=payload)
        outs = run(ctrl, plant, 0.0, 2500)
        final[kind] = np.abs(outs[-1].error)
    # PD settles at e = payload / (command gain * k1); FSMC's integral action removes it.
    np.testing.assert_allclose(final["pd"], payload / (KC * table_ii_gains().k1), rtol=0.02)
    assert np.all(final["fsmc"] < 0.25 * final["pd"])


def test_batched_equals_per_trial_loop_exactly():
    rng = np.random.default_rng(1)
    b = 4
    q0 = POSE + rng.normal(scale=0.05, size=(b, 3))
    payload = rng.uniform(0.0, 1.0, size=(b, 3))
    batched = JointController(MODEL, table_ii_gains(), batch_shape=(b,), transfer_time_s=0.1)
    batched.set_reference(Sine())
    plant = Plant(q0, payload_nm=payload)
    singles = [JointController(MODEL, table_ii_gains(), transfer_time_s=0.1) for _ in range(b)]
    plants = [Plant(q0[i], payload_nm=payload[i]) for i in range(b)]
    for c in singles:
        c.set_reference(Sine())
    for k in range(300):
        if k == 120:
            batched.set_mode(controller="pd", gravity="partial")
            for c in singles:
                c.set_mode(controller="pd", gravity="partial")
        out = batched.compute(k * TS, plant.q, plant.dq)
        plant.step(out.effort_nm)
        for i in range(b):
            single = singles[i].compute(k * TS, plants[i].q, plants[i].dq)
            plants[i].step(single.effort_nm)
            for field in ("effort_nm", "sliding_surface", "error_integral", "gravity_torque", "switching_control"):
                np.testing.assert_array_equal(getattr(out, field)[i], getattr(single, field))


@pytest.mark.parametrize(
    "start, change",
    [
        ("pd", {"controller": "fsmc"}),
        ("fsmc", {"controller": "pd"}),
        ("fsmc", {"controller": "smc"}),
        ("fsmc", {"gravity": "none"}),
        ("pd", {"gravity": "partial", "controller": "fsmc"}),
    ],
)
def test_mode_switch_is_bumpless(start, change):
    transfer = 0.2
    ctrl = make(controller=start, gravity="full", transfer_time_s=transfer)
    ctrl.set_reference(Sine(amp=(0.02, 0.02, 0.02)))
    plant = Plant(POSE, payload_nm=np.array([0.8, 1.5, 0.6]))
    outs = run(ctrl, plant, 0.0, 600)
    before, normal = outs[-1].effort_nm, np.max(np.abs(outs[-1].effort_nm - outs[-2].effort_nm))
    ctrl.set_mode(**change)
    after = run(ctrl, plant, 600 * TS, 1)[0]
    # What the new configuration commands by itself (eq. 24, from the reported terms):
    new = after.equivalent_control + after.switching_control + after.gravity_torque
    jump = np.max(np.abs(new - before))
    # The crossfade sends exactly T_s / transfer_time of that jump in the first cycle.
    np.testing.assert_allclose(after.effort_nm - before, (TS / transfer) * (new - before), rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(after.effort_nm - before)) < max(0.1, 3 * normal)  # N m
    if change == {"controller": "fsmc"}:
        assert jump < 0.01  # re-seeding S = 0 alone makes PD -> FSMC bumpless
    else:
        assert jump > 0.5  # without the crossfade these switches jump by about a N m or more
    settled = run(ctrl, plant, 601 * TS, int(transfer / TS))[-1]
    np.testing.assert_allclose(
        settled.effort_nm, settled.equivalent_control + settled.switching_control + settled.gravity_torque, rtol=1e-12
    )


@pytest.mark.parametrize("gravity", ["none", "partial", "full"])
def test_start_up_crossfades_from_the_holding_torque(gravity):
    transfer = 0.2
    ctrl = make(controller="fsmc", gravity=gravity, transfer_time_s=transfer)
    plant = Plant(POSE)  # at rest, the model's own gravity, no payload
    hold = gravity_torque(POSE, MODEL, "full")  # eq. 23, every segment: what keeps the arm still
    first = run(ctrl, plant, 0.0, 1)[0]
    new = first.equivalent_control + first.switching_control + first.gravity_torque
    # Nothing has been sent before the first cycle: the crossfade starts at the holding
    # torque and moves T_s / transfer_time of the way to the law's torque.
    np.testing.assert_allclose(first.effort_nm, hold + (TS / transfer) * (new - hold), rtol=1e-9, atol=1e-12)
    if gravity == "full":
        # The law itself holds this plant (its gravity is the model's): the arm does not move
        # while the law fades in. 1e-9 rad: the rounding of tau_g - tau_g over 100 steps; an
        # unsupported share of the weight would move the elbow at tau_g / J = 39 rad/s^2 (a
        # fade from zero torque moves this plant's joints 0.04 / 0.15 / 0.09 rad).
        outs = run(ctrl, plant, TS, int(transfer / TS))
        drift = np.max(np.abs(np.array([out.position for out in outs]) - POSE))
        assert drift < 1e-9, drift


def test_entering_fsmc_from_pd_reseeds_the_surface_to_zero():
    ctrl = make(controller="pd")
    plant = Plant(POSE, payload_nm=np.array([0.8, 1.5, 0.6]))
    run(ctrl, plant, 0.0, 1000)  # PD winds the unused integral up
    before = np.abs(ctrl.last_output.sliding_surface)
    assert np.all(before > 0.1)
    ctrl.set_mode(controller="fsmc")
    out = run(ctrl, plant, 1000 * TS, 1)[0]
    assert np.all(np.abs(out.sliding_surface) < 0.01 * before)


def test_asmc_and_unknown_modes_are_refused_with_the_reason():
    ctrl = make(controller="fsmc", gravity="partial")
    with pytest.raises(ModeError) as info:
        ctrl.set_mode(controller="asmc")
    assert str(info.value) == ASMC_REASON
    with pytest.raises(ModeError, match="pd, smc, fsmc"):
        ctrl.set_mode(controller="pid", gravity="full")
    with pytest.raises(ModeError, match="none, partial, full"):
        ctrl.set_mode(controller="pd", gravity="payload")
    assert (ctrl.controller, ctrl.gravity_mode) == ("fsmc", "partial")
    with pytest.raises(ModeError, match="regressor"):
        make(controller="asmc")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"k1": -1.0}, "k1"),
        ({"k2": float("nan")}, "finite"),
        ({"rho": 1e3}, "rho"),
        ({"lam": 0.0}, "lam"),
        ({"k1": float("inf")}, "finite"),
        ({}, "at least one"),
    ],
)
def test_set_gains_validates_and_keeps_old_gains_on_refusal(kwargs, message):
    ctrl = make()
    before = ctrl.gains
    with pytest.raises(GainError, match=message):
        ctrl.set_gains("shoulder_flexion", **kwargs)
    assert ctrl.gains is before
    np.testing.assert_array_equal(ctrl._law.gains["k1"], before.k1)


def test_set_gains_applies_to_the_law():
    ctrl = make()
    ctrl.set_gains("elbow_flexion", k1=12.5, lam=3.0)
    ctrl.set_gains(0, rho=0.1)
    np.testing.assert_array_equal(ctrl._law.gains["k1"], [11.0, 18.0, 12.5])
    np.testing.assert_array_equal(ctrl._law.gains["lam"], [2.0, 2.0, 3.0])
    np.testing.assert_array_equal(ctrl.gains.rho, [0.1, 0.8, 0.3])
    with pytest.raises(GainError, match="unknown joint"):
        ctrl.set_gains("wrist", k1=1.0)


def test_estop_then_reset_rebases_on_the_measured_pose():
    ctrl = make(transfer_time_s=0.2)
    ctrl.set_reference(Sine(amp=(0.3, 0.3, 0.3)))
    plant = Plant(POSE)
    run(ctrl, plant, 0.0, 200)
    ctrl.estop("red button")
    outs = run(ctrl, plant, 200 * TS, 25)  # limp: the arm falls (slower than the velocity trip)
    assert all(np.array_equal(o.effort_nm, np.zeros(3)) and o.safety_state == "estop" for o in outs)
    assert ctrl.status.reason == "red button"
    fallen = plant.q.copy()
    ctrl.reset()
    out = run(ctrl, plant, 225 * TS, 1)[0]
    assert out.safety_state == "ok"
    assert ctrl.reference is None  # a plain trajectory is dropped, not resumed
    np.testing.assert_array_equal(out.reference_position, fallen)  # holds where the arm is
    np.testing.assert_array_equal(out.error_integral, 0.0)
    # It ramps from zero torque toward holding the pose, never toward the stale reference.
    np.testing.assert_allclose(out.effort_nm, (TS / 0.2) * gravity_torque(fallen, MODEL, "full"), rtol=1e-12)
    later = run(ctrl, plant, 226 * TS, 100)
    np.testing.assert_allclose(later[-1].reference_position, fallen)


def test_watchdog_holds_then_recovery_rebases_a_reference_queue():
    ctrl = make(watchdog_timeout_s=0.05)
    plant = Plant(POSE)
    queue = ReferenceQueue(POSE)
    ctrl.set_reference(queue)
    queue.add(JointTrajectorySpline([0.0, 2.0], [POSE, POSE + 0.3]))
    last = run(ctrl, plant, 0.0, 100)[-1]
    t_last = 99 * TS
    assert ctrl.check_watchdog(t_last + 0.01) is None
    safe = ctrl.check_watchdog(t_last + 0.08)
    assert safe.safety_state == "watchdog" and "no joint state" in safe.safety_reason
    # Hold at the last measured pose: gravity + PD toward it (0) - k2 * last dq (damping).
    damping = KC * table_ii_gains().k2 * last.velocity
    np.testing.assert_allclose(safe.effort_nm, gravity_torque(last.position, MODEL, "full") - damping, rtol=1e-12)
    assert ctrl.check_watchdog(t_last + 0.09) is not None  # keeps sending the safe output
    out = ctrl.compute(t_last + 0.09, plant.q, plant.dq)  # states are back
    assert out.safety_state == "ok" and ctrl.reference is queue
    np.testing.assert_array_equal(out.reference_position, plant.q)  # re-based: stale segment dropped
    assert len(queue) == 0
    assert ctrl.check_watchdog(t_last + 0.1) is None


def test_non_finite_state_faults_and_is_never_a_torque():
    ctrl = make()
    plant = Plant(POSE)
    run(ctrl, plant, 0.0, 10)
    out = ctrl.compute(10 * TS, np.array([np.nan, -0.8, 0.9]), np.zeros(3))
    assert np.all(np.isfinite(out.effort_nm)) and out.safety_state == "fault"
    assert "non-finite input: q[shoulder_abduction]=nan" in out.safety_reason
    # Hold: gravity at the last valid pose plus the PD part toward it.
    later = ctrl.compute(11 * TS, plant.q, plant.dq)
    assert later.safety_state == "fault" and np.all(np.isfinite(later.effort_nm))
    ctrl.reset()
    again = ctrl.compute(12 * TS, plant.q, plant.dq)
    assert again.safety_state == "ok" and np.all(np.isfinite(again.sliding_surface))


def test_broken_reference_is_a_fault_with_its_reason():
    class Broken:
        def sample(self, t):
            raise RuntimeError("segment lost")

    ctrl = make()
    ctrl.compute(0.0, POSE, np.zeros(3))
    ctrl.set_reference(Broken())
    out = ctrl.compute(TS, POSE, np.zeros(3))
    assert out.safety_state == "fault" and "segment lost" in out.safety_reason
    assert np.all(np.isfinite(out.effort_nm))


def test_set_reference_none_holds_the_last_reference_point():
    ctrl = make()
    plant = Plant(POSE)
    ctrl.set_reference(Sine())
    outs = run(ctrl, plant, 0.0, 300)
    ctrl.set_reference(None)
    after = run(ctrl, plant, 300 * TS, 1)[0]
    np.testing.assert_array_equal(after.reference_position, outs[-1].reference_position)
    np.testing.assert_array_equal(after.reference_velocity, 0.0)


def test_bad_input_raises_and_changes_nothing():
    ctrl = make()
    ctrl.compute(0.0, POSE, np.zeros(3))
    before = dataclasses.asdict(ctrl.last_output)
    with pytest.raises(ControllerInputError, match="shape"):
        ctrl.compute(TS, np.zeros(4), np.zeros(4))
    with pytest.raises(ControllerInputError, match="t: expected a number"):
        ctrl.compute("now", POSE, np.zeros(3))
    with pytest.raises(ControllerInputError, match="sample"):
        ctrl.set_reference(object())
    after = dataclasses.asdict(ctrl.last_output)
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    assert ctrl.status.counters["states"] == 1
