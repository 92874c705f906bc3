"""Reading rosbag2 MCAP bags back: raw records, deserialized messages, numpy arrays, recovery.

    read_raw(path)        -> RawMessage(topic, type_name, log_time_ns, publish_time_ns, data, sequence)
    read_messages(path)   -> BagMessage(topic, type_name, log_time_ns, publish_time_ns, msg)
    controller_state_arrays(path) / task_status_arrays(path) / joint_state_arrays(path)

`path` is a bag folder (metadata.yaml and/or *.mcap) or one .mcap file. A complete file is read
through its index in log-time order (the `mcap` package). A file without its summary (the
recorder was killed) is read by this module's own recovery reader, which walks the records from
the start, keeps every complete record and every chunk whose CRC checks, and stops at the first
incomplete record; `repair_bag` turns such a folder back into a complete bag with metadata.yaml.

Deserialization: `decoder="rclpy"` uses rclpy.serialization.deserialize_message with the
generated message class (the real ROS path, needs the workspace sourced); `decoder="schema"`
decodes from the definition stored in the bag with mcap-ros2-support (ROS-free: works on a
laptop without the message packages); `"auto"` (default) takes rclpy when the type imports, the
stored schema otherwise. Either gives objects with the message's attribute names.

The numpy helpers take time from each message's header.stamp (s, float64), which is the time
the data describes (sim time in simulation), not when the recorder received it.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from exo_control.controller import CONTROLLER_STATE_FIELDS
from exo_planning.robot_model import JointOrderError, joint_order

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 1, 2, 3, 4, 5, 6, 15


class BagError(Exception):
    """A bag cannot be read as asked (missing, not MCAP, truncated when recovery is off, ...)."""


class TruncatedBagError(BagError):
    """The MCAP file has no summary/footer (recording interrupted) and recovery was not allowed."""


@dataclass(frozen=True)
class RawMessage:
    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    sequence: int = 0


@dataclass(frozen=True)
class BagMessage:
    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    msg: object


@dataclass
class RecoveryReport:
    """What the recovery reader found in one file."""

    path: Path
    file_bytes: int
    bytes_used: int = 0
    messages: int = 0
    chunks: int = 0
    bad_chunks: int = 0
    complete: bool = False
    stop_reason: str = ""


@dataclass
class _Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class _Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# Files of a bag
# --------------------------------------------------------------------------------------------


def mcap_files(path) -> list[Path]:
    """The MCAP files of a bag folder (metadata.yaml order, else sorted *.mcap) or of one file."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise BagError(f"no bag at {path}")
    meta = read_metadata(path)
    if meta is not None:
        files = [path / rel for rel in meta.get("relative_file_paths", [])]
        if files and all(f.is_file() for f in files):
            return files
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path} holds no .mcap file")
    return files


def read_metadata(path) -> dict | None:
    """rosbag2_bagfile_information of the folder's metadata.yaml, or None when there is none."""
    path = Path(path)
    meta_path = (path if path.is_dir() else path.parent) / "metadata.yaml"
    if not meta_path.is_file():
        return None
    try:
        data = yaml.safe_load(meta_path.read_text())
        return data["rosbag2_bagfile_information"]
    except (yaml.YAMLError, KeyError, TypeError) as exc:
        raise BagError(f"{meta_path} is not rosbag2 metadata: {exc}") from None


