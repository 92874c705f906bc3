"""Operator console logic without ROS: configuration, the browser protocol, plot decimation
and the shared state every browser sees (the paper's MATLAB GUI, section II-C: "select
control mode, tune control parameters, send high-level control commands, and check the
running data").

The node (console_node.py) only moves data between ROS and the objects here; everything the
page can ask, and everything it is shown, goes through this module and is tested without
ROS (test/test_console_core.py).

Two WebSocket paths per page (docs/console.md, "Protocol"):
  /ws/stream   server -> page: JSON "hello" and "state" snapshots, binary plot frames.
  /ws/control  page -> server: JSON commands; server -> page: JSON "result" per command.
Commands travel on their own TCP connection, so an e-stop is never queued behind plot
frames, in either direction.

Units: positions rad, torques N m, times s. Wall times are the server's time.time() (s since
the epoch, what the page's Date.now() / 1000 also reads on the same machine); data times are
the message stamps (sim time in simulation, the bag's time in a replay).
"""

from __future__ import annotations

import ipaddress
import json
import math
import struct
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from exo_control.names import CONTROLLERS, GAIN_PARAMETERS, GRAVITY_MODES
from exo_planning.robot_model import ACTUATED_JOINTS, JointOrderError, joint_order
from exo_planning.stamps import NS_PER_S, fields_to_seconds
from exo_planning.tasks import MAX_TIME_SCALE

# The page offers every controller of names.CONTROLLERS, asmc too: the controller refuses it
# on the exoskeleton with its reason, and the page shows what the controller says rather
# than guessing.
#: The controller's per-joint gain parameters <joint>.<gain> (Table II; lambda of eq. 19).
GAIN_NAMES = tuple(GAIN_PARAMETERS)
DEFAULT_JOINTS = ACTUATED_JOINTS
DEFAULT_TASKS = ("drinking", "eating")
GLOVE_STATES = ("open", "closing", "closed", "opening")  # exo_msgs/GloveState constants 0..3
OPS = ("set_mode", "set_gain", "start_task", "cancel_task", "glove", "estop", "reset")
GLOVE_COMMANDS = ("open", "close")

#: A source is shown stale when nothing arrived for this long (wall clock), s. The
#: controller and the plant run at 500 Hz: 0.25 s is 125 missed states, far beyond jitter,
#: and the page, which ages each source itself on every animation frame, then says so
#: within 0.5 s of the last message; glove and task status come at 10 Hz; the controller
#: and the simulator publish /diagnostics at 1 Hz.
STALE_AFTER_S = {
    "controller_state": 0.25,
    "joint_states": 0.25,
    "glove": 1.0,
    "task_status": 1.0,
    "diagnostics": 5.0,
}
#: Rates are measured over windows of at least this long, s.
RATE_WINDOW_S = 1.0
#: Data time going backwards by more than this (a simulator reset, a bag replayed again)
#: restarts the plots instead of drawing a line back in time, s.
TIME_JUMP_BACK_S = 0.5

# Binary plot frame (little endian):
#   u8 kind (=1), u8 flags (bit 0: reset: drop what you have), u8 joints, u8 pad,
#   u32 samples, u32 sequence number of the last sample, f64 wall time at sending (s),
#   f64 t_base (data time of the first sample, s); then per sample float32 values:
#   t - t_base, reference position per joint (rad), position per joint (rad), effort per
#   joint (N m). 28 bytes + 4 * (1 + 3 * joints) per sample: 40 bytes a sample for 3 joints.
FRAME_HEADER = struct.Struct("<BBBxIIdd")
FRAME_KIND_PLOT = 1
FLAG_RESET = 1

#: Files the page may load: a fixed list, nothing else on the disk is ever served.
STATIC_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
}


class ConsoleError(ValueError):
    """Base of the console's errors."""


class ConsoleConfigError(ConsoleError):
    """A console parameter is out of range."""


class ProtocolError(ConsoleError):
    """A message from a page is malformed or asks for something unknown; nothing was done.

    command_id, op: the command's, once they were read (None and "?" before), so the refusal
    goes back to the control the operator used."""

    def __init__(self, message: str, command_id=None, op: str = "?"):
        super().__init__(message)
        self.command_id, self.op = command_id, op


