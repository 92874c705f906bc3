"""The simulator node's stepping policy, ROS-free: which command is fresh, which command is
in force for a step, and how many steps a real-time tick takes.

exo_sim.sim_node wires these to its subscription and timers; every time is passed in (sim
time as integer ns of the state stamps, the steady clock as float s), so the policy is
tested with plain pytest and explicit times (test/test_stepping.py).

Freshness (CommandPolicy.offer): in lockstep a command is fresh when it answers the newest
published state exactly and that state has no answer yet; in real time when it answers a
state newer than the last valid command's and not newer than the newest published one (the
newest valid command is in force, late or not), again only until the newest state has its
answer. A command that is not fresh is counted (stale_commands) and ignored.

Stale-command policy (CommandPolicy.in_force, both modes): the last valid command stays in
force for at most stale_limit_ns of sim time after the state it answered; after that the
simulated driver applies zero torque (goes limp, counted as limp_steps), as the firmware's
watchdog does.

Real-time schedule (RealTimeSchedule.due): sim time follows the steady clock in whole control
periods from the start. A tick that comes late takes every step that is due, at most
MAX_CATCH_UP_STEPS; beyond that the lost wall time is skipped and counted as overruns, so a
busy machine slows the plant's clock only in overruns, never silently.
"""

from __future__ import annotations

import numpy as np

#: realtime: most steps one late timer tick takes to catch up with the wall clock (0.1 s at
#: 2 ms): enough for the scheduling stalls of a loaded machine (seen: 40-100 ms on 2 shared
#: cores), small enough that a suspended process does not flood the controller with states.
MAX_CATCH_UP_STEPS = 50


class CommandPolicy:
    """Freshness and the stale-command policy of the simulator's commands (module docstring).

    lockstep: the mode (True: lockstep, False: real time). stale_limit_ns: sim time a valid
    command stays in force after the state it answers, ns. State, read by the node:
    ``awaiting_ns`` (stamp of the newest published state, None before the first),
    ``answered`` (the newest published state has its fresh command), ``last_valid_ns``,
    ``last_valid_command`` (N m, (3,)), ``counts`` (stale_commands, limp_steps).
    """

    def __init__(self, lockstep: bool, stale_limit_ns: int) -> None:
        self.lockstep = bool(lockstep)
        self.stale_limit_ns = int(stale_limit_ns)
        self.last_valid_command = np.zeros(3)
        self.last_valid_ns = 0  # sim time (ns) of the state the last valid command answered
        self.awaiting_ns: int | None = None
        self.answered = True
        self.counts = {"stale_commands": 0, "limp_steps": 0}

    def published(self, ns: int) -> None:
        """A state stamped ns (sim time) was published: it waits for its command."""
        self.awaiting_ns = int(ns)
        self.answered = False

    def offer(self, ns: int, effort: np.ndarray) -> bool:
        """A valid command answering the state stamped ns, effort N m (3,): True if it is fresh
        (it is then in force, and answers the newest state when ns is that state's stamp)."""
        if self.awaiting_ns is None or self.answered:
            fresh = False
        elif self.lockstep:
            fresh = ns == self.awaiting_ns
        else:
            fresh = self.last_valid_ns < ns <= self.awaiting_ns
        if not fresh:
            self.counts["stale_commands"] += 1
            return False
        self.last_valid_command = effort
        self.last_valid_ns = int(ns)
        if ns == self.awaiting_ns:
            self.answered = True
        return True

    def in_force(self, sim_ns: int) -> np.ndarray:
        """The command (N m, (3,)) for a step taken at sim time sim_ns: the last valid one, or
        zero once it is older than stale_limit_ns."""
        if sim_ns - self.last_valid_ns > self.stale_limit_ns:
            self.counts["limp_steps"] += 1
            return np.zeros(3)
        return self.last_valid_command

    def discard(self, sim_ns: int) -> None:
        """A reset at sim time sim_ns: zero torque, and every command computed before it is stale."""
        self.last_valid_command = np.zeros(3)
        self.last_valid_ns = int(sim_ns) - 1


class RealTimeSchedule:
    """Sim time on the steady clock, in whole control periods from start(now_s).

    ``start_s`` (steady time of the start, None before it), ``periods`` (control periods of
    sim time accounted for since the start: taken, skipped or rested), ``overruns``.
    """

    def __init__(self, period_s: float, max_catch_up: int = MAX_CATCH_UP_STEPS) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self.max_catch_up = int(max_catch_up)
        self.start_s: float | None = None
        self.periods = 0
        self.overruns = 0

    def start(self, now_s: float) -> None:
        """The time line starts at steady time now_s."""
        self.start_s = float(now_s)
        self.periods = 0

    def elapsed_periods(self, now_s: float) -> int:
        """Whole control periods of the steady clock since the start."""
        return int((now_s - self.start_s) / self.period_s)

    def advance_to(self, now_s: float) -> int | None:
        """Account every period up to now_s without steps (the arm at rest); the new period
        count if it moved, else None."""
        periods = self.elapsed_periods(now_s)
        if periods > self.periods:
            self.periods = periods
            return periods
        return None

    def due(self, now_s: float) -> int:
        """Steps a tick at now_s takes (at most max_catch_up; the periods beyond are skipped
        and added to overruns); the periods are accounted for as taken."""
        due = self.elapsed_periods(now_s) - self.periods
        if due > self.max_catch_up:
            self.overruns += due - self.max_catch_up
            self.periods += due - self.max_catch_up
            due = self.max_catch_up
        due = max(due, 0)
        self.periods += due
        return due

    def skip(self) -> None:
        """One period taken by something else (a reset's state), so sim time stays on the clock."""
        self.periods += 1


__all__ = ["MAX_CATCH_UP_STEPS", "CommandPolicy", "RealTimeSchedule"]
