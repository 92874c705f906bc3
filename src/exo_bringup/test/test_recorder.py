"""The ROS-free recording core: message definitions, QoS strings, the MCAP bag writer, the
writer thread and loss detection. Every bag written here is read back by independent readers
(the `mcap` package, rosbags, mcap-ros2-support); CDR bytes come from mcap-ros2-support's
encoder, so no rclpy is needed."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest
import yaml
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from exo_bringup import bag as bagmod
from exo_bringup.recorder import (
    DEFINITION_DELIMITER,
    BagExistsError,
    BagWriter,
    MessageDefinitionError,
    RecorderError,
    SequenceGapDetector,
    ThreadedBagWriter,
    WriterStateError,
    duration_dict,
    find_msg_file,
    message_definition,
    metadata_from_record,
    msg_dependencies,
    qos_profile_dict,
    qos_profiles_yaml,
    rosbag2_log_time_ns,
    split_type_name,
    type_description_hash,
    yaml_profiles,
)

ROOT = Path(__file__).resolve().parents[3]


def prefixes() -> list[str]:
    """The ament prefixes of this workspace: AMENT_PREFIX_PATH, else the build's and the venv's."""
    env = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return env + [str(ROOT / "install" / "exo_msgs"), sys.prefix]


@pytest.fixture(autouse=True)
def _ament_path(monkeypatch):
    monkeypatch.setenv("AMENT_PREFIX_PATH", os.pathsep.join(prefixes()))


def sections(definition: str) -> dict:
    """{type: text} of a full definition; the first section under the key ''."""
    parts = definition.split("\n" + DEFINITION_DELIMITER + "\n")
    out = {"": parts[0]}
    for part in parts[1:]:
        header, _, text = part.partition("\n")
        assert header.startswith("MSG: "), header
        out[header[5:]] = text
    return out


# -- message definitions --------------------------------------------------------------------


def test_full_definition_is_the_msg_text_then_each_dependency_once():
    definition = message_definition("exo_msgs/msg/ControllerState")
    parts = sections(definition)
    assert parts[""] == find_msg_file("exo_msgs/ControllerState").read_text()
    assert list(parts) == ["", "std_msgs/Header", "builtin_interfaces/Time"]
    assert parts["std_msgs/Header"] == find_msg_file("std_msgs/msg/Header").read_text()
    assert parts["builtin_interfaces/Time"] == find_msg_file("builtin_interfaces/Time").read_text()
    # JointTrajectory: Header (-> Time) and JointTrajectoryPoint (-> Duration), each once.
    traj = sections(message_definition("trajectory_msgs/msg/JointTrajectory"))
    assert sorted(traj) == sorted(
        [
            "",
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "trajectory_msgs/JointTrajectoryPoint",
            "builtin_interfaces/Duration",
        ]
    )


def test_full_definition_parses_in_an_independent_ros2msg_parser():
    # mcap-ros2-support builds decoders for the top type and every dependency from the text.
    definition = message_definition("diagnostic_msgs/msg/DiagnosticArray")
    decoders = generate_dynamic("diagnostic_msgs/msg/DiagnosticArray", definition)
    assert {"diagnostic_msgs/DiagnosticStatus", "diagnostic_msgs/KeyValue", "std_msgs/Header"} <= set(decoders)
    encode = serialize_dynamic("diagnostic_msgs/msg/DiagnosticArray", definition)["diagnostic_msgs/msg/DiagnosticArray"]
    status = {
        "level": 1,
        "name": "recorder",
        "message": "m",
        "hardware_id": "",
        "values": [{"key": "k", "value": "v"}],
    }
    data = encode({"header": {"stamp": {"sec": 3, "nanosec": 4}, "frame_id": "f"}, "status": [status]})
    decoded = decoders["diagnostic_msgs/msg/DiagnosticArray"](data)
    assert decoded.header.stamp.sec == 3 and decoded.status[0].values[0].value == "v"


def test_dependencies_of_a_package_of_our_own(tmp_path):
    share = tmp_path / "share" / "demo_pkg" / "msg"
    share.mkdir(parents=True)
    (share / "A.msg").write_text(
        "# a comment naming other_pkg/Nope\n"
        "std_msgs/Header header\n"
        "B[] many\n"
        "B[<=3] few\n"
        "string<=5 short  # bounded string\n"
        "int32[4] fixed\n"
        "uint8 CONST = 7\n"
        "demo_pkg/C c\n"
    )
    (share / "B.msg").write_text("C inner\nfloat64 x\n")
    (share / "C.msg").write_text("bool flag\n")
    assert msg_dependencies((share / "A.msg").read_text(), "demo_pkg") == [
        "demo_pkg/B",
        "demo_pkg/C",
        "std_msgs/Header",
    ]
    parts = sections(message_definition("demo_pkg/msg/A", [tmp_path, *prefixes()]))
    # depth first, every type once (C is reached through B before A's own reference).
    assert list(parts) == ["", "demo_pkg/B", "demo_pkg/C", "std_msgs/Header", "builtin_interfaces/Time"]
    (share / "B.msg").write_text("Missing inner\n")
    with pytest.raises(MessageDefinitionError, match="demo_pkg/msg/Missing"):
        message_definition("demo_pkg/msg/A", [tmp_path, *prefixes()])


@pytest.mark.parametrize("bad", ["JointState", "a/b/c/d", "pkg/srv/Thing", "/x", ""])
def test_bad_type_names_are_refused(bad):
    with pytest.raises(MessageDefinitionError):
        split_type_name(bad)


def test_unknown_type_names_the_search_path():
    with pytest.raises(MessageDefinitionError, match="no_such_pkg/msg/Thing"):
        message_definition("no_such_pkg/msg/Thing", [sys.prefix])


# -- QoS ------------------------------------------------------------------------------------


def test_qos_profiles_in_rosbag2_form():
    latched = qos_profile_dict(depth=1000, durability="transient_local", lifespan_ns=10_000_000_000)
    assert latched["lifespan"] == {"sec": 10, "nsec": 0}
    assert latched["deadline"] == {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE
    text = qos_profiles_yaml([latched, qos_profile_dict(reliability="best_effort")])
    assert text.startswith(
        "- history: keep_last\n  depth: 1000\n  reliability: reliable\n  durability: transient_local"
    )
    back = yaml_profiles(text)
    assert back[0] == latched and back[1]["reliability"] == "best_effort"
    assert qos_profiles_yaml([]) == "" and yaml_profiles("") == []
    assert duration_dict(1_500_000_001) == {"sec": 1, "nsec": 500_000_001}
    with pytest.raises(RecorderError):
        duration_dict(-1)
    with pytest.raises(RecorderError):
        yaml_profiles("just a string")


# -- the bag writer -------------------------------------------------------------------------


def encoder(type_name: str):
    return serialize_dynamic(type_name, message_definition(type_name))[type_name]


def write_demo_bag(bag_dir: Path, n: int = 50, **kwargs) -> tuple[BagWriter, list]:
    """Two topics, n messages each, log times 1 ms apart; returns the writer and what was written."""
    writer = BagWriter(bag_dir, **kwargs)
    header = encoder("std_msgs/msg/Header")
    point = encoder("geometry_msgs/msg/Point")
    qos = [qos_profile_dict(depth=7)]
    a = writer.add_topic(
        "/a",
        "std_msgs/msg/Header",
        message_definition("std_msgs/msg/Header"),
        qos,
        type_description_hash("std_msgs/msg/Header"),
    )
    b = writer.add_topic("/b", "geometry_msgs/Point", message_definition("geometry_msgs/Point"), qos)
    written = []
    for k in range(n):
        t = 1_000_000_000 + 1_000_000 * (2 * k)
        data = header({"stamp": {"sec": k, "nanosec": 7}, "frame_id": f"frame{k}"})
        writer.write(a, t, data, t - 5, sequence=k + 1)
        written.append(("/a", t, data))
        data = point({"x": float(k), "y": -1.0, "z": 0.5})
        writer.write(b, t + 1_000_000, data)
        written.append(("/b", t + 1_000_000, data))
    return writer, written


def test_metadata_yaml_is_rebuilt_from_a_record_of_either_form():
    info = {"version": 9, "storage_identifier": "mcap", "relative_file_paths": ["b_0.mcap"]}
    assert metadata_from_record(yaml.safe_dump(info)) == {"rosbag2_bagfile_information": info}
    wrapped = yaml.safe_dump({"rosbag2_bagfile_information": info})  # files of earlier versions
    assert metadata_from_record(wrapped) == {"rosbag2_bagfile_information": info}
    for bad in ("", "[1, 2]", "version: 9"):
        with pytest.raises(ValueError, match="not a rosbag2 BagMetadata"):
            metadata_from_record(bad)


def test_bag_round_trip_through_three_independent_readers(tmp_path):
    bag_dir = tmp_path / "run1"
    writer, written = write_demo_bag(bag_dir)
    meta = writer.close(custom_data={"note": "x"})["rosbag2_bagfile_information"]
    mcap_path = bag_dir / "run1_0.mcap"
    assert sorted(p.name for p in bag_dir.iterdir()) == ["metadata.yaml", "run1_0.mcap"]
    # metadata.yaml: rosbag2 v9 layout, counts and times of what was written.
    on_disk = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert on_disk == meta
    assert (on_disk["version"], on_disk["storage_identifier"], on_disk["relative_file_paths"]) == (
        9,
        "mcap",
        ["run1_0.mcap"],
    )
    assert on_disk["message_count"] == 100
    assert on_disk["starting_time"]["nanoseconds_since_epoch"] == 1_000_000_000
    assert on_disk["duration"]["nanoseconds"] == 2 * 49 * 1_000_000 + 1_000_000
    topics = {t["topic_metadata"]["name"]: t for t in on_disk["topics_with_message_count"]}
    assert topics["/a"]["message_count"] == 50 and topics["/b"]["message_count"] == 50
    assert topics["/a"]["topic_metadata"]["type"] == "std_msgs/msg/Header"
    assert topics["/b"]["topic_metadata"]["type"] == "geometry_msgs/msg/Point"
    assert topics["/a"]["topic_metadata"]["offered_qos_profiles"][0]["depth"] == 7
    assert topics["/a"]["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    assert on_disk["files"][0]["message_count"] == 100 and on_disk["custom_data"] == {"note": "x"}
    # The "rosbag2" record in the .mcap, decoded as rosbag2's MCAP plugin does (MetadataIo::
    # deserialize_metadata: the YAML document is the BagMetadata, no wrapper key): each field
    # of rosbag2's version-9 metadata is there, equal to metadata.yaml's.
    with open(mcap_path, "rb") as f:
        (record,) = [m for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]
    in_file = yaml.safe_load(record.metadata["serialized_metadata"])
    bag_metadata_fields = (
        "version",
        "storage_identifier",
        "duration",
        "starting_time",
        "message_count",
        "topics_with_message_count",
        "compression_format",
        "compression_mode",
        "relative_file_paths",
        "files",
        "custom_data",
        "ros_distro",
    )
    assert set(in_file) == set(bag_metadata_fields)
    for field_name in bag_metadata_fields:
        assert in_file[field_name] == on_disk[field_name], field_name

    # 1. the mcap package: profile, schemas, channel metadata, every record byte for byte.
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == 100
        assert {s.name: s.encoding for s in summary.schemas.values()} == {
            "std_msgs/msg/Header": "ros2msg",
            "geometry_msgs/msg/Point": "ros2msg",
        }
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            assert yaml_profiles(channel.metadata["offered_qos_profiles"])[0]["depth"] == 7
        got = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=True)]
        f.seek(0)
        publish = [m.publish_time for _, c, m in make_reader(f).iter_messages(topics=["/a"])]
    assert got == written
    assert publish == [t - 5 for topic, t, _ in written if topic == "/a"]
    # 2. rosbags (its own MCAP and CDR implementation) reads the folder through metadata.yaml.
    from rosbags.highlevel import AnyReader

    with AnyReader([bag_dir]) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == {"/a": 50, "/b": 50}
        frames = [reader.deserialize(raw, c.msgtype).frame_id for c, _, raw in reader.messages() if c.topic == "/a"]
    assert frames == [f"frame{k}" for k in range(50)]
    # 3. this package's recovery reader walks the same records.
    recovered = [(c.topic, log_t, data) for _, c, log_t, _, _, data in bagmod.recover_records(mcap_path)]
    assert recovered == written


def test_flushed_data_survives_an_unfinished_file_at_every_cut(tmp_path):
    writer, written = write_demo_bag(tmp_path / "live", n=40, chunk_size=10**9)
    writer.flush()  # what the recorder does every flush period
    flushed_size = writer.mcap_path.stat().st_size
    late = encoder("std_msgs/msg/Header")({"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "late"})
    writer.write(1, 9_000_000_000, late)
    writer.flush()
    snapshot = writer.mcap_path.read_bytes()  # the file as a SIGKILL would leave it: no summary, no footer
    assert not bagmod.is_complete(writer.mcap_path)
    for cut in [len(snapshot)] + [flushed_size + d for d in (-1, 0, 1, 50)] + list(range(0, len(snapshot), 997)):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(snapshot[:cut])
        if cut <= 8:  # killed before the first record: nothing, but no error either
            assert list(bagmod.recover_records(part)) == []
            continue
        report = bagmod.RecoveryReport(part, cut)
        got = [(c.topic, log_t, data) for _, c, log_t, _, _, data in bagmod.recover_records(part, report)]
        everything = written + [("/a", 9_000_000_000, late)]
        assert got == everything[: len(got)], f"cut {cut}: not a prefix of what was written"
        if cut >= flushed_size:
            assert len(got) >= len(written), f"cut {cut}: lost flushed messages"
        if cut == len(snapshot):
            assert got == everything
        assert not report.complete
    (tmp_path / "not.mcap").write_bytes(b"PK\x03\x04 a zip file, not MCAP")
    with pytest.raises(bagmod.BagError, match="not an MCAP file"):
        list(bagmod.recover_records(tmp_path / "not.mcap"))
    # mcap's own reader, used non-strictly: iterate until the truncation error.
    part = tmp_path / "cut_end.mcap"
    part.write_bytes(snapshot[: flushed_size + 10])
    seen = []
    with open(part, "rb") as f:
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                seen.append((channel.topic, message.log_time, message.data))
        except Exception:
            pass
    assert seen == written


def test_repair_makes_a_killed_recording_a_complete_bag(tmp_path):
    writer, written = write_demo_bag(tmp_path / "killed", n=30)
    writer.flush()
    snapshot = writer.mcap_path.read_bytes()
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "victim_0.mcap").write_bytes(snapshot[: len(snapshot) - 3])  # the last chunk is incomplete
    meta = bagmod.repair_bag(victim)["rosbag2_bagfile_information"]
    assert bagmod.is_complete(victim / "victim_0.mcap")
    assert (victim / "victim_0.mcap.truncated").is_file()
    from rosbags.highlevel import AnyReader

    with AnyReader([victim]) as reader:
        got = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    assert meta["message_count"] == len(got) > 0
    assert got == sorted(written[: len(got)], key=lambda w: w[1])


def test_writer_refuses_bad_input_without_changing_state(tmp_path):
    existing = tmp_path / "full"
    existing.mkdir()
    (existing / "keep.txt").write_text("precious")
    with pytest.raises(BagExistsError):
        BagWriter(existing)
    assert [p.name for p in existing.iterdir()] == ["keep.txt"]
    with pytest.raises(RecorderError, match="compression"):
        BagWriter(tmp_path / "x", compression="brotli")
    writer, _ = write_demo_bag(tmp_path / "ok", n=2)
    before = writer.message_count
    with pytest.raises(WriterStateError, match="unknown channel"):
        writer.write(99, 1, b"\x00\x01\x00\x00")
    with pytest.raises(RecorderError, match="negative"):
        writer.write(1, -5, b"\x00\x01\x00\x00")
    with pytest.raises(RecorderError, match="bytes"):
        writer.write(1, 5, "not bytes")
    with pytest.raises(RecorderError, match="already registered"):
        writer.add_topic("/a", "std_msgs/msg/Header", message_definition("std_msgs/msg/Header"))
    with pytest.raises(RecorderError, match="fully qualified"):
        writer.add_topic("rel", "std_msgs/msg/Header", message_definition("std_msgs/msg/Header"))
    assert writer.message_count == before and len(writer.topics) == 2
    writer.close()
    with pytest.raises(WriterStateError, match="closed"):
        writer.write(1, 5, b"\x00\x01\x00\x00")


# -- writer thread and loss accounting ------------------------------------------------------


def test_threaded_writer_counts_queue_overflow_per_topic(tmp_path):
    writer = BagWriter(tmp_path / "q")
    header = encoder("std_msgs/msg/Header")
    cid = writer.add_topic("/h", "std_msgs/msg/Header", message_definition("std_msgs/msg/Header"))
    threaded = ThreadedBagWriter(writer, max_queued=5)  # not started: the queue can only fill
    data = header({"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""})
    accepted = [threaded.enqueue(cid, data, 10 + k) for k in range(8)]
    assert accepted == [True] * 5 + [False] * 3
    threaded.note_lost(cid, 4)
    stats = threaded.stats()
    assert (stats.dropped_queue, stats.lost_upstream, stats.dropped, stats.queued) == (3, 4, 7, 5)
    assert stats.per_topic_dropped == {"/h": 7}
    threaded.start()
    meta = threaded.close()["rosbag2_bagfile_information"]
    assert meta["message_count"] == 5 and threaded.stats().written == 5


def test_threaded_writer_flushes_while_running(tmp_path):
    writer = BagWriter(tmp_path / "t", chunk_size=10**9)
    header = encoder("std_msgs/msg/Header")
    cid = writer.add_topic("/h", "std_msgs/msg/Header", message_definition("std_msgs/msg/Header"))
    threaded = ThreadedBagWriter(writer, flush_period_s=0.05)
    threaded.start()
    for k in range(20):
        threaded.enqueue(cid, header({"stamp": {"sec": k, "nanosec": 0}, "frame_id": ""}), 100 + k)
    import time

    deadline = time.monotonic() + 5.0
    found = 0
    while time.monotonic() < deadline and found < 20:
        time.sleep(0.05)
        shutil.copy(writer.mcap_path, tmp_path / "copy.mcap")
        found = sum(1 for _ in bagmod.recover_records(tmp_path / "copy.mcap"))
    assert found == 20, "the writer thread did not flush the chunk within its flush period"
    threaded.close()
    with pytest.raises(RecorderError):
        ThreadedBagWriter(writer, flush_period_s=0.0)


def test_sequence_gaps_count_lost_messages_only():
    gaps = SequenceGapDetector()
    assert [gaps.observe("t", s) for s in (5, 6, 7, 10, 11, 15)] == [0, 0, 0, 2, 0, 3]
    assert gaps.observe("t", 1) == 0  # restarted publisher: numbers start again
    assert gaps.observe("t", 2) == 0
    assert gaps.observe("other", 3) == 0 and gaps.observe("t", None) == 0
    gaps.forget("t")
    assert gaps.observe("t", 9) == 0


def test_log_time_is_the_reception_time_or_sim_time_as_in_rosbag2():
    # rosbag2_transport's recorder (Jazzy): received_timestamp of the message info on wall
    # time, the node clock with use_sim_time; the clock when the middleware gave no stamp.
    received, callback_clock = 1_700_000_000_000_000_000, 1_700_000_000_004_000_000

    def unread():
        raise AssertionError("the clock is read although the reception time is the log time")

    assert rosbag2_log_time_ns(received, unread, use_sim_time=False) == received
    assert rosbag2_log_time_ns(received, lambda: 12_000_000, use_sim_time=True) == 12_000_000
    assert rosbag2_log_time_ns(0, lambda: callback_clock, use_sim_time=False) == callback_clock