# --- configuration --------------------------------------------------------------------------
@dataclass(frozen=True)
class ConsoleConfig:
    """Console parameters (ROS parameters of node operator_console, docs/console.md).

    port: TCP port of the page and the WebSockets. bind_address: interface to listen on
    (127.0.0.1: this machine only; the console has no authentication). plot_window_s: seconds
    of history in the plots. publish_rate_hz: frames per second sent to each page.
    plot_sample_rate_hz: decimated samples per second of data time kept for the plots.
    state_rate_hz: state snapshots per second when nothing changed. allowed_hosts: names
    (besides LOOPBACK_HOSTS) requests may give in Host, for a console bound to another
    interface and reached by that name.
    """

    port: int = 8080
    bind_address: str = "127.0.0.1"
    plot_window_s: float = 10.0
    publish_rate_hz: float = 30.0
    plot_sample_rate_hz: float = 50.0
    state_rate_hz: float = 5.0
    joints: tuple = DEFAULT_JOINTS
    tasks: tuple = DEFAULT_TASKS
    allowed_hosts: tuple = ()
    #: per joint, rad: anatomical angle = DH angle + offset (robot.yaml anatomical_offset_rad);
    #: empty = all zero (the DH angles are shown twice)
    anatomical_offset_rad: tuple = ()

    def __post_init__(self):
        def number(name, low, high):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConsoleConfigError(f"{name}: expected a finite number, got {value!r}")
            if not low <= value <= high:
                raise ConsoleConfigError(f"{name}: must lie in [{low}, {high}], got {value}")

        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ConsoleConfigError(f"port: expected an integer in [0, 65535] (0: any free port), got {self.port!r}")
        if not isinstance(self.bind_address, str) or not self.bind_address:
            raise ConsoleConfigError(f"bind_address: expected an address such as 127.0.0.1, got {self.bind_address!r}")
        number("plot_window_s", 1.0, 120.0)
        number("publish_rate_hz", 1.0, 120.0)
        number("plot_sample_rate_hz", 1.0, 1000.0)
        number("state_rate_hz", 0.5, 60.0)
        for name in ("joints", "tasks"):
            values = tuple(getattr(self, name))
            if not values or len(set(values)) != len(values) or not all(isinstance(v, str) and v for v in values):
                raise ConsoleConfigError(f"{name}: expected distinct non-empty names, got {values!r}")
            object.__setattr__(self, name, values)
        hosts = tuple(self.allowed_hosts)
        bad = [h for h in hosts if not isinstance(h, str) or host_name(h) != h.lower() or not h]
        if bad:
            raise ConsoleConfigError(f"allowed_hosts: expected host names without port, got {bad!r}")
        object.__setattr__(self, "allowed_hosts", hosts)
        if len(self.joints) > 255:
            raise ConsoleConfigError(f"joints: at most 255, got {len(self.joints)}")
        offsets = tuple(self.anatomical_offset_rad) or (0.0,) * len(self.joints)
        if len(offsets) != len(self.joints) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in offsets
        ):
            raise ConsoleConfigError(
                f"anatomical_offset_rad: expected {len(self.joints)} finite numbers (one per joint), got {offsets!r}"
            )
        object.__setattr__(self, "anatomical_offset_rad", tuple(float(v) for v in offsets))

    @property
    def request_hosts(self) -> tuple:
        """Names besides LOOPBACK_HOSTS that requests may give in Host: allowed_hosts, and
        bind_address when it is one specific IP address (an address cannot be rebound)."""
        try:
            address = ipaddress.ip_address(self.bind_address)
        except ValueError:
            return self.allowed_hosts
        if address.is_unspecified:
            return self.allowed_hosts
        literal = f"[{address}]" if address.version == 6 else str(address)
        return (*self.allowed_hosts, literal)

    @property
    def ring_capacity(self) -> int:
        """Decimated samples kept: the plot window plus 20 % slack."""
        return int(math.ceil(self.plot_window_s * self.plot_sample_rate_hz * 1.2)) + 16

    def page_config(self) -> dict:
        """What a page needs to build itself (sent in "hello")."""
        return {
            "joints": list(self.joints),
            "tasks": list(self.tasks),
            "controllers": list(CONTROLLERS),
            "gravity_modes": list(GRAVITY_MODES),
            "gains": list(GAIN_NAMES),
            "plot_window_s": self.plot_window_s,
            "publish_rate_hz": self.publish_rate_hz,
            "plot_sample_rate_hz": self.plot_sample_rate_hz,
            "stale_after_s": dict(STALE_AFTER_S),
            "anatomical_offset_rad": list(self.anatomical_offset_rad),
        }


