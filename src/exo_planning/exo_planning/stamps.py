"""Times as seconds, integer nanoseconds and builtin_interfaces/Time, converted in one place.

A time of t s is round(t * 1e9) whole nanoseconds (no float drift), which a stamp holds as
sec and nanosec; a stamp reads back as sec + nanosec * 1e-9 s, the value every subscriber
computes. Plain Python (and numpy arrays where said): only seconds_to_stamp needs the
message type, imported when it is called.
"""

from __future__ import annotations

NS_PER_S = 1_000_000_000


def seconds_to_ns(seconds: float) -> int:
    """Whole nanoseconds of a time in s (round half to even, as round() does)."""
    return int(round(seconds * 1e9))


def split_ns(ns):
    """(sec, nanosec) of a time in integer ns, as builtin_interfaces/Time and Duration hold
    it; ns is an int or an integer numpy array."""
    return divmod(ns, NS_PER_S)


def ns_to_seconds(ns):
    """Seconds of a time in integer ns as a subscriber reads them from its stamp,
    sec + nanosec * 1e-9; ns is an int or an integer numpy array."""
    sec, nanosec = divmod(ns, NS_PER_S)
    return sec + nanosec * 1e-9


def seconds_to_stamp(seconds: float):
    """builtin_interfaces/Time for a time in s (exact nanoseconds); negative times raise ValueError."""
    from builtin_interfaces.msg import Time as TimeMsg

    ns = seconds_to_ns(seconds)
    if ns < 0:
        raise ValueError(f"a stamp cannot be negative, got {seconds} s")
    sec, nanosec = split_ns(ns)
    return TimeMsg(sec=sec, nanosec=nanosec)


def stamp_to_ns(stamp) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time or Duration (anything with sec and
    nanosec)."""
    return stamp.sec * NS_PER_S + stamp.nanosec


def stamp_to_seconds(stamp) -> float:
    """Seconds of a builtin_interfaces/Time (anything with sec and nanosec)."""
    return fields_to_seconds(stamp.sec, stamp.nanosec)


def fields_to_seconds(sec: int, nanosec: int) -> float:
    """Seconds of a stamp given as its two fields, sec + nanosec * 1e-9."""
    return sec + nanosec * 1e-9
