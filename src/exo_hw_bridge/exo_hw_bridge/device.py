"""The device side of the link, emulated in Python (ROS-free; numpy + stdlib).

Two layers, mirroring the firmware (firmware/core/exo_core.c and exo_due/exo_due.ino):

DeviceCore
    The Python twin of the firmware core: the same state machine (DISABLED / ENABLED /
    ESTOP), torque limits, device watchdog, e-stop latch, glove switching, fault flags,
    frame numbering and transmit queue, on integers only. Given the same inputs it queues
    byte-for-byte the same output as the C core; both replay test_vectors/scenarios.txt
    (generated from this class by generate_scenarios.py, checked by `make -C firmware test`).
    Semantics: doc/protocol.md section 7.

EmulatedDevice
    The board layer around a DeviceCore, with a simulated plant in place of motors and
    encoders: every control period it turns the applied driver counts into joint torque
    (calibration), advances the plant ``plant_step(torque_nm (3,), dt_s) -> (q (3,), dq (3,))``,
    reads the "encoders" (q -> counts) and ticks the core. It can be driven step by step
    (lock-step tests, offline runs) or serve a file descriptor in real time
    (``serve(fd)``, e.g. the master side of a pseudo-terminal the host opens as its
    serial port).
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from exo_hw_bridge import protocol as p
from exo_hw_bridge.calibration import Calibration

FW_VERSION = (1, 0, 0)  # EXO_FW_MAJOR/MINOR/PATCH of the firmware this twin mirrors
TX_CAPACITY = 512  # bytes, EXO_TX_CAPACITY
GLOVE_STATE_EVERY_TICKS = 50
LINK_STATS_EVERY_TICKS = 500

#: Board status bits passed to DeviceCore.tick (EXO_HW_* in exo_core.h).
HW_DRIVER_FAULT = 0x01
HW_ENCODER_FAULT = 0x02
HW_OVERRUN = 0x04

_REPORTED = p.Fault.ESTOP | p.Fault.WATCHDOG | p.Fault.HW | p.Fault.OVERRUN
_U32 = 0xFFFFFFFF


class DeviceError(ValueError):
    """Bad input to the emulated device (parameters, counts, times, plant output); no state changed."""


@dataclass(frozen=True)
class DeviceParams:
    """Device parameters (exo_params_t); ranges are those PARAM_SET accepts (protocol.PARAM_RANGES)."""

    watchdog_timeout_ms: int = 50
    torque_limit_counts: tuple = (4000, 4000, 2000)  # driver counts per joint
    glove_min_switch_ms: int = 500
    state_decimation: int = 1
    glove_off_on_estop: bool = True

    def __post_init__(self) -> None:
        def check(name, value):
            r = p.PARAM_RANGE_BY_NAME[name]
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or not r.accepts(value):
                raise DeviceError(f"DeviceParams.{name}: {value!r} is not an integer in [{r.low}, {r.high}]")
            return int(value)

        object.__setattr__(self, "watchdog_timeout_ms", check("watchdog_timeout_ms", self.watchdog_timeout_ms))
        limits = tuple(self.torque_limit_counts)
        if len(limits) != 3:
            raise DeviceError(f"DeviceParams.torque_limit_counts: expected 3 values, got {limits!r}")
        object.__setattr__(self, "torque_limit_counts", tuple(check("torque_limit_counts", v) for v in limits))
        object.__setattr__(self, "glove_min_switch_ms", check("glove_min_switch_ms", self.glove_min_switch_ms))
        object.__setattr__(self, "state_decimation", check("state_decimation", self.state_decimation))
        if not isinstance(self.glove_off_on_estop, bool | int) or self.glove_off_on_estop not in (0, 1):
            raise DeviceError(f"DeviceParams.glove_off_on_estop: expected a bool, got {self.glove_off_on_estop!r}")
        object.__setattr__(self, "glove_off_on_estop", bool(self.glove_off_on_estop))

    @classmethod
    def from_settings(cls, settings) -> DeviceParams:
        """From calibration.DeviceSettings (bridge.yaml ``device``)."""
        return cls(
            watchdog_timeout_ms=settings.watchdog_timeout_ms,
            torque_limit_counts=tuple(settings.torque_limit_counts),
            glove_min_switch_ms=settings.glove_min_switch_ms,
            state_decimation=settings.state_decimation,
            glove_off_on_estop=settings.glove_off_on_estop,
        )


def _u32(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value <= _U32:
        raise DeviceError(f"{name}: {value!r} is not a u32 microsecond time")
    return int(value)


def _clamp(v: int, limit: int) -> tuple[int, bool]:
    if v > limit:
        return limit, True
    if v < -limit:
        return -limit, True
    return v, False


class DeviceCore:
    """Python twin of exo_core.c: feed rx(), call tick() each period, send tx_read().

    Public state (read-only by convention): ``applied`` (3 driver counts actually
    commanded), ``motors_enabled``, ``glove_on``, ``glove_requested``, ``mode`` (Mode),
    ``faults`` (Fault), ``params`` (DeviceParams), ``decoder`` (FrameDecoder with the
    error counters), ``tx_dropped``, ``tick_count``, ``last_cmd_seq``.
    """

    def __init__(
        self, params: DeviceParams | None = None, build_id: int = 0, control_period_us: int = 2000, now_us: int = 0
    ) -> None:
        self.params = params if params is not None else DeviceParams()
        if not isinstance(self.params, DeviceParams):
            raise DeviceError(f"params must be DeviceParams, got {type(self.params).__name__}")
        self.build_id = _u32(build_id, "build_id")
        self.control_period_us = _u32(control_period_us, "control_period_us")
        now_us = _u32(now_us, "now_us")
        self.decoder = p.FrameDecoder("host_to_device")
        self.applied = [0, 0, 0]
        self.motors_enabled = False
        self.glove_on = False
        self.mode = p.Mode.DISABLED
        self.faults = p.Fault(0)
        self._reported_faults = p.Fault(0)
        self._reported_mode = p.Mode.DISABLED
        self._last_feed_us = now_us
        self.last_cmd_seq = 0
        self.glove_requested = False
        self._glove_switched_once = False
        self._glove_last_switch_us = 0
        self._prev_counts = [0, 0, 0]
        self._prev_tick_us = now_us
        self._have_prev = False
        self.tick_count = 0
        self._tx_seq = 0
        self._tx = bytearray()
        self.tx_dropped = 0
        self._send_version()

    # -- transmit ---------------------------------------------------------------------
    def _queue(self, msg: p._Message) -> None:
        wire = p.encode(msg, self._tx_seq)
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF  # a dropped frame still uses its number
        if len(self._tx) + len(wire) > TX_CAPACITY:
            self.tx_dropped += 1
            return
        self._tx += wire

    def tx_read(self, cap: int | None = None) -> bytes:
        """Remove and return up to ``cap`` queued bytes (all if None)."""
        n = len(self._tx) if cap is None else max(0, min(int(cap), len(self._tx)))
        out = bytes(self._tx[:n])
        del self._tx[:n]
        return out

    @property
    def tx_pending(self) -> int:
        """Bytes waiting in the transmit queue."""
        return len(self._tx)

    def _send_version(self) -> None:
        self._queue(p.FirmwareVersion(p.PROTOCOL_VERSION, *FW_VERSION, self.build_id, self.control_period_us))

    def _ack(self, frame: p.DecodedFrame, result: p.AckResult, detail: int) -> None:
        self._queue(p.Ack(frame.seq, frame.msg_type, result, int(detail)))

    def _send_glove_state(self, now_us: int) -> None:
        ms = (
            ((now_us - self._glove_last_switch_us) & _U32) // 1000
            if self._glove_switched_once
            else p.GLOVE_NEVER_SWITCHED
        )
        self._queue(p.GloveState(int(self.glove_requested), int(self.glove_on), ms))

    def _send_link_stats(self) -> None:
        e = self.decoder.errors
        self._queue(
            p.LinkStats(
                *(v & _U32 for v in (self.decoder.frames_ok, e["crc"], e["framing"], e["length"], e["version"])),
                e["unknown_type"] & _U32,
                self.tx_dropped & _U32,
            )
        )

    def _report_faults(self) -> None:
        now_flags = self.faults & _REPORTED
        if now_flags != self._reported_faults or self.mode != self._reported_mode:
            self._queue(p.FaultReport(int(self.faults), int(now_flags & ~self._reported_faults), int(self.mode)))
            self._reported_faults = now_flags
            self._reported_mode = self.mode

    # -- outputs ----------------------------------------------------------------------
    def _update_outputs(self) -> None:
        self.motors_enabled = self.mode == p.Mode.ENABLED
        if not self.motors_enabled:
            self.applied = [0, 0, 0]

    def _glove_set_output(self, on: bool, now_us: int) -> None:
        self.glove_on = on
        self._glove_last_switch_us = now_us
        self._glove_switched_once = True
        self._send_glove_state(now_us)

    def _glove_try_switch(self, now_us: int) -> None:
        if self.glove_on == self.glove_requested:
            return
        since = (now_us - self._glove_last_switch_us) & _U32
        if not self._glove_switched_once or since >= self.params.glove_min_switch_ms * 1000:
            self._glove_set_output(self.glove_requested, now_us)

    # -- receive ----------------------------------------------------------------------
    def rx(self, data: bytes, now_us: int) -> None:
        """Feed received bytes (any content); complete frames are handled at once."""
        now_us = _u32(now_us, "now_us")
        for frame in self.decoder.feed(data):
            self._handle(frame, now_us)

    def _handle(self, fr: p.DecodedFrame, now_us: int) -> None:
        m = fr.message
        t = fr.msg_type
        if t == p.MsgType.HEARTBEAT:
            self._last_feed_us = now_us
        elif t == p.MsgType.TORQUE_CMD:
            self._last_feed_us = now_us
            self.last_cmd_seq = fr.seq
            if self.mode == p.Mode.ENABLED:
                clamped_any = False
                for j in range(3):
                    self.applied[j], clamped = _clamp(m.command_counts[j], self.params.torque_limit_counts[j])
                    clamped_any |= clamped
                if clamped_any:
                    self.faults |= p.Fault.LIMIT
                else:
                    self.faults &= ~p.Fault.LIMIT
        elif t == p.MsgType.GLOVE_CMD:
            if m.on > 1:
                self._ack(fr, p.AckResult.BAD_VALUE, self.glove_on)
            elif m.on == 1 and self.mode == p.Mode.ESTOP and self.params.glove_off_on_estop:
                self._ack(fr, p.AckResult.REFUSED_ESTOP, self.glove_on)
            else:
                self.glove_requested = bool(m.on)
                self._glove_try_switch(now_us)
                self._ack(fr, p.AckResult.OK, self.glove_on != self.glove_requested)  # 1: deferred
        elif t == p.MsgType.ENABLE:
            if self.mode == p.Mode.ESTOP:
                self._ack(fr, p.AckResult.REFUSED_ESTOP, self.faults)
            elif self.faults & p.Fault.HW:
                self._ack(fr, p.AckResult.REFUSED_FAULT, self.faults)
            else:
                if self.mode != p.Mode.ENABLED:
                    self.applied = [0, 0, 0]  # no stale command survives a re-enable
                    self.faults &= ~p.Fault.LIMIT
                self.mode = p.Mode.ENABLED
                self.faults &= ~(p.Fault.WATCHDOG | p.Fault.OVERRUN)
                self._last_feed_us = now_us
                self._ack(fr, p.AckResult.OK, 0)
        elif t == p.MsgType.DISABLE:
            if self.mode == p.Mode.ENABLED:
                self.mode = p.Mode.DISABLED
            self._update_outputs()
            self._ack(fr, p.AckResult.OK, 0)
        elif t == p.MsgType.ESTOP:
            self.mode = p.Mode.ESTOP
            self.faults |= p.Fault.ESTOP
            self._update_outputs()
            if self.params.glove_off_on_estop:
                self.glove_requested = False
                if self.glove_on:
                    self._glove_set_output(False, now_us)  # safety overrides glove_min_switch_ms
            self._ack(fr, p.AckResult.OK, 0)
        elif t == p.MsgType.ESTOP_RESET:
            if m.magic != p.RESET_MAGIC:
                self._ack(fr, p.AckResult.BAD_VALUE, 0)
            else:
                if self.mode == p.Mode.ESTOP:
                    self.mode = p.Mode.DISABLED
                self.faults &= ~(p.Fault.ESTOP | p.Fault.HW | p.Fault.WATCHDOG | p.Fault.OVERRUN)
                self._ack(fr, p.AckResult.OK, 0)
        elif t == p.MsgType.PARAM_SET:
            self._handle_param(fr)
        elif t == p.MsgType.VERSION_REQUEST:
            self._send_version()
        self._update_outputs()
        self._report_faults()

    def _handle_param(self, fr: p.DecodedFrame) -> None:
        m = fr.message
        prm = self.params
        r = p.PARAM_RANGES.get(m.param)
        if r is None:
            self._ack(fr, p.AckResult.UNKNOWN_PARAM, 0)
        elif not r.per_joint:
            current = int(getattr(prm, r.name))
            if m.index != 0 or not r.accepts(m.value):
                self._ack(fr, p.AckResult.BAD_VALUE, current)
                return
            value = bool(m.value) if r.name == "glove_off_on_estop" else m.value
            self.params = replace(prm, **{r.name: value})
            self._ack(fr, p.AckResult.OK, m.value)
        else:  # TORQUE_LIMIT
            if m.index >= 3:
                self._ack(fr, p.AckResult.BAD_VALUE, 0)
                return
            if not r.accepts(m.value):
                self._ack(fr, p.AckResult.BAD_VALUE, prm.torque_limit_counts[m.index])
                return
            limits = list(prm.torque_limit_counts)
            limits[m.index] = m.value
            self.params = replace(prm, torque_limit_counts=tuple(limits))
            self.applied[m.index], _ = _clamp(self.applied[m.index], m.value)  # takes effect now
            self._ack(fr, p.AckResult.OK, m.value)

    # -- control period ---------------------------------------------------------------
    def tick(self, now_us: int, counts: Sequence[int], hw_status: int = 0) -> None:
        """One control period: encoder counts (3 x int32), board status bits (HW_*)."""
        now_us = _u32(now_us, "now_us")
        try:
            cnt = [int(c) for c in counts]
        except (TypeError, ValueError):
            raise DeviceError(f"counts: expected 3 integers, got {counts!r}") from None
        if len(cnt) != 3 or any(c != x for c, x in zip(cnt, counts, strict=True)):
            raise DeviceError(f"counts: expected 3 integers, got {counts!r}")
        if any(not -(2**31) <= c < 2**31 for c in cnt):
            raise DeviceError(f"counts: {cnt} outside the int32 range")
        if isinstance(hw_status, bool) or not isinstance(hw_status, int) or not 0 <= hw_status <= 0xFF:
            raise DeviceError(f"hw_status: expected a u8 of HW_* bits, got {hw_status!r}")
        dt_us = (now_us - self._prev_tick_us) & _U32
        if hw_status & (HW_DRIVER_FAULT | HW_ENCODER_FAULT):
            self.faults |= p.Fault.HW
        if hw_status & HW_OVERRUN:
            self.faults |= p.Fault.OVERRUN
        if self.mode == p.Mode.ENABLED and self.faults & p.Fault.HW:
            self.mode = p.Mode.DISABLED
        if (
            self.mode == p.Mode.ENABLED
            and ((now_us - self._last_feed_us) & _U32) > self.params.watchdog_timeout_ms * 1000
        ):
            self.mode = p.Mode.DISABLED
            self.faults |= p.Fault.WATCHDOG
        self._update_outputs()
        self._glove_try_switch(now_us)
        self._report_faults()

        velocity = []
        for j in range(3):
            v = 0
            if self._have_prev and dt_us > 0:
                num = (cnt[j] - self._prev_counts[j]) * 1_000_000
                v = abs(num) // dt_us * (1 if num >= 0 else -1)  # truncation toward zero, as C
                v = max(-(2**31), min(2**31 - 1, v))
            velocity.append(v)
        state = p.JointState(
            now_us,
            tuple(cnt),
            tuple(velocity),
            tuple(self.applied),
            self.last_cmd_seq,
            int(self.mode),
            int(self.faults),
        )
        self._prev_counts = cnt
        self._prev_tick_us = now_us
        self._have_prev = True
        self.tick_count += 1
        if self.tick_count % self.params.state_decimation == 0:
            self._queue(state)
        if self.tick_count % GLOVE_STATE_EVERY_TICKS == 0:
            self._send_glove_state(now_us)
        if self.tick_count % LINK_STATS_EVERY_TICKS == 0:
            self._send_link_stats()


PlantStep = Callable[[np.ndarray, float], tuple]


class EmulatedDevice:
    """An emulated Arduino Due: DeviceCore + plant + calibration, driven by steps or a file descriptor.

    plant_step(torque_nm, dt_s) -> (q_rad, dq_rad_s): the plant advanced by dt_s under the
    joint torques (3,), N m (ACTUATED_JOINTS order); the encoders read q. Torque is
    calibration.counts_to_torque(applied counts): zero unless the core is ENABLED.
    q0_rad: joint angles before the first step (default: the calibration offsets, i.e.
    encoder counts 0, the power-up pose). hw_status: board status bits for the next ticks
    (inject_hw_status). The device clock is an u32 microsecond counter starting at
    start_us and advancing by control_period_us per step (it wraps like the Due's micros()).
    """

    def __init__(
        self,
        plant_step: PlantStep,
        calibration: Calibration,
        params: DeviceParams | None = None,
        control_period_us: int = 2000,
        build_id: int = 0x454D5531,  # "1UME" little-endian: marks the emulator in FIRMWARE_VERSION
        q0_rad=None,
        start_us: int = 0,
    ) -> None:
        if not callable(plant_step):
            raise DeviceError("plant_step must be callable: plant_step(torque_nm (3,), dt_s) -> (q, dq)")
        if not isinstance(calibration, Calibration):
            raise DeviceError(f"calibration must be a Calibration, got {type(calibration).__name__}")
        period = _u32(control_period_us, "control_period_us")
        if period == 0:
            raise DeviceError("control_period_us must be > 0")
        self.plant_step = plant_step
        self.calibration = calibration
        self.control_period_us = period
        self.now_us = _u32(start_us, "start_us")
        self.core = DeviceCore(params, build_id=build_id, control_period_us=period, now_us=self.now_us)
        q0 = calibration.offset_rad if q0_rad is None else np.asarray(q0_rad, dtype=float)
        self.q_rad = np.array(q0, dtype=float)
        self.dq_rad_s = np.zeros(3)
        self.counts = self._encoders(self.q_rad)
        self.torque_nm = np.zeros(3)
        self.hw_status = 0
        self.steps = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self._pending_out = b""

    @property
    def dt_s(self) -> float:
        """Control period, s."""
        return self.control_period_us * 1e-6

    def _encoders(self, q) -> np.ndarray:
        try:
            return self.calibration.rad_to_counts(q)
        except ValueError as exc:
            raise DeviceError(f"plant state cannot be read by the encoders: {exc}") from exc

    def inject_hw_status(self, bits: int) -> None:
        """Board status bits (HW_DRIVER_FAULT, HW_ENCODER_FAULT, HW_OVERRUN) for the following ticks."""
        if isinstance(bits, bool) or not isinstance(bits, int) or not 0 <= bits <= 0xFF:
            raise DeviceError(f"hw_status bits must be a u8, got {bits!r}")
        self.hw_status = bits

    def receive(self, data: bytes) -> None:
        """Bytes from the host, at the current device time (any content; errors are counted)."""
        self.bytes_in += len(data)
        self.core.rx(data, self.now_us)

    def step(self) -> None:
        """One control period: apply torque, advance the plant, read encoders, tick the core."""
        torque = self.calibration.counts_to_torque(self.core.applied) if self.core.motors_enabled else np.zeros(3)
        result = self.plant_step(torque.copy(), self.dt_s)
        try:
            q, dq = (np.asarray(v, dtype=float) for v in result)
        except (TypeError, ValueError):
            raise DeviceError(f"plant_step must return (q, dq), got {result!r}") from None
        if q.shape != (3,) or dq.shape != (3,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            raise DeviceError(f"plant_step returned q {q!r}, dq {dq!r}: need two finite (3,) arrays")
        counts = self._encoders(q)
        self.now_us = (self.now_us + self.control_period_us) & _U32
        self.torque_nm = torque
        self.q_rad, self.dq_rad_s, self.counts = q, dq, counts
        self.core.tick(self.now_us, [int(c) for c in counts], self.hw_status)
        self.steps += 1

    def read(self, cap: int | None = None) -> bytes:
        """Bytes for the host (up to cap)."""
        out = self.core.tx_read(cap)
        self.bytes_out += len(out)
        return out

    # -- real time on a file descriptor -----------------------------------------------
    def pump_fd(self, fd: int) -> None:
        """Non-blocking: read what the fd holds into the core, write what the fd accepts.

        Like the sketch, bytes are taken from the core's queue only when the previous ones
        went out, so a host that stops reading makes the queue overflow (tx_dropped).
        """
        while True:
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EIO):  # EIO: no host has the slave open
                    break
                raise
            if not data:
                break
            self.receive(data)
        if not self._pending_out:
            self._pending_out = self.core.tx_read()
        if self._pending_out:
            try:
                n = os.write(fd, self._pending_out)
            except (BlockingIOError, InterruptedError):
                n = 0
            self.bytes_out += n
            self._pending_out = self._pending_out[n:]

    def serve(self, fd: int, stop: threading.Event, duration_s: float | None = None) -> None:
        """Run in real time on fd until ``stop`` is set (or duration_s elapsed).

        One step per control period on the monotonic clock; when the loop falls behind by
        more than two periods it skips ahead and reports HW_OVERRUN for one tick (as the
        board does on a missed timer tick). fd is made non-blocking.
        """
        os.set_blocking(fd, False)
        period = self.dt_s
        start = time.monotonic()
        next_t = start + period
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - start >= duration_s:
                break
            if now >= next_t:
                overrun = now - next_t > 2 * period
                if overrun:
                    next_t = now
                saved = self.hw_status
                if overrun:
                    self.hw_status |= HW_OVERRUN
                self.pump_fd(fd)
                self.step()
                self.hw_status = saved
                self.pump_fd(fd)
                next_t += period
            timeout = max(0.0, min(next_t - time.monotonic(), period))
            select.select([fd], [], [], timeout)
            self.pump_fd(fd)
