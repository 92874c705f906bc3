"""The offline runner's fused inner loop: many closed-loop control steps per compiled call.

Between two events a step of the offline runner (exo_bringup.experiments.offline) is the
same three kernel calls every time: the active reference segment sampled by the compiled
quintic evaluator (exo_planning.trajectory._quintic_into, what JointTrajectorySpline.sample
calls), the controller's cycle (exo_control.kernel.control_step with FAST, what
JointController.compute calls when every trial is "ok") and the plant's step
(exo_sim.kernel.drink_step while the hand holds the bottle, then exo_sim.kernel.plant_step,
what ExoSimulator.step calls). `fused_steps` runs those calls for steps k0, k0 + 1, ...
in one compiled loop and writes each step's recorded fields into preallocated arrays, so
the per-step cost is the kernels' arithmetic instead of Python's dispatch around them.
Nothing is re-implemented here: the loop calls the kernels the node path calls, with the
arguments that path passes, in its order.

The loop stops, before doing anything for that step, at the step `k_stop` that the caller
(`run_chunk`) computes from the events: the next segment's start, the next glove command,
the grasp (the glove finishing closing), the task's last step. It also stops at a step
whose control_step call reports ABNORMAL (a non-finite input or a velocity trip: the
supervisor's work, which the caller's JointController.compute does). The caller then runs
that step the step-by-step way (compute, glove schedule, ExoSimulator.step) and re-enters.
`run_chunk` hands the loop's end state back to the controller (JointController.advance_fast)
and the simulator, so either way of running a step continues from the same state, and the
fused runner records the same numbers as the step-by-step runner bit for bit
(test_fused_offline.py).

Shapes: M = B trials, J = 3 joints; states (M, 3); recorded fields (R, N, M, 3) for R
fields over N steps. Units: s, rad, rad/s, N m, kg.

The kernel's on-disk cache key includes a hash of the source files whose kernels it calls
(numba checks only the caller's own file), so an edit of any of them recompiles it.
"""

from __future__ import annotations

import bisect
import hashlib
from pathlib import Path

import numpy as np

from exo_control import kernel as control_kernel
from exo_planning import compiled, trajectory
from exo_planning.compiled import kernel
from exo_planning.trajectory import JointTrajectorySpline, _quintic_into
from exo_sim import kernel as plant_kernel
from exo_sim.realism import GLOVE_CLOSED
from exo_sim.simulator import Measurement, SimulatorError

#: Why fused_steps returned (its first result).
STOPPED = 0  # reached k_stop
ABNORMAL = 1  # control_step reported ABNORMAL at the returned step: nothing done for it
DIVERGED = 2  # the plant's state became non-finite in the returned step

#: No drinking check in the loop's steps (the hand holds no bottle, or payload is off).
NO_DRINK = -1


def _dependency_stamp() -> int:
    """A hash of the sources of every kernel fused_steps calls, as an int: part of the
    cached kernel's key, so that an edit of any of them recompiles the loop."""
    digest = hashlib.sha256()
    for module in (control_kernel, plant_kernel, trajectory, compiled):
        digest.update(Path(module.__file__).read_bytes())
    return int(digest.hexdigest()[:15], 16)