def is_complete(mcap_path) -> bool:
    """True when the file ends with the MCAP footer and magic (it was finished cleanly)."""
    mcap_path = Path(mcap_path)
    size = mcap_path.stat().st_size
    footer_record = 1 + 8 + 20  # opcode, length, summary_start u64, summary_offset_start u64, crc u32
    if size < 2 * len(MCAP_MAGIC) + footer_record:
        return False
    with open(mcap_path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        f.seek(size - len(MCAP_MAGIC) - footer_record)
        tail = f.read()
    return head == MCAP_MAGIC and tail[-len(MCAP_MAGIC) :] == MCAP_MAGIC and tail[0] == _OP_FOOTER


# --------------------------------------------------------------------------------------------
# The recovery reader (own implementation of MCAP record framing)
# --------------------------------------------------------------------------------------------


class _Cursor:
    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf, pos: int = 0, end: int | None = None):
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    def take(self, n: int):
        if n < 0 or self.pos + n > self.end:
            raise EOFError
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return struct.unpack("<H", self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack("<I", self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack("<Q", self.take(8))[0]

    def string(self) -> str:
        return bytes(self.take(self.u32())).decode("utf-8")

    def string_map(self) -> dict:
        end = self.pos + self.u32()
        if end > self.end:
            raise EOFError
        out = {}
        while self.pos < end:
            key = self.string()
            out[key] = self.string()
        return out


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    raise BagError(f"unsupported chunk compression {compression!r}")


def _records(buf, start: int, end: int):
    """(opcode, content cursor) of each complete record in buf[start:end]; stops at an incomplete one."""
    pos = start
    while pos + 9 <= end:
        opcode = buf[pos]
        (length,) = struct.unpack_from("<Q", buf, pos + 1)
        body = pos + 9
        if body + length > end:
            return pos, "incomplete record at the end"
        yield opcode, _Cursor(buf, body, body + length)
        pos = body + length
    return pos, "end of data" if pos == end else "incomplete record header at the end"


def recover_records(mcap_path, report: RecoveryReport | None = None):
    """Yield (schema, channel, log_time, publish_time, sequence, data) of every message that can be
    recovered from an MCAP file, complete or truncated, in file order. Fills `report`."""
    mcap_path = Path(mcap_path)
    report = report if report is not None else RecoveryReport(mcap_path, mcap_path.stat().st_size)
    with open(mcap_path, "rb") as f:
        if report.file_bytes <= len(MCAP_MAGIC):
            head = f.read()
            if not MCAP_MAGIC.startswith(head):
                raise BagError(f"{mcap_path} is not an MCAP file (bad magic)")
            report.stop_reason = "the file ends before its first record"  # killed right at the start
            return
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        gen = None
        try:
            if buf[: len(MCAP_MAGIC)] != MCAP_MAGIC:
                raise BagError(f"{mcap_path} is not an MCAP file (bad magic)")
            schemas: dict[int, _Schema] = {}
            channels: dict[int, _Channel] = {}
            report.bytes_used = len(MCAP_MAGIC)

            def handle(opcode, cur):
                if opcode == _OP_SCHEMA:
                    sid = cur.u16()
                    schemas[sid] = _Schema(sid, cur.string(), cur.string(), bytes(cur.take(cur.u32())))
                elif opcode == _OP_CHANNEL:
                    cid = cur.u16()
                    channels[cid] = _Channel(cid, cur.u16(), cur.string(), cur.string(), cur.string_map())
                elif opcode == _OP_MESSAGE:
                    cid, seq, log_t, pub_t = struct.unpack("<HIQQ", cur.take(22))
                    channel = channels.get(cid)
                    if channel is None:
                        return None  # a message whose channel record was lost: unusable
                    data = bytes(cur.take(cur.end - cur.pos))
                    return (schemas.get(channel.schema_id), channel, log_t, pub_t, seq, data)
                return None

            gen = _records(buf, len(MCAP_MAGIC), len(buf))
            while True:
                try:
                    opcode, cur = next(gen)
                except StopIteration as stop:
                    _, reason = stop.value
                    report.stop_reason = reason
                    return
                record_end = cur.end
                try:
                    if opcode == _OP_CHUNK:
                        _start, _end, size, crc = struct.unpack("<QQQI", cur.take(28))
                        compression = cur.string()
                        data = cur.take(cur.u64())
                        try:
                            raw = _decompress(compression, data, size)
                        except Exception:
                            raw = None
                        if raw is None or len(raw) != size or (crc and zlib.crc32(raw) != crc):
                            report.bad_chunks += 1
                        else:
                            report.chunks += 1
                            inner = _records(raw, 0, len(raw))
                            for op, icur in inner:
                                found = handle(op, icur)
                                if found is not None:
                                    report.messages += 1
                                    yield found
                    elif opcode in (_OP_DATA_END, _OP_FOOTER):
                        report.bytes_used = record_end
                        report.complete = opcode == _OP_FOOTER or is_complete(mcap_path)
                        report.stop_reason = "data end"
                        return
                    else:
                        found = handle(opcode, cur)
                        if found is not None:
                            report.messages += 1
                            yield found
                except (EOFError, UnicodeDecodeError, struct.error):
                    report.stop_reason = f"malformed record (opcode {opcode}) at byte {cur.pos}"
                    return
                report.bytes_used = record_end
        finally:
            if gen is not None:
                gen.close()
            del gen
            buf.close()


# --------------------------------------------------------------------------------------------
# Raw and deserialized messages
# --------------------------------------------------------------------------------------------


def _indexed_records(mcap_path, topics):
    from mcap.reader import make_reader

    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            yield (schema, channel, message.log_time, message.publish_time, message.sequence, message.data)


def _file_records(mcap_path, topics, recover):
    complete = is_complete(mcap_path)
    if not complete and recover is False:
        raise TruncatedBagError(f"{mcap_path} was not finished (no footer); read it with recover=True")
    if complete and recover is not True:
        yield from _indexed_records(mcap_path, topics)
        return
    for record in recover_records(mcap_path):
        if topics is None or record[1].topic in topics:
            yield record


def read_raw(path, topics=None, *, recover="auto"):
    """Every message of the bag as RawMessage (serialized CDR bytes), in log-time order per file.

    topics: an iterable of topic names to keep (None: all). recover: "auto" reads a truncated
    file with the recovery reader, False raises TruncatedBagError for it, True always uses the
    recovery reader (file order).
    """
    topics = None if topics is None else set(topics)
    for mcap_path in mcap_files(path):
        for schema, channel, log_t, pub_t, seq, data in _file_records(mcap_path, topics, recover):
            yield RawMessage(channel.topic, schema.name if schema else "", log_t, pub_t, data, seq)


class _Decoders:
    """Deserializers per type: rclpy with the generated class, or the stored schema."""

    def __init__(self, mode: str):
        if mode not in ("auto", "rclpy", "schema"):
            raise BagError(f"decoder must be auto, rclpy or schema, got {mode!r}")
        self.mode = mode
        self._cache: dict = {}
        self._schema_factory = None

    def _rclpy(self, type_name: str):
        from rclpy.serialization import deserialize_message

        from exo_bringup.recorder import import_message_class

        cls = import_message_class(type_name)
        return lambda data: deserialize_message(data, cls)

    def _schema(self, schema):
        if self._schema_factory is None:
            from mcap_ros2.decoder import DecoderFactory

            self._schema_factory = DecoderFactory()
        from mcap.records import Schema

        record = Schema(id=schema.id, name=schema.name, encoding=schema.encoding, data=schema.data)
        decoder = self._schema_factory.decoder_for("cdr", record)
        if decoder is None:
            raise BagError(f"no decoder for schema {schema.name} ({schema.encoding})")
        return decoder

    def get(self, schema):
        key = (schema.name, schema.encoding, schema.data)
        decoder = self._cache.get(key)
        if decoder is None:
            if self.mode == "schema":
                decoder = self._schema(schema)
            elif self.mode == "rclpy":
                decoder = self._rclpy(schema.name)
            else:
                try:
                    decoder = self._rclpy(schema.name)
                except Exception:
                    decoder = self._schema(schema)
            self._cache[key] = decoder
        return decoder


def read_messages(path, topics=None, *, decoder: str = "auto", recover="auto"):
    """Every message of the bag deserialized, as BagMessage(topic, type_name, log/publish ns, msg)."""
    decoders = _Decoders(decoder)
    topics = None if topics is None else set(topics)
    for mcap_path in mcap_files(path):
        for schema, channel, log_t, pub_t, _seq, data in _file_records(mcap_path, topics, recover):
            if schema is None:
                raise BagError(f"{channel.topic} in {mcap_path} has no schema; cannot deserialize")
            msg = decoders.get(schema)(data)
            yield BagMessage(channel.topic, schema.name, log_t, pub_t, msg)


def bag_summary(path) -> dict:
    """{topic: {"type", "count", "offered_qos_profiles" (YAML string)}} counted from the files."""
    out: dict = {}
    for mcap_path in mcap_files(path):
        if is_complete(mcap_path):
            from mcap.reader import make_reader

            with open(mcap_path, "rb") as f:
                summary = make_reader(f).get_summary()
            counts = summary.statistics.channel_message_counts if summary and summary.statistics else {}
            for cid, channel in (summary.channels if summary else {}).items():
                schema = summary.schemas.get(channel.schema_id)
                entry = out.setdefault(
                    channel.topic,
                    {
                        "type": schema.name if schema else "",
                        "count": 0,
                        "offered_qos_profiles": channel.metadata.get("offered_qos_profiles", ""),
                    },
                )
                entry["count"] += int(counts.get(cid, 0))
        else:
            for schema, channel, *_ in recover_records(mcap_path):
                entry = out.setdefault(
                    channel.topic,
                    {
                        "type": schema.name if schema else "",
                        "count": 0,
                        "offered_qos_profiles": channel.metadata.get("offered_qos_profiles", ""),
                    },
                )
                entry["count"] += 1
    return out


def stack_topic(recorded, name: str) -> str:
    """The recorded name of a stack's topic given relative (e.g. "exo/controller_state").

    recorded: the bag's topic names (bag_summary's keys do). A stack in the root namespace
    records "/name"; one started with a namespace records "/NS/name". The root one is taken
    when present, else the only namespaced one; several namespaces raise BagError, which
    names them. "/name" comes back when the bag has none (the caller says it is missing)."""
    name = name.lstrip("/")
    if "/" + name in recorded:
        return "/" + name
    found = sorted(topic for topic in recorded if topic.endswith("/" + name))
    if len(found) > 1:
        raise BagError(f"{name} was recorded in several namespaces ({', '.join(found)}); analyse one stack per bag")
    return found[0] if found else "/" + name


def repair_bag(path) -> dict:
    """Make an interrupted recording a complete bag again (as `ros2 bag reindex` would, and more).

    Every message the recovery reader finds is rewritten into a complete MCAP file of the same
    name (indexes, summary, footer) and metadata.yaml is written; the damaged original is kept
    beside it as <name>.truncated. Returns the new metadata. A complete bag is left alone (its
    metadata.yaml is written if missing).
    """
    from exo_bringup.recorder import BagWriter, bag_metadata, write_metadata_yaml, yaml_profiles

    path = Path(path)
    if not path.is_dir():
        raise BagError(f"repair_bag needs a bag folder, got {path}")
    files = mcap_files(path)
    if len(files) != 1:
        raise BagError(f"repair_bag handles one-file bags; {path} has {len(files)}")
    original = files[0]
    if is_complete(original):
        meta = read_metadata(path)
        if meta is not None:
            return {"rosbag2_bagfile_information": meta}
        topics, start, end, total = [], None, None, 0
        from exo_bringup.recorder import TopicRecord

        for i, (topic, info) in enumerate(sorted(bag_summary(path).items())):
            topics.append(
                TopicRecord(topic, info["type"], i + 1, yaml_profiles(info["offered_qos_profiles"]), "", info["count"])
            )
            total += info["count"]
        for m in read_raw(path):
            start = m.log_time_ns if start is None else min(start, m.log_time_ns)
            end = m.log_time_ns if end is None else max(end, m.log_time_ns)
        metadata = bag_metadata(
            relative_file=original.name, topics=topics, start_ns=start or 0, end_ns=end or 0, message_count=total
        )
        write_metadata_yaml(path, metadata)
        return metadata
    damaged = original.with_name(original.name + ".truncated")
    original.rename(damaged)
    staging = path / ".repair"
    writer = BagWriter(staging)
    channels: dict = {}
    for schema, channel, log_t, pub_t, seq, data in recover_records(damaged):
        key = (channel.topic, schema.name if schema else "")
        cid = channels.get(key)
        if cid is None:
            if schema is None:
                continue
            cid = writer.add_topic(
                channel.topic,
                schema.name,
                schema.data.decode(),
                yaml_profiles(channel.metadata.get("offered_qos_profiles", "")),
                channel.metadata.get("topic_type_hash", ""),
            )
            channels[key] = cid
        writer.write(cid, log_t, data, pub_t, seq)
    writer.close(custom_data={"repaired_from": damaged.name})
    (staging / writer.relative_file).rename(original)
    metadata = writer.current_metadata(custom_data={"repaired_from": damaged.name})
    metadata["rosbag2_bagfile_information"]["relative_file_paths"] = [original.name]
    metadata["rosbag2_bagfile_information"]["files"][0]["path"] = original.name
    write_metadata_yaml(path, metadata)
    (staging / "metadata.yaml").unlink()
    staging.rmdir()
    return metadata


# --------------------------------------------------------------------------------------------
# numpy views of the control topics
# --------------------------------------------------------------------------------------------


def stamp_s(header) -> float:
    """header.stamp as float seconds."""
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def _messages_of(source, topic: str):
    if isinstance(source, str | Path):
        return [m.msg for m in read_messages(source, [topic])]
    return [m.msg if isinstance(m, BagMessage) else m for m in source]


def _per_joint(values, order, names, what: str) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return np.full(len(order), np.nan)
    if values.shape != (len(names),):
        raise BagError(f"{what} has {values.size} values for {len(names)} joints")
    return values[order]


@dataclass
class ControllerStateSeries:
    """exo_msgs/ControllerState over time: t (N,) s; fields[name] (N, J) in joint_names order."""

    t: np.ndarray
    joint_names: tuple
    fields: dict
    controller: np.ndarray
    gravity: np.ndarray
    safety_state: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)


def _joint_order(names, reference, what: str):
    try:
        return joint_order(names, reference)
    except JointOrderError as exc:
        raise BagError(f"{what}: {exc}") from None


def controller_state_arrays(source, topic: str = "/exo/controller_state", joint_names=None) -> ControllerStateSeries:
    """ControllerState messages (a bag path or an iterable of messages) as numpy arrays.

    Joint order: joint_names if given, else the first message's. Empty arrays in a message
    become NaN; a wrong-length array raises BagError. Samples are sorted by stamp.
    """
    msgs = _messages_of(source, topic)
    if not msgs:
        raise BagError(f"no {topic} messages")
    reference = tuple(joint_names) if joint_names is not None else tuple(msgs[0].joint_names)
    t = np.empty(len(msgs))
    data = {f: np.empty((len(msgs), len(reference))) for f in CONTROLLER_STATE_FIELDS}
    controller, gravity, safety = [], [], []
    for k, msg in enumerate(msgs):
        t[k] = stamp_s(msg.header)
        names = list(msg.joint_names)
        order = _joint_order(names, reference, f"{topic} message {k}")
        for f in CONTROLLER_STATE_FIELDS:
            data[f][k] = _per_joint(getattr(msg, f), order, names, f"{topic} message {k} field {f}")
        controller.append(str(msg.controller))
        gravity.append(str(msg.gravity))
        safety.append(str(msg.safety_state))
    idx = np.argsort(t, kind="stable")
    return ControllerStateSeries(
        t=t[idx],
        joint_names=reference,
        fields={f: v[idx] for f, v in data.items()},
        controller=np.asarray(controller)[idx],
        gravity=np.asarray(gravity)[idx],
        safety_state=np.asarray(safety)[idx],
    )


@dataclass
class TaskStatusSeries:
    """exo_msgs/TaskStatus over time (sorted by header stamp, s)."""

    t: np.ndarray
    task: np.ndarray
    phase: np.ndarray
    phase_index: np.ndarray
    progress: np.ndarray
    elapsed: np.ndarray
    duration: np.ndarray
    state: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)


