"""Helpers for tests that run real ROS 2 processes: spawn, wait, spin until a condition."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


class Process:
    """A child process with its output captured to a file, stopped with SIGINT then SIGKILL."""

    def __init__(self, args, name: str, log_dir: Path, env: dict | None = None):
        self.name = name
        self.log_path = Path(log_dir) / f"{name}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(
            [str(a) for a in args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self._log.close()
        return self.popen.returncode


def python_module(module: str, *args) -> list:
    """Command line running a module with the test's own interpreter."""
    return [sys.executable, "-m", module, *args]


def spin_until(node, predicate, timeout: float, step: float = 0.02) -> bool:
    """Spin node's context until predicate() is true or timeout (s) passes."""
    import rclpy

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=step)
        if predicate():
            return True
    return predicate()
