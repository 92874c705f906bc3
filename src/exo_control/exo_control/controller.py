"""The joint controller of the exoskeleton: law + gravity compensation + safety. ROS-free.

JointController is the ONE implementation used by the ROS controller node and by the offline
experiment runner, so a number measured offline is a number of the real stack.

One cycle (compute(t, q, dq)), paper eq. (24) with the unit conversion:

    q_d, dq_d      = reference.sample(t)                 (rad, rad/s; hold pose when none)
    u              = law.step(q_d, q)                    (driver units; eqs. 10-20)
    tau_g          = gravity_torque(q, model, mode)      (N m; eq. 23, "none"/"partial"/"full")
    tau            = command_gain_nm_per_unit * u + tau_g  (N m; eq. 24: u_hat = u + tau_g)
    effort_nm      = supervisor(tau)                     (saturation, soft limits, faults)

The paper adds tau_g (N m) to u directly; this project reads u as a driver command and
converts it with the model's command gain first (exo_planning robot.yaml "actuator"), so
tau_g is never scaled. ControlOutput reports equivalent_control and switching_control in
N m too (command gain * u_eq, command gain * u_s).

Bumpless transfer: any change of controller kind, gravity mode or gains, a re-base, and the
start-up begin a linear crossfade over transfer_time_s from the last torque sent to the new
configuration's torque: effort = tau_from + a (tau_new - tau_from), a = (t - t_switch) /
transfer_time_s in [0, 1]. At start-up no torque has been sent: tau_from is the model's full
holding torque tau_g(q) (eq. 23, every segment) at the first measured pose, the torque that
keeps a resting arm where it rests (from zero, the arm sags under its own weight while the
law fades in). Integral re-seeding alone cannot do it (leaving FSMC drops a
switching term of up to rho; a gravity-mode change moves tau_g by several N m). In addition,
entering "smc"/"fsmc" from "pd" re-seeds the integral so that S = 0 at the switch: the
integral has wound up unused under PD, and S = 0 makes the new switching term start at 0.
transfer_time_s = 0 disables the crossfade (the paper's law exactly, from the first sample).

Re-base (after reset() or a recovered watchdog): the reference is re-based on the measured
pose and the law is reset (integral cleared, no derivative kick), so the arm never jumps
toward a stale reference (ros2_control issue 674). A reference with a hold(position) method
(exo_control.reference.ReferenceQueue) is told to hold the measured pose, dropping its queued
segments, and stays the active reference; any other reference (a plain trajectory) is
dropped and the controller holds the measured pose itself. At start-up the law is reset the
same way, and a reference set before the first state is kept as it is.

Vectorised over a batch of trials: batch_shape=(B,) makes q, dq and every output (B, 3);
the numbers of each trial are identical to running it alone (tested).

Per-trial configuration (offline experiments): with batch_shape=(B,), gravity may be a
sequence of B modes and trial_gains={name: (B, 3) array} replaces some gains per trial, so
one batched controller runs several methods at once (Table III: PD is FSMC with rho = 0,
paper section III, and the gravity modes differ only in the segments compensated). Each
trial's numbers equal those of a controller built with that trial's gains and mode alone,
bit for bit (tested); the controller kind is shared. set_gains / set_gain_set apply one
GainSet to every trial and so end the per-trial gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model

from . import kernel
from .gains import GAIN_NAMES, GainError, GainSet, load_gains, trial_gain_arrays
from .gravity import GRAVITY_MODES, GravityCompensator
from .laws import CONTROLLER_KINDS, SlidingModeLaw
from .safety import SafetyStatus, SafetySupervisor

__all__ = [
    "ASMC_REASON",
    "CONTROLLER_STATE_FIELDS",
    "CONTROLLER_STATE_ROWS",
    "FastPathInputs",
    "ControlOutput",
    "ControllerInputError",
    "GainError",
    "JointController",
    "ModeError",
]

#: The per-joint fields of exo_msgs/ControllerState, which ControlOutput carries under the
#: same names: the contract of the controller node, the recorder, the analysis and the
#: offline runner.
CONTROLLER_STATE_FIELDS = (
    "reference_position",
    "reference_velocity",
    "position",
    "velocity",
    "error",
    "error_rate",
    "sliding_surface",
    "equivalent_control",
    "switching_control",
    "gravity_torque",
    "effort",
)

#: The row of control_step's output block (exo_control.kernel) that holds each of
#: CONTROLLER_STATE_FIELDS in a fast-path cycle (the effort row is then the limited torque).
CONTROLLER_STATE_ROWS = {
    "reference_position": kernel.REFERENCE_POSITION,
    "reference_velocity": kernel.REFERENCE_VELOCITY,
    "position": kernel.POSITION,
    "velocity": kernel.VELOCITY,
    "error": kernel.ERROR,
    "error_rate": kernel.ERROR_RATE,
    "sliding_surface": kernel.SLIDING_SURFACE,
    "equivalent_control": kernel.EQUIVALENT_NM,
    "switching_control": kernel.SWITCHING_NM,
    "gravity_torque": kernel.GRAVITY,
    "effort": kernel.EFFORT,
}

#: Why the exoskeleton refuses the adaptive sliding mode controller.
ASMC_REASON = "asmc needs the plant's regressor, which exists only for the 2-DOF benchmark"


#: control_step flags (exo_control.kernel).
FAST_FLAG = kernel.FAST
DIFFERENCE_FLAG = kernel.DIFFERENCE
RAMP_FLAG = kernel.RAMP
#: Rows of control_step's block that are the law's LawOutput fields, in LawOutput order.
_LAW_ROWS = (
    kernel.ERROR,
    kernel.ERROR_RATE,
    kernel.ERROR_INTEGRAL,
    kernel.SLIDING_SURFACE,
    kernel.U_EQ,
    kernel.U_S,
    kernel.MEMBERSHIP,
    kernel.U,
)


def _kernel_rows(value: np.ndarray) -> np.ndarray:
    """value (3,) or (..., 3) as C-contiguous, writable float64 rows (R, 3) for a kernel."""
    arr = value if value.ndim == 2 else value.reshape(-1, 3)
    if arr.dtype != np.float64 or not (arr.flags.c_contiguous and arr.flags.writeable):
        arr = np.array(arr, dtype=float, order="C")
    return arr


@dataclass(frozen=True)
class FastPathInputs:
    """Everything a fast-path cycle passes to exo_control.kernel.control_step besides the
    measured state and the reference: what a compiled loop needs to run fast-path cycles
    of this controller itself (JointController.fast_path_inputs / advance_fast).

    flags: FAST plus DIFFERENCE when the law differentiates the error; kind: the kernel's
    controller code; sampling_time_s: T_s (s); gravity_constants: (gx, gy, gz, c2, s2);
    gains (4, G, 3), moments (H, 3), joint (N_JOINT_ROWS, 3): the kernel's tables (not
    copies: read only). prev_error, integral (M, 3): copies of the law's state (rad, rad s).
    ramp_on: a crossfade is running; ramp_start_s (s), transfer_time_s (s), ramp_from
    (M, 3) N m: its start, length and start torque (ramp_from is (1, 3) zeros when off).
    """

    flags: int
    kind: int
    sampling_time_s: float
    gravity_constants: tuple
    gains: np.ndarray
    moments: np.ndarray
    joint: np.ndarray
    prev_error: np.ndarray
    integral: np.ndarray
    ramp_on: bool
    ramp_start_s: float
    transfer_time_s: float
    ramp_from: np.ndarray


class ModeError(ValueError):
    """A controller kind or gravity mode the controller refuses; the mode is unchanged."""


class ControllerInputError(ValueError):
    """Malformed input (array shape, time stamp type, reference object); nothing changed."""


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One control cycle. Arrays are (..., 3) over ACTUATED_JOINTS.

    effort_nm: the joint torque to send (N m). reference_position (rad), reference_velocity
    (rad/s), position (rad), velocity (rad/s): as used this cycle. error = q_d - q (rad),
    error_rate (rad/s), error_integral (rad s), sliding_surface S (rad/s, eq. 10), membership
    mu1 (eq. 19). equivalent_control and switching_control in N m (command gain * u_eq,
    command gain * u_s); gravity_torque tau_g (N m, eq. 23). During a crossfade or in a
    safe state effort_nm differs from equivalent + switching + gravity. gravity_mode is
    "per_trial" when the trials of a batch use different modes.
    """

    time_s: float
    effort_nm: np.ndarray
    reference_position: np.ndarray
    reference_velocity: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    error: np.ndarray
    error_rate: np.ndarray
    error_integral: np.ndarray
    sliding_surface: np.ndarray
    membership: np.ndarray
    equivalent_control: np.ndarray
    switching_control: np.ndarray
    gravity_torque: np.ndarray
    controller: str
    gravity_mode: str
    safety_state: str
    safety_reason: str

    @property
    def effort(self) -> np.ndarray:
        """Alias of effort_nm (the ControllerState field name)."""
        return self.effort_nm