# --- commands from a page -------------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    """One validated request of a page. id: the page's own tag, echoed in the result."""

    op: str
    id: object = None
    args: dict = field(default_factory=dict)


def _text_field(msg: dict, name: str, choices, allow_empty: bool = False) -> str:
    value = msg.get(name, "")
    if not isinstance(value, str):
        raise ProtocolError(f"{name}: expected a string, got {value!r}")
    if value == "" and allow_empty:
        return value
    if value not in choices:
        raise ProtocolError(f"{name}: {value!r} is not one of {', '.join(choices)}")
    return value


def _number_field(msg: dict, name: str) -> float:
    value = msg.get(name)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"{name}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ProtocolError(f"{name}: must be finite, got {value!r}")
    return value


def parse_command(raw, config: ConsoleConfig) -> Command:
    """A page's JSON command (text) as a Command; ProtocolError says what is wrong.

    Ops and fields: set_mode {controller, gravity} (either may be "" = keep; not both),
    set_gain {joint, gain, value}, start_task {task, time_scale (0 = as written)},
    cancel_task, glove {command: open | close}, estop, reset. Values are checked for type and membership here; whether a
    value is acceptable (gain bounds, asmc on this plant) is the controller's decision and
    comes back in the result.
    """
    if isinstance(raw, (bytes, bytearray)):
        raise ProtocolError("commands are JSON text messages, not binary")
    if len(raw) > 4096:
        raise ProtocolError(f"command too long ({len(raw)} characters, at most 4096)")
    try:
        msg = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"not JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise ProtocolError(f"expected a JSON object, got {type(msg).__name__}")
    cid = msg.get("id")
    if cid is not None and (isinstance(cid, bool) or not isinstance(cid, (int, str))):
        raise ProtocolError(f"id: expected an integer or a string, got {cid!r}")
    op = msg.get("op")
    if op not in OPS:
        raise ProtocolError(f"op: {op!r} is not one of {', '.join(OPS)}")
    try:
        return Command(op=op, id=cid, args=_command_args(msg, op, config))
    except ProtocolError as exc:
        raise ProtocolError(str(exc), cid, op) from None


def _command_args(msg: dict, op: str, config: ConsoleConfig) -> dict:
    """The checked arguments of one command (parse_command)."""
    args = {}
    if op == "set_mode":
        args["controller"] = _text_field(msg, "controller", CONTROLLERS, allow_empty=True)
        args["gravity"] = _text_field(msg, "gravity", GRAVITY_MODES, allow_empty=True)
        if not args["controller"] and not args["gravity"]:
            raise ProtocolError("set_mode: give a controller, a gravity mode or both")
    elif op == "set_gain":
        args["joint"] = _text_field(msg, "joint", config.joints)
        args["gain"] = _text_field(msg, "gain", GAIN_NAMES)
        args["value"] = _number_field(msg, "value")
    elif op == "start_task":
        args["task"] = _text_field(msg, "task", config.tasks)
        scale = _number_field(msg, "time_scale") if "time_scale" in msg else 1.0
        if not 0.0 <= scale <= MAX_TIME_SCALE:
            raise ProtocolError(f"time_scale: must lie in [0, {MAX_TIME_SCALE}] (0 = as written), got {scale}")
        args["time_scale"] = scale
    elif op == "glove":
        args["command"] = _text_field(msg, "command", GLOVE_COMMANDS)
    return args


def result_message(command_id, op: str, ok: bool, message: str) -> str:
    """The JSON answer to one command, sent on /ws/control."""
    return json.dumps({"type": "result", "id": command_id, "op": op, "ok": bool(ok), "message": message})


# --- web server helpers ---------------------------------------------------------------------
#: Host names every request may address: this machine's loopback names. A page served from
#: any other name could be a DNS rebinding attack (a foreign site whose name now resolves to
#: 127.0.0.1: its requests carry its own name in Host and Origin, which then match).
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")

