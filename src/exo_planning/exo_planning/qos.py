"""QoS profiles of the stack's topics, one definition for every node (rclpy).

Per-cycle topics whose every sample counts (/joint_states, /exo/joint_commands,
/exo/controller_state) are reliable and keep the last EVERY_SAMPLE_DEPTH samples on the
publisher's side too: a reliable writer can only resend what its history still holds, so
with a short history a reader that is not scheduled for a while (the recorder on a loaded
machine) loses samples whatever its own depth is. KEEP_ALL is not used: when a reader falls
behind, a KEEP_ALL writer blocks publish() until that reader acknowledges (up to the
middleware's max blocking time), which would stall the control loop behind its slowest
reader. With KEEP_LAST a reader that falls more than the depth behind loses the oldest
samples; the recorder counts such losses from the publication sequence numbers and reports
them (docs/interfaces.md, "QoS").

The publishers are transient-local: a reader that matches late (the recorder, which finds
topics by polling the graph, may match a moment after the loop's first cycle) receives the
samples still in the history, so a bag holds the run from its first cycle. Subscribers that
want no history (the loop's own) stay volatile, which is compatible.

The loop's own state subscription (the controller's /joint_states) keeps only the newest
sample, and its reliability is the loop's mode (newest_state_qos): reliable in lockstep,
where the plant waits for the answer to every state, so none may be lost; best effort in
real time, where a state the arm has left is worth nothing, so a lost one is skipped and the
controller never waits for a repair of it. A best-effort reader matches the reliable
publisher; the recorder's reliable reader still receives every sample.

Low-rate topics whose every message belongs in the record (task status, trajectories, glove
commands and states) keep EVENT_DEPTH on the publisher's side (event_qos), for the same
reason at their rate.

State that a node must know the moment it matches (the controller's running totals and
safety state, the e-stop) is published with latched_qos: reliable and transient-local, so a
node that starts or reconnects later receives the latest samples at once instead of waiting
for the next change, which may never come. Its subscribers ask for transient-local too.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: History of every-sample topics, messages: 2 s at 500 Hz, 1 s at 1 kHz.
EVERY_SAMPLE_DEPTH = 1000


def every_sample_qos(depth: int = EVERY_SAMPLE_DEPTH) -> QoSProfile:
    """Reliable, transient-local, KEEP_LAST(depth): for the publishers of per-cycle topics."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


#: History of the low-rate topics whose every message belongs in the record (task status,
#: trajectories, glove commands and states), messages: 10 s of a 10 Hz topic, for a reader
#: (the recorder beside a real-time loop) that falls seconds behind; the writer needs it to
#: repair what that reader's socket dropped.
EVENT_DEPTH = 100


def event_qos() -> QoSProfile:
    """Reliable, volatile, KEEP_LAST(EVENT_DEPTH): for the publishers of low-rate topics whose
    every message counts (the defaults of a plain depth, only deeper)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=EVENT_DEPTH, reliability=ReliabilityPolicy.RELIABLE)


#: The reliabilities the loop's state subscription may take (newest_state_qos).
STATE_RELIABILITIES = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}


def newest_state_qos(reliability: str) -> QoSProfile:
    """KEEP_LAST(1), volatile, with reliability "reliable" (lockstep) or "best_effort" (real
    time): for the loop's own subscription to the plant's states. ValueError for another name."""
    if reliability not in STATE_RELIABILITIES:
        raise ValueError(f"state_reliability {reliability!r}: one of {' | '.join(STATE_RELIABILITIES)}")
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=STATE_RELIABILITIES[reliability])


def latched_qos(depth: int = 1) -> QoSProfile:
    """Reliable, transient-local, KEEP_LAST(depth): for latched state (publishers and the
    subscribers that want the latest sample on matching)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


__all__ = [
    "EVENT_DEPTH",
    "EVERY_SAMPLE_DEPTH",
    "STATE_RELIABILITIES",
    "event_qos",
    "every_sample_qos",
    "latched_qos",
    "newest_state_qos",
]
