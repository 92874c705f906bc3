"""Conversions between builtin_interfaces/Time stamps and seconds, shared by the nodes.

Stamps are built from whole nanoseconds (no float drift): a time t s becomes
round(t * 1e9) ns, split into sec and nanosec.
"""

from __future__ import annotations

from builtin_interfaces.msg import Time as TimeMsg


def seconds_to_stamp(seconds: float) -> TimeMsg:
    """builtin_interfaces/Time for a time in s (exact nanoseconds); negative times raise ValueError."""
    ns = int(round(seconds * 1e9))
    if ns < 0:
        raise ValueError(f"a stamp cannot be negative, got {seconds} s")
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_to_seconds(stamp) -> float:
    """Seconds of a builtin_interfaces/Time."""
    return stamp.sec + stamp.nanosec * 1e-9
