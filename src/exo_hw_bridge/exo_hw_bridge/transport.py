"""pyserial transport of the Arduino Due link, with reconnection and the host watchdog (ROS-free).

SerialTransport owns one serial port (``serial.Serial`` on a path: /dev/ttyACM0, a
/dev/serial/by-id link, or the slave side of a pseudo-terminal served by an emulated
device). It is polled, never blocks, and never raises on line trouble:

- ``open()`` tries once; if the port is missing the transport is LOST and ``poll()``
  retries every ``reconnect_interval_s``; every successful open drops stale input and
  sends VERSION_REQUEST, so each connection starts with the device's FIRMWARE_VERSION;
- ``poll()`` reads whatever bytes are waiting, returns the decoded device frames, and turns
  a disappearing port (SerialException / OSError on read, write or in_waiting) into
  state LOST, closing the handle and re-opening it when the path comes back;
- ``send(msg)`` numbers host frames (u16 ``seq``) and writes without blocking; a frame
  that cannot be written whole is counted (the next frame's leading 0x00 resynchronises
  the device's decoder, so a partial write costs only that frame);
- the host watchdog: ``is_stale()`` is true when no JOINT_STATE arrived for
  ``stale_timeout_s`` (doc/protocol.md section 8); the bridge then reports the device
  stale and stops publishing its state. Device frame numbers are checked by a
  SequenceTracker (lost / out-of-order counts; reset on FIRMWARE_VERSION, i.e. a reboot).

State and counters are plain attributes so that the bridge node can publish them as
diagnostics.
"""

from __future__ import annotations

import enum
import select
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import serial

from exo_hw_bridge import protocol as p


class TransportError(ValueError):
    """Bad transport argument (port, rates, timeouts); nothing was opened."""


class LinkState(enum.Enum):
    """CLOSED: not wanted open; OPEN: port open; LOST: wanted open, port gone, retrying."""

    CLOSED = "closed"
    OPEN = "open"
    LOST = "lost"


@dataclass
class TransportCounters:
    """Cumulative counters of a SerialTransport (never reset by reconnection)."""

    opens: int = 0  # successful opens, the first included
    open_failures: int = 0  # failed open attempts
    disconnects: int = 0  # OPEN -> LOST transitions
    bytes_rx: int = 0
    bytes_tx: int = 0
    frames_rx: int = 0  # valid device frames decoded
    frames_tx: int = 0  # frames written whole
    write_incomplete: int = 0  # frames written partly or not at all while OPEN
    send_while_down: int = 0  # send() while CLOSED or LOST
    stale_events: int = 0  # fresh -> stale transitions seen by is_stale()

    def as_dict(self) -> dict:
        """The counters as a plain dict (diagnostics)."""
        return asdict(self)


