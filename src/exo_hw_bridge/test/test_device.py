"""The emulated device: the firmware core (exo_core.c through ctypes) against the recorded
scenarios, and EmulatedDevice + SerialTransport over a real pseudo-terminal pair (pty.openpty,
pyserial on os.ttyname(slave))."""

from __future__ import annotations

import importlib.util
import math
import os
import pty
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from exo_hw_bridge import calibration as c
from exo_hw_bridge import device as d
from exo_hw_bridge import protocol as p
from exo_hw_bridge import transport as t

VECTORS_DIR = Path(__file__).resolve().parent.parent / "test_vectors"
INERTIA = 0.05  # kg m^2, toy plant


class ToyPlant:
    """Three decoupled rotors, I dq/dt = tau, semi-implicit Euler; records every torque it gets."""

    def __init__(self, q0):
        self.q = np.array(q0, dtype=float)
        self.dq = np.zeros(3)
        self.torques = []

    def __call__(self, torque_nm, dt):
        self.torques.append(np.array(torque_nm))
        self.dq = self.dq + torque_nm / INERTIA * dt
        self.q = self.q + self.dq * dt
        return self.q.copy(), self.dq.copy()


def _wait(cond, timeout=2.0):
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.0005)
    return True


class Link:
    """Host transport and emulated device on the two ends of one pseudo-terminal, in lock-step."""

    def __init__(self, path=None, params=None, host=None):
        self.cal = c.load_calibration()
        self.plant = ToyPlant(self.cal.offset_rad)
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = path or os.ttyname(self.slave)
        self.device = d.EmulatedDevice(self.plant, self.cal, params=params)
        self.extra_to_host = 0  # bytes written to the host behind the device's back
        self.frames = []
        self.attach(host or t.SerialTransport(self.path, stale_timeout_s=0.02))

    def attach(self, host):
        """Use this transport from now on; byte accounting starts at its current counters."""
        self.host = host
        self._tx_base = host.counters.bytes_tx
        self._rx_base = host.counters.bytes_rx

    def open(self):
        assert self.host.open()
        self.sync()

    def sync(self):
        """Move everything in flight: host -> device, device -> host."""
        sent = self.host.counters.bytes_tx - self._tx_base
        assert _wait(lambda: (self.device.pump_fd(self.master), self.device.bytes_in)[1] >= sent)
        self.device.pump_fd(self.master)
        target = self.device.bytes_out + self.extra_to_host
        assert _wait(
            lambda: (self.frames.extend(self.host.poll()), self.host.counters.bytes_rx - self._rx_base)[1] >= target
        )

    def step(self, n=1):
        for _ in range(n):
            self.sync()
            self.device.step()
            self.sync()

    def take(self, msg_type=None):
        out = [f for f in self.frames if msg_type is None or f.msg_type == msg_type]
        self.frames = [f for f in self.frames if not (msg_type is None or f.msg_type == msg_type)]
        return out

    def close(self):
        self.host.close()
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def link():
    lk = Link()
    lk.open()
    yield lk
    lk.close()


def _acks(frames, seq):
    return [f.message for f in frames if f.msg_type == p.MsgType.ACK and f.message.acked_seq == seq]


