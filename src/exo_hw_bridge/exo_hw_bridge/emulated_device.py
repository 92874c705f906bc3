"""The emulated exoskeleton on a pseudo-terminal: ``emulated_device --link PATH [--seed N] ...``.

A stand-in for the Arduino Due and the arm it drives, for running the real serial path
without hardware: the bridge opens PATH exactly as it opens /dev/ttyACM0. Not a ROS node.

    emulated_device --link /tmp/exo.pty [--seed 0] [--task drinking] [--control-period 0.002]
                    [--initial-pose Q1 Q2 Q3] [--user NAME] [--config bridge.yaml] [--sim-config sim.yaml]
                    [--line-noise BURSTS_PER_S] [--no-hold] [--duration S]

- **Port**: a pty pair is opened (raw mode) and PATH is made a symbolic link to its slave
  side (atomically, replacing a stale link; a regular file at PATH is refused). The process
  keeps only the master side: the pty lives as long as the process, a host may close and
  re-open PATH at will, and the device knows whether a host holds the port open (reading
  the master fails with EIO while nobody has the slave open). Like the sketch, which sends
  only while a host holds the native USB port open, the device's output is discarded while
  no host is there, so a host never receives a backlog from before it connected. On exit the
  link is removed (only if it still points at this process's pty), so the host sees the
  port disappear as when a USB cable is pulled; a new process on the same PATH is the cable
  plugged back in (a rebooted device).
- **Device**: exo_hw_bridge.device.EmulatedDevice around the firmware's own core
  (exo_core.c, built as a host library: exo_hw_bridge.firmware_core) with the boot defaults of the firmware (the host sends bridge.yaml's
  parameters after connecting, as it does to the real board).
- **Plant**: exo_sim.simulator.ExoSimulator with sim.yaml's realism (``--sim-config``, like
  the sim node's ``sim_config``; the same object and configuration as the offline runner and
  the sim node: same seed, same trial), reset to the
  task's initial pose (or ``--initial-pose``, rad) with the task's scene (bottle, mouth) applied; the glove of the
  simulator follows the device's glove output. The simulator's measured joint angles are
  what the emulated encoders count (bridge.yaml's 204800 counts per revolution, 12.5 times
  finer than the simulated 14-bit encoder, so the wire adds at most half a count, 15 urad).
- **Hold until enabled** (default; ``--no-hold`` to disable): the plant stands still at the
  initial pose until the host first enables the motors. The drinking task's initial pose
  has the forearm on the wheelchair's armrest, which the simulator does not model; without
  the hold the arm would fall while the rest of the system starts up. From the first
  enable on, physics runs continuously (a later disable or e-stop lets the arm drop).
- **Real time**: one control period per ``--control-period`` of the monotonic clock. Each
  tick: read what the host sent, EmulatedDevice.step() (plant advanced one period under the
  torque in effect, encoders read, the core ticked), write the queued frames. Between
  ticks the process waits in select() on the pty and feeds commands to the core as they
  arrive (the firmware applies a command on receipt). Timing of the torque: step() runs at
  the end of each period and the simulator delays the actuator by one sample (sim.yaml
  ``delay_samples: 1``), so the torque in effect at tick k drives the plant over the next
  period (a zero-order hold at the ticks). A command computed from the state of tick k
  that arrives before tick k+1 therefore acts exactly as in the offline runner; one that
  arrives later acts one period later (one extra sample of delay). When this process falls
  behind (a loaded machine) it takes up to MAX_CATCH_UP_STEPS late steps at once, so the
  plant's time keeps up with the wall clock; beyond that the lost time is skipped, the
  device clock jumps with it (as micros() would), and the next tick reports HW_OVERRUN.
- **Line noise** (``--line-noise R``, default 0): on average R bursts per second of 1-32
  random bytes are put on the device -> host line between frames (a noisy cable or
  ground loop). Frames stay intact; the host's decoder must count the bursts and drop them.
- **Plant faults**: if the simulation diverges or the simulated arm passes its end stops by
  more than PLANT_RANGE_MARGIN_RAD (the simulator's stops hold it within a few hundredths of
  a radian, so this guards against a diverging integration only), the plant freezes and the
  board reports an encoder fault (HW): the bridge then latches an e-stop.
- **Fault injection**: SIGUSR1 makes the board report an encoder fault (HW) from its next
  tick on, as a broken encoder cable would (the fault-injection tests' hardware fault).
- Stops cleanly on SIGINT or SIGTERM (exit status 0) and prints its counters.
"""