def check_controller_kind(kind) -> str:
    """Return kind if this controller runs it; ModeError (with the reason) otherwise."""
    if kind == "asmc":
        raise ModeError(ASMC_REASON)
    if kind not in CONTROLLER_KINDS:
        raise ModeError(f"unknown controller {kind!r}; choose from {', '.join(CONTROLLER_KINDS)}")
    return kind


def check_gravity(mode, batch_shape: tuple | None = None):
    """Return mode if it is a gravity compensation mode; ModeError otherwise.

    With batch_shape (B,), a sequence of B modes (one per trial) is accepted and returned
    as a tuple.
    """
    if isinstance(mode, str):
        if mode not in GRAVITY_MODES:
            raise ModeError(f"unknown gravity compensation mode {mode!r}; choose from {', '.join(GRAVITY_MODES)}")
        return mode
    try:
        modes = tuple(mode)
    except TypeError:
        raise ModeError(f"gravity: expected a mode name or a sequence of them, got {mode!r}") from None
    if batch_shape is None or len(batch_shape) != 1 or len(modes) != batch_shape[0]:
        raise ModeError(f"per-trial gravity modes need batch_shape=({len(modes)},), got {batch_shape}")
    for m in modes:
        check_gravity(m)
    return modes


class JointController:
    """PD / SMC / FSMC joint controller with gravity compensation and a safety supervisor.

    model: exo_planning RobotModel (default: load_robot_model()). gains: GainSet over the
    three actuated joints (default: config/gains.yaml, Table II); its sampling_time_s is the
    law's T_s. controller: "pd", "smc" or "fsmc". gravity: "none", "partial" or "full".
    derivative: "difference" (algorithm box) or "velocity" (de = dq_d - dq).
    batch_shape: () or (B,). watchdog_timeout_s, safe_state ("hold"/"zero"): see
    exo_control.safety. transfer_time_s: crossfade length of a bumpless transfer (s).
    Per trial (batch_shape=(B,) only): gravity may be a sequence of B modes; trial_gains
    {name: (B, 3) array} overrides some of k1, k2, rho, lam per trial (validated against
    gains.bounds).
    """

    def __init__(
        self,
        model=None,
        gains: GainSet | None = None,
        controller: str = "fsmc",
        gravity: str = "full",
        derivative: str = "difference",
        batch_shape: tuple = (),
        watchdog_timeout_s: float = 0.1,
        safe_state: str = "hold",
        transfer_time_s: float = 0.2,
        trial_gains=None,
    ):
        kernel.load()  # machine code now, not at the first cycle
        self._model = model if model is not None else load_robot_model()
        self._gains = gains if gains is not None else load_gains()
        if tuple(self._gains.joint_names) != ACTUATED_JOINTS:
            raise GainError(f"gains must be for {list(ACTUATED_JOINTS)}, got {list(self._gains.joint_names)}")
        self._kind = check_controller_kind(controller)
        batch = tuple(int(b) for b in batch_shape)
        self._gravity = check_gravity(gravity, batch)
        law_gains = trial_gain_arrays(self._gains, batch, trial_gains)
        try:
            transfer = float(transfer_time_s)
        except (TypeError, ValueError):
            raise ControllerInputError(f"transfer_time_s: expected a number, got {transfer_time_s!r}") from None
        if not np.isfinite(transfer) or transfer < 0.0:
            raise ControllerInputError(f"transfer_time_s: must be >= 0 and finite, got {transfer_time_s!r}")
        self._transfer = transfer
        g = self._gains
        self._law = SlidingModeLaw(controller, *(law_gains[name] for name in GAIN_NAMES), g.sampling_time_s, derivative)
        self._trial_gains = {name: law_gains[name] for name in (trial_gains or {})}
        self._batch_shape = batch
        self._shape = self._batch_shape + (3,)
        self._gravity_model = GravityCompensator(self._model)
        self._command_gain = np.asarray(self._model.command_gain_nm_per_unit, dtype=float).copy()
        self._supervisor = SafetySupervisor(
            self._model,
            watchdog_timeout_s=watchdog_timeout_s,
            safe_state=safe_state,
            hold_torque=self._hold_torque,
            batch_shape=self._batch_shape,
        )
        self._rows = int(np.prod(self._batch_shape, dtype=int))
        self._zeros = np.zeros(self._shape)
        self._zero_rows = np.zeros((1, 3))
        self._joint_table = self._supervisor.joint_table.copy()
        self._joint_table[kernel.JOINT_COMMAND_GAIN] = self._command_gain
        self._gravity_constants = self._gravity_model.constants
        self._moments = self._gravity_model.moment_table(self._gravity, self._rows)
        self._difference = DIFFERENCE_FLAG if derivative == "difference" else 0
        self._reference = None
        self._hold_position: np.ndarray | None = None
        self._started = False
        self._rebase_pending = False
        self._last_effort = np.zeros(self._shape)
        self._last_reference: np.ndarray | None = None
        self._last_t: float | None = None
        self._last_output: ControlOutput | None = None
        self._ramp_from: np.ndarray | None = None
        self._ramp_start = 0.0

    # ----------------------------------------------------------------- properties
    @property
    def model(self):
        return self._model

    @property
    def gains(self) -> GainSet:
        return self._gains

    @property
    def controller(self) -> str:
        return self._kind

    @property
    def gravity_mode(self):
        """The gravity mode (str), or a tuple of one mode per trial."""
        return self._gravity

    @property
    def trial_gains(self) -> dict:
        """The per-trial gain overrides in force, {name: (B, 3) array} (empty when none)."""
        return dict(self._trial_gains)

    @property
    def sampling_time_s(self) -> float:
        return self._law.sampling_time_s

    @property
    def batch_shape(self) -> tuple:
        return self._batch_shape

    @property
    def transfer_time_s(self) -> float:
        return self._transfer

    @property
    def reference(self):
        """The active reference (an object with sample(t)), or None when holding a pose."""
        return self._reference

    @property
    def status(self) -> SafetyStatus:
        """The supervisor's status: state ("ok", "watchdog", "fault", "estop"), reason, counters."""
        return self._supervisor.status

    @property
    def last_output(self) -> ControlOutput | None:
        return self._last_output

    # ----------------------------------------------------------------- commands
    def set_reference(self, trajectory) -> None:
        """Track trajectory (any object with sample(t) -> (q, dq, ddq), rad, rad/s, rad/s^2).

        None holds a pose: the last reference position if there was one (no torque jump),
        otherwise the measured pose at the next cycle. The law's integral is kept.
        """
        if trajectory is not None and not callable(getattr(trajectory, "sample", None)):
            raise ControllerInputError("reference must have a sample(t) -> (q, dq, ddq) method, or be None")
        if trajectory is None:
            self._hold_position = None if self._last_reference is None else self._last_reference.copy()
        self._reference = trajectory

    def set_mode(self, controller: str | None = None, gravity: str | None = None) -> None:
        """Switch the control law and/or gravity compensation without a torque jump.

        controller: "pd", "smc", "fsmc" ("asmc" raises ModeError: ASMC_REASON). gravity:
        "none", "partial", "full" (or, batched, a sequence of one per trial). Both are
        validated before either changes.
        """
        kind = self._kind if controller is None else check_controller_kind(controller)
        mode = self._gravity if gravity is None else check_gravity(gravity, self._batch_shape)
        if kind == self._kind and mode == self._gravity:
            return
        if self._kind == "pd" and kind != "pd":
            self._law.seed_integral_for_zero_surface()
        moments = self._gravity_model.moment_table(mode, self._rows)
        self._law.kind = kind
        self._kind = kind
        self._gravity = mode
        self._moments = moments
        self._start_ramp()

    def set_gains(self, joint, k1=None, k2=None, rho=None, lam=None) -> None:
        """Change gains of one joint (name or index), validated against the gain bounds.

        k1, k2 >= 0, rho >= 0, lam > 0, all finite and below gains.bounds; GainError with the
        reason otherwise, and the old gains stay. Crossfaded like a mode switch.
        """
        changes = {name: v for name, v in zip(GAIN_NAMES, (k1, k2, rho, lam), strict=True) if v is not None}
        if not changes:
            raise GainError("set_gains: give at least one of k1, k2, rho, lam")
        self.set_gain_set(self._gains.with_joint(joint, **changes))

    def set_gain_set(self, gains: GainSet) -> None:
        """Replace every gain at once (same joints and sampling time); crossfaded."""
        if not isinstance(gains, GainSet):
            raise GainError(f"expected a GainSet, got {type(gains).__name__}")
        if tuple(gains.joint_names) != ACTUATED_JOINTS:
            raise GainError(f"gains must be for {list(ACTUATED_JOINTS)}, got {list(gains.joint_names)}")
        if gains.sampling_time_s != self._law.sampling_time_s:
            raise GainError(
                f"sampling_time_s {gains.sampling_time_s} differs from the running {self._law.sampling_time_s};"
                " create a new controller to change T_s"
            )
        self._law.set_gains(k1=gains.k1, k2=gains.k2, rho=gains.rho, lam=gains.lam)
        self._gains = gains
        self._trial_gains = {}
        self._start_ramp()

    def estop(self, reason: str = "e-stop") -> None:
        """Zero torque, latched until reset() (the paper's red button)."""
        self._supervisor.estop(reason)

    def reset(self) -> None:
        """Clear e-stop and faults; the next cycle re-bases on the measured pose."""
        self._supervisor.reset()
        self._supervisor.consume_rebase()
        self._rebase_pending = True

    # ----------------------------------------------------------------- cycle
    def _as_state(self, name, value) -> np.ndarray:
        try:
            arr = np.array(value, dtype=float, order="C")  # a copy: the output must not alias the caller's array
        except (TypeError, ValueError):
            raise ControllerInputError(f"{name}: expected numbers, got {value!r}") from None
        if arr.shape != self._shape:
            raise ControllerInputError(f"{name}: expected shape {self._shape}, got {arr.shape}")
        return arr

    def _hold_torque(self, hold_pose, q, dq) -> np.ndarray:
        """Safe "hold" torque (N m): gravity compensation + the PD part toward hold_pose."""
        target = np.where(np.isfinite(hold_pose), hold_pose, q)
        gains = self._law.gains
        pd = gains["k1"] * (target - q) - gains["k2"] * dq
        return self._gravity_model.torque(q, self._gravity) + self._command_gain * pd

    def _start_ramp(self) -> None:
        if self._transfer > 0.0 and self._last_t is not None:
            self._ramp_from = self._last_effort.copy()
            self._ramp_start = self._last_t

    def _rebase(self, t: float, q_valid: np.ndarray, drop_reference: bool) -> None:
        if drop_reference:
            hold = getattr(self._reference, "hold", None)
            if callable(hold):
                hold(q_valid.copy())  # a re-basable reference (e.g. ReferenceQueue) is kept
            else:
                self._reference = None
        self._hold_position = q_valid.copy()
        q_d, _ = self._sample_reference(t, q_valid)
        self._law.reset(q_d if np.all(np.isfinite(q_d)) else q_valid, q_valid)
        if self._transfer > 0.0:
            # At start-up nothing has been sent yet: the crossfade begins at the torque that
            # holds the resting arm (the model's full tau_g at the measured pose), not at
            # zero, so the arm does not sag under its weight while the law fades in.
            self._ramp_from = self._last_effort.copy() if self._started else self._gravity_model.torque(q_valid, "full")
            self._ramp_start = t - self._law.sampling_time_s
        self._started = True
        self._rebase_pending = False

    def _sample_reference(self, t: float, q_valid: np.ndarray):
        reference = self._reference
        if reference is None:
            if self._hold_position is None:
                self._hold_position = q_valid.copy()
            return self._hold_position, self._zeros
        try:
            t_sample = t
            end = getattr(reference, "end_time", None)
            if isinstance(end, (int, float)) and np.isfinite(end) and t_sample > end:
                t_sample = float(end)  # never extrapolate past the last point
            sample = reference.sample(t_sample)
            q_d = np.broadcast_to(np.asarray(sample[0], dtype=float), self._shape)
            dq_d = np.broadcast_to(np.asarray(sample[1], dtype=float), self._shape)
        except Exception as exc:  # a broken reference is a fault with a reason, never a crash
            self._supervisor.fault(f"reference sample failed at t = {t}: {type(exc).__name__}: {exc}")
            fallback = self._last_reference if self._last_reference is not None else q_valid
            return fallback, self._zeros
        return q_d, dq_d

    def compute(self, t, q, dq) -> ControlOutput:
        """One control cycle for the joint state (t s, q rad (..., 3), dq rad/s (..., 3)).

        The cycle's arithmetic is one call of exo_control.kernel.control_step. When every
        trial is "ok", no re-base is due and the kernel finds every input finite and within
        the velocity limit, that call also checks and limits the torque (the supervisor's
        work for an "ok" cycle); otherwise the supervised path runs the supervisor's checks,
        the re-base and the safe state around the same kernel.
        """
        q = self._as_state("q", q)
        dq = self._as_state("dq", dq)
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise ControllerInputError(f"t: expected a number (s), got {t!r}") from None
        if self._started and not self._rebase_pending and self._supervisor.fast_ready and math.isfinite(t):
            out = self._fast_cycle(t, q, dq)
            if out is not None:
                return out
        with np.errstate(all="ignore"):
            return self._supervised_cycle(t, q, dq)

    def _reference_rows(self, t: float):
        """(q_d, dq_d) as C-contiguous (1 or M, 3) rows for the kernel, or None if the
        reference cannot be sampled here (the supervised path samples it again and faults)."""
        reference = self._reference
        if reference is None:
            if self._hold_position is None:
                return None
            return _kernel_rows(self._hold_position), self._zero_rows
        try:
            t_sample = t
            end = getattr(reference, "end_time", None)
            if isinstance(end, (int, float)) and math.isfinite(end) and t_sample > end:
                t_sample = float(end)  # never extrapolate past the last point
            sample = reference.sample(t_sample)
            return self._as_rows(sample[0]), self._as_rows(sample[1])
        except Exception:
            return None

    def _as_rows(self, value) -> np.ndarray:
        """A reference value as (1, 3) rows (one for every trial) or (M, 3) rows; ValueError
        when it does not broadcast to the state's shape."""
        arr = np.asarray(value, dtype=float)
        if arr.shape != (3,) and arr.shape != self._shape:
            arr = np.broadcast_to(arr, self._shape)
        return _kernel_rows(arr)

    def _ramp_weight(self, t: float):
        """(flags, weight, from rows) of the crossfade at t; ends it once its weight reaches 1."""
        if self._ramp_from is not None:
            running, weight = kernel.crossfade_weight(t, self._ramp_start, self._transfer)
            if running:
                return RAMP_FLAG, weight, _kernel_rows(self._ramp_from)
            self._ramp_from = None
        return 0, 0.0, self._zero_rows

    def _step(self, flags, t, q_rows, dq_rows, qd_rows, dqd_rows):
        """control_step for this controller's configuration; (code, block (N_ROWS, M, 3))."""
        ramp_flag, weight, ramp_rows = self._ramp_weight(t)
        law = self._law
        state = law.state_rows()
        if state is None:  # the law's implicit reset: previous error = this error, integral 0
            error = np.array(np.broadcast_to(qd_rows - q_rows, q_rows.shape), order="C")
            state = error, np.zeros_like(error)
        gx, gy, gz, c2, s2 = self._gravity_constants
        return kernel.control_step(
            flags | self._difference | ramp_flag,
            law.kind_code,
            law.sampling_time_s,
            weight,
            gx,
            gy,
            gz,
            c2,
            s2,
            q_rows,
            dq_rows,
            qd_rows,
            dqd_rows,
            state[0],
            state[1],
            law.gain_table,
            self._moments,
            self._joint_table,
            ramp_rows,
        )

    def _fast_cycle(self, t: float, q: np.ndarray, dq: np.ndarray) -> ControlOutput | None:
        reference = self._reference_rows(t)
        if reference is None:
            return None
        q_rows = q.reshape(self._rows, 3)
        dq_rows = dq.reshape(self._rows, 3)
        code, block = self._step(FAST_FLAG, t, q_rows, dq_rows, reference[0], reference[1])
        if code & kernel.ABNORMAL:
            return None
        self._supervisor.record_fast_cycle(t, q, dq, code)
        fields = block.reshape((kernel.N_ROWS,) + self._shape)
        return self._finish(t, fields, fields[kernel.EFFORT], "ok", "")

    def _supervised_cycle(self, t: float, q: np.ndarray, dq: np.ndarray) -> ControlOutput:
        sup = self._supervisor
        sup.check_state(t, q, dq)
        if sup.consume_rebase():
            self._rebase_pending = True
        q_valid = sup.last_valid_position
        valid = bool(np.all(np.isfinite(q_valid))) and np.isfinite(t)
        if valid and (self._rebase_pending or not self._started):
            self._rebase(t, q_valid, drop_reference=self._started)
        q_d, dq_d = self._sample_reference(t, q_valid)
        code, block = self._step(
            0, t, q.reshape(self._rows, 3), dq.reshape(self._rows, 3), _kernel_rows(q_d), _kernel_rows(dq_d)
        )
        fields = block.reshape((kernel.N_ROWS,) + self._shape)
        effort = sup.filter_torque(
            q, dq, fields[kernel.REFERENCE_POSITION], fields[kernel.REFERENCE_VELOCITY], fields[kernel.EFFORT]
        )
        state, reason = ("ok", "") if sup.ok else (sup.status.state, sup.status.reason)
        return self._finish(t, fields, effort, state, reason)

    def fast_path_inputs(self) -> FastPathInputs | None:
        """The constant tables and the state of the next cycle's control_step call when that
        cycle is due to take the fast path (started, no re-base due, every trial "ok"), else
        None. The reference is the caller's to sample; a loop that runs cycles with these
        inputs hands its result back with advance_fast."""
        if not (self._started and not self._rebase_pending and self._supervisor.fast_ready):
            return None
        state = self._law.state_rows()
        if state is None:
            return None
        ramp_on = self._ramp_from is not None
        return FastPathInputs(
            flags=FAST_FLAG | self._difference,
            kind=self._law.kind_code,
            sampling_time_s=self._law.sampling_time_s,
            gravity_constants=tuple(float(c) for c in self._gravity_constants),
            gains=self._law.gain_table,
            moments=self._moments,
            joint=self._joint_table,
            prev_error=np.array(state[0], dtype=float, order="C"),
            integral=np.array(state[1], dtype=float, order="C"),
            ramp_on=ramp_on,
            ramp_start_s=float(self._ramp_start),
            transfer_time_s=self._transfer,
            ramp_from=_kernel_rows(self._ramp_from) if ramp_on else self._zero_rows,
        )

    def advance_fast(
        self, t: float, block: np.ndarray, cycles: int, soft_limited: int, saturated: int, ramp_on: bool
    ) -> ControlOutput:
        """Take `cycles` fast-path cycles run outside compute (by a compiled loop from
        fast_path_inputs): block (N_ROWS, M, 3) is control_step's output of the last of them,
        at time t (s); soft_limited and saturated count the cycles whose code had
        SOFT_LIMITED / SATURATED; ramp_on False ends the crossfade. The controller, the law
        and the supervisor then stand where `cycles` calls of compute would have left them;
        returns the last cycle's ControlOutput."""
        if self._ramp_from is not None and not ramp_on:
            self._ramp_from = None
        fields = block.reshape((kernel.N_ROWS,) + self._shape)
        self._supervisor.record_fast_cycles(
            t, fields[kernel.POSITION].copy(), fields[kernel.VELOCITY].copy(), cycles, soft_limited, saturated
        )
        return self._finish(t, fields, fields[kernel.EFFORT], "ok", "")

    def _finish(self, t: float, fields: np.ndarray, effort: np.ndarray, state: str, reason: str) -> ControlOutput:
        """The ControlOutput of a cycle from the kernel's block (fields: (N_ROWS,) + shape)."""
        self._law.advance(fields, _LAW_ROWS)
        out = ControlOutput(
            time_s=t,
            effort_nm=effort,
            reference_position=fields[kernel.REFERENCE_POSITION],
            reference_velocity=fields[kernel.REFERENCE_VELOCITY],
            position=fields[kernel.POSITION],
            velocity=fields[kernel.VELOCITY],
            error=fields[kernel.ERROR],
            error_rate=fields[kernel.ERROR_RATE],
            error_integral=fields[kernel.ERROR_INTEGRAL],
            sliding_surface=fields[kernel.SLIDING_SURFACE],
            membership=fields[kernel.MEMBERSHIP],
            equivalent_control=fields[kernel.EQUIVALENT_NM],
            switching_control=fields[kernel.SWITCHING_NM],
            gravity_torque=fields[kernel.GRAVITY],
            controller=self._kind,
            gravity_mode=self._gravity if isinstance(self._gravity, str) else "per_trial",
            safety_state=state,
            safety_reason=reason,
        )
        self._last_effort = effort
        self._last_reference = out.reference_position
        self._last_t = t
        self._last_output = out
        return out

    def check_watchdog(self, now) -> ControlOutput | None:
        """Call from a timer: if no state arrived for watchdog_timeout_s, the safe output.

        Returns None while states arrive in time (or before the first one); otherwise the
        last cycle's output with effort_nm replaced by the safe torque (hold, or zero; zero
        in an e-stop), to be sent since no cycle will.
        """
        if self._last_output is None or not self._supervisor.check_watchdog(now):
            return None
        with np.errstate(all="ignore"):
            effort = self._supervisor.safe_output()
        status = self._supervisor.status
        self._last_effort = effort
        self._last_output = replace(
            self._last_output, effort_nm=effort, safety_state=status.state, safety_reason=status.reason
        )
        return self._last_output