#: Headers of every HTTP response: no other site may frame the page (clickjacking of E-STOP,
#: Reset or Start through a transparent iframe).
SECURITY_HEADERS = (("Content-Security-Policy", "frame-ancestors 'none'"), ("X-Frame-Options", "DENY"))


def host_name(authority: str | None) -> str | None:
    """The name part of a Host header or of an Origin's authority ("name:port", "[v6]:port",
    "name"), lower case; None when it is missing or malformed."""
    if not authority or any(c in authority for c in "/?#@ \t"):
        return None
    if authority.startswith("["):
        end = authority.find("]")
        rest = authority[end + 1 :]
        if end < 0 or (rest and not (rest.startswith(":") and rest[1:].isdigit())):
            return None
        return authority[: end + 1].lower()
    name, _, port = authority.partition(":")
    if not name or (port and not port.isdigit()) or ":" in port:
        return None
    return name.lower()


def request_refusal(host: str | None, origin: str | None, allowed_hosts=()) -> str:
    """Why a request must be refused ("" when it may proceed), from its Host and Origin headers.

    Host must name a loopback address (LOOPBACK_HOSTS) or one of allowed_hosts (names the
    operator configured for another interface): this refuses DNS rebinding, whose requests
    name the attacker's host. Origin, when present, must be this very page, scheme http(s)
    and the same host:port as Host: any other web page open in the operator's browser
    could otherwise open a WebSocket to the console or post an e-stop (cross-site requests).
    No Origin is not a browser acting for a page (curl, scripts) and is allowed.
    """
    name = host_name(host)
    allowed = {*LOOPBACK_HOSTS, *(h.lower() for h in allowed_hosts)}
    if name is None or name not in allowed:
        return f"host {host!r} is not one of {', '.join(sorted(allowed))}"
    if origin is None:
        return ""
    scheme, sep, authority = origin.partition("://")
    if not sep or scheme not in ("http", "https") or authority.lower() != host.lower():
        return f"cross-origin request from {origin!r}"
    return ""


def static_file(web_dir: Path, path: str) -> tuple[bytes, str] | None:
    """(content, content type) of one of STATIC_FILES, or None for anything else."""
    entry = STATIC_FILES.get(path.split("?", 1)[0])
    if entry is None:
        return None
    name, content_type = entry
    return (Path(web_dir) / name).read_bytes(), content_type


# --- decimation and the plot ring -----------------------------------------------------------
def cdr_header_stamp(raw: bytes) -> float | None:
    """The header.stamp (s) of a serialized message whose first field is std_msgs/Header
    (ControllerState, JointState), read from the CDR bytes without deserialising, or None
    when the encapsulation is not plain little-endian CDR (then deserialise to know).

    CDR: 2 bytes representation id (00 01 = CDR little endian), 2 bytes options, then the
    fields: stamp.sec int32, stamp.nanosec uint32. Reading 8 bytes lets the console pick
    the one state in five it plots without paying for the other four."""
    if len(raw) < 12 or raw[0] != 0 or raw[1] != 1:
        return None
    sec, nanosec = struct.unpack_from("<iI", raw, 4)
    if nanosec >= NS_PER_S:
        return None
    return fields_to_seconds(sec, nanosec)


class Decimator:
    """Picks one sample per period of data time (sample and hold: the first sample at or
    after each boundary of the grid k * period, unchanged).

    Why not averages or min/max: an average hides the switching term's chattering the
    operator wants to see; a min/max envelope needs separate times per channel. A picked
    sample is a true measurement; content above half the plot rate is aliased (the MCAP
    recording keeps every cycle for analysis). Decimating on data time, not arrival time,
    keeps the plot right for a lockstep simulator or a replay that runs faster than real time.
    """

    def __init__(self, period_s: float):
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ConsoleConfigError(f"decimation period must be positive, got {period_s}")
        self.period_s = float(period_s)
        self._next = -math.inf
        self._last = None

    def wants(self, t: float) -> bool:
        """Should the sample of data time t (s) be kept? Updates the grid when it says yes.
        A jump back in time (reset, replay restarted) restarts the grid."""
        if not math.isfinite(t):
            return False
        if self._last is not None and t < self._last - TIME_JUMP_BACK_S:
            self._next = -math.inf
        self._last = t
        # Stamps are integer nanoseconds made float: a sample on a boundary may land a hair
        # below it. 1 us is far below any control period and above double rounding at epoch
        # times (2e-7 s at 1.8e9 s).
        t = t + 1e-6
        if t < self._next:
            return False
        self._next = (math.floor(t / self.period_s) + 1) * self.period_s
        return True