def _make_fused_steps(dependencies: int):
    """fused_steps, compiled with `dependencies` (the _dependency_stamp) in its cache key."""

    @kernel
    def fused_steps(k0, k_stop, times, reference, control, law, ramp, measured, record, plant, drink):
        """Closed-loop steps k0, k0 + 1, ... < k_stop of the offline runner (see the module).

        times (N,) s: the controller's time of every step. reference: (knots (K,) s, coef
        (K-1, 6, J), positions (K, J) rad) of the active segment (a hold: K = 1). control:
        (flags, kind, T_s, gx, gy, gz, c2, s2, gains, moments, joint) of control_step. law:
        (prev_error, integral) (M, 3), updated. ramp: (on, start s, transfer s, from (M, 3)
        N m). measured: (qm, dqm) (M, 3), the measurement of step k0, updated. record:
        (rows (R,) int64 of control_step's block, fields (R, N, M, 3), payload (N, M) kg),
        written at each step done. plant: (q, dq, q_next, dq_next, applied, motor, line,
        head, saturate, limits, gain_ratio, phasor, rot, disturbance_on, extra, extra_on,
        const, grav, friction (tuple), stops (tuple), integrator, substeps, h, encoder_on,
        resolution, inv_period, alpha, prev, vel): ExoSimulator.step's plant_step
        arguments and buffers. drink: (mode or NO_DRINK, bare, payload, mouth, tolerance,
        max_speed, held, mass, rate, empty, period): its drink_step arguments.

        Returns (why, k, head, ramp_on, soft_limited, saturated, last): why STOPPED,
        ABNORMAL or DIVERGED; k the first step not done (the one that stopped the loop);
        head the actuator's delay-line head; ramp_on whether the crossfade still runs; the
        number of steps done whose code had SOFT_LIMITED / SATURATED; last the block of
        the last step done ((0, M, 3) when none). The plant's state after the last step
        done is in plant's q, dq, applied, motor, its measurement in measured.
        """
        _stamp = dependencies  # the closure puts it in the cache key (_dependency_stamp)
        knots, coef, positions = reference
        flags, kind, ts, gx, gy, gz, c2, s2, gains, moments, joint = control
        prev_error, integral = law
        ramp_on, ramp_start, transfer, ramp_from = ramp
        qm, dqm = measured
        rows, fields, payload_out = record
        (
            q,
            dq,
            q_next,
            dq_next,
            applied,
            motor,
            line,
            head,
            saturate,
            limits,
            gain_ratio,
            phasor,
            rot,
            disturbance_on,
            extra,
            extra_on,
            const,
            grav,
            friction,
            stops,
            integrator,
            substeps,
            h,
            encoder_on,
            resolution,
            inv_period,
            alpha,
            prev,
            vel,
        ) = plant
        mode, bare, payload, mouth, tolerance, max_speed, held, mass, rate, empty, period = drink
        m = qm.shape[0]
        joints = positions.shape[1]
        no_ramp = np.zeros((1, 3))
        last = np.empty((0, m, 3))
        soft = 0
        sat = 0
        why = STOPPED
        k = k0
        while k < k_stop:
            t = times[k]
            # The reference as ReferenceQueue.sample -> JointTrajectorySpline.sample gives it.
            sample = np.zeros((3, 1, joints))
            _quintic_into(sample, 0, t, knots, coef, positions)
            # The crossfade as JointController._ramp_weight gives it (ends once a >= 1).
            step_flags = flags
            weight = 0.0
            ramp_rows = no_ramp
            if ramp_on:
                ramp_on, a = control_kernel.crossfade_weight(t, ramp_start, transfer)
                if ramp_on:
                    step_flags = flags | control_kernel.RAMP
                    weight = a
                    ramp_rows = ramp_from
            code, block = control_kernel.control_step(
                step_flags,
                kind,
                ts,
                weight,
                gx,
                gy,
                gz,
                c2,
                s2,
                qm,
                dqm,
                sample[0],
                sample[1],
                prev_error,
                integral,
                gains,
                moments,
                joint,
                ramp_rows,
            )
            if code & control_kernel.ABNORMAL:
                why = ABNORMAL
                break
            if code & control_kernel.SOFT_LIMITED:
                soft += 1
            if code & control_kernel.SATURATED:
                sat += 1
            prev_error = block[control_kernel.ERROR]
            integral = block[control_kernel.ERROR_INTEGRAL]
            last = block
            for r in range(rows.size):
                fields[r, k] = block[rows[r]]
            for b in range(m):
                payload_out[k, b] = mass[b] if held[b] else 0.0
            # ExoSimulator.step: the bottle at the start of the step, then the plant.
            if mode != NO_DRINK:
                plant_kernel.drink_step(
                    q, dq, const, bare, payload, mouth, mode, tolerance, max_speed, held, mass, rate, empty, period
                )
            finite, head = plant_kernel.plant_step(
                q,
                dq,
                block[control_kernel.EFFORT],
                line,
                head,
                saturate,
                limits,
                gain_ratio,
                phasor,
                rot,
                disturbance_on,
                extra,
                extra_on,
                const,
                grav,
                *friction,
                *stops,
                integrator,
                substeps,
                h,
                encoder_on,
                resolution,
                inv_period,
                alpha,
                prev,
                vel,
                q_next,
                dq_next,
                applied,
                motor,
                qm,
                dqm,
            )
            if not finite:
                why = DIVERGED
                break
            q, q_next = q_next, q
            dq, dq_next = dq_next, dq
            k += 1
        # The state after the last step done, in the buffers the caller reads (plant's q, dq):
        # after an odd number of swaps it is in the caller's q_next.
        if (k - k0) % 2 == 1:
            q_next[:] = q
            dq_next[:] = dq
        return why, k, head, ramp_on, soft, sat, last

    return fused_steps


