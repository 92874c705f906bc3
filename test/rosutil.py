"""Helpers for tests that run real ROS 2 processes: spawn, wait, spin until a condition."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PEERS = ROOT / "test" / "peers"  # the test-only peer processes


def child_env(env: dict | None = None) -> dict:
    """This process's environment with env's entries over it; an entry of None removes that
    variable."""
    merged = {**os.environ, **(env or {})}
    return {k: v for k, v in merged.items() if v is not None}


class Process:
    """A child process with its output captured to a file, stopped with SIGINT then SIGKILL.
    env: see child_env."""

    def __init__(self, args, name: str, log_dir: Path, env: dict | None = None):
        self.name = name
        self.log_path = Path(log_dir) / f"{name}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(
            [str(a) for a in args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=child_env(env),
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


#: Most messages take_pending hands on per subscription in one call. On a loaded machine a
#: test process can take fewer ControllerStates per second than the 500 Hz they arrive at;
#: a take without a bound then never returns, and nothing else its caller waits for (a
#: service response, its predicate, its deadline) is served. 100 messages keep one call
#: to a fraction of a second at the slowest take rate measured (docs/benchmarks.md).
TAKE_LIMIT = 100


def take_pending(node, limit: int = TAKE_LIMIT) -> int:
    """Hand the messages already received by node's subscriptions to their callbacks, at most
    limit per subscription (TAKE_LIMIT).

    rclpy's executor runs one callback per wait, about 0.3 ms each on this machine: a test
    process subscribed to 500 Hz topics needs a fifth of a core for that alone and falls
    behind on a loaded machine (its replies then answer states seconds old). Taking the
    queued messages directly (rclpy's take, as the executor does) costs 20 us each.
    A callback gets the message, and the message info if it asks for it (as the executor
    decides). Returns how many messages were handed on.
    """
    from rclpy.exceptions import InvalidHandle
    from rclpy.subscription import Subscription

    taken = 0
    for sub in list(node.subscriptions):
        message_only = sub._callback_type is Subscription.CallbackType.MessageOnly
        for _ in range(limit):
            try:
                with sub.handle:
                    taken_msg = sub.handle.take_message(sub.msg_type, sub.raw)
            except InvalidHandle:  # destroyed meanwhile (by a callback)
                break
            except RuntimeError as exc:  # rclpy's conversion to Python failed: name the topic
                raise RuntimeError(f"taking a {sub.msg_type.__name__} from {sub.topic_name}: {exc}") from exc
            if taken_msg is None:
                break
            sub.callback(taken_msg[0]) if message_only else sub.callback(*taken_msg)
            taken += 1
    return taken


def spin_until(node, predicate, timeout: float, step: float = 0.02) -> bool:
    """Spin node's context until predicate() is true or timeout (s) passes: each pass waits
    for one event (timer, service reply, message), then takes every queued message."""
    import rclpy

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=step)
        take_pending(node)
        if predicate():
            return True
    return predicate()


def poll_until(predicate, timeout: float, period: float = 0.02):
    """predicate()'s first truthy value within timeout s, else its last value: for what has no
    event to wait on (a child's log file), checked every period s."""
    deadline = time.monotonic() + timeout
    while (value := predicate()) is False or value is None:
        if time.monotonic() >= deadline:
            return value
        time.sleep(period)
    return value