class SampleRing:
    """The decimated plot samples of the last plot window, shared by every page.

    Each sample has a sequence number; a page's writer remembers the last one it sent and
    takes everything after it at its next frame, so a slow page gets bigger frames, never a
    backlog, and a new page gets the whole window at once (it sees what the others see).
    epoch changes when the history is dropped (time jumped back): pages then reset.
    """

    def __init__(self, capacity: int, n_joints: int):
        if capacity < 2:
            raise ConsoleConfigError(f"ring capacity must be at least 2, got {capacity}")
        self.n_joints = int(n_joints)
        self._samples = deque(maxlen=int(capacity))  # (seq, t, values tuple)
        self._seq = 0
        self.epoch = 0

    @property
    def last_seq(self) -> int:
        return self._seq

    def __len__(self) -> int:
        return len(self._samples)

    def append(self, t: float, reference, position, effort) -> None:
        """One sample at data time t (s): reference and position (rad), effort (N m) per joint."""
        n = self.n_joints
        if not (len(reference) == len(position) == len(effort) == n):
            raise ConsoleError(f"a plot sample needs {n} values per signal")
        if self._samples and t < self._samples[-1][1] - TIME_JUMP_BACK_S:
            self._samples.clear()
            self.epoch += 1
        self._seq += 1
        self._samples.append((self._seq, float(t), (*reference, *position, *effort)))

    def since(self, seq: int | None, epoch: int | None):
        """Samples after sequence number seq as (samples [(t, values)], reset flag).
        reset is True when the page must drop its history first: a new page (seq None), a
        new epoch, or a page so late that samples it never got have left the ring."""
        samples = self._samples
        oldest = samples[0][0] if samples else self._seq + 1
        reset = seq is None or epoch != self.epoch or seq + 1 < oldest
        if reset:
            return [(t, v) for _, t, v in samples], True
        if seq >= self._seq:
            return [], False
        count = self._seq - seq  # the newest `count` samples
        return [(t, v) for _, t, v in list(samples)[-count:]], False


def encode_plot_frame(samples, n_joints: int, last_seq: int, wall_time_s: float, reset: bool) -> bytes:
    """Binary frame of decimated samples [(t, values)] (layout at FRAME_HEADER)."""
    t_base = samples[0][0] if samples else 0.0
    per = 1 + 3 * n_joints
    payload = []
    for t, values in samples:
        if len(values) != per - 1:
            raise ConsoleError(f"a sample needs {per - 1} values, got {len(values)}")
        payload.append(t - t_base)
        payload.extend(values)
    header = FRAME_HEADER.pack(
        FRAME_KIND_PLOT, FLAG_RESET if reset else 0, n_joints, len(samples), last_seq & 0xFFFFFFFF, wall_time_s, t_base
    )
    return header + struct.pack(f"<{len(payload)}f", *payload)


def decode_plot_frame(frame: bytes) -> dict:
    """The inverse of encode_plot_frame (what app.js does), for tests and tools."""
    if len(frame) < FRAME_HEADER.size:
        raise ProtocolError(f"plot frame too short: {len(frame)} bytes")
    kind, flags, n_joints, n, last_seq, wall, t_base = FRAME_HEADER.unpack_from(frame)
    if kind != FRAME_KIND_PLOT:
        raise ProtocolError(f"unknown frame kind {kind}")
    per = 1 + 3 * n_joints
    expected = FRAME_HEADER.size + 4 * per * n
    if len(frame) != expected:
        raise ProtocolError(f"plot frame of {n} samples must be {expected} bytes, got {len(frame)}")
    values = struct.unpack_from(f"<{per * n}f", frame, FRAME_HEADER.size)
    rows = [values[i * per : (i + 1) * per] for i in range(n)]
    return {
        "reset": bool(flags & FLAG_RESET),
        "last_seq": last_seq,
        "wall_time_s": wall,
        "t": [t_base + r[0] for r in rows],
        "reference": [list(r[1 : 1 + n_joints]) for r in rows],
        "position": [list(r[1 + n_joints : 1 + 2 * n_joints]) for r in rows],
        "effort": [list(r[1 + 2 * n_joints :]) for r in rows],
    }