from __future__ import annotations

import argparse
import errno
import gc
import math
import os
import pty
import select
import signal
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np

from exo_hw_bridge import protocol as p
from exo_hw_bridge.calibration import CalibrationError, load_bridge_config
from exo_hw_bridge.device import HW_ENCODER_FAULT, HW_OVERRUN, DeviceError, EmulatedDevice

#: Late control periods taken at once to catch up with the wall clock (40 ms at 2 ms), the
#: same bound as the sim node's real-time mode.
MAX_CATCH_UP_STEPS = 20
#: How far beyond robot.yaml's joint limits the simulated arm may go before it counts as
#: having hit the end stops (a plant fault), rad.
PLANT_RANGE_MARGIN_RAD = 0.5
#: Longest noise burst, bytes.
NOISE_BURST_MAX = 32
_U32 = 0xFFFFFFFF


class EmulatorError(RuntimeError):
    """The emulated device cannot be set up (link path, task, configuration); nothing is left behind."""


# ----------------------------------------------------------------------------- the port
class PtyLink:
    """A raw pty pair whose slave is reachable through a symbolic link at ``path``."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if self.path.exists() and not self.path.is_symlink():
            raise EmulatorError(f"{self.path} exists and is not a symbolic link: refusing to replace it")
        if not self.path.parent.is_dir():
            raise EmulatorError(f"folder {self.path.parent} does not exist")
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.slave_name = os.ttyname(self.slave)
        os.close(self.slave)  # see the module docstring: host presence from the master's EIO
        self.slave = None
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            if tmp.is_symlink():
                tmp.unlink()
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, self.path)  # atomic: a host never sees a half-made link
        except OSError as exc:
            self._close_fds()
            raise EmulatorError(f"cannot create the link {self.path} -> {self.slave_name}: {exc}") from exc

    def _close_fds(self) -> None:
        for fd in (self.master, self.slave):
            if fd is None:
                continue
            try:
                os.close(fd)
            except OSError:
                pass
        self.master = self.slave = None

    def close(self) -> None:
        """Remove the link (if it is still ours) and close the pty: the port disappears."""
        try:
            if self.path.is_symlink() and os.readlink(self.path) == self.slave_name:
                self.path.unlink()
        except OSError:
            pass
        self._close_fds()


# ----------------------------------------------------------------------------- the plant
class SimulatedPlant:
    """ExoSimulator as EmulatedDevice's plant_step(torque_nm (3,), dt_s) -> (q (3,), dq (3,)).

    Reset to the task's initial pose with its scene; seed draws the trial (exo run --seed).
    initial_pose: (3,) rad instead of the task's. sim_config: a sim.yaml (default: exo_sim's). ``device`` (set after the EmulatedDevice exists) provides the glove output and, with
    hold_until_enabled, the moment physics starts (see the module docstring).
    """

    def __init__(
        self,
        seed: int = 0,
        task: str = "drinking",
        control_period_s: float = 0.002,
        user: str | None = None,
        hold_until_enabled: bool = True,
        initial_pose=None,
        sim_config: str | os.PathLike | None = None,
    ) -> None:
        from exo_planning.robot_model import load_robot_model
        from exo_planning.tasks import TaskError, load_task
        from exo_sim.scene import apply_scene, task_scene
        from exo_sim.simulator import ExoSimulator, SimulatorError, load_sim_config

        try:
            model = load_robot_model(user=user or None)
            stepping, uncertainty = load_sim_config(sim_config or None)
            stepping = stepping.with_control_period(float(control_period_s))
            self.sim = ExoSimulator(model, uncertainty, stepping, n_trials=1, seed=int(seed))
            loaded = load_task(task, model)
            pose = loaded.initial_pose if initial_pose is None else np.asarray(initial_pose, dtype=float)
            measurement = self.sim.reset(pose, seed=int(seed))
            apply_scene(self.sim, task_scene(loaded))
        except (TaskError, SimulatorError, ValueError, OSError, RuntimeError) as exc:
            raise EmulatorError(f"cannot set up the simulated plant: {exc}") from exc
        self.control_period_s = float(control_period_s)
        self._simulator_error = SimulatorError
        limits = np.asarray(model.position_limits_rad, dtype=float)
        self.range_rad = limits + np.array([-PLANT_RANGE_MARGIN_RAD, PLANT_RANGE_MARGIN_RAD])
        self.fault: str | None = None
        self._fault_request: str | None = None
        self.q0 = measurement.position_rad[0].copy()
        self._q, self._dq = self.q0.copy(), np.zeros(3)
        self.hold_until_enabled = bool(hold_until_enabled)
        self.running = not self.hold_until_enabled
        self.device: EmulatedDevice | None = None
        self._glove = False
        self.glove_switches = 0

    def __call__(self, torque_nm: np.ndarray, dt_s: float):
        if not math.isclose(dt_s, self.control_period_s, rel_tol=1e-9):
            raise DeviceError(f"plant step {dt_s} s differs from the simulator's period {self.control_period_s} s")
        dev = self.device
        if dev is not None:
            if not self.running and dev.core.motors_enabled:
                self.running = True
            glove = bool(dev.core.glove_on)
            if glove != self._glove:
                self._glove = glove
                self.glove_switches += 1
                self.sim.command_glove(glove)
        if self._fault_request is not None and self.fault is None:
            return self._fail(self._fault_request)
        if not self.running or self.fault is not None:
            return self._q, self._dq
        try:
            m = self.sim.step(np.asarray(torque_nm, dtype=float))
        except self._simulator_error as exc:
            return self._fail(f"the simulation diverged: {exc}")
        q = m.position_rad[0]
        if np.any(q < self.range_rad[:, 0]) or np.any(q > self.range_rad[:, 1]):
            return self._fail(f"the arm left its mechanical range at q = {np.round(q, 3).tolist()} rad")
        self._q, self._dq = q, m.velocity_rad_s[0]
        return self._q, self._dq

    def request_fault(self, reason: str) -> None:
        """Report an encoder fault (HW) from the next tick on (safe from a signal handler)."""
        self._fault_request = str(reason)

    def _fail(self, reason: str):
        """Freeze the plant and report an encoder fault (HW) from the next tick on."""
        self.fault = reason
        print(f"emulated_device: plant fault: {reason}; frozen, reporting an encoder fault", flush=True)
        if self.device is not None:
            self.device.inject_hw_status(self.device.hw_status | HW_ENCODER_FAULT)
        self._dq = np.zeros(3)
        return self._q, self._dq


# ----------------------------------------------------------------------------- real time
class RealTimeRunner:
    """Runs an EmulatedDevice on a file descriptor in real time (see the module docstring).

    Counters: steps (control periods executed), late_steps (executed more than one period
    late, while catching up), skipped (periods dropped beyond MAX_CATCH_UP_STEPS),
    noise_bursts, noise_bytes, bytes_in, bytes_out, bytes_discarded (output while no host had
    the port open), connects (times a host appeared). host_present: a host has the port open.
    """

    def __init__(
        self,
        device: EmulatedDevice,
        fd: int,
        line_noise_per_s: float = 0.0,
        seed: int = 0,
        max_catch_up: int = MAX_CATCH_UP_STEPS,
    ) -> None:
        if not (math.isfinite(line_noise_per_s) and 0.0 <= line_noise_per_s <= 1000.0):
            raise EmulatorError(f"line noise must be 0..1000 bursts per second, got {line_noise_per_s!r}")
        self.device = device
        self.fd = fd
        self.noise_probability = min(1.0, line_noise_per_s * device.dt_s)
        self._rng = np.random.default_rng(seed + 0x5EED)
        self.max_catch_up = int(max_catch_up)
        self._pending = b""
        self._noise_waiting = 0
        self.host_present = False
        self.connects = 0
        self.bytes_discarded = 0
        self.steps = self.late_steps = self.skipped = 0
        # ticks with the motors enabled; of those, ticks under a command that arrived since
        # the previous tick; watchdog trips (the device's own count, see summary())
        self.ticks_enabled = self.ticks_new_command = self.watchdog_trips = 0
        self._cmd_seq_at_tick = -1
        self._watchdog_was = False
        self.tick_due_s = 0.0  # monotonic time (s) the running tick is due at (run())
        self.noise_bursts = self.noise_bytes = self.bytes_in = self.bytes_out = 0

    def summary(self) -> str:
        """The device's own account of the loop's timing, one line (exo run prints it)."""
        share = self.ticks_new_command / self.ticks_enabled if self.ticks_enabled else float("nan")
        return (
            f"loop: {self.ticks_enabled} ticks enabled, {self.ticks_new_command} under a new command "
            f"(share {share:.4f}), watchdog trips {self.watchdog_trips}, late steps {self.late_steps}, "
            f"skipped {self.skipped}"
        )

    def _present(self, present: bool) -> None:
        if present and not self.host_present:
            self.connects += 1
        self.host_present = present

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.fd, 4096)
            except BlockingIOError:
                self._present(True)
                return
            except OSError as exc:
                if exc.errno == errno.EIO:  # nobody has the slave open
                    self._present(False)
                    return
                if exc.errno == errno.EAGAIN:
                    self._present(True)
                    return
                raise
            if not data:
                return
            self._present(True)
            self.bytes_in += len(data)
            self.device.receive(data)

    def _noise(self) -> bytes:
        out = bytearray()
        for _ in range(self._noise_waiting):
            n = int(self._rng.integers(1, NOISE_BURST_MAX + 1))
            out += self._rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            self.noise_bursts += 1
        self.noise_bytes += len(out)
        self._noise_waiting = 0
        return bytes(out)

    def _write(self) -> None:
        # Like the sketch: new bytes are taken from the core's 512-byte queue only once the
        # previous ones went out, so a host that does not read makes the device drop frames.
        if not self.host_present:
            self.bytes_discarded += len(self._pending) + len(self.device.read())
            self._pending = b""
            return
        if not self._pending:
            chunk = self.device.read()
            if chunk and self._noise_waiting:
                chunk += self._noise()  # after whole frames: between two frames on the line
            self._pending = chunk
        if not self._pending:
            return
        try:
            n = os.write(self.fd, self._pending)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO):
                return
            raise
        self.bytes_out += n
        self._pending = self._pending[n:]

    def _tick(self, overrun: bool) -> None:
        dev = self.device
        self._read()
        core = dev.core
        if core.motors_enabled:
            # The command in force at this tick: new since the previous tick (it answers the
            # previous state at the latest) or the same one again (the host missed a period).
            self.ticks_enabled += 1
            if core.last_cmd_seq != self._cmd_seq_at_tick:
                self.ticks_new_command += 1
        self._cmd_seq_at_tick = core.last_cmd_seq
        if overrun:
            dev.hw_status |= HW_OVERRUN  # for this tick only (the plant may add HW bits)
        try:
            dev.step()
        finally:
            if overrun:
                dev.hw_status &= ~HW_OVERRUN
        self.steps += 1
        watchdog = bool(core.faults & p.Fault.WATCHDOG)  # the core's watchdog runs in its tick
        if watchdog and not self._watchdog_was:
            self.watchdog_trips += 1
            # The tick's due time on CLOCK_MONOTONIC (one clock for every process here), so
            # that a test can time the cut against the moment it silenced the host.
            print(
                f"emulated_device: watchdog trip in the tick due at {self.tick_due_s:.6f} s (monotonic): "
                f"no command for {core.params.watchdog_timeout_ms} ms; motors "
                f"{'enabled' if core.motors_enabled else 'off'}, applied torque counts {list(core.applied)}",
                flush=True,
            )
        self._watchdog_was = watchdog
        if self.noise_probability and self._rng.random() < self.noise_probability:
            self._noise_waiting += 1
        self._write()

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Serve until stop is set (or duration_s of wall time passed)."""
        dev = self.device
        period = dev.dt_s
        os.set_blocking(self.fd, False)
        start = time.monotonic()
        done = 0  # control periods accounted for (taken or skipped)
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - start >= duration_s:
                break
            due = int((now - start) / period) - done
            overrun = False
            if due > self.max_catch_up:
                lost = due - self.max_catch_up
                self.skipped += lost
                done += lost
                dev.now_us = (dev.now_us + lost * dev.control_period_us) & _U32
                overrun = True
                due = self.max_catch_up
            for i in range(due):
                if i < due - 1:
                    self.late_steps += 1
                self.tick_due_s = start + (done + 1) * period
                self._tick(overrun and i == 0)
                done += 1
            timeout = max(0.0, min(start + (done + 1) * period - time.monotonic(), period))
            if self.host_present:
                select.select([self.fd], [], [], timeout)  # wakes when the host sends
            else:
                time.sleep(timeout)  # a master without a slave is always "readable" (EIO)
            self._read()  # also tells whether a host is there (select does not wake on EIO)
            self._write()


