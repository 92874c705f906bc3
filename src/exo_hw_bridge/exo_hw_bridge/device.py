"""The device side of the link, emulated (ROS-free; numpy + stdlib + the firmware's C core).

Two layers, as on the board (firmware/core/exo_core.c and exo_due/exo_due.ino):

FirmwareCore (exo_hw_bridge.firmware_core)
    The firmware's core itself, built from its C sources as a host library: the state
    machine (DISABLED / ENABLED / ESTOP), torque limits, device watchdog, e-stop latch,
    glove switching, fault flags, frame numbering and transmit queue. Semantics:
    doc/protocol.md section 7.

EmulatedDevice
    The board layer around a FirmwareCore, with a simulated plant in place of motors and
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
from collections.abc import Callable

import numpy as np

from exo_hw_bridge.calibration import Calibration
from exo_hw_bridge.firmware_core import (
    HW_DRIVER_FAULT,
    HW_ENCODER_FAULT,
    HW_OVERRUN,
    DeviceError,
    DeviceParams,
    FirmwareCore,
    check_u32,
)

__all__ = [
    "HW_DRIVER_FAULT",
    "HW_ENCODER_FAULT",
    "HW_OVERRUN",
    "DeviceError",
    "DeviceParams",
    "EmulatedDevice",
    "FirmwareCore",
]

_U32 = 0xFFFFFFFF

PlantStep = Callable[[np.ndarray, float], tuple]


class EmulatedDevice:
    """An emulated Arduino Due: FirmwareCore + plant + calibration, driven by steps or a file descriptor.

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
        period = check_u32(control_period_us, "control_period_us")
        if period == 0:
            raise DeviceError("control_period_us must be > 0")
        self.plant_step = plant_step
        self.calibration = calibration
        self.control_period_us = period
        self.now_us = check_u32(start_us, "start_us")
        self.core = FirmwareCore(params, build_id=build_id, control_period_us=period, now_us=self.now_us)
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
