"""The firmware's core (firmware/core/exo_core.c), run on the host through ctypes.

The emulated device runs the firmware's own logic: the same C sources as the Cortex-M3
build, compiled into the shared library exo_hw_bridge._exocore when the package is built
(setup.py), with the host-only access functions of firmware/host/exo_host.c. FirmwareCore
holds one exo_core_t and validates every argument before it reaches C, so a bad input
raises DeviceError and changes nothing.

Semantics (state machine, watchdog, e-stop latch, torque limits, glove switching, fault
flags, frame numbering, transmit queue): doc/protocol.md section 7 and exo_core.h.
"""

from __future__ import annotations

import ctypes
import importlib.machinery
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exo_hw_bridge import protocol as p


class DeviceError(ValueError):
    """Bad input to the emulated device (parameters, counts, times, plant output); no state changed."""


_U32 = 0xFFFFFFFF


def _library_path() -> Path:
    """The built exo_hw_bridge._exocore: beside this module when it is the installed package,
    else the first one on sys.path (the installed one, when the tests import the source tree)."""
    names = [f"_exocore{suffix}" for suffix in importlib.machinery.EXTENSION_SUFFIXES]
    for folder in [Path(__file__).resolve().parent] + [Path(entry or ".") / "exo_hw_bridge" for entry in sys.path]:
        for name in names:
            if (folder / name).is_file():
                return folder / name
    raise ImportError(
        "exo_hw_bridge._exocore (the firmware core built as a host library) is missing: "
        "build the workspace (colcon build --base-paths src), which compiles firmware/core"
    )


def _load_library() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(_library_path()))
    u32, i64, size_t = ctypes.c_uint32, ctypes.c_int64, ctypes.c_size_t
    lib.exo_host_core_size.restype = size_t
    lib.exo_host_core_size.argtypes = []
    lib.exo_host_core_init.restype = None
    lib.exo_host_core_init.argtypes = [
        ctypes.c_void_p,
        u32,
        ctypes.POINTER(ctypes.c_int32),
        u32,
        u32,
        u32,
        u32,
        u32,
        u32,
    ]
    lib.exo_core_rx.restype = None
    lib.exo_core_rx.argtypes = [ctypes.c_void_p, ctypes.c_char_p, size_t, u32]
    lib.exo_core_tick.restype = None
    lib.exo_core_tick.argtypes = [ctypes.c_void_p, u32, ctypes.POINTER(ctypes.c_int32), ctypes.c_uint8]
    lib.exo_core_tx_read.restype = size_t
    lib.exo_core_tx_read.argtypes = [ctypes.c_void_p, ctypes.c_char_p, size_t]
    lib.exo_host_state_count.restype = size_t
    lib.exo_host_state_count.argtypes = []
    lib.exo_host_state_name.restype = ctypes.c_char_p
    lib.exo_host_state_name.argtypes = [size_t]
    lib.exo_host_state.restype = None
    lib.exo_host_state.argtypes = [ctypes.c_void_p, ctypes.POINTER(i64)]
    lib.exo_host_constant.restype = i64
    lib.exo_host_constant.argtypes = [ctypes.c_char_p, ctypes.POINTER(ctypes.c_int)]
    return lib


_LIB = _load_library()
#: Index of each name of the core's public state in exo_host_state's output.
_STATE_INDEX = {_LIB.exo_host_state_name(i).decode(): i for i in range(_LIB.exo_host_state_count())}


def firmware_constant(name: str) -> int:
    """A constant of exo_core.h / exo_protocol.h by its name without the EXO_ prefix."""
    found = ctypes.c_int(0)
    value = _LIB.exo_host_constant(name.encode(), ctypes.byref(found))
    if not found.value:
        raise KeyError(f"exo_host_constant: unknown name {name!r}")
    return int(value)


#: Board status bits passed to tick() (EXO_HW_*).
HW_DRIVER_FAULT = firmware_constant("HW_DRIVER_FAULT")
HW_ENCODER_FAULT = firmware_constant("HW_ENCODER_FAULT")
HW_OVERRUN = firmware_constant("HW_OVERRUN")
#: FIRMWARE_VERSION's (major, minor, patch) of the core.
FW_VERSION = tuple(firmware_constant(f"FW_{part}") for part in ("MAJOR", "MINOR", "PATCH"))
#: Bytes the core's transmit queue holds (EXO_TX_CAPACITY).
TX_CAPACITY = firmware_constant("TX_CAPACITY")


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


