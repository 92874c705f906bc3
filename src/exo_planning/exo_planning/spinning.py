"""How a node's spin ends on a signal (rclpy).

rclpy's signal handler (SIGINT, SIGTERM) shuts the context down under the executor. The spin
then ends with ExternalShutdownException, or, when the executor was just building its wait
set or taking a message, with a RuntimeError of rclpy's C layer (RCLError "the given context
is not valid", or pybind11's failed conversion in a take). Each is a normal end, not a
crash to print a traceback for: `shutdown_race` tells them from a real failure, which
happens while the context is still valid.

run_nodes is every long-running node's main(): init, build, spin on one single-threaded
executor until a signal, and a clean end in every case. A node that must finish its work
after a signal (the recorder takes what its subscriptions still hold) passes ``drain``: the
signal then only sets a flag (StopRequest), and the drain runs with the context still valid.
"""

from __future__ import annotations

import gc
import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

#: With a drain: the longest the spin waits before it looks at the stop flag again, s.
STOP_POLL_S = 0.1


def shutdown_race(exc: BaseException, context=None) -> bool:
    """True when `exc`, raised by a spin, comes from the context being shut down under it."""
    return isinstance(exc, RuntimeError) and not rclpy.ok(context=context)


def _sigint_seen_by_rclpy(signum, frame) -> None:
    """Python's part of a SIGINT: nothing (rclpy's handler has shut the context down)."""


def sigint_through_rclpy() -> None:
    """Let SIGINT end the node through rclpy alone. Call right before rclpy.init.

    rclpy's handler shuts the context down, and the spin ends at a wait point. It then calls
    the handler it found installed: Python's default raises KeyboardInterrupt wherever the
    main thread is. Under load that was once inside rclpy's Task constructor, whose half-built
    object printed a traceback from its __del__ at exit. A Python handler that does nothing,
    installed before rclpy.init (so rclpy keeps it as the one it calls), removes that. A
    second Ctrl-C then changes nothing; SIGKILL still ends a node that does not stop.
    """
    signal.signal(signal.SIGINT, _sigint_seen_by_rclpy)


class StopRequest:
    """SIGINT and SIGTERM set ``requested`` instead of shutting the context down: for a node
    that drains after a signal. Python runs the handler in the main thread between two
    bytecodes, so a spin that returns every STOP_POLL_S sees it that soon."""

    def __init__(self) -> None:
        self.requested = False
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        self.requested = True


@contextmanager
def signal_ends_normally(context=None) -> Iterator[None]:
    """Around a spin: a signal's end (ExternalShutdownException, KeyboardInterrupt, or the
    RuntimeError of shutdown_race) leaves the block quietly; any other exception propagates."""
    try:
        yield
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError as exc:
        if not shutdown_race(exc, context):  # a signal's shutdown racing the executor is a normal end
            raise


def run_nodes(
    make_nodes: Callable,
    args=None,
    *,
    program: str,
    refused: tuple = (),
    refused_status: int = 1,
    freeze_gc: bool = False,
    closing: Callable | None = None,
    drain: Callable | None = None,
) -> int:
    """Run the nodes make_nodes() builds (one node or a list) on one single-threaded executor
    until a signal; returns the exit status.

    A signal's end (ExternalShutdownException, KeyboardInterrupt, shutdown_race) is status 0.
    An exception of a type in ``refused`` (what the nodes refuse at start: a bad parameter, a
    port that will not open) prints "<program>: <reason>" as one line on stderr and gives
    refused_status; anything else propagates (a bug: its traceback is the report).
    freeze_gc: move the start-up objects out of the collector's way before spinning (shorter
    GC pauses in a control loop). closing(nodes) runs before the nodes are destroyed, whatever
    the end (e.g. a recorder closing its file); a status it returns (an int) replaces 0.
    drain(executor, nodes): after a signal (StopRequest), before closing, with the context
    still valid: the nodes finish their work on the executor (bounded by the drain itself).
    """
    if drain is None:
        sigint_through_rclpy()  # KeyboardInterrupt never lands inside rclpy
        rclpy.init(args=args)
    else:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        stop = StopRequest()
    nodes: list = []
    executor = SingleThreadedExecutor()
    status = 0
    try:
        with signal_ends_normally():
            built = make_nodes()
            nodes = list(built) if isinstance(built, list | tuple) else [built]
            for node in nodes:
                executor.add_node(node)
            if freeze_gc:
                gc.freeze()
            if drain is None:
                executor.spin()
            else:
                while not stop.requested:
                    executor.spin_once(timeout_sec=STOP_POLL_S)
                drain(executor, nodes)
    except refused as exc:
        print(f"{program}: {exc}", file=sys.stderr)
        status = refused_status
    finally:
        try:
            if closing is not None and nodes:
                closed = closing(nodes)
                if isinstance(closed, int) and status == 0:
                    status = closed
        finally:
            executor.shutdown()
            for node in reversed(nodes):
                node.destroy_node()
            rclpy.try_shutdown()
    return status


__all__ = ["StopRequest", "run_nodes", "shutdown_race", "sigint_through_rclpy", "signal_ends_normally"]
