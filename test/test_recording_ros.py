"""Recording, recovery and replay over real DDS between real processes.

A publisher process (peers/synthetic_publisher.py) sends the control topics with analytic
values; the recorder node runs as its own process (`python -m exo_bringup.recorder_node`, the
same code as the `recorder` console script). The bag is then read by independent readers
(rosbags, which also checks every stored definition against its type hash, and
mcap-ros2-support), compared with the formulas, and analysed; a recorder killed with SIGKILL
must leave a file readable up to about its last flush; a replay must reproduce the recorded
timing and drive /clock.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from rosutil import PEERS, Process, python_module, spin_until

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parent.parent
PEER = PEERS / "synthetic_publisher.py"
SRC = ROOT / "src" / "exo_bringup"
# The children run the checked-out sources (the install tree may be older).
CHILD_ENV = {"PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
RATE = 300.0
PUBLISHED_TOPICS = ["/joint_states", "/exo/joint_commands", "/exo/controller_state", "/exo/task/status", "/clock"]
JOINTS = ["shoulder_abduction", "shoulder_flexion", "elbow_flexion"]


class _Peer:
    """The peer module (its formulas are the expected values), imported when first used: it
    needs the built workspace, which the `ros` tests require anyway."""

    def __getattr__(self, name):
        if str(PEERS) not in sys.path:
            sys.path.insert(0, str(PEERS))
        import synthetic_publisher

        return getattr(synthetic_publisher, name)


peer = _Peer()


def recorder(log_dir: Path, bag_dir: Path, name: str = "recorder", *params) -> Process:
    args = ["--ros-args", "-p", f"output_dir:={bag_dir}"]
    for p in params:
        args += ["-p", p]
    return Process(python_module("exo_bringup.recorder_node", *args), name, log_dir, env=CHILD_ENV)


def wait_exit(proc: Process, timeout: float) -> int:
    try:
        return proc.popen.wait(timeout=timeout)
    except Exception:
        raise AssertionError(f"{proc.name} did not finish in {timeout} s:\n{proc.output()}") from None


def k_of(stamp) -> int:
    return round((stamp.sec + 1e-9 * stamp.nanosec - peer.T0) * RATE)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """One recording of a 2 s synthetic run; also listens to the recorder's /diagnostics."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    tmp = tmp_path_factory.mktemp("recording")
    bag_dir = tmp / "bag"
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("diagnostics_listener", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    diagnostics = []
    node.create_subscription(
        DiagnosticArray,
        "/diagnostics",
        lambda m: diagnostics.extend(s for s in m.status if s.name == "recorder"),
        10,
    )
    rec = recorder(tmp, bag_dir)
    pub = Process(
        [sys.executable, PEER, "--rate", RATE, "--duration", 2.0, "--out", tmp / "published.json"], "pub", tmp
    )
    try:
        deadline = time.monotonic() + 60.0
        while pub.alive() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert wait_exit(pub, 5.0) == 0, pub.output()
        end = time.monotonic() + 1.5  # one more diagnostics period after the last message
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    finally:
        code = rec.stop()
        pub.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert code == 0, rec.log_path.read_text(errors="replace")
    return {
        "bag": bag_dir,
        "published": json.loads((tmp / "published.json").read_text())["counts"],
        "recorder_log": rec.log_path.read_text(errors="replace"),
        "publisher_log": pub.log_path.read_text(errors="replace"),
        "diagnostics": diagnostics,
    }


def test_bag_counts_and_metadata_match_what_was_published(recording):
    from mcap.reader import make_reader

    bag = recording["bag"]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert (meta["version"], meta["storage_identifier"], meta["relative_file_paths"]) == (9, "mcap", ["bag_0.mcap"])
    counted = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    with open(bag / "bag_0.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
    channels = {c.topic: c for c in summary.channels.values()}
    in_mcap = {c.topic: summary.statistics.channel_message_counts.get(cid, 0) for cid, c in summary.channels.items()}
    assert counted == in_mcap, "metadata.yaml and the MCAP statistics disagree"
    assert meta["message_count"] == summary.statistics.message_count == sum(in_mcap.values())
    assert meta["starting_time"]["nanoseconds_since_epoch"] == summary.statistics.message_start_time
    assert (
        meta["duration"]["nanoseconds"] == summary.statistics.message_end_time - summary.statistics.message_start_time
    )
    for topic in PUBLISHED_TOPICS:
        assert counted[topic] == recording["published"][topic], f"{topic}: recorded {counted[topic]}"
    # Log times are the middleware's reception times (the recorder runs on wall time): on
    # one host the same clock as the publisher's source stamps, so never before them.
    from exo_bringup.bag import read_raw

    for message in read_raw(bag, PUBLISHED_TOPICS):
        assert message.publish_time_ns <= message.log_time_ns, message.topic
    for topic, channel in channels.items():
        assert channel.message_encoding == "cdr"
        assert summary.schemas[channel.schema_id].encoding == "ros2msg"
        profiles = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        assert profiles and all(p["reliability"] in ("reliable", "best_effort") for p in profiles), topic
        assert channel.metadata["topic_type_hash"].startswith("RIHS01_"), topic
    # /rosout is latched (transient local): the peer's first log line, written before the
    # recorder could match it, reached the bag through the history.
    rosout = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}["/rosout"]
    assert {p["durability"] for p in rosout["offered_qos_profiles"]} == {"transient_local"}
    from exo_bringup.bag import read_messages

    logs = [m.msg for m in read_messages(bag, ["/rosout"])]
    assert any(m.name == "synthetic_publisher" and m.msg == "synthetic publisher started" for m in logs)


def test_independent_decoders_give_the_published_values(recording):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    bag = recording["bag"]
    n = recording["published"]["/exo/controller_state"]
    # rosbags: opening checks each stored full definition against the type hash the publisher's
    # type support announced (RIHS01), so a missing or wrong dependency fails here.
    seen = {"/exo/controller_state": [], "/joint_states": [], "/clock": [], "/exo/task/status": []}
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic in seen]
        for connection, _, raw in reader.messages(connections=connections):
            seen[connection.topic].append(reader.deserialize(raw, connection.msgtype))
    assert [k_of(m.header.stamp) for m in seen["/exo/controller_state"]] == list(range(n))
    for msg in seen["/exo/controller_state"]:
        ref, err, pos, eff = peer.values(k_of(msg.header.stamp), RATE)
        np.testing.assert_allclose(msg.reference_position, ref, rtol=0, atol=1e-15)
        np.testing.assert_allclose(msg.error, err, rtol=0, atol=1e-15)
        np.testing.assert_allclose(msg.position, pos, rtol=0, atol=1e-15)
        np.testing.assert_allclose(msg.effort, eff, rtol=0, atol=1e-15)
        assert (list(msg.joint_names), msg.controller, msg.gravity) == (JOINTS, "fsmc", "partial")
    assert [m.velocity[0] for m in seen["/joint_states"]] == list(range(n))  # the counter: none lost or reordered
    assert [k_of(m.clock) for m in seen["/clock"]] == list(range(n))
    assert [m.state for m in seen["/exo/task/status"]][-1] == "succeeded"
    # mcap-ros2-support decodes every message of every topic (/rosout, /diagnostics too).
    decoded = {}
    with open(bag / "bag_0.mcap", "rb") as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append(msg)
    assert {t: len(v) for t, v in decoded.items()} == {
        t["topic_metadata"]["name"]: t["message_count"]
        for t in yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"][
            "topics_with_message_count"
        ]
        if t["message_count"]
    }
    for a, b in zip(decoded["/exo/controller_state"], seen["/exo/controller_state"], strict=True):
        assert list(a.sliding_surface) == list(b.sliding_surface) and list(a.effort) == list(b.effort)