def task_status_arrays(source, topic: str = "/exo/task/status") -> TaskStatusSeries:
    """TaskStatus messages (a bag path or an iterable of messages) as numpy arrays."""
    msgs = _messages_of(source, topic)
    t = np.array([stamp_s(m.header) for m in msgs], dtype=float)
    idx = np.argsort(t, kind="stable")

    def col(name, dtype=None):
        return np.asarray([getattr(m, name) for m in msgs], dtype=dtype)[idx] if msgs else np.asarray([], dtype=dtype)

    return TaskStatusSeries(
        t=t[idx],
        task=col("task", str),
        phase=col("phase", str),
        phase_index=col("phase_index", np.int64),
        progress=col("progress", float),
        elapsed=col("elapsed", float),
        duration=col("duration", float),
        state=col("state", str),
    )


@dataclass
class JointStateSeries:
    """sensor_msgs/JointState over time: position (rad), velocity (rad/s), effort (N m), (N, J)."""

    t: np.ndarray
    joint_names: tuple
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def joint_state_arrays(source, topic: str = "/joint_states", joint_names=None) -> JointStateSeries:
    """JointState messages as numpy arrays, in joint_names order (default: the first message's)."""
    msgs = _messages_of(source, topic)
    if not msgs:
        raise BagError(f"no {topic} messages")
    reference = tuple(joint_names) if joint_names is not None else tuple(msgs[0].name)
    n, j = len(msgs), len(reference)
    t = np.empty(n)
    out = {f: np.empty((n, j)) for f in ("position", "velocity", "effort")}
    for k, msg in enumerate(msgs):
        t[k] = stamp_s(msg.header)
        names = list(msg.name)
        order = _joint_order(names, reference, f"{topic} message {k}")
        for f in out:
            out[f][k] = _per_joint(getattr(msg, f), order, names, f"{topic} message {k} field {f}")
    idx = np.argsort(t, kind="stable")
    return JointStateSeries(t[idx], reference, out["position"][idx], out["velocity"][idx], out["effort"][idx])