# --- freshness ------------------------------------------------------------------------------
class SourceMonitor:
    """Arrival bookkeeping of one input: age of the last message and its rate (wall clock)."""

    def __init__(self, stale_after_s: float):
        self.stale_after_s = float(stale_after_s)
        self.count = 0
        self.last_arrival = None
        self._window = None  # (start time, count at start)
        self.rate_hz = 0.0

    def note(self, now: float) -> None:
        self.count += 1
        self.last_arrival = now

    def status(self, now: float) -> dict:
        """{received, age_s (None: never), stale, rate_hz}; updates the rate window."""
        if self._window is None:
            self._window = (now, self.count)
        start, count0 = self._window
        if now - start >= RATE_WINDOW_S:
            self.rate_hz = (self.count - count0) / (now - start)
            self._window = (now, self.count)
        age = None if self.last_arrival is None else max(0.0, now - self.last_arrival)
        return {
            "received": self.count > 0,
            "age_s": age,
            "stale": age is None or age > self.stale_after_s,
            "rate_hz": round(self.rate_hz, 1),
        }


# --- the shared state -----------------------------------------------------------------------
def _finite_list(values, ndigits: int = 5) -> list:
    """Values for JSON: rounded, NaN and inf as None (JSON has no NaN)."""
    return [round(float(v), ndigits) if math.isfinite(float(v)) else None for v in values]