fused_steps = _make_fused_steps(_dependency_stamp())


class FusedRunner:
    """Runs chunks of fused steps for one offline run (its controller, simulator, queue).

    controller: the run's JointController (batch (B,)); simulator: its ExoSimulator;
    reference: the ReferenceQueue set on the controller; times (N,) s: the controller's
    time of every step (offline.ros_time of the simulator's); glove_steps: the steps at
    which the glove schedule applies a command (sorted); rows: control_step block rows of
    the recorded fields; fields (R, N, B, 3) and payload (N, B): the run's record arrays.
    """

    def __init__(self, controller, simulator, reference, times, glove_steps, rows, fields, payload):
        self.controller = controller
        self.simulator = simulator
        self.reference = reference
        self.times = times
        self.glove_steps = list(glove_steps)
        self.rows = np.asarray(rows, dtype=np.int64)
        self.fields = fields
        self.payload = payload
        self.fused_steps = 0  # steps run by fused_steps (the rest ran step by step)

    def next_stop(self, k: int, limit: int) -> int:
        """The first step >= k (at most limit) that the loop must leave to Python: a
        segment's start, a glove command, the grasp. k itself when step k is one."""
        stop = limit
        i = bisect.bisect_left(self.glove_steps, k)
        if i < len(self.glove_steps):
            stop = min(stop, self.glove_steps[i])
        schedule = self.reference.schedule()
        if schedule is None:
            return k
        _hold, starts, _segments = schedule
        j = bisect.bisect_right(starts, self.times[k])
        if j < len(starts):
            stop = min(stop, int(np.searchsorted(self.times, starts[j], side="left")))
        sim = self.simulator
        if sim._grasp_pending and sim.uncertainty.payload.enabled:
            # ExoSimulator._events grasps at the first step whose start sees the glove closed.
            for s in range(k, stop):
                if sim.glove.state(sim._t0 + s * sim._period) == GLOVE_CLOSED:
                    return s
        return stop

    def run_chunk(self, k: int, limit: int, measurement):
        """Fused steps from k while no event and no abnormal input interrupts them, at most
        up to limit (exclusive). Returns (k, measurement, output): the first step not done,
        the measurement at its start and the last step's ControlOutput (None when no step was
        done: step k is then the caller's to run step by step)."""
        ctrl, sim = self.controller, self.simulator
        inputs = ctrl.fast_path_inputs()
        if inputs is None or ctrl.reference is not self.reference or sim._injections:
            return k, measurement, None
        stop = self.next_stop(k, limit)
        if stop <= k:
            return k, measurement, None
        reference = self._reference_table(self.times[k])
        if reference is None:
            return k, measurement, None
        b = sim.n_trials
        qm = np.array(measurement.position_rad, dtype=float, order="C")
        dqm = np.array(measurement.velocity_rad_s, dtype=float, order="C")
        law = (inputs.prev_error, inputs.integral)
        ramp = (inputs.ramp_on, inputs.ramp_start_s, inputs.transfer_time_s, inputs.ramp_from)
        plant, q, dq, applied, motor = self._plant_arguments()
        control = (inputs.flags, inputs.kind, inputs.sampling_time_s, *inputs.gravity_constants)
        control += (inputs.gains, inputs.moments, inputs.joint)
        why, end, head, ramp_on, soft, sat, last = fused_steps(
            k,
            stop,
            self.times,
            reference,
            control,
            law,
            ramp,
            (qm, dqm),
            (self.rows, self.fields, self.payload),
            plant,
            self._drink_arguments(),
        )
        sim.actuator.head = head
        if why == DIVERGED:
            raise SimulatorError(
                f"the plant state became non-finite after t = {sim._t0 + end * sim._period:.6f} s (integration diverged)"
            )
        done = end - k
        if done == 0:
            return k, measurement, None
        self.fused_steps += done
        output = ctrl.advance_fast(float(self.times[end - 1]), last.copy(), done, soft, sat, ramp_on)
        # The simulator as `done` calls of ExoSimulator.step leave it.
        sim._q, sim._dq = q, dq
        sim._applied, sim._motor = applied, motor
        sim._command = np.array(output.effort_nm, dtype=float, order="C").reshape(b, 3)
        sim._k += done
        return end, Measurement(sim.time_s, qm, dqm, applied.copy()), output

    def _reference_table(self, t: float):
        """(knots, coef, positions) of what ReferenceQueue.sample(t) samples, or None."""
        schedule = self.reference.schedule()
        if schedule is None:
            return None
        hold, starts, segments = schedule
        index = bisect.bisect_right(starts, t) - 1
        if index < 0:
            # A one-point table: _quintic_into holds positions[0] with zero velocity, as the
            # queue's hold does; read-only like a spline's tables (one kernel signature).
            knots, positions = np.zeros(1), np.array(hold[None, :], dtype=float, order="C")
            knots.setflags(write=False)
            positions.setflags(write=False)
            return knots, np.zeros((0, 6, hold.size)), positions
        segment = segments[index]
        if not isinstance(segment, JointTrajectorySpline):
            return None
        return segment.times, segment.coefficients, segment.positions

    def _plant_arguments(self):
        """plant_step's arguments as ExoSimulator.step passes them, with fresh state buffers:
        (tuple for fused_steps, q, dq, applied, motor)."""
        sim = self.simulator
        b = sim.n_trials
        q = np.array(sim._q, dtype=float, order="C")
        dq = np.array(sim._dq, dtype=float, order="C")
        q_next, dq_next, applied, motor = (np.empty((b, 3)) for _ in range(4))
        act, enc, dist = sim.actuator, sim.encoder, sim.disturbance
        phasor, rot = dist.phasors
        prev, vel = enc.state if enc.config.enabled else (sim._no_extra, sim._no_extra)
        plant = (
            q,
            dq,
            q_next,
            dq_next,
            applied,
            motor,
            act.line,
            act.head,
            act.config.saturate,
            act.limits,
            act.gain_ratio,
            phasor,
            rot,
            dist.active,
            sim._no_extra,
            False,
            sim.dynamics.constants,
            sim.dynamics.gravity_vector,
            tuple(sim._friction_args),
            tuple(sim._stop_args),
            sim._integrator,
            sim.config.substeps,
            sim._h,
            enc.config.enabled,
            enc.resolution_rad,
            enc.inv_period,
            enc.alpha,
            prev,
            vel,
        )
        return plant, q, dq, applied, motor

    def _drink_arguments(self):
        """drink_step's arguments as ExoSimulator._events passes them (mode NO_DRINK when it
        would not call it)."""
        sim = self.simulator
        cfg, bottle, dyn = sim.uncertainty.payload, sim.bottle, sim.dynamics
        mode = NO_DRINK
        if cfg.enabled and bottle.any_held:
            if sim._drinking_override is not None:
                mode = plant_kernel.DRINK_ON if sim._drinking_override else plant_kernel.DRINK_OFF
            elif sim._mouth is not None:
                mode = plant_kernel.DRINK_AT_MOUTH
        _const, bare, payload = dyn.payload_buffers()
        mouth = sim._mouth if sim._mouth is not None else sim._no_extra
        return (
            mode,
            bare,
            payload,
            mouth,
            float(cfg.mouth_tolerance_m),
            float(cfg.drink_max_speed_rad_s),
            bottle.held,
            bottle.mass_kg,
            bottle.drink_rate_kg_s,
            float(cfg.empty_mass_kg),
            float(sim._period),
        )


def warm() -> None:
    """Compile (or load) fused_steps with the offline runner's argument types: a short
    drinking run, fused."""
    from .offline import run_task_offline

    run_task_offline("drinking", seeds=(0, 1), time_scale=0.01, record=("error",))


__all__ = ["ABNORMAL", "DIVERGED", "STOPPED", "FusedRunner", "fused_steps", "warm"]