# ----------------------------------------------------------------------------- parity with the C core
def _load_generator():
    spec = importlib.util.spec_from_file_location("generate_scenarios", VECTORS_DIR / "generate_scenarios.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    return gen


def test_scenarios_file_is_current():
    """scenarios.txt (replayed by `make -C firmware test` against exo_core.c) is the firmware core's output."""
    lines = (VECTORS_DIR / "scenarios.txt").read_text(encoding="ascii").splitlines()
    assert lines == _load_generator().build_lines()
    assert sum(line.startswith("scenario ") for line in lines) >= 10
    assert sum(line.startswith("expect ") for line in lines) > 700


def test_scenarios_replay_on_a_fresh_core():
    """Replaying the recorded inputs reproduces every recorded output (the format the C test parses)."""
    core = None
    checked = 0
    for line in (VECTORS_DIR / "scenarios.txt").read_text(encoding="ascii").splitlines():
        if not line or line.startswith("#"):
            continue
        kind, *tokens = line.split()
        f = dict(tok.split("=", 1) for tok in tokens)
        if kind == "scenario":
            watchdog_ms, l0, l1, l2, glove_ms, decimation, glove_off = (int(v) for v in f["params"].split(","))
            params = d.DeviceParams(watchdog_ms, (l0, l1, l2), glove_ms, decimation, bool(glove_off))
            core = d.FirmwareCore(params, int(f["build_id"]), int(f["period_us"]), int(f["t"]))
        elif kind == "rx":
            core.rx(bytes.fromhex(f["wire"]), int(f["t"]))
        elif kind == "tick":
            core.tick(int(f["t"]), [int(v) for v in f["counts"].split(",")], int(f["hw"]))
        elif kind == "expect":
            want = b"" if f["tx"] == "-" else bytes.fromhex(f["tx"])
            assert core.tx_read() == want
            assert core.applied == [int(v) for v in f["applied"].split(",")]
            assert (int(core.motors_enabled), int(core.glove_on), int(core.mode), int(core.faults)) == tuple(
                int(f[k]) for k in ("motors", "glove", "mode", "faults")
            )
            checked += 1
    assert checked > 700


def test_the_emulated_device_runs_the_firmware_core():
    """The device logic is exo_core.c itself (the library built from firmware/core), and the
    host codec's enumerations are the C header's."""
    from exo_hw_bridge import firmware_core as fc

    device = d.EmulatedDevice(lambda tau, dt: (np.zeros(3), np.zeros(3)), c.load_calibration())
    assert isinstance(device.core, fc.FirmwareCore)
    assert not hasattr(d, "DeviceCore")
    for mode in p.Mode:
        assert fc.firmware_constant(f"MODE_{mode.name}") == mode.value
    for flag in p.Fault:
        assert fc.firmware_constant(f"FAULT_{flag.name}") == flag.value
    assert fc.FW_VERSION == (1, 0, 0)
    with pytest.raises(KeyError, match="unknown name"):
        fc.firmware_constant("NO_SUCH_CONSTANT")


def test_param_ranges_of_the_host_are_the_firmware_s():
    """protocol.PARAM_RANGES (which the bridge and DeviceParams check) is what exo_core.c
    accepts: each bound is acked OK, one past it BAD_VALUE, and a per-joint parameter takes
    the joint indices 0-2 only (the others index 0 only)."""
    from exo_hw_bridge import firmware_core as fc

    core = fc.FirmwareCore()
    core.tx_read()
    decoder = p.FrameDecoder("device_to_host")
    seq = 0

    def result(param, index, value):
        nonlocal seq
        seq += 1
        core.rx(p.encode(p.ParamSet(int(param), index, value), seq), 0)
        (ack,) = [f.message for f in decoder.feed(core.tx_read()) if f.msg_type == p.MsgType.ACK]
        assert ack.acked_seq == seq
        return p.AckResult(ack.result)

    for param, r in p.PARAM_RANGES.items():
        indices = range(3) if r.per_joint else [0]
        for index in indices:
            assert result(param, index, r.low) == p.AckResult.OK, (param, index)
            assert result(param, index, r.high) == p.AckResult.OK, (param, index)
            assert result(param, index, r.low - 1) == p.AckResult.BAD_VALUE, (param, index)
            assert result(param, index, r.high + 1) == p.AckResult.BAD_VALUE, (param, index)
        assert result(param, 3 if r.per_joint else 1, r.low) == p.AckResult.BAD_VALUE, param
    assert result(max(p.PARAM_RANGES) + 1, 0, 0) == p.AckResult.UNKNOWN_PARAM


def test_core_refuses_bad_inputs_without_state_change():
    core = d.FirmwareCore()
    before = core.tx_read()
    assert p.FrameDecoder().feed(before)[0].msg_type == p.MsgType.FIRMWARE_VERSION
    with pytest.raises(d.DeviceError, match="int32"):
        core.tick(2000, [2**31, 0, 0])
    with pytest.raises(d.DeviceError, match="3 integers"):
        core.tick(2000, [1.5, 0, 0])
    with pytest.raises(d.DeviceError, match="3 integers"):
        core.tick(2000, [0, 0])
    with pytest.raises(d.DeviceError, match="u32"):
        core.tick(-1, [0, 0, 0])
    with pytest.raises(p.DecoderInputError):
        core.rx("not bytes", 0)
    assert core.tick_count == 0 and core.tx_pending == 0
    with pytest.raises(d.DeviceError, match="watchdog_timeout_ms"):
        d.DeviceParams(watchdog_timeout_ms=4)
    with pytest.raises(d.DeviceError, match="torque_limit_counts"):
        d.DeviceParams(torque_limit_counts=(1, 2, 40000))


# ----------------------------------------------------------------------------- over a real pty
def test_torque_command_arrives_and_joint_state_comes_back(link):
    fw = [f.message for f in link.take(p.MsgType.FIRMWARE_VERSION)]
    assert fw and fw[0].protocol_version == 1 and fw[0].control_period_us == 2000
    seq = link.host.send(p.Enable())
    link.sync()
    assert _acks(link.frames, seq)[0].result == p.AckResult.OK
    tau = np.array([1.0, -2.0, 0.5])  # N m
    counts = link.cal.torque_to_counts(tau)
    assert counts.tolist() == [100, -200, 50]
    n = 100
    for _ in range(n):
        cmd_seq = link.host.send(p.TorqueCommand(counts))
        link.step()
    # the plant received exactly the commanded torque in N m, every period
    assert np.allclose(np.array(link.plant.torques), tau, atol=1e-12)
    states = [f.message for f in link.take(p.MsgType.JOINT_STATE)]
    assert len(states) == n and states[-1].last_command_seq == cmd_seq
    assert states[-1].applied_counts == (100, -200, 50) and states[-1].mode == p.Mode.ENABLED
    assert [s.device_time_us for s in states] == [2000 * (k + 1) for k in range(n)]
    # encoder angles against the closed form of the discrete double integrator
    dt = 0.002
    q_expected = link.cal.offset_rad + tau / INERTIA * dt**2 * n * (n + 1) / 2
    q_measured = link.cal.counts_to_rad(states[-1].encoder_counts)
    assert np.max(np.abs(q_measured - q_expected)) <= link.cal.rad_per_count.max()
    # device velocity (finite difference of counts) against the plant's dq = a * n * dt
    v = link.cal.counts_per_s_to_rad_s(states[-1].velocity_counts_per_s)
    assert v == pytest.approx(tau / INERTIA * n * dt, rel=0.02)
    assert link.host.sequence.lost == 0 and link.host.decoder.error_total == 0


def test_garbage_on_the_line_is_counted_and_ignored_both_ways(link):
    rng = np.random.default_rng(11)
    link.host.send(p.Enable())
    link.step()
    for k in range(50):
        noise = rng.integers(0, 256, size=int(rng.integers(1, 80)), dtype=np.uint8).tobytes()
        assert link.host.write(noise)  # host -> device garbage
        os.write(link.master, noise[::-1])  # device -> host garbage
        link.extra_to_host += len(noise)
        link.host.send(p.TorqueCommand((k, -k, 2 * k)))
        link.step()
    states = [f.message for f in link.take(p.MsgType.JOINT_STATE)]
    assert [s.applied_counts for s in states[-50:]] == [(k, -k, 2 * k) for k in range(50)]
    assert link.device.core.decoder.error_total >= 40  # almost every burst is an error
    assert link.device.core.decoder.frames_ok == 52  # VERSION_REQUEST at open, ENABLE, 50 commands
    assert link.host.decoder.error_total >= 40
    assert link.host.sequence.lost == 0
    # the device reports its own error counters in LINK_STATS every 500 periods
    for _ in range(500 - link.device.steps):
        link.host.send(p.Heartbeat())
        link.step()
    (stats,) = [f.message for f in link.take(p.MsgType.LINK_STATS)]
    dec = link.device.core.decoder
    assert (
        stats.err_crc + stats.err_framing + stats.err_length + stats.err_version + stats.err_unknown_type
        == dec.error_total
    )
    assert stats.frames_ok == dec.frames_ok


def test_device_watchdog_trips_when_commands_stop(link):
    link.host.send(p.Enable())
    for _ in range(10):
        link.host.send(p.TorqueCommand((300, 300, 300)))
        link.step()
    link.take()
    # last command received at device time 18 ms; the 50 ms timeout is exceeded at the
    # tick of 70 ms, the 25th period without a command
    link.step(24)
    assert link.take(p.MsgType.FAULT) == [] and link.device.core.mode == p.Mode.ENABLED
    link.step(1)
    faults = [f.message for f in link.take(p.MsgType.FAULT)]
    assert len(faults) == 1 and faults[0].raised == p.Fault.WATCHDOG and faults[0].mode == p.Mode.DISABLED
    link.step(3)
    assert np.allclose(link.plant.torques[-28:-3], 3.0)  # 25 silent periods still under torque
    assert np.allclose(link.plant.torques[-3:], 0.0)  # then the safe state: zero torque
    state = link.take(p.MsgType.JOINT_STATE)[-1].message
    assert state.mode == p.Mode.DISABLED and state.applied_counts == (0, 0, 0) and state.faults & p.Fault.WATCHDOG
    assert not link.device.core.motors_enabled


def test_estop_round_trip(link):
    link.host.send(p.Enable())
    link.host.send(p.GloveCommand(1))
    link.host.send(p.TorqueCommand((2000, -2000, 1000)))
    link.step()
    assert link.device.core.glove_on
    seq = link.host.send(p.EStop())
    link.sync()
    assert _acks(link.frames, seq)[0].result == p.AckResult.OK
    for _ in range(20):  # commands keep coming: no effect
        link.host.send(p.TorqueCommand((2000, -2000, 1000)))
        link.step()
    assert np.allclose(link.plant.torques[-20:], 0.0)
    states = [f.message for f in link.take(p.MsgType.JOINT_STATE)]
    assert all(s.mode == p.Mode.ESTOP and s.applied_counts == (0, 0, 0) for s in states[-20:])
    assert not link.device.core.glove_on  # the grasp is released
    seq = link.host.send(p.Enable())
    link.sync()
    assert _acks(link.frames, seq)[0].result == p.AckResult.REFUSED_ESTOP
    seq = link.host.send(p.EStopReset())
    link.sync()
    assert _acks(link.frames, seq)[0].result == p.AckResult.OK
    link.host.send(p.TorqueCommand((2000, -2000, 1000)))
    link.step()
    assert np.allclose(link.plant.torques[-1], 0.0)  # reset -> DISABLED, not straight back to torque
    link.host.send(p.Enable())
    link.host.send(p.TorqueCommand((2000, -2000, 1000)))
    link.step()
    assert link.plant.torques[-1] == pytest.approx([20.0, -20.0, 10.0])


def test_limits_clamp_and_hardware_fault(link):
    link.host.send(p.Enable())
    link.host.send(p.TorqueCommand((9000, -9000, 9000)))
    link.step()
    assert link.plant.torques[-1] == pytest.approx([40.0, -40.0, 20.0])  # robot.yaml torque limits
    state = link.take(p.MsgType.JOINT_STATE)[-1].message
    assert state.faults & p.Fault.LIMIT
    link.device.inject_hw_status(d.HW_DRIVER_FAULT)
    link.host.send(p.TorqueCommand((100, 100, 100)))
    link.step()  # the command is applied for this period, the tick then sees the fault
    assert link.plant.torques[-1] == pytest.approx([1.0, 1.0, 1.0])
    link.host.send(p.TorqueCommand((100, 100, 100)))
    link.step()
    assert np.allclose(link.plant.torques[-1], 0.0)
    assert link.take(p.MsgType.FAULT)[-1].message.raised & p.Fault.HW
    seq = link.host.send(p.Enable())
    link.sync()
    assert _acks(link.frames, seq)[0].result == p.AckResult.REFUSED_FAULT


def test_plant_output_is_checked():
    cal = c.load_calibration()
    dev = d.EmulatedDevice(lambda tau, dt: (np.full(3, np.nan), np.zeros(3)), cal)
    with pytest.raises(d.DeviceError, match="finite"):
        dev.step()
    assert dev.steps == 0 and dev.now_us == 0
    dev = d.EmulatedDevice(lambda tau, dt: None, cal)
    with pytest.raises(d.DeviceError, match=r"\(q, dq\)"):
        dev.step()
    with pytest.raises(d.DeviceError, match="callable"):
        d.EmulatedDevice(None, cal)


# ----------------------------------------------------------------------------- transport
def test_transport_reconnects_when_the_port_comes_back(tmp_path):
    """The port path is a symlink (like /dev/serial/by-id/...): device gone, then back on a new pty."""
    link_path = tmp_path / "exo_due"
    clock = [100.0]
    host = t.SerialTransport(str(link_path), reconnect_interval_s=0.5, clock=lambda: clock[0])
    first = Link(path=str(link_path), host=host)
    os.symlink(os.ttyname(first.slave), link_path)
    first.open()
    assert host.state is t.LinkState.OPEN and first.take(p.MsgType.FIRMWARE_VERSION)
    host.send(p.Heartbeat())
    first.step(3)
    assert len(first.take(p.MsgType.JOINT_STATE)) == 3
    # unplug: the device side closes, the path goes away
    os.close(first.master)
    os.close(first.slave)
    link_path.unlink()
    assert _wait(lambda: (host.poll(), host.state)[1] is t.LinkState.LOST)
    assert host.counters.disconnects == 1 and "read" in host.last_error
    assert host.send(p.Heartbeat()) is None and host.counters.send_while_down == 1
    assert host.is_stale()
    clock[0] += 0.6
    host.poll()  # retry while the port is missing
    assert host.counters.open_failures == 1 and host.state is t.LinkState.LOST
    host.poll()  # no new attempt before reconnect_interval_s
    assert host.counters.open_failures == 1
    # plug back in: a rebooted device on a new pty behind the same path
    second = Link(path=str(link_path), host=host)
    os.symlink(os.ttyname(second.slave), link_path)
    clock[0] += 0.6
    assert host.poll() == [] and host.state is t.LinkState.OPEN
    second.attach(host)
    second.sync()
    # the rebooted device numbers from 0 again: the tracker resynchronised, nothing "lost"
    assert [f.seq for f in second.take(p.MsgType.FIRMWARE_VERSION)][0] == 0
    host.send(p.Heartbeat())
    second.step(2)
    assert len(second.take(p.MsgType.JOINT_STATE)) == 2
    assert host.counters.opens == 2 and host.counters.disconnects == 1 and host.sequence.lost == 0
    assert not host.is_stale()
    second.close()


def test_host_watchdog_marks_the_device_stale(link):
    clock = [0.0]
    link.host._clock = lambda: clock[0]
    assert link.host.is_stale()  # no JOINT_STATE yet
    link.host.send(p.Heartbeat())
    link.step()
    assert not link.host.is_stale()
    clock[0] += 0.019
    assert not link.host.is_stale()
    clock[0] += 0.002
    assert link.host.is_stale() and link.host.counters.stale_events == 1
    link.step()
    assert not link.host.is_stale()
    diag = link.host.diagnostics()
    assert diag["state"] == "open" and diag["stale"] is False and diag["frames_rx"] > 0


def test_transport_argument_errors():
    with pytest.raises(t.TransportError, match="port"):
        t.SerialTransport("")
    with pytest.raises(t.TransportError, match="stale_timeout_s"):
        t.SerialTransport("/dev/null", stale_timeout_s=0)
    with pytest.raises(t.TransportError, match="accept"):
        t.SerialTransport("/dev/ttyX", accept="sideways")
    tr = t.SerialTransport("/nonexistent/port")
    assert tr.open() is False and tr.state is t.LinkState.LOST and tr.counters.open_failures == 1


def test_real_time_serve_watchdog_and_stale():
    """EmulatedDevice.serve on the wall clock: streaming keeps it enabled, silence trips it."""
    cal = c.load_calibration()
    plant = ToyPlant(cal.offset_rad)
    master, slave = pty.openpty()
    tty.setraw(slave)
    dev = d.EmulatedDevice(plant, cal, params=d.DeviceParams(watchdog_timeout_ms=200))
    stop = threading.Event()
    server = threading.Thread(target=dev.serve, args=(master, stop), daemon=True)
    server.start()
    host = t.SerialTransport(os.ttyname(slave), stale_timeout_s=0.1)
    frames = []
    try:
        assert host.open()
        host.send(p.Enable())
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:  # stream commands at about 500 Hz
            host.send(p.TorqueCommand((100, 0, 0)))
            frames += host.poll()
            time.sleep(0.002)
        last_cmd = time.monotonic()
        assert _wait(
            lambda: (
                frames.extend(host.poll()),
                any(f.msg_type == p.MsgType.FAULT and f.message.raised & p.Fault.WATCHDOG for f in frames),
            )[1],
            2.0,
        )
        trip_delay = time.monotonic() - last_cmd
        states = [f.message for f in frames if f.msg_type == p.MsgType.JOINT_STATE]
        enabled = [s for s in states if s.mode == p.Mode.ENABLED]
        assert len(enabled) > 50 and enabled[-1].applied_counts == (100, 0, 0)
        assert states[-1].mode == p.Mode.DISABLED and states[-1].applied_counts == (0, 0, 0)
        assert trip_delay >= 0.19
        assert not host.is_stale()
    finally:
        stop.set()
        server.join(2.0)
    assert _wait(lambda: (host.poll(), host.is_stale())[1], 1.0)  # device silent -> stale
    host.close()
    os.close(master)
    os.close(slave)
    assert math.isfinite(dev.q_rad.sum())


def test_wait_readable_wakes_on_device_output(link):
    link.take()
    t0 = time.monotonic()
    assert link.host.wait_readable(0.05) is False  # nothing in flight
    assert time.monotonic() - t0 >= 0.04
    link.device.step()
    link.device.pump_fd(link.master)
    assert link.host.wait_readable(1.0) is True
    frames = []
    assert _wait(lambda: (frames.extend(link.host.poll()), frames)[1] != [])
    assert frames[0].msg_type == p.MsgType.JOINT_STATE
    link.host.close()
    assert link.host.wait_readable(0.001) is False and link.host.state is t.LinkState.CLOSED
