"""Host-side logic of the serial bridge, without ROS (numpy + stdlib + this package).

The bridge node (bridge_node.py) is a thin adapter around ``BridgeCore``: it passes the
controller's torque commands, glove commands and e-stops in, and publishes what ``poll()``
returns. Everything that decides anything lives here, so it is tested with plain pytest over
a real pseudo-terminal (test/test_bridge_core.py). Behaviour (doc/protocol.md section 8):

- **Connection**: every (re)open of the port is followed by the device's FIRMWARE_VERSION
  (the transport asks for it; asked again every VERSION_RETRY_S until it comes). The core checks the protocol version and the control period,
  then sends the device parameters of bridge.yaml (PARAM_SET: watchdog, torque limits from
  robot.yaml, glove minimum switching time, state decimation, glove-off-on-e-stop); the
  device counts as *configured* once every one is acknowledged. A device that answers with
  another protocol version or control period is never configured nor enabled.
- **Enable**: with ``auto_enable`` the device is enabled (ENABLE) once it is configured,
  DISABLED, not e-stopped, fresh, and torque commands are streaming (one arrived within
  ``command_timeout_s``). So the motors switch on only when a controller is actually
  commanding, and come back after a device watchdog trip or a reconnection as soon as
  commands resume (the controller re-bases on the measured pose when its own watchdog
  recovers, exo_control/safety.py). ``disable()`` turns this off until ``enable()``.
- **Active**: torque and glove commands reach the device only while the core is active
  (the serial_bridge node's lifecycle: ``activate()`` on activate, ``deactivate()`` on
  deactivate, which also sends DISABLE); otherwise they are withheld and counted.
  ``device_ready()`` says whether a configured device answers and is compatible (the
  configure transition's check).
- **Torque**: a command (N m, ACTUATED_JOINTS order) is converted to driver counts
  (calibration.py) and written at once. It is *withheld* while the device is stale or
  e-stopped: no state, no control, and the device's own watchdog (50 ms) then takes the
  motors off. No HEARTBEAT is ever sent to keep an enabled device alive: only the torque
  stream feeds the device watchdog, so a dead controller makes the device safe.
- **Host watchdog**: the device is stale when no JOINT_STATE arrived for
  ``stale_timeout_s`` (transport.is_stale). Joint states are only produced from frames, so
  none are published while stale; in addition a state whose sample time is already older
  than ``max_state_age_s`` (0.1 s: the controller's watchdog) when it is read is dropped and
  counted: after a stall the device's backlog must not reach the controller as news.
- **E-stop**: ``estop()`` latches the host e-stop and sends ESTOP until it is acknowledged
  (resent on every reconnection while latched). A device found in ESTOP that the host did
  not command, or a device HW fault (driver fault, lost motor power: the red button), latches
  the host e-stop too and is reported in ``BridgeEvents.estop`` (the node publishes
  /exo/estop true). ``reset_estop()`` sends ESTOP_RESET; the latch is released when the
  device acknowledges it. The device then is DISABLED, and re-enabled by the rules above.
- **Acknowledged commands** (PARAM_SET, ENABLE, DISABLE, ESTOP, ESTOP_RESET, GLOVE_CMD) are
  resent with a new sequence number every ``ack_timeout_s`` until the ACK arrives (ESTOP
  without limit, the others ``ACK_ATTEMPTS`` times); a newer request of the same kind
  replaces an older one (the last glove command wins).
- **Glove**: a command with a stamp in the future is held until that time (host clock), so
  a glove command means the same as in simulation (exo_planning.glove.GloveSchedule); otherwise it
  is sent at once. The last requested glove state is sent again after a reconnection.
- **Time stamps**: a JOINT_STATE carries the device clock (u32 us). ``ClockMapper`` maps it
  to the host clock (the node's ROS clock), so that the stamps of consecutive states are
  exactly one control period apart (the controller samples its reference at the stamp), not
  spread by the host's read jitter.
- **Link health**: frame rates, decoder errors by kind (checksum, framing, ...), lost
  device frames (sequence gaps), the device's own counters (LINK_STATS), the command round
  trip (TORQUE_CMD written -> first JOINT_STATE echoing its seq), the loop latency (state
  read -> the command answering it written) and the *command delay* at the device: for each
  tick, how many control periods old the state was from which the command in force was
  computed (1 = on time; 2 = the command missed the tick, one extra sample of delay), also
  as a histogram since start-up (DELAY_BINS).

Thread safety: every public method takes the core's lock, so the node's reader thread
(``poll``/``wait_readable``) and its executor thread (commands, services) can share one core.
Units: s, ns (stamps), rad, rad/s, N m.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from exo_hw_bridge import protocol as p
from exo_hw_bridge.calibration import INT16_MAX, BridgeConfig
from exo_hw_bridge.transport import LinkState, SerialTransport
from exo_planning.glove import GloveSchedule
from exo_planning.robot_model import ACTUATED_JOINTS, JointOrderError, values_in_joint_order

#: Attempts of an acknowledged command (other than ESTOP) before the core gives up and logs.
ACK_ATTEMPTS = 10
#: After a refused ENABLE, the next one waits this long, s (a refusing device is not flooded;
#: after a watchdog trip the device is enabled again as soon as commands resume).
ENABLE_RETRY_S = 0.25
#: States and commands remembered for the latency and delay statistics (2 s at 500 Hz would
#: be 1000; 64 covers any delay that still matters).
HISTORY = 64
#: A gap in the device clock longer than this (s), or a step backwards, restarts the mapping.
MAX_CLOCK_GAP_S = 1.0
#: Time between VERSION_REQUESTs while a connection has not yet seen FIRMWARE_VERSION, s (the
#: answer to the transport's request can be lost like any frame).
VERSION_RETRY_S = 0.25
_U32 = 0xFFFFFFFF
#: Bins of the command delay histogram (diagnostics command_delay_histogram): (lowest delay
#: in periods, label). 1 is on time: the command answered the previous state.
DELAY_BINS = ((0, "<=1"), (2, "2"), (3, "3"), (4, "4-9"), (10, ">=10"))

LOG_INFO, LOG_WARN, LOG_ERROR = "info", "warn", "error"
LEVEL_OK, LEVEL_WARN, LEVEL_ERROR = 0, 1, 2


@dataclass
class SentTorque:
    """A TORQUE_CMD the bridge wrote: when (host steady clock, s), the stamp of the state it
    answers (ns; None for a command not computed from a state), and whether a JOINT_STATE
    naming it as the last command has come back (its round trip is counted once)."""

    sent_at_s: float
    answers_stamp_ns: int | None
    acknowledged: bool = False


class BridgeError(ValueError):
    """Bad input to the bridge (command shape, names, NaN/inf, bad option); nothing was sent or changed."""


# ----------------------------------------------------------------------------- clock mapping
class ClockMapper:
    """Device clock (u32 us, wrapping) -> host stamps (ns): the lower envelope of host - device.

    For every state, ``host_rx_ns - device_ns`` is the transfer latency plus the (unknown)
    clock offset. Its smallest value is the offset plus the least latency, so
    ``stamp = device_ns + offset`` with ``offset = min(offset + drift * elapsed, observed)``:
    the minimum follows a faster frame, and may creep upwards at ``drift`` (a rate, 1e-3 = 1 ms
    per second) so that a device clock running slow against the host's (crystal tolerance, NTP
    slewing of the wall clock: at most 5e-4) or a device that skipped time is followed too.
    The offset falls by at most half the device time since the previous state, so a frame that
    beats the latency floor by more (right after the start, when the first frames came late) is
    followed over a few states, and consecutive stamps are always at least half their device
    interval apart: a velocity from two stamps is never a division by (almost) zero. Stamps of
    consecutive states are thus the device's period apart (plus at most drift x period, 2 us,
    between two least-latency frames), not spread by the host's read jitter; they lag the true
    sample time by the least latency (well below a period on USB). Integer nanoseconds
    throughout (a float cannot hold a 2020s stamp to the ns). A step backwards of the device
    clock or a gap over ``max_gap_s`` (a reboot, a stalled device) restarts the mapping from
    the host time; a restarted stamp that would not be after the previous one is placed 1 ns
    after it.
    """

    def __init__(self, drift: float = 1e-3, max_gap_s: float = MAX_CLOCK_GAP_S) -> None:
        if not (math.isfinite(drift) and 0.0 <= drift < 0.1):
            raise BridgeError(f"ClockMapper drift must be a rate in [0, 0.1), got {drift!r}")
        if not (math.isfinite(max_gap_s) and max_gap_s > 0.0):
            raise BridgeError(f"ClockMapper max_gap_s must be positive, got {max_gap_s!r}")
        self.drift = float(drift)
        self.max_gap_us = int(max_gap_s * 1e6)
        self.restarts = 0
        self.reset()

    def reset(self) -> None:
        """Forget the mapping (a new connection or device)."""
        self._last_us: int | None = None
        self._device_ns = 0
        self._offset_ns = 0
        self._last_stamp: int | None = None

    @property
    def offset_ns(self) -> int:
        """Current estimate of host time - device time, ns (0 before the first sample)."""
        return self._offset_ns

    def map(self, device_time_us: int, host_rx_ns: int) -> int:
        """The host stamp (ns) of a sample taken at device_time_us and read at host_rx_ns."""
        if self._last_us is None:
            self._start(device_time_us, host_rx_ns)
        else:
            delta_us = (int(device_time_us) - self._last_us) & _U32
            if delta_us >= 0x80000000 or delta_us > self.max_gap_us:
                self.restarts += 1
                last = self._last_stamp
                self._start(device_time_us, host_rx_ns)
                self._last_stamp = last
            else:
                self._last_us = int(device_time_us)
                self._device_ns += delta_us * 1000
                observed = int(host_rx_ns) - self._device_ns
                envelope = min(self._offset_ns + int(self.drift * delta_us * 1000), observed)
                self._offset_ns = max(envelope, self._offset_ns - delta_us * 500)
        stamp = self._device_ns + self._offset_ns
        if self._last_stamp is not None and stamp <= self._last_stamp:
            stamp = self._last_stamp + 1
        self._last_stamp = stamp
        return stamp

    def _start(self, device_time_us: int, host_rx_ns: int) -> None:
        self._last_us = int(device_time_us)
        self._device_ns = int(device_time_us) * 1000
        self._offset_ns = int(host_rx_ns) - self._device_ns


# ----------------------------------------------------------------------------- outputs
@dataclass(frozen=True)
class JointSample:
    """One JOINT_STATE in SI units (ACTUATED_JOINTS order).

    stamp_ns: host time of the sample (ClockMapper), ns; device_time_us: the device clock;
    position_rad, velocity_rad_s, effort_nm: (3,) arrays (effort = the applied driver
    command, zero unless the device is ENABLED); mode: protocol.Mode; faults: protocol.Fault.
    """

    stamp_ns: int
    device_time_us: int
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    effort_nm: np.ndarray
    mode: int
    faults: int


@dataclass(frozen=True)
class GloveSample:
    """One GLOVE_STATE: requested and actual output (True = on / closed), ms since the last
    switch (None before the first one)."""

    requested: bool
    output: bool
    ms_since_switch: int | None


@dataclass
class BridgeEvents:
    """What one poll() produced. estop: the reason when the device side e-stopped (publish
    /exo/estop true), else None. logs: (level, text) with level info | warn | error."""

    joint_states: list = field(default_factory=list)
    glove_states: list = field(default_factory=list)
    estop: str | None = None
    logs: list = field(default_factory=list)
    frames: int = 0


@dataclass
class Request:
    """An acknowledged command in flight (see the module docstring).

    done is set when the ACK arrived (result: protocol.AckResult, detail), when the core gave
    up (result None, gave_up True) or when a newer request replaced it (superseded True).
    """

    key: str
    message: object
    max_attempts: int | None = ACK_ATTEMPTS
    seqs: list = field(default_factory=list)
    sent_at: float | None = None
    attempts: int = 0
    result: int | None = None
    detail: int | None = None
    gave_up: bool = False
    superseded: bool = False
    done: threading.Event = field(default_factory=threading.Event)

    @property
    def ok(self) -> bool:
        """True when the device acknowledged it with OK."""
        return self.result == p.AckResult.OK

    def wait(self, timeout_s: float) -> bool:
        """Block until done (True) or timeout_s passed (False)."""
        return self.done.wait(timeout_s)


def order_efforts(names: Sequence[str], efforts: Sequence[float]) -> np.ndarray:
    """Efforts (N m) given per name -> (3,) in ACTUATED_JOINTS order; BridgeError if the names
    are not exactly the actuated joints, the lengths differ or a value is not finite."""
    try:
        out = values_in_joint_order(names, efforts, quantity="efforts")
    except JointOrderError as exc:
        raise BridgeError(str(exc)) from None
    if not np.all(np.isfinite(out)):
        raise BridgeError(f"non-finite effort {out.tolist()}")
    return out


_MODE_NAMES = {int(m): m.name.lower() for m in p.Mode}


def fault_names(flags: int) -> str:
    """'estop|watchdog' style names of fault flags ('' for none)."""
    return "|".join(f.name.lower() for f in p.Fault if flags & f)


class BridgeCore:
    """The bridge's host logic on one SerialTransport (see the module docstring).

    transport: a SerialTransport (not yet opened). config: calibration.BridgeConfig (the
    calibration, the device parameters to send, the control period to expect).
    stamp_clock: host time in ns for the published stamps (the node's ROS clock);
    default time.time_ns. clock: monotonic seconds for timeouts and statistics, default the
    transport's clock. auto_enable, command_timeout_s, ack_timeout_s, max_state_age_s: see the
    module docstring. clock_drift: ClockMapper drift rate.
    """

    def __init__(
        self,
        transport: SerialTransport,
        config: BridgeConfig,
        stamp_clock: Callable[[], int] | None = None,
        clock: Callable[[], float] | None = None,
        auto_enable: bool = True,
        command_timeout_s: float = 0.1,
        ack_timeout_s: float = 0.05,
        max_state_age_s: float = 0.1,
        clock_drift: float = 1e-3,
        active: bool = True,
    ) -> None:
        if not isinstance(transport, SerialTransport):
            raise BridgeError(f"transport must be a SerialTransport, got {type(transport).__name__}")
        if not isinstance(config, BridgeConfig):
            raise BridgeError(f"config must be a BridgeConfig, got {type(config).__name__}")
        for name, value in (
            ("command_timeout_s", command_timeout_s),
            ("ack_timeout_s", ack_timeout_s),
            ("max_state_age_s", max_state_age_s),
        ):
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 < value <= 10.0:
                raise BridgeError(f"{name} must be a number of seconds in (0, 10], got {value!r}")
        if not isinstance(auto_enable, bool):
            raise BridgeError(f"auto_enable must be true or false, got {auto_enable!r}")
        if not isinstance(active, bool):
            raise BridgeError(f"active must be true or false, got {active!r}")
        self.transport = transport
        self.config = config
        self.calibration = config.calibration
        # The calibration's per-joint constants, once (its properties rebuild them per call):
        # integers from the wire cannot be NaN, so the conversions need no validation here.
        cal = config.calibration
        self._rad_per_count = cal.rad_per_count
        self._offset_rad = cal.offset_rad
        self._nm_per_count = cal.nm_per_count
        self._stamp_clock = stamp_clock if stamp_clock is not None else time.time_ns
        self._clock = clock if clock is not None else transport._clock
        self.want_enabled = auto_enable
        #: Torque and glove commands reach the device only while active (the managed node's
        #: active state; see activate()).
        self.active = active
        self.command_timeout_s = float(command_timeout_s)
        self.ack_timeout_s = float(ack_timeout_s)
        self.max_state_age_s = float(max_state_age_s)
        self.period_ns = int(config.device.control_period_us) * 1000
        self.mapper = ClockMapper(drift=clock_drift)
        self._lock = threading.RLock()
        # latched / wanted state (survives reconnections)
        self.host_estop = False
        self.estop_reason = ""
        self.glove_desired: bool | None = None
        self._glove_schedule = GloveSchedule()  # host time
        # per connection
        self._opens_seen = 0
        self._link_state = transport.state
        self.firmware: p.FirmwareVersion | None = None
        self.incompatible: str | None = None
        self.configured = False
        self.config_failed: str | None = None
        self.device_mode: int | None = None
        self.device_faults = 0
        self.device_link_stats: p.LinkStats | None = None
        self.glove: GloveSample | None = None
        self._requests: dict = {}  # key -> Request
        self._param_keys: set = set()
        self._next_enable_at = 0.0
        self._version_requested_at = 0.0
        self._stale = True
        self._last_command_at: float | None = None
        # seq -> [monotonic send time, stamp of the state it answered (or None), rtt measured]
        self._torque_sent: OrderedDict[int, SentTorque] = OrderedDict()  # by TORQUE_CMD seq
        self._state_rx: OrderedDict = OrderedDict()  # stamp ns -> monotonic read time
        self._prev_state_stamp: int | None = None
        self._prev_state_us: int | None = None
        self.newest_stamp_ns: int | None = None
        self.last_state_at: float | None = None
        # cumulative counters
        self.counters = {
            "joint_states": 0,
            "stale_states_dropped": 0,
            "commands": 0,
            "commands_sent": 0,
            "commands_withheld_stale": 0,
            "commands_withheld_estop": 0,
            "commands_withheld_inactive": 0,
            "commands_unmatched": 0,
            "commands_rejected": 0,
            "ticks_on_time": 0,
            "ticks_late": 0,
            "device_watchdog_trips": 0,
            "device_overruns": 0,
            "enables": 0,
            "estops_sent": 0,
            "acks_gave_up": 0,
        }
        #: ticks per command delay (periods, rounded) since start-up, bins DELAY_BINS
        self.delay_histogram = [0] * len(DELAY_BINS)
        self._window_reset(self._clock())

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> bool:
        """Open the port (once; poll() keeps retrying while it is missing). True if open."""
        with self._lock:
            return self.transport.open()

    def close(self) -> None:
        """Close the port; pending requests are released (done, result None)."""
        with self._lock:
            for req in self._requests.values():
                req.gave_up = True
                req.done.set()
            self._requests.clear()
            self.transport.close()

    def wait_readable(self, timeout_s: float) -> bool:
        """Block (without the lock) until the port has input or timeout_s passed."""
        return self.transport.wait_readable(timeout_s)

    # -- the reader side ----------------------------------------------------------------------
    def poll(self) -> BridgeEvents:
        """Read and handle everything the device sent; run the timers (acks, enable, glove)."""
        events = BridgeEvents()
        with self._lock:
            now = self._clock()  # the transport's poll time too (frames read late are not "old")
            frames = self.transport.poll()
            rx_ns = int(self._stamp_clock())
            self._track_link(events, now)
            events.frames = len(frames)
            for fr in frames:
                self._handle(fr, now, rx_ns, events)
            self._track_stale(now, events)
            self._glove_due(rx_ns)
            self._service_requests(now, events)
            self._maybe_enable(now)
        return events

    def _track_link(self, events: BridgeEvents, now: float) -> None:
        tr = self.transport
        if tr.counters.opens != self._opens_seen:
            self._opens_seen = tr.counters.opens
            self._version_requested_at = now  # the transport asked on opening
            self._on_connect(events)
        elif tr.is_open and self.firmware is None and now - self._version_requested_at >= VERSION_RETRY_S:
            self._version_requested_at = now
            tr.send(p.VersionRequest())
        if tr.state is not self._link_state:
            if tr.state is LinkState.LOST and self._link_state is LinkState.OPEN:
                events.logs.append(
                    (
                        LOG_ERROR,
                        f"serial link lost ({tr.last_error}); retrying {tr.port} every {tr.reconnect_interval_s} s",
                    )
                )
            self._link_state = tr.state

    def _on_connect(self, events: BridgeEvents) -> None:
        """A new connection: everything learnt about the device is forgotten."""
        events.logs.append((LOG_INFO, f"serial port {self.transport.port} open; waiting for the device's version"))
        self.firmware = None
        self.incompatible = None
        self.configured = False
        self.config_failed = None
        self.device_mode = None
        self.device_faults = 0
        self.mapper.reset()
        self._torque_sent.clear()
        self._state_rx.clear()
        self._prev_state_stamp = None
        self._prev_state_us = None
        for req in self._requests.values():
            req.superseded = True
            req.done.set()
        self._requests.clear()
        self._param_keys.clear()
        if self.host_estop:
            self._send_estop()

    def _track_stale(self, now: float, events: BridgeEvents) -> None:
        stale = self.transport.is_stale(now)
        if stale != self._stale:
            self._stale = stale
            if stale:
                age = "never" if self.last_state_at is None else f"{(now - self.last_state_at) * 1e3:.0f} ms ago"
                events.logs.append(
                    (
                        LOG_WARN,
                        f"device stale: last joint state {age} (> {self.transport.stale_timeout_s * 1e3:.0f} ms); "
                        "joint states and torque commands suspended",
                    )
                )
            else:
                events.logs.append((LOG_INFO, "device fresh: joint states resumed"))

    def _handle(self, fr: p.DecodedFrame, now: float, rx_ns: int, events: BridgeEvents) -> None:
        m = fr.message
        t = fr.msg_type
        if t == p.MsgType.JOINT_STATE:
            self._on_joint_state(fr, now, rx_ns, events)
        elif t == p.MsgType.ACK:
            self._on_ack(m, events)
        elif t == p.MsgType.FAULT:
            self._on_fault(m, events)
        elif t == p.MsgType.GLOVE_STATE:
            never = m.ms_since_switch == p.GLOVE_NEVER_SWITCHED
            self.glove = GloveSample(bool(m.requested), bool(m.output), None if never else int(m.ms_since_switch))
            events.glove_states.append(self.glove)
        elif t == p.MsgType.FIRMWARE_VERSION:
            self._on_version(m, events)
        elif t == p.MsgType.LINK_STATS:
            self.device_link_stats = m

    def _on_version(self, m: p.FirmwareVersion, events: BridgeEvents) -> None:
        self.firmware = m
        self.mapper.reset()
        self._prev_state_stamp = None
        self._prev_state_us = None
        expected = self.config.device.control_period_us
        if m.protocol_version != p.PROTOCOL_VERSION:
            self.incompatible = f"protocol version {m.protocol_version}, this host speaks {p.PROTOCOL_VERSION}"
        elif m.control_period_us != expected:
            self.incompatible = f"control period {m.control_period_us} us, bridge.yaml expects {expected} us"
        else:
            self.incompatible = None
        if self.incompatible:
            self.configured = False
            events.logs.append((LOG_ERROR, f"incompatible device ({self.incompatible}): it will not be enabled"))
            return
        events.logs.append(
            (
                LOG_INFO,
                f"device firmware {m.major}.{m.minor}.{m.patch} (build 0x{m.build_id:08x}), protocol "
                f"{m.protocol_version}, {m.control_period_us} us period; sending the parameters",
            )
        )
        self._configure()

    def _configure(self) -> None:
        dev = self.config.device
        self.configured = False
        self.config_failed = None
        params = [(p.ParamId.WATCHDOG_TIMEOUT_MS, 0, dev.watchdog_timeout_ms)]
        params += [(p.ParamId.TORQUE_LIMIT, j, int(v)) for j, v in enumerate(dev.torque_limit_counts)]
        params += [
            (p.ParamId.GLOVE_MIN_SWITCH_MS, 0, dev.glove_min_switch_ms),
            (p.ParamId.STATE_DECIMATION, 0, dev.state_decimation),
            (p.ParamId.GLOVE_OFF_ON_ESTOP, 0, int(dev.glove_off_on_estop)),
        ]
        self._param_keys = set()
        for param, index, value in params:
            key = f"param:{int(param)}:{index}"
            self._param_keys.add(key)
            self._request(key, p.ParamSet(int(param), index, int(value)))

    def _on_joint_state(self, fr: p.DecodedFrame, now: float, rx_ns: int, events: BridgeEvents) -> None:
        m: p.JointState = fr.message
        self.last_state_at = now
        self._note_device_mode(m.mode, m.faults, events)
        sent = self._torque_sent.get(m.last_command_seq)
        if sent is not None and not sent.acknowledged:
            sent.acknowledged = True
            self._window["rtt"].append(now - sent.sent_at_s)
        stamp = self.mapper.map(m.device_time_us, rx_ns)
        # Command delay at the device: the command in force at this tick answered which state?
        step_us = self.config.device.control_period_us * self.config.device.state_decimation
        consecutive = self._prev_state_us is not None and ((m.device_time_us - self._prev_state_us) & _U32) == step_us
        if (
            sent is not None
            and sent.answers_stamp_ns is not None
            and self._prev_state_stamp is not None
            and consecutive
        ):
            periods = (stamp - sent.answers_stamp_ns) / self.period_ns
            self._window["delay"].append(periods)
            whole = round(periods)
            bin_index = 0
            for i, (low, _) in enumerate(DELAY_BINS):
                if whole >= low:
                    bin_index = i
            self.delay_histogram[bin_index] += 1
            if sent.answers_stamp_ns >= self._prev_state_stamp:
                self.counters["ticks_on_time"] += 1
            else:
                self.counters["ticks_late"] += 1
        self._prev_state_stamp = stamp
        self._prev_state_us = m.device_time_us
        self.newest_stamp_ns = stamp
        self._state_rx[stamp] = now
        while len(self._state_rx) > HISTORY:
            self._state_rx.popitem(last=False)
        if rx_ns - stamp > self.max_state_age_s * 1e9:
            self.counters["stale_states_dropped"] += 1
            return
        sample = JointSample(  # calibration.py's formulas (counts_to_rad, ...), on wire integers
            stamp_ns=stamp,
            device_time_us=m.device_time_us,
            position_rad=self._offset_rad + np.array(m.encoder_counts, dtype=float) * self._rad_per_count,
            velocity_rad_s=np.array(m.velocity_counts_per_s, dtype=float) * self._rad_per_count,
            effort_nm=np.array(m.applied_counts, dtype=float) * self._nm_per_count,
            mode=m.mode,
            faults=m.faults,
        )
        self.counters["joint_states"] += 1
        self._window["states"] += 1
        events.joint_states.append(sample)

    def _note_device_mode(self, mode: int, faults: int, events: BridgeEvents) -> None:
        self.device_mode = int(mode)
        self.device_faults = int(faults)
        if self.host_estop:
            return
        if mode == p.Mode.ESTOP:
            self._latch_estop("the device reports an e-stop the bridge did not command", events, send=False)
        elif faults & p.Fault.HW:
            self._latch_estop(
                "device hardware fault (motor driver fault, motor power cut by the red button, or encoder fault)",
                events,
                send=True,
            )

    def _latch_estop(self, reason: str, events: BridgeEvents, send: bool) -> None:
        self.host_estop = True
        self.estop_reason = reason
        events.estop = reason
        events.logs.append((LOG_ERROR, f"E-STOP from the device: {reason}; latched until reset"))
        self._requests.pop("enable", None)
        if send:
            self._send_estop()

    def _on_fault(self, m: p.FaultReport, events: BridgeEvents) -> None:
        raised = p.Fault(m.raised)
        if raised & p.Fault.WATCHDOG:
            self.counters["device_watchdog_trips"] += 1
            events.logs.append(
                (
                    LOG_WARN,
                    f"device watchdog tripped: no torque command for {self.config.device.watchdog_timeout_ms} ms; "
                    "motors off (re-enabled when commands resume)",
                )
            )
        if raised & p.Fault.OVERRUN:
            self.counters["device_overruns"] += 1
            events.logs.append((LOG_WARN, "device missed a control tick (overrun)"))
        self._note_device_mode(m.mode, m.faults, events)

    def _on_ack(self, m: p.Ack, events: BridgeEvents) -> None:
        req = None
        for candidate in self._requests.values():
            if m.acked_seq in candidate.seqs and int(candidate.message.TYPE) == m.acked_type:
                req = candidate
                break
        if req is None:
            return  # the ack of a request that was replaced or already answered
        del self._requests[req.key]
        req.result, req.detail = int(m.result), int(m.detail)
        ok = req.result == p.AckResult.OK
        result_name = p.AckResult(req.result).name if req.result in set(p.AckResult) else str(req.result)
        if req.key in self._param_keys:
            self._param_keys.discard(req.key)
            if not ok:
                self.config_failed = f"{req.message} refused: {result_name}"
                events.logs.append((LOG_ERROR, f"device refused a parameter: {self.config_failed}"))
            elif not self._param_keys and self.config_failed is None:
                self.configured = True
                events.logs.append((LOG_INFO, "device configured (bridge.yaml parameters acknowledged)"))
        elif req.key == "enable":
            if ok:
                self.device_mode = int(p.Mode.ENABLED)
                self.counters["enables"] += 1
                events.logs.append((LOG_INFO, "device enabled: torque commands are applied"))
            else:
                self._next_enable_at = self._clock() + ENABLE_RETRY_S
                events.logs.append(
                    (LOG_WARN, f"device refused ENABLE: {result_name} (faults {fault_names(req.detail)})")
                )
        elif req.key == "estop":
            events.logs.append((LOG_INFO if ok else LOG_ERROR, f"device acknowledged the e-stop: {result_name}"))
        elif req.key == "reset":
            if ok:
                self.host_estop = False
                self.estop_reason = ""
                events.logs.append((LOG_INFO, "e-stop reset acknowledged: device disabled, e-stop released"))
            else:
                events.logs.append((LOG_ERROR, f"device refused the e-stop reset: {result_name}"))
        elif req.key == "glove" and not ok:
            events.logs.append((LOG_WARN, f"device refused the glove command: {result_name}"))
        req.done.set()

    # -- requests ----------------------------------------------------------------------------
    def _request(self, key: str, message, max_attempts: int | None = ACK_ATTEMPTS) -> Request:
        old = self._requests.pop(key, None)
        if old is not None:
            old.superseded = True
            old.done.set()
        req = Request(key, message, max_attempts=max_attempts)
        self._requests[key] = req
        self._send_request(req, self._clock())
        return req

    def _send_request(self, req: Request, now: float) -> None:
        req.sent_at = now
        seq = self.transport.send(req.message)
        if seq is not None:
            req.seqs.append(seq)
            req.attempts += 1
            if len(req.seqs) > HISTORY:
                del req.seqs[0]

    def _service_requests(self, now: float, events: BridgeEvents) -> None:
        if not self.transport.is_open:
            return
        for req in list(self._requests.values()):
            if req.sent_at is not None and now - req.sent_at < self.ack_timeout_s:
                continue
            if req.max_attempts is not None and req.attempts >= req.max_attempts:
                del self._requests[req.key]
                self._param_keys.discard(req.key)
                if req.key.startswith("param:"):
                    self.config_failed = f"no answer to {req.message}"
                req.gave_up = True
                req.done.set()
                self.counters["acks_gave_up"] += 1
                events.logs.append(
                    (LOG_ERROR, f"no ACK for {type(req.message).__name__} after {req.attempts} attempts; gave up")
                )
                continue
            self._send_request(req, now)

    def _send_estop(self) -> Request:
        self.counters["estops_sent"] += 1
        return self._request("estop", p.EStop(), max_attempts=None)

    def _maybe_enable(self, now: float) -> None:
        if not (
            self.want_enabled
            and self.configured
            and not self.host_estop
            and self.incompatible is None
            and self.device_mode == p.Mode.DISABLED
            and not self.device_faults & p.Fault.HW
            and not self._stale
            and self._last_command_at is not None
            and now - self._last_command_at <= self.command_timeout_s
            and "enable" not in self._requests
            and now >= self._next_enable_at
        ):
            return
        self._request("enable", p.Enable())

    def _glove_due(self, now_ns: int) -> None:
        for closed in self._glove_schedule.pop_due(now_ns):
            self._send_glove(closed)

    def _send_glove(self, closed: bool) -> None:
        self.glove_desired = closed
        self._request("glove", p.GloveCommand(1 if closed else 0))

    # -- the command side ---------------------------------------------------------------------
    def command_torque(self, effort_nm, answers_stamp_ns: int | None = None) -> bool:
        """Send joint torques (N m, (3,) ACTUATED_JOINTS order) computed for the state stamped
        answers_stamp_ns (ns; None if unknown). True if written; False if withheld (stale,
        e-stopped, link down). BridgeError (nothing sent, not counted as a command) for a wrong
        shape or a non-finite value."""
        try:
            arr = np.asarray(effort_nm, dtype=float)
        except (TypeError, ValueError):
            raise BridgeError(f"effort must be 3 numbers in N m, got {effort_nm!r}") from None
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise BridgeError(f"effort must be 3 finite numbers in N m ({list(ACTUATED_JOINTS)}), got {arr.tolist()}")
        with self._lock:
            now = self._clock()
            self._last_command_at = now
            self.counters["commands"] += 1
            if answers_stamp_ns is not None:
                read_at = self._state_rx.get(int(answers_stamp_ns))
                if read_at is None:
                    self.counters["commands_unmatched"] += 1
                    answers_stamp_ns = None
                else:
                    self._window["loop"].append(now - read_at)
            if not self.active:
                self.counters["commands_withheld_inactive"] += 1
                return False
            if self.host_estop:
                self.counters["commands_withheld_estop"] += 1
                return False
            if self.transport.is_stale(now):
                self.counters["commands_withheld_stale"] += 1
                return False
            # Calibration.torque_to_counts on a checked array: round, saturate to the int16 wire range
            counts = np.clip(np.rint(arr / self._nm_per_count), -INT16_MAX, INT16_MAX)
            seq = self.transport.send(p.TorqueCommand(tuple(int(c) for c in counts)))
            if seq is None:
                return False
            self._torque_sent[seq] = SentTorque(now, None if answers_stamp_ns is None else int(answers_stamp_ns))
            while len(self._torque_sent) > HISTORY:
                self._torque_sent.popitem(last=False)
            self.counters["commands_sent"] += 1
            return True

    def reject_command(self) -> None:
        """Count a command the caller rejected (bad names, lengths, values)."""
        with self._lock:
            self.counters["commands_rejected"] += 1

    def command_glove(self, closed: bool, at_ns: int | None = None) -> None:
        """Close (True) or open (False) the glove at host time at_ns (ns; None, 0 or past: now)."""
        if not isinstance(closed, bool | np.bool_):
            raise BridgeError(f"glove command must be True (close) or False (open), got {closed!r}")
        if at_ns is not None and (isinstance(at_ns, bool) or not isinstance(at_ns, int | np.integer) or at_ns < 0):
            raise BridgeError(f"glove command time must be a non-negative integer of ns, got {at_ns!r}")
        with self._lock:
            if not self.active:
                return  # no actuator moves outside the active state
            if at_ns is None or at_ns == 0 or at_ns <= self._stamp_clock():
                self._send_glove(bool(closed))
            else:
                self._glove_schedule.add(at_ns, closed)

    def estop(self, reason: str = "e-stop requested") -> Request:
        """Latch the host e-stop and send ESTOP until acknowledged. Returns the request."""
        with self._lock:
            self.host_estop = True
            self.estop_reason = str(reason)
            old = self._requests.pop("enable", None)
            if old is not None:
                old.superseded = True
                old.done.set()
            existing = self._requests.get("estop")
            return existing if existing is not None else self._send_estop()

    def reset_estop(self) -> Request:
        """Send ESTOP_RESET; the host latch is released when the device acknowledges it."""
        with self._lock:
            pending = self._requests.pop("estop", None)  # a late ESTOP resend must not re-trip it
            if pending is not None:
                pending.superseded = True
                pending.done.set()
            return self._request("reset", p.EStopReset())

    def enable(self) -> Request | str:
        """Allow enabling (again, after disable() or with auto_enable off) and send ENABLE now.

        Returns the request, or the reason (str) why nothing was sent: e-stop latched, device
        incompatible or not configured yet (enabling then follows the automatic rules).
        """
        with self._lock:
            self.want_enabled = True
            self._next_enable_at = 0.0
            if self.host_estop:
                return f"e-stop latched ({self.estop_reason}): call the reset first"
            if self.incompatible:
                return f"incompatible device: {self.incompatible}"
            if not self.configured:
                return "device not connected or not configured yet"
            return self._request("enable", p.Enable())

    def disable(self) -> Request:
        """Send DISABLE and stop enabling automatically until enable()."""
        with self._lock:
            self.want_enabled = False
            self._requests.pop("enable", None)
            return self._request("disable", p.Disable())

    # -- managed life cycle (the node's lifecycle transitions) -------------------------------
    def device_ready(self) -> str | None:
        """None when the device can be activated: the port open, the device's version and
        control period compatible, every parameter acknowledged. Else the reason, for a
        configure transition that fails."""
        with self._lock:
            if not self.transport.is_open:
                return f"port {self.transport.port} not open ({self.transport.last_error or 'not opened'})"
            if self.incompatible:
                return f"incompatible device: {self.incompatible}"
            if self.config_failed:
                return f"device configuration failed: {self.config_failed}"
            if self.firmware is None:
                return f"no FIRMWARE_VERSION from the device on {self.transport.port}"
            if not self.configured:
                return "the device has not acknowledged every parameter"
            return None

    def activate(self) -> Request | str:
        """The active state: commands reach the device, and it is enabled now and again after
        a watchdog trip while commands stream (the enable rules above). Returns enable()'s."""
        with self._lock:
            self.active = True
            return self.enable()

    def deactivate(self) -> Request:
        """Leave the active state: commands and glove switches are withheld and DISABLE is
        sent. Even unacknowledged, the device is limp within its watchdog period, since no
        torque command feeds the watchdog any more."""
        with self._lock:
            self.active = False
            self._glove_schedule.clear()
            return self.disable()

    # -- health -------------------------------------------------------------------------------
    def _window_reset(self, now: float) -> None:
        self._window = {
            "start": now,
            "states": 0,
            "frames": self.transport.counters.frames_rx,
            "bytes": self.transport.counters.bytes_rx,
            "errors": self.transport.decoder.error_total,
            "rtt": [],
            "loop": [],
            "delay": [],
        }

    @property
    def stale(self) -> bool:
        """The host watchdog's verdict at the last poll()."""
        return self._stale

    def diagnostics(self) -> tuple:
        """(level, message, values) of link health since the previous call.

        level: LEVEL_OK / LEVEL_WARN / LEVEL_ERROR; values: an ordered dict of str -> str.
        Rates and latency statistics cover the time since the previous call (the window).
        """
        with self._lock:
            now = self._clock()
            tr = self.transport
            w = self._window
            span = max(now - w["start"], 1e-9)
            decoder_errors = tr.decoder.error_total
            new_errors = decoder_errors - w["errors"]
            diag = tr.diagnostics(now)

            def stats(values, scale):
                if not values:
                    return "", ""
                return f"{np.mean(values) * scale:.3f}", f"{np.max(values) * scale:.3f}"

            rtt_mean, rtt_max = stats(w["rtt"], 1e3)
            loop_mean, loop_max = stats(w["loop"], 1e3)
            delay_mean, delay_max = stats(w["delay"], 1.0)
            ticks = self.counters["ticks_on_time"] + self.counters["ticks_late"]
            mode = "unknown" if self.device_mode is None else _MODE_NAMES.get(self.device_mode, str(self.device_mode))
            fw = self.firmware
            values = OrderedDict(
                state=diag["state"],
                port=tr.port,
                stale=str(self._stale).lower(),
                configured=str(self.configured).lower(),
                device_mode=mode,
                device_faults=fault_names(self.device_faults),
                host_estop=str(self.host_estop).lower(),
                firmware="" if fw is None else f"{fw.major}.{fw.minor}.{fw.patch} build 0x{fw.build_id:08x}",
                joint_state_rate_hz=f"{w['states'] / span:.1f}",
                frames_per_s=f"{(tr.counters.frames_rx - w['frames']) / span:.1f}",
                bytes_per_s=f"{(tr.counters.bytes_rx - w['bytes']) / span:.0f}",
                last_state_age_ms="" if self.last_state_at is None else f"{(now - self.last_state_at) * 1e3:.1f}",
                rtt_ms_mean=rtt_mean,
                rtt_ms_max=rtt_max,
                loop_latency_ms_mean=loop_mean,
                loop_latency_ms_max=loop_max,
                command_delay_periods_mean=delay_mean,
                command_delay_periods_max=delay_max,
                late_tick_fraction=f"{self.counters['ticks_late'] / ticks:.4f}" if ticks else "",
                command_delay_histogram=" ".join(
                    f"{label}:{n}" for (_, label), n in zip(DELAY_BINS, self.delay_histogram, strict=True)
                ),
                rx_errors_in_window=str(new_errors),
            )
            for key in ("crc", "framing", "length", "version", "unknown_type"):
                values[f"rx_err_{key}"] = str(diag[f"rx_err_{key}"])
            values["rx_lost"] = str(diag["rx_lost"])
            values["rx_out_of_order"] = str(diag["rx_out_of_order"])
            for key in ("opens", "open_failures", "disconnects", "frames_rx", "frames_tx", "write_incomplete"):
                values[key] = str(diag[key])
            values["stale_events"] = str(diag["stale_events"])
            values.update((k, str(v)) for k, v in self.counters.items())
            ls = self.device_link_stats
            if ls is not None:
                for key in ("frames_ok", "err_crc", "err_framing", "err_length", "err_version", "err_unknown_type"):
                    values[f"device_{key}"] = str(getattr(ls, key))
                values["device_tx_dropped"] = str(ls.tx_dropped)
            values["last_error"] = diag["last_error"] or ""
            level, message = self._verdict(new_errors)
            self._window_reset(now)
            return level, message, values

    def _verdict(self, new_errors: int) -> tuple:
        tr = self.transport
        if tr.state is not LinkState.OPEN:
            return LEVEL_ERROR, f"link {tr.state.value}: {tr.last_error or 'not open'}"
        if self.incompatible:
            return LEVEL_ERROR, f"incompatible device: {self.incompatible}"
        if self.host_estop:
            return LEVEL_ERROR, f"e-stop latched: {self.estop_reason}"
        if self._stale:
            return LEVEL_ERROR, "device stale: no joint states"
        if self.config_failed:
            return LEVEL_ERROR, f"configuration failed: {self.config_failed}"
        if not self.configured:
            return LEVEL_WARN, "waiting for the device's configuration"
        if self.device_faults & (p.Fault.WATCHDOG | p.Fault.OVERRUN):
            return LEVEL_WARN, f"device faults: {fault_names(self.device_faults)}"
        if new_errors:
            return LEVEL_WARN, f"{new_errors} corrupted frame(s) on the line"
        mode = "unknown" if self.device_mode is None else _MODE_NAMES.get(self.device_mode, str(self.device_mode))
        return LEVEL_OK, f"device {mode}"