def json_safe(value):
    """value with every non-finite float replaced by None, recursively (JSON has no NaN, and
    a NaN shown as a number would be a lie)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def reorder(names, values, joints) -> list | None:
    """values (ordered as names) in the console's joint order; None when a joint is missing
    or the lengths disagree."""
    names = list(names)
    values = list(values)
    if len(values) != len(names):
        return None
    try:
        return [values[i] for i in joint_order(names, joints)]
    except JointOrderError:
        return None


class ConsoleState:
    """Everything the pages show, one copy for all of them (two pages see the same state).

    Not thread safe: the node holds one lock around every call. `version` grows whenever
    something discrete changes (mode, safety state, task, glove, gains, events) so the
    server sends a snapshot at once instead of at the next periodic one.
    """

    MAX_EVENTS = 40

    def __init__(self, config: ConsoleConfig):
        self.config = config
        self.version = 0
        self.monitors = {name: SourceMonitor(limit) for name, limit in STALE_AFTER_S.items()}
        self.ring = SampleRing(config.ring_capacity, len(config.joints))
        self.decimator = Decimator(1.0 / config.plot_sample_rate_hz)
        self.controller = None  # dict of the latest ControllerState
        self.joint_state = None
        self.glove = None
        self.task = None  # latest TaskStatus
        self.goal = None  # the console's own goal: {task, state, phase, progress, message}
        self.diagnostics = {}  # name -> {level, message, arrival}
        self.gains = {j: dict.fromkeys(GAIN_NAMES) for j in config.joints}
        self.gains_known = False
        self.services = {}  # name -> available
        self.events = deque(maxlen=self.MAX_EVENTS)
        self._event_seq = 0
        self.clients = 0

    def _changed(self):
        self.version += 1

    # --- inputs ---
    def note_arrival(self, source: str, now: float) -> None:
        self.monitors[source].note(now)

    def update_controller(self, now: float, msg: dict) -> None:
        """A ControllerState as a dict of its fields (joint_names, reference_position,
        position, error, effort, controller, gravity, safety_state, safety_reason, stamp_s)."""
        joints = self.config.joints
        names = msg.get("joint_names") or list(joints)
        out = {key: msg.get(key, "") for key in ("controller", "gravity", "safety_state", "safety_reason")}
        for key in ("reference_position", "position", "error", "effort"):
            values = reorder(names, msg.get(key, ()), joints)
            out[key] = _finite_list(values) if values is not None else None
        out["stamp_s"] = msg.get("stamp_s")
        old = self.controller
        if old is None or any(old[k] != out[k] for k in ("controller", "gravity", "safety_state", "safety_reason")):
            self._changed()
        self.controller = out

    def wants_plot_sample(self, t: float | None) -> bool:
        """Is the ControllerState of data time t (s) one the plots keep (Decimator)?"""
        return t is not None and self.decimator.wants(t)

    def add_plot_sample(self, msg: dict) -> bool:
        """Append a ControllerState (dict as above) the decimator chose; False when its
        arrays do not name every joint."""
        t = msg.get("stamp_s")
        if t is None or not math.isfinite(t):
            return False
        joints = self.config.joints
        names = msg.get("joint_names") or list(joints)
        signals = [reorder(names, msg.get(key, ()), joints) for key in ("reference_position", "position", "effort")]
        if any(s is None for s in signals):
            return False
        self.ring.append(t, *signals)
        return True

    def update_joint_state(self, msg: dict) -> None:
        joints = self.config.joints
        names = msg.get("name", ())
        out = {}
        for key in ("position", "velocity", "effort"):
            values = reorder(names, msg.get(key, ()), joints)
            out[key] = _finite_list(values) if values is not None else None
        self.joint_state = out

    def update_glove(self, state: int, grip_strength: float, holding_object: bool, payload_mass: float) -> None:
        name = GLOVE_STATES[state] if 0 <= state < len(GLOVE_STATES) else f"unknown ({state})"
        out = {
            "state": name,
            "grip_strength": round(float(grip_strength), 3),
            "holding_object": bool(holding_object),
            "payload_mass": round(float(payload_mass), 3),
        }
        if out != self.glove:
            self._changed()
        self.glove = out

    def update_task_status(self, status: dict) -> None:
        """TaskStatus fields: task, phase, phase_index, progress, elapsed, duration, state, refusal."""
        old = self.task
        self.task = dict(status)
        if old is None or any(old.get(k) != status.get(k) for k in ("task", "phase", "state", "refusal")):
            self._changed()

    def update_diagnostics(self, now: float, statuses) -> None:
        """DiagnosticStatus entries as (name, level, message)."""
        for name, level, message in statuses:
            old = self.diagnostics.get(name)
            if old is None or old["level"] != level or old["message"] != message:
                self._changed()
            self.diagnostics[name] = {"level": int(level), "message": message, "arrival": now}

    def set_gain(self, joint: str, gain: str, value: float) -> None:
        if joint in self.gains and gain in GAIN_NAMES and self.gains[joint][gain] != value:
            self.gains[joint][gain] = value
            self._changed()

    def set_gains_known(self) -> None:
        if not self.gains_known:
            self.gains_known = True
            self._changed()

    def set_services(self, available: dict) -> None:
        if available != self.services:
            self.services = dict(available)
            self._changed()

    def set_goal(self, **fields) -> None:
        self.goal = {**(self.goal or {}), **fields}
        self._changed()

    def add_event(self, now: float, kind: str, text: str, ok: bool = True) -> None:
        """An entry of the shared event log (results of commands, task results, warnings)."""
        self._event_seq += 1
        self.events.append({"seq": self._event_seq, "time": now, "kind": kind, "ok": bool(ok), "text": text})
        self._changed()

    def set_clients(self, n: int) -> None:
        if n != self.clients:
            self.clients = n
            self._changed()

    # --- output ---
    def snapshot(self, now: float, wall_time: float) -> dict:
        """The "state" message every page gets (JSON-ready). now: the monotonic clock the
        arrivals were noted on, s; wall_time: time.time() at sending, s."""
        sources = {name: m.status(now) for name, m in self.monitors.items()}
        diagnostics = []
        for name in sorted(self.diagnostics):
            d = self.diagnostics[name]
            age = now - d["arrival"]
            diagnostics.append(
                {
                    "name": name,
                    "level": d["level"],
                    "message": d["message"],
                    "age_s": round(age, 2),
                    "stale": age > STALE_AFTER_S["diagnostics"],
                }
            )
        return json_safe(
            {
                "type": "state",
                "version": self.version,
                "server_time": wall_time,
                "sources": sources,
                "controller": self.controller,
                "joint_state": self.joint_state,
                "glove": self.glove,
                "task": self.task,
                "goal": self.goal,
                "diagnostics": diagnostics,
                "gains": self.gains,
                "gains_known": self.gains_known,
                "services": self.services,
                "events": list(self.events),
                "clients": self.clients,
                "plot_samples": len(self.ring),
            }
        )
