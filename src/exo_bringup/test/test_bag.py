"""Reading bags back: rclpy and schema deserialization agree with what rclpy serialized, the
numpy views reorder joints and refuse malformed arrays, truncated files need recovery."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

from exo_bringup import bag as bagmod
from exo_bringup.recorder import BagWriter, message_definition, qos_profile_dict

pytestmark = pytest.mark.ros

JOINTS = ["shoulder_abduction", "shoulder_flexion", "elbow_flexion"]


def _stamp(msg, t: float) -> None:
    msg.header.stamp.sec = int(math.floor(t))
    msg.header.stamp.nanosec = int(round((t - math.floor(t)) * 1e9))


def controller_state(k: int, names=JOINTS, **overrides):
    from exo_msgs.msg import ControllerState

    msg = ControllerState(joint_names=list(names), controller="pd", gravity="full", safety_state="ok")
    for i, field in enumerate(bagmod.CONTROLLER_STATE_FIELDS):
        # value = 100 * field index + 10 * joint position in JOINTS + k / 1000 (joint-identifying)
        setattr(msg, field, [100.0 * i + 10.0 * JOINTS.index(n) + k / 1000.0 for n in names])
    for key, value in overrides.items():
        setattr(msg, key, value)
    _stamp(msg, 50.0 + 0.002 * k)
    return msg


def write_bag(path, messages, chunk_size=256 * 1024):
    """messages: (topic, log_ns, rclpy message); serialized with rclpy, one channel per topic."""
    from rclpy.serialization import serialize_message

    writer = BagWriter(path, chunk_size=chunk_size)
    channels = {}
    for topic, log_ns, msg in messages:
        type_name = type(msg).__module__.split(".")[0] + "/msg/" + type(msg).__name__
        if topic not in channels:
            channels[topic] = writer.add_topic(topic, type_name, message_definition(type_name), [qos_profile_dict()])
        writer.write(channels[topic], log_ns, serialize_message(msg), log_ns)
    writer.close()
    return path


def test_rclpy_and_schema_decoders_return_what_was_serialized(tmp_path):
    from sensor_msgs.msg import JointState

    from exo_msgs.msg import TaskStatus

    js = JointState(name=JOINTS, position=[0.1, 0.2, 0.3], velocity=[1.0, 2.0, 3.0], effort=[-1.5, 0.0, 2.5])
    _stamp(js, 12.25)
    status = TaskStatus(task="drinking", phase="to_mouth", phase_index=3, progress=0.5, state="running")
    sent = [("/exo/controller_state", 10 + k, controller_state(k)) for k in range(5)]
    sent += [("/joint_states", 100, js), ("/exo/task/status", 101, status)]
    path = write_bag(tmp_path / "b", sent)
    for decoder in ("rclpy", "schema"):
        got = list(bagmod.read_messages(path, decoder=decoder))
        assert [(m.topic, m.log_time_ns) for m in got] == [(t, n) for t, n, _ in sent]
        for (_, _, msg), m in zip(sent, got, strict=True):
            assert m.type_name == type(msg).__module__.split(".")[0] + "/msg/" + type(msg).__name__
            if decoder == "rclpy":
                assert m.msg == msg
            else:  # a dynamic class: compare field by field
                for field in msg.get_fields_and_field_types():
                    want, have = getattr(msg, field), getattr(m.msg, field)
                    if field == "header":
                        assert (have.stamp.sec, have.stamp.nanosec) == (want.stamp.sec, want.stamp.nanosec)
                    elif isinstance(want, str | int | float):
                        assert have == pytest.approx(want)
                    else:
                        assert list(have) == pytest.approx(list(want))
    raw = list(bagmod.read_raw(path, topics=["/joint_states"]))
    from rclpy.serialization import serialize_message

    assert len(raw) == 1 and raw[0].data == serialize_message(js) and raw[0].type_name == "sensor_msgs/msg/JointState"
    with pytest.raises(bagmod.BagError, match="decoder"):
        list(bagmod.read_messages(path, decoder="magic"))


def test_controller_state_arrays_reorder_joints_and_mark_missing_fields(tmp_path):
    reordered = ["elbow_flexion", "shoulder_abduction", "shoulder_flexion"]
    msgs = [controller_state(0), controller_state(1, names=reordered), controller_state(2, reference_velocity=[])]
    msgs[0], msgs[2] = msgs[2], msgs[0]  # out of stamp order in the file
    path = write_bag(tmp_path / "c", [("/exo/controller_state", 10 + k, m) for k, m in enumerate(msgs)])
    series = bagmod.controller_state_arrays(path, joint_names=JOINTS)
    assert series.t.tolist() == pytest.approx([50.0, 50.002, 50.004])
    for i, field in enumerate(bagmod.CONTROLLER_STATE_FIELDS):
        want = np.array([[100.0 * i + 10.0 * j + k / 1000.0 for j in range(3)] for k in range(3)])
        if field == "reference_velocity":
            want[2] = np.nan
        np.testing.assert_allclose(series.fields[field], want, err_msg=field)
    assert series.controller.tolist() == ["pd"] * 3 and series.gravity.tolist() == ["full"] * 3

    bad = write_bag(tmp_path / "bad", [("/exo/controller_state", 1, controller_state(0, error=[1.0, 2.0]))])
    with pytest.raises(bagmod.BagError, match="error"):
        bagmod.controller_state_arrays(bad)
    missing = write_bag(tmp_path / "missing", [("/exo/controller_state", 1, controller_state(0, names=JOINTS[:2]))])
    with pytest.raises(bagmod.BagError, match=r"lack \[.elbow_flexion.\]"):
        bagmod.controller_state_arrays(missing, joint_names=JOINTS)
    with pytest.raises(bagmod.BagError, match="no /exo/controller_state"):
        bagmod.controller_state_arrays([])


def test_task_status_and_joint_state_arrays(tmp_path):
    from sensor_msgs.msg import JointState

    from exo_msgs.msg import TaskStatus

    sent = []
    for k in range(4):
        s = TaskStatus(task="eating", phase=f"p{k // 2}", phase_index=k // 2, progress=k / 4, elapsed=k * 0.5)
        s.state = "running"
        _stamp(s, 3.0 + 0.5 * k)
        sent.append(("/exo/task/status", k, s))
        js = JointState(
            name=JOINTS[::-1], position=[3.0 + k, 2.0 + k, 1.0 + k], velocity=[0.0] * 3, effort=[9.0, 8.0, 7.0]
        )
        _stamp(js, 3.0 + 0.5 * k)
        sent.append(("/joint_states", k, js))
    path = write_bag(tmp_path / "s", sent)
    status = bagmod.task_status_arrays(path)
    assert status.phase.tolist() == ["p0", "p0", "p1", "p1"]
    assert status.phase_index.tolist() == [0, 0, 1, 1] and status.t.tolist() == [3.0, 3.5, 4.0, 4.5]
    assert status.progress.tolist() == pytest.approx([0, 0.25, 0.5, 0.75])
    joints = bagmod.joint_state_arrays(path, joint_names=JOINTS)
    np.testing.assert_allclose(joints.position[:, 0], [1.0, 2.0, 3.0, 4.0])  # reordered by name
    np.testing.assert_allclose(joints.effort[0], [7.0, 8.0, 9.0])


def test_truncated_bags_need_recovery_and_missing_bags_are_named(tmp_path):
    sent = [("/exo/controller_state", 10 + k, controller_state(k)) for k in range(200)]
    path = write_bag(tmp_path / "full", sent, chunk_size=4096)
    cut = tmp_path / "cut"
    cut.mkdir()
    data = (path / "full_0.mcap").read_bytes()
    (cut / "cut_0.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(bagmod.TruncatedBagError):
        list(bagmod.read_raw(cut, recover=False))
    recovered = list(bagmod.read_messages(cut))
    assert 0 < len(recovered) < 200
    assert [m.msg for m in recovered] == [m for _, _, m in sent[: len(recovered)]]
    with pytest.raises(bagmod.BagError, match="no bag"):
        list(bagmod.read_raw(tmp_path / "nowhere"))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(bagmod.BagError, match="no .mcap"):
        list(bagmod.read_raw(empty))
    shutil.rmtree(cut)


def test_a_stack_topic_is_found_in_the_root_or_in_its_one_namespace():
    assert bagmod.stack_topic({"/exo/controller_state", "/left/exo/controller_state"}, "exo/controller_state") == (
        "/exo/controller_state"
    )
    assert bagmod.stack_topic({"/left/exo/controller_state", "/rosout"}, "exo/controller_state") == (
        "/left/exo/controller_state"
    )
    assert bagmod.stack_topic({"/rosout"}, "exo/controller_state") == "/exo/controller_state"
    with pytest.raises(bagmod.BagError, match="several namespaces"):
        bagmod.stack_topic({"/left/exo/controller_state", "/right/exo/controller_state"}, "exo/controller_state")