class SerialTransport:
    """Non-blocking, self-reconnecting serial link to the device (see the module docstring).

    port: path of the serial device. baudrate: line rate (nominal for USB CDC).
    reconnect_interval_s: seconds between open attempts while LOST. stale_timeout_s: host
    watchdog. accept: which frame types the decoder accepts ("device_to_host" for the
    host). clock: monotonic time source in seconds (time.monotonic).
    """

    def __init__(
        self,
        port: str,
        baudrate: int = 921600,
        reconnect_interval_s: float = 0.5,
        stale_timeout_s: float = 0.02,
        accept: str = "device_to_host",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not isinstance(port, str) or not port:
            raise TransportError(f"port must be a non-empty path, got {port!r}")
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise TransportError(f"baudrate must be a positive integer, got {baudrate!r}")
        for name, value in (("reconnect_interval_s", reconnect_interval_s), ("stale_timeout_s", stale_timeout_s)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < 3600:
                raise TransportError(f"{name} must be a positive number of seconds, got {value!r}")
        self.port = port
        self.baudrate = baudrate
        self.reconnect_interval_s = float(reconnect_interval_s)
        self.stale_timeout_s = float(stale_timeout_s)
        self._clock = clock
        try:
            self.decoder = p.FrameDecoder(accept)
        except p.ProtocolError as exc:
            raise TransportError(str(exc)) from None
        self.sequence = p.SequenceTracker()
        self.counters = TransportCounters()
        self.state = LinkState.CLOSED
        self.last_error: str | None = None
        self.last_rx_time: float | None = None  # clock time of the last valid frame
        self.last_state_time: float | None = None  # clock time of the last JOINT_STATE
        self.firmware: p.FirmwareVersion | None = None
        self._serial: serial.Serial | None = None
        self._next_attempt = 0.0
        self._tx_seq = 0
        self._was_stale = True

    # -- state ----------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        """True while the port is open."""
        return self.state is LinkState.OPEN

    @property
    def next_seq(self) -> int:
        """The sequence number the next send() will use."""
        return self._tx_seq

    def is_stale(self, now: float | None = None) -> bool:
        """Host watchdog: no JOINT_STATE for more than stale_timeout_s (or none yet, or link down)."""
        now = self._clock() if now is None else now
        stale = (
            self.state is not LinkState.OPEN
            or self.last_state_time is None
            or now - self.last_state_time > self.stale_timeout_s
        )
        if stale and not self._was_stale:
            self.counters.stale_events += 1
        self._was_stale = stale
        return stale

    # -- open / close ---------------------------------------------------------------
    def open(self) -> bool:
        """Try to open the port now. True if open; else LOST, and poll() keeps retrying."""
        if self.state is LinkState.OPEN:
            return True
        return self._try_open(self._clock())

    def close(self) -> None:
        """Close the port and stop reconnecting (state CLOSED)."""
        self._drop_handle()
        self.state = LinkState.CLOSED

    def _try_open(self, now: float) -> bool:
        self._next_attempt = now + self.reconnect_interval_s
        try:
            handle = serial.Serial(self.port, self.baudrate, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            self.counters.open_failures += 1
            self.last_error = f"open {self.port}: {exc}"
            self.state = LinkState.LOST
            return False
        try:
            handle.reset_input_buffer()  # bytes from before this open belong to nobody
        except (serial.SerialException, OSError):
            pass
        self._serial = handle
        self.decoder.reset()
        self.sequence.reset()
        self.state = LinkState.OPEN
        self.counters.opens += 1
        # The boot FIRMWARE_VERSION may have been sent before this open (and was dropped
        # above): ask again, so that every connection learns the device's version.
        self.send(p.VersionRequest())
        return True

    def _drop_handle(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except (serial.SerialException, OSError):
                pass
        self._serial = None

    def _lost(self, where: str, exc: BaseException) -> None:
        self.last_error = f"{where} {self.port}: {exc}"
        self._drop_handle()
        self.state = LinkState.LOST
        self.counters.disconnects += 1
        self._next_attempt = self._clock() + self.reconnect_interval_s

    # -- transfer -------------------------------------------------------------------
    def write(self, data: bytes) -> bool:
        """Write encoded frames without blocking. True if all bytes went out."""
        if self.state is not LinkState.OPEN:
            self.counters.send_while_down += 1
            return False
        try:
            n = self._serial.write(data)
        except (serial.SerialException, OSError) as exc:
            self._lost("write", exc)
            return False
        n = len(data) if n is None else n
        self.counters.bytes_tx += n
        if n != len(data):
            self.counters.write_incomplete += 1
            return False
        return True

    def send(self, msg: p._Message) -> int | None:
        """Encode msg with the next host sequence number and write it.

        Returns the sequence number used (to match the device's ACK), or None if the
        frame did not go out whole. Raises protocol.MessageError for a non-message.
        """
        seq = self._tx_seq
        wire = p.encode(msg, seq)
        self._tx_seq = (seq + 1) & 0xFFFF
        if self.write(wire):
            self.counters.frames_tx += 1
            return seq
        return None

    def wait_readable(self, timeout_s: float) -> bool:
        """Block up to timeout_s until the port has input (for a reader thread); False if closed.

        While the port is not open this just sleeps timeout_s (so a reader loop does not spin)
        and returns False; a port error marks the link LOST.
        """
        handle = self._serial  # another thread may close the port meanwhile (send() failing)
        if self.state is not LinkState.OPEN or handle is None:
            time.sleep(max(0.0, timeout_s))
            return False
        try:
            ready, _, _ = select.select([handle.fileno()], [], [], max(0.0, timeout_s))
        except (OSError, ValueError, serial.SerialException) as exc:
            if handle is self._serial and self.state is LinkState.OPEN:  # not already handled elsewhere
                self._lost("select", exc)
            return False
        return bool(ready)

    def poll(self) -> list:
        """Read all waiting bytes and return the decoded frames (DecodedFrame), oldest first.

        While LOST, retries opening every reconnect_interval_s. Never blocks, never raises
        on line or port trouble.
        """
        now = self._clock()
        if self.state is LinkState.LOST and now >= self._next_attempt:
            self._try_open(now)
        if self.state is not LinkState.OPEN:
            return []
        try:
            waiting = self._serial.in_waiting
            data = self._serial.read(max(waiting, 1))
        except (serial.SerialException, OSError) as exc:
            self._lost("read", exc)
            return []
        if not data:
            return []
        self.counters.bytes_rx += len(data)
        frames = self.decoder.feed(data)
        if frames:
            self.last_rx_time = now
            self.counters.frames_rx += len(frames)
        for fr in frames:
            if fr.msg_type == p.MsgType.FIRMWARE_VERSION:
                self.firmware = fr.message
                self.sequence.reset()  # the device (re)started its numbering
            elif fr.msg_type == p.MsgType.JOINT_STATE:
                self.last_state_time = now
            self.sequence.update(fr.seq)
        return frames

    def diagnostics(self, now: float | None = None) -> dict:
        """State, counters, decoder errors and sequence statistics as a flat dict."""
        out = {"state": self.state.value, "port": self.port, "stale": self.is_stale(now), "last_error": self.last_error}
        out.update(self.counters.as_dict())
        out.update({f"rx_err_{k}": v for k, v in self.decoder.errors.items()})
        out.update({"rx_lost": self.sequence.lost, "rx_out_of_order": self.sequence.out_of_order})
        return out