def test_rmse_recomputed_from_decoded_messages_matches_analyze_bag(recording):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from exo_bringup.analysis import analyze_bag

    bag = recording["bag"]
    states, statuses = [], []
    with open(bag / "bag_0.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages(topics=["/exo/controller_state", "/exo/task/status"]):
            (states if channel.topic == "/exo/controller_state" else statuses).append(msg)

    def stamp(m):
        return m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec

    t = np.array([stamp(m) for m in states])
    error = np.array([list(m.error) for m in states])
    running = [stamp(s) for s in statuses if s.state == "running"]
    end = min(stamp(s) for s in statuses if s.state != "running" and stamp(s) >= running[0])
    window = (t >= running[0]) & (t <= end)
    expected = np.sqrt(np.mean(error[window] ** 2, axis=0))
    report = analyze_bag(bag, seed=11)
    assert report["seed"] == 11 and report["task"] == "synthetic" and report["controller"] == "fsmc"
    assert [report["rmse_rad"][j] for j in JOINTS] == pytest.approx(expected.tolist(), rel=1e-12)
    # 600 samples cover four whole periods of the 2 Hz error: the closed form holds.
    closed = [math.sqrt((0.01 * (j + 1)) ** 2 / 2 + (0.002 * (j + 1)) ** 2) for j in range(3)]
    assert [report["rmse_rad"][j] for j in JOINTS] == pytest.approx(closed, rel=1e-9)
    assert [report["max_abs_error_rad"][j] for j in JOINTS] == pytest.approx(np.max(np.abs(error), axis=0), rel=1e-12)
    effort = np.array([list(m.effort) for m in states])[window]
    tv = np.sum(np.abs(np.diff(effort, axis=0)), axis=0) / (t[window][-1] - t[window][0])
    assert [report["torque_total_variation"][j] for j in JOINTS] == pytest.approx(tv.tolist(), rel=1e-12)
    # phases change at 0.5 s and 1.5 s of the 2 s run: 150, 300 and 150 control cycles
    assert {p: v["samples"] for p, v in report["per_phase"].items()} == {"initial_hold": 150, "reach": 300, "hold": 150}


def test_recorder_reports_its_counts_on_diagnostics_and_when_it_stops(recording):
    meta = yaml.safe_load((recording["bag"] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    final = [line for line in recording["recorder_log"].splitlines() if "messages written" in line]
    assert final, recording["recorder_log"]
    assert f"{meta['message_count']} messages written, 0 dropped" in final[-1]
    assert recording["diagnostics"], "no recorder status on /diagnostics"
    last = {kv.key: kv.value for kv in recording["diagnostics"][-1].values}
    assert recording["diagnostics"][-1].level == b"\x00"
    assert last["messages_dropped"] == "0"
    assert sum(recording["published"].values()) <= int(last["messages_written"]) <= meta["message_count"]
    assert int(last["written /exo/controller_state"]) == recording["published"]["/exo/controller_state"]


def test_a_recorder_killed_with_sigkill_leaves_a_readable_file(tmp_path):
    from mcap.reader import NonSeekingReader

    from exo_bringup import bag as bagmod
    from exo_bringup.analysis import analyze_bag

    bag_dir = tmp_path / "killed"
    rec = recorder(tmp_path, bag_dir, "recorder_killed")
    pub = Process([sys.executable, PEER, "--rate", RATE, "--duration", 12.0], "pub_long", tmp_path)
    try:
        deadline = time.monotonic() + 40.0
        while "subscribers:" not in pub.output() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "subscribers:" in pub.output(), pub.output() + rec.output()
        # The length of the recording before the kill is the test's input (3.5 s: more than
        # two flush periods, so more than 2 s of messages are on disk), not a wait for an event.
        time.sleep(3.5)
        killed_at = time.time_ns()
        os.killpg(rec.popen.pid, signal.SIGKILL)
        rec.popen.wait(timeout=5.0)
    finally:
        pub.stop()
        rec.stop()
    mcap_path = bag_dir / "killed_0.mcap"
    assert not (bag_dir / "metadata.yaml").exists() and not bagmod.is_complete(mcap_path)
    report = bagmod.RecoveryReport(mcap_path, mcap_path.stat().st_size)
    ours = [(c.topic, log_t, data) for _, c, log_t, _, _, data in bagmod.recover_records(mcap_path, report)]
    theirs = []
    with open(mcap_path, "rb") as f:  # mcap's reader, non-strict: keep what comes before the error
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                theirs.append((channel.topic, message.log_time, message.data))
        except Exception:
            pass
    assert ours == theirs, f"recovery readers disagree: {len(ours)} vs {len(theirs)}"
    joint_states = [m for m in ours if m[0] == "/joint_states"]
    last_ns = max(m[1] for m in joint_states)
    print(f"SIGKILL: last recovered message {(killed_at - last_ns) / 1e9:.3f} s before the kill; {report}")
    # flush period 1 s + writer poll + executor lag on a loaded machine (typically 0.5-1 s here)
    assert killed_at - last_ns < 2.0e9, f"lost {(killed_at - last_ns) / 1e9:.2f} s before the kill ({report})"
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    counters = [deserialize_message(m[2], JointState).velocity[0] for m in joint_states]
    assert counters == list(range(int(counters[0]), int(counters[0]) + len(counters))), (
        "a gap inside the recovered part"
    )
    assert len(counters) > 2.0 * RATE
    # repaired, it is a complete bag again, and the analysis runs on the truncated one directly
    meta = bagmod.repair_bag(bag_dir)["rosbag2_bagfile_information"]
    assert meta["message_count"] == len(ours) and bagmod.is_complete(mcap_path)
    from rosbags.highlevel import AnyReader

    with AnyReader([bag_dir]) as reader:
        assert sum(c.msgcount for c in reader.connections) == len(ours)
    (bag_dir / "metadata.yaml").unlink()
    mcap_path.unlink()
    (bag_dir / "killed_0.mcap.truncated").rename(mcap_path)
    result = analyze_bag(bag_dir)
    assert result["recovered_from_truncated_file"] and result["window"]["samples"] > 2 * RATE


def test_replay_reproduces_the_recorded_timing_and_drives_clock(recording, ros_node, tmp_path):
    from rclpy.qos import QoSProfile
    from rosgraph_msgs.msg import Clock

    from exo_bringup.bag import read_raw
    from exo_msgs.msg import ControllerState, TaskStatus

    topics = ["/exo/controller_state", "/exo/task/status"]
    rate = 2.0
    received = {t: [] for t in topics}
    clocks = []
    for topic, msg_type in zip(topics, [ControllerState, TaskStatus], strict=True):
        ros_node.create_subscription(
            msg_type,
            topic,
            lambda data, info, t=topic: received[t].append((info["received_timestamp"], data)),
            QoSProfile(depth=1000),
            raw=True,
        )
    ros_node.create_subscription(Clock, "/clock", lambda m, info: clocks.append((info["received_timestamp"], m)), 100)
    recorded = {t: [(m.log_time_ns, m.data) for m in read_raw(recording["bag"], [t])] for t in topics}
    replay = Process(
        python_module(
            "exo_bringup.replay", recording["bag"], "--rate", rate, "--topics", *topics, "--wait-for-subscribers", 20
        ),
        "replay",
        tmp_path,
        env=CHILD_ENV,
    )
    try:
        done = spin_until(
            ros_node, lambda: all(len(received[t]) == len(recorded[t]) for t in topics) and not replay.alive(), 40.0
        )
    finally:
        code = replay.stop()
    log = replay.log_path.read_text(errors="replace")
    assert done and code == 0, f"{ {t: len(v) for t, v in received.items()} }\n{log}"
    assert "replayed" in log
    residuals = []
    t0_rec = min(recorded[t][0][0] for t in topics)
    t0_rx = min(received[t][0][0] for t in topics)
    for topic in topics:
        assert [d for _, d in received[topic]] == [d for _, d in recorded[topic]], f"{topic}: bytes differ"
        for (rx, _), (log_ns, _) in zip(received[topic], recorded[topic], strict=True):
            residuals.append(((rx - t0_rx) - (log_ns - t0_rec) / rate) / 1e9)
    residuals = np.abs(np.array(residuals) - np.median(residuals))
    # The rate over the last three quarters of the messages: the first ones can come late,
    # most likely in one burst when this reader's side of the DDS match completes after the
    # replay saw it and reliable repair delivers what it missed (once beside two CPU burners:
    # a span of 0.919 s for 1.000 s over all messages).
    first = len(recorded[topics[0]]) // 4
    span_rec = (recorded[topics[0]][-1][0] - recorded[topics[0]][first][0]) / 1e9 / rate
    span_rx = (received[topics[0]][-1][0] - received[topics[0]][first][0]) / 1e9
    print(
        f"replay timing residuals: median {np.median(residuals) * 1e3:.2f} ms, "
        f"p95 {np.percentile(residuals, 95) * 1e3:.2f} ms, max {residuals.max() * 1e3:.2f} ms; "
        f"span {span_rx:.4f} s for {span_rec:.4f} s"
    )
    # Tolerances fit a 2-core machine shared with other jobs (seen: load 9, median 30 ms); an idle
    # machine gives a median near 1 ms and a p95 near 6 ms. A replay that ignored the timing would
    # be off by up to the whole span (1 s), one at the wrong rate fails the span check.
    assert span_rx == pytest.approx(span_rec, rel=0.08), "replay not at the requested rate"
    assert np.median(residuals) < 0.05 and np.percentile(residuals, 95) < 0.2, (
        f"timing off: median {np.median(residuals) * 1e3:.1f} ms, p95 {np.percentile(residuals, 95) * 1e3:.1f} ms"
    )
    # /clock: the bag's time line, advancing `rate` bag-seconds per wall second
    assert len(clocks) > 20
    values = np.array([m.clock.sec + 1e-9 * m.clock.nanosec for _, m in clocks])
    wall = np.array([rx for rx, _ in clocks]) / 1e9
    assert np.all(np.diff(values) >= 0)
    assert values[0] >= t0_rec / 1e9 - 1e-6 and values[-1] <= max(r[-1][0] for r in recorded.values()) / 1e9 + 0.05
    slope = np.polyfit(wall - wall[0], values - values[0], 1)[0]
    assert slope == pytest.approx(rate, rel=0.05)


def test_the_recorder_refuses_bad_parameters_and_an_occupied_folder(tmp_path):
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "old_0.mcap").write_bytes(b"precious")
    procs = [
        recorder(tmp_path, occupied, "rec_occupied"),
        recorder(tmp_path, tmp_path / "never", "rec_bad_flush", "flush_period_s:=0.0"),
        recorder(tmp_path, tmp_path / "never2", "rec_bad_compression", "compression:=brotli"),
    ]
    codes = [wait_exit(p, 30.0) for p in procs]
    logs = [p.log_path.read_text(errors="replace") for p in procs]
    for p in procs:
        p.stop()
    assert codes == [1, 1, 1], logs
    assert "exists and is not an empty folder" in logs[0]
    assert "flush_period_s must be positive" in logs[1] and "compression must be one of" in logs[2]
    assert [f.name for f in occupied.iterdir()] == ["old_0.mcap"] and (
        occupied / "old_0.mcap"
    ).read_bytes() == b"precious"
    assert not (tmp_path / "never").exists() and not (tmp_path / "never2").exists()


def test_a_stopped_recorder_takes_what_its_subscriptions_still_hold(ros_node, tmp_path):
    """SIGINT ends the recording, not the node at once: messages that reached the recorder's
    process but were not taken yet (here: published while it was suspended, as a recorder
    starved by a real-time loop is) are still written. Without the drain the signal would shut
    the context down and the bag would hold none of them."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    # 100 JointStates: about 100 kB of datagrams, inside even a system-default socket
    # buffer (208 KiB), so none needs a repair (which comes only with the 3 s heartbeat).
    count = 100
    topic = "/drain_probe/joint_states"
    bag_dir = tmp_path / "bag"
    rec = recorder(tmp_path, bag_dir, "rec_drain", f"topics:=['{topic}']", "discovery_period_s:=0.1")
    pub = ros_node.create_publisher(JointState, topic, QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    try:
        # 30 s: the recorder's start-up and one graph poll on a loaded machine
        assert spin_until(ros_node, lambda: pub.get_subscription_count() > 0, 30.0), rec.output()
        rec.popen.send_signal(signal.SIGSTOP)
        for k in range(count):
            pub.publish(JointState(name=JOINTS, position=[0.0] * 3, velocity=[float(k)] * 3, effort=[0.0] * 3))
        rec.popen.send_signal(signal.SIGINT)
        rec.popen.send_signal(signal.SIGCONT)
        assert wait_exit(rec, 30.0) == 0, rec.output()
    finally:
        rec.popen.send_signal(signal.SIGCONT)
        rec.stop()
    log = rec.log_path.read_text(errors="replace")
    info = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert counts.get(topic) == count, (counts, log)
    # The signal's handler runs in the main thread at the first bytecode after the wait that
    # the resumed process returns from, so at most one message is taken before it.
    took = re.search(r"took (\d+) messages still held after the stop signal", log)
    assert took is not None and int(took.group(1)) >= count - 1, log