# ----------------------------------------------------------------------------- command line
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="emulated_device",
        description="Emulated exoskeleton (Arduino Due firmware logic + simulated arm) on a pseudo-terminal.",
    )
    ap.add_argument("--link", required=True, help="path of the symbolic link to create (the host opens it)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated trial (as exo run --seed)")
    ap.add_argument("--task", default="drinking", help="task whose initial pose and scene are set up")
    ap.add_argument("--control-period", type=float, default=0.002, help="control period, s (firmware: 0.002)")
    ap.add_argument(
        "--initial-pose", type=float, nargs=3, default=None, metavar="Q", help="start pose, rad (default: the task's)"
    )
    ap.add_argument("--user", default="", help="user profile (config/users)")
    ap.add_argument("--config", default="", help="bridge.yaml for the encoder/driver calibration (default: package)")
    ap.add_argument("--sim-config", default="", help="sim.yaml of the simulated plant (default: exo_sim's)")
    ap.add_argument("--line-noise", type=float, default=0.0, help="garbage bursts per second on the line to the host")
    ap.add_argument("--no-hold", action="store_true", help="run the physics from the start, not from the first enable")
    ap.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: run until signalled)")
    return ap


def main(argv=None) -> int:
    """Entry point of the ``emulated_device`` console script; returns the exit status."""
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    period_us = int(round(args.control_period * 1e6))
    if not (args.control_period > 0.0 and 100 <= period_us <= 100_000):
        print(f"emulated_device: --control-period must be 0.0001..0.1 s, got {args.control_period}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum, _frame):
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    plant = None

    def _on_fault_signal(signum, _frame):
        if plant is not None:
            plant.request_fault("encoder fault injected (SIGUSR1)")

    signal.signal(signal.SIGUSR1, _on_fault_signal)
    try:
        from exo_planning.robot_model import load_robot_model

        config = load_bridge_config(args.config or None, robot_model=load_robot_model(user=args.user or None))
        plant = SimulatedPlant(
            args.seed,
            args.task,
            args.control_period,
            args.user or None,
            not args.no_hold,
            args.initial_pose,
            args.sim_config or None,
        )
        device = EmulatedDevice(plant, config.calibration, control_period_us=period_us, q0_rad=plant.q0)
        plant.device = device
        runner_noise = float(args.line_noise)
        link = PtyLink(args.link)
    except (EmulatorError, CalibrationError, DeviceError, ValueError) as exc:
        print(f"emulated_device: {exc}", file=sys.stderr)
        return 1
    try:
        runner = RealTimeRunner(device, link.master, runner_noise, seed=args.seed)
        print(
            f"emulated_device: {link.path} -> {link.slave_name}; seed {args.seed}, task {args.task}, "
            f"period {period_us} us, line noise {runner_noise}/s, "
            f"{'holding the initial pose until enabled' if plant.hold_until_enabled else 'physics running'}",
            flush=True,
        )
        gc.freeze()  # start-up objects out of the collector's way: shorter GC pauses in the loop
        runner.run(stop, args.duration if args.duration > 0 else None)
    except EmulatorError as exc:
        print(f"emulated_device: {exc}", file=sys.stderr)
        return 1
    finally:
        link.close()
    core = device.core
    print(
        f"emulated_device: stopped after {runner.steps} steps ({runner.late_steps} late, {runner.skipped} skipped), "
        f"{runner.bytes_in} B in, {runner.bytes_out} B out, {runner.noise_bursts} noise bursts, "
        f"rx errors {dict(core.decoder.errors)}, tx dropped {core.tx_dropped}, glove switches {plant.glove_switches}",
        flush=True,
    )
    print(f"emulated_device: {runner.summary()}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