def check_u32(value, name: str) -> int:
    """value as an int if it is a u32 microsecond time, else DeviceError naming it."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value <= _U32:
        raise DeviceError(f"{name}: {value!r} is not a u32 microsecond time")
    return int(value)


class RxCounters:
    """The core decoder's counters, named as protocol.FrameDecoder's (frames_ok, errors by kind)."""

    def __init__(self, core: FirmwareCore) -> None:
        self._core = core

    @property
    def frames_ok(self) -> int:
        return self._core._get("rx_frames_ok")

    @property
    def errors(self) -> dict:
        return {kind: self._core._get(f"rx_err_{kind}") for kind in p.ERROR_KINDS}

    @property
    def error_total(self) -> int:
        return sum(self.errors.values())


class FirmwareCore:
    """One exo_core_t of the firmware: feed rx(), call tick() each period, send tx_read().

    params: DeviceParams (exo_params_t); build_id, control_period_us, now_us: u32 (the
    FIRMWARE_VERSION frame queued at initialisation carries the first two). Public state,
    read from the core after every call: ``applied`` (3 driver counts actually commanded),
    ``motors_enabled``, ``glove_on``, ``glove_requested``, ``mode`` (Mode), ``faults``
    (Fault), ``params`` (DeviceParams, as PARAM_SET left them), ``decoder`` (RxCounters),
    ``tx_dropped``, ``tick_count``, ``last_cmd_seq``, ``tx_pending``.
    """

    def __init__(self, params=None, build_id: int = 0, control_period_us: int = 2000, now_us: int = 0) -> None:
        params = params if params is not None else DeviceParams()
        if not isinstance(params, DeviceParams):
            raise DeviceError(f"params must be DeviceParams, got {type(params).__name__}")
        build_id = check_u32(build_id, "build_id")
        control_period_us = check_u32(control_period_us, "control_period_us")
        now_us = check_u32(now_us, "now_us")
        self._core = ctypes.create_string_buffer(_LIB.exo_host_core_size())
        self._state = (ctypes.c_int64 * len(_STATE_INDEX))()
        self._counts = (ctypes.c_int32 * 3)()
        self._tx_buffer = ctypes.create_string_buffer(TX_CAPACITY)  # tx_read's, made once (not per tick)
        limits = (ctypes.c_int32 * 3)(*params.torque_limit_counts)
        _LIB.exo_host_core_init(
            self._core,
            params.watchdog_timeout_ms,
            limits,
            params.glove_min_switch_ms,
            params.state_decimation,
            int(params.glove_off_on_estop),
            build_id,
            control_period_us,
            now_us,
        )
        self.build_id = build_id
        self.control_period_us = control_period_us
        self.decoder = RxCounters(self)
        self._refresh()

    # -- calls into the core ----------------------------------------------------------
    def _refresh(self) -> None:
        _LIB.exo_host_state(self._core, self._state)

    def _get(self, name: str) -> int:
        return self._state[_STATE_INDEX[name]]

    def rx(self, data: bytes, now_us: int) -> None:
        """Feed received bytes (any content); complete frames are handled at once."""
        now_us = check_u32(now_us, "now_us")
        if not isinstance(data, bytes | bytearray | memoryview):
            raise p.DecoderInputError(f"rx() needs bytes, bytearray or memoryview, got {type(data).__name__}")
        data = bytes(data)
        _LIB.exo_core_rx(self._core, data, len(data), now_us)
        self._refresh()

    def tick(self, now_us: int, counts: Sequence[int], hw_status: int = 0) -> None:
        """One control period: encoder counts (3 x int32), board status bits (HW_*)."""
        now_us = check_u32(now_us, "now_us")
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
        self._counts[0], self._counts[1], self._counts[2] = cnt
        _LIB.exo_core_tick(self._core, now_us, self._counts, hw_status)
        self._refresh()

    def tx_read(self, cap: int | None = None) -> bytes:
        """Remove and return up to ``cap`` queued bytes (all if None)."""
        pending = self.tx_pending
        n = pending if cap is None else max(0, min(int(cap), pending))
        if n == 0:
            return b""
        got = _LIB.exo_core_tx_read(self._core, self._tx_buffer, n)
        self._refresh()
        return self._tx_buffer.raw[:got]

    # -- public state -----------------------------------------------------------------
    @property
    def tx_pending(self) -> int:
        """Bytes waiting in the transmit queue."""
        return self._get("tx_len")

    @property
    def applied(self) -> list:
        return [self._get("applied_0"), self._get("applied_1"), self._get("applied_2")]

    @property
    def motors_enabled(self) -> bool:
        return bool(self._get("motors_enabled"))

    @property
    def glove_on(self) -> bool:
        return bool(self._get("glove_on"))

    @property
    def glove_requested(self) -> bool:
        return bool(self._get("glove_requested"))

    @property
    def mode(self) -> p.Mode:
        return p.Mode(self._get("mode"))

    @property
    def faults(self) -> p.Fault:
        return p.Fault(self._get("faults"))

    @property
    def last_cmd_seq(self) -> int:
        return self._get("last_cmd_seq")

    @property
    def tick_count(self) -> int:
        return self._get("tick_count")

    @property
    def tx_dropped(self) -> int:
        return self._get("tx_dropped")

    @property
    def params(self) -> DeviceParams:
        return DeviceParams(
            watchdog_timeout_ms=self._get("watchdog_timeout_ms"),
            torque_limit_counts=(self._get("torque_limit_0"), self._get("torque_limit_1"), self._get("torque_limit_2")),
            glove_min_switch_ms=self._get("glove_min_switch_ms"),
            state_decimation=self._get("state_decimation"),
            glove_off_on_estop=bool(self._get("glove_off_on_estop")),
        )
