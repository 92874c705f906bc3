"""Recording ROS 2 topics into rosbag2-compatible MCAP (ROS-free core of the `recorder` node).

What a bag written here looks like (the layout `ros2 bag record -s mcap` of Jazzy produces, so
`ros2 bag info`, `ros2 bag play`, Foxglove, rosbags and mcap-ros2-support read it):

    <bag_dir>/
        <bag_name>_0.mcap     profile "ros2"; one schema per message type (encoding "ros2msg",
                              the type's .msg text followed by every dependency, each after a
                              line of 80 '=' and "MSG: pkg/Type"); one channel per topic
                              (message encoding "cdr", metadata offered_qos_profiles as rosbag2's
                              YAML string and topic_type_hash); messages with log_time (when
                              the message was received, ns: see rosbag2_log_time_ns) and
                              publish_time (the publisher's source timestamp, ns).
        metadata.yaml         rosbag2 metadata, version 9 (written when the recording is closed;
                              `exo bag recover` rebuilds it for a recording that was killed).

The file is chunked (LZ4, about 256 KiB or one flush period per chunk, whichever is first) and
flushed every `flush_period_s` (FLUSH_PERIOD_S, 0.5 s, by default): a recorder killed with
SIGKILL leaves every chunk that was flushed intact, i.e. everything up to at most one flush
period (plus the writer thread's 10 ms poll and the delivery lag) before the kill. Chunks are
finished and written whole, so a reader in recovery mode loses at most the chunk being written;
`exo bag recover` (bag_recover.py) rewrites what is on disk into a complete bag with this
module's BagWriter. No fsync is done by default: the data survives the death of the process
(it is in the kernel's page cache), not the loss of the machine's power; `BagWriter(fsync=True)`
adds that at some cost.

Threads: `ThreadedBagWriter` decouples the ROS callbacks (which only append to a queue, O(1))
from the MCAP writer (one thread: serialisation into chunks, compression, flush). A queue that
overflows drops the message and counts it per topic; the node also counts messages the network
lost (gaps in the publisher's sequence numbers). Both are "dropped" in the statistics.

Everything here is ROS-free (stdlib, pyyaml and the `mcap` package), so it is tested with plain
pytest; `recorder_node.py` is the thin rclpy adapter.
"""

from __future__ import annotations

import os
import re
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from exo_planning.stamps import split_ns

#: rosbag2 metadata.yaml version written (Jazzy's: QoS policies as strings, a list per topic).
ROSBAG2_METADATA_VERSION = 9
#: The separator rosbag2 puts between the sections of a full message definition.
DEFINITION_DELIMITER = "=" * 80
#: Primitive field types of the ROS 2 .msg format (no dependency to resolve).
PRIMITIVE_TYPES = frozenset(
    {
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
        "wstring",
    }
)
#: rmw's RMW_DURATION_INFINITE as rosbag2 writes it ({sec, nsec}).
INFINITE_DURATION_NS = 9223372036854775807
COMPRESSIONS = ("lz4", "zstd", "none")
#: Default flush period, s: the chunk in progress is closed and the file flushed this often, so
#: a recorder killed with SIGKILL loses at most about this much (plus the writer's poll and the
#: delivery lag). Half of the one second a kill may cost, the other half is the margin for a
#: loaded machine.
FLUSH_PERIOD_S = 0.5


def rosbag2_log_time_ns(received_ns: int, clock_now_ns, use_sim_time: bool) -> int:
    """A message's log time, ns, as rosbag2's recorder (Jazzy) gives it.

    Wall time: the middleware's reception time (MessageInfo.received_timestamp), so that a
    recorder whose callbacks lag still logs when each message arrived. With use_sim_time:
    the recorder's clock at the callback (sim time has no reception stamp). A middleware
    that gives no reception time (0) gets the clock too. The publish time is the source
    timestamp in either case (ThreadedBagWriter.enqueue's publish_time_ns). clock_now_ns: a
    callable returning the clock's time, ns, read only when it is the log time."""
    if use_sim_time or received_ns <= 0:
        return int(clock_now_ns())
    return int(received_ns)


class RecorderError(Exception):
    """Base class of every error this module raises."""


class MessageDefinitionError(RecorderError):
    """A message type (or one of its dependencies) has no .msg file on any ament prefix."""


class BagExistsError(RecorderError):
    """The output folder already holds files; a recording never overwrites one."""


class WriterStateError(RecorderError):
    """The writer was used out of order (written after close, unknown channel, ...)."""


# --------------------------------------------------------------------------------------------
# Message definitions (rosbag2's "full text" of a type)
# --------------------------------------------------------------------------------------------


def split_type_name(type_name: str) -> tuple[str, str]:
    """("pkg", "Type") from "pkg/msg/Type" or "pkg/Type"; MessageDefinitionError otherwise."""
    parts = str(type_name).strip().split("/")
    if len(parts) == 3 and parts[1] == "msg" and all(parts):
        return parts[0], parts[2]
    if len(parts) == 2 and all(parts):
        return parts[0], parts[1]
    raise MessageDefinitionError(f"not a message type name: {type_name!r} (expected 'pkg/msg/Type' or 'pkg/Type')")


def import_message_class(type_name: str):
    """The Python class of a ROS message type ("pkg/msg/Type"), as rosidl_runtime_py's get_message.

    Imports the generated module `pkg.msg` (needs the package built and sourced). Raises
    MessageDefinitionError naming the type when it is not importable.
    """
    import importlib

    package, name = split_type_name(type_name)
    try:
        module = importlib.import_module(f"{package}.msg")
        cls = getattr(module, name)
    except (ImportError, AttributeError) as exc:
        raise MessageDefinitionError(f"message type {package}/msg/{name} is not importable: {exc}") from None
    if not hasattr(cls, "_TYPE_SUPPORT"):
        raise MessageDefinitionError(f"{package}.msg.{name} is not a generated ROS message class")
    return cls


def ament_prefixes(prefixes=None) -> list[Path]:
    """The install prefixes searched for share/<pkg>/msg/<Type>.msg: `prefixes` or AMENT_PREFIX_PATH."""
    if prefixes is None:
        prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [Path(p) for p in prefixes]


def find_msg_file(type_name: str, prefixes=None) -> Path:
    """The .msg file of a type, first found along the prefixes (ament_index's share/ layout)."""
    package, name = split_type_name(type_name)
    searched = ament_prefixes(prefixes)
    for prefix in searched:
        path = prefix / "share" / package / "msg" / f"{name}.msg"
        if path.is_file():
            return path
    raise MessageDefinitionError(
        f"no definition of {package}/msg/{name}: share/{package}/msg/{name}.msg is on none of "
        f"{[str(p) for p in searched] or 'the (empty) AMENT_PREFIX_PATH'}"
    )


_ARRAY_SUFFIX = re.compile(r"\[[^\]]*\]$")


def msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types used by a .msg text, as sorted unique "pkg/Type" names.

    A bare type name refers to the same package (ROS 2 .msg rules); array suffixes ([], [N],
    [<=N]) and string bounds (string<=N) are removed. Constants have primitive types only.
    """
    deps = set()
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = _ARRAY_SUFFIX.sub("", line.split()[0])
        base = field_type.split("<=", 1)[0]
        if base in PRIMITIVE_TYPES:
            continue
        if "/" in base:
            pkg, name = split_type_name(base)
        else:
            pkg, name = package, base
        deps.add(f"{pkg}/{name}")
    return sorted(deps)


def message_definition(type_name: str, prefixes=None) -> str:
    """The full message definition rosbag2 stores as an MCAP schema (encoding "ros2msg").

    The type's own .msg text, then for each dependency (depth first, each type once, in the
    sorted order rosbag2's std::set gives) a line of 80 '=', a line "MSG: pkg/Type" and that
    type's .msg text. Raises MessageDefinitionError naming the missing type.
    """
    package, name = split_type_name(type_name)
    seen = set()

    def full_text(pkg: str, typ: str) -> str:
        text = find_msg_file(f"{pkg}/{typ}", prefixes).read_text()
        out = text
        for dep in msg_dependencies(text, pkg):
            if dep in seen:
                continue
            seen.add(dep)
            dep_pkg, dep_name = dep.split("/")
            out += f"\n{DEFINITION_DELIMITER}\nMSG: {dep}\n" + full_text(dep_pkg, dep_name)
        return out

    return full_text(package, name)


def type_description_hash(type_name: str, prefixes=None) -> str:
    """The type's RIHS01 hash from share/<pkg>/msg/<Type>.json (rosidl's type description), or ""."""
    import json

    package, name = split_type_name(type_name)
    full = f"{package}/msg/{name}"
    for prefix in ament_prefixes(prefixes):
        path = prefix / "share" / package / "msg" / f"{name}.json"
        if path.is_file():
            try:
                hashes = json.loads(path.read_text()).get("type_hashes", [])
            except (OSError, ValueError):
                return ""
            return next((h.get("hash_string", "") for h in hashes if h.get("type_name") == full), "")
    return ""


# --------------------------------------------------------------------------------------------
# QoS in rosbag2's form
# --------------------------------------------------------------------------------------------


def duration_dict(ns: int) -> dict:
    """{sec, nsec} of a duration in ns (rmw_time_t as rosbag2 writes it)."""
    ns = int(ns)
    if ns < 0:
        raise RecorderError(f"negative QoS duration: {ns} ns")
    sec, nsec = split_ns(ns)
    return {"sec": sec, "nsec": nsec}


def qos_profile_dict(
    *,
    history: str = "keep_last",
    depth: int = 10,
    reliability: str = "reliable",
    durability: str = "volatile",
    deadline_ns: int = INFINITE_DURATION_NS,
    lifespan_ns: int = INFINITE_DURATION_NS,
    liveliness: str = "automatic",
    liveliness_lease_duration_ns: int = INFINITE_DURATION_NS,
    avoid_ros_namespace_conventions: bool = False,
) -> dict:
    """One QoS profile as rosbag2 (metadata version 9) writes it: policies as lower-case strings
    (keep_last, reliable, best_effort, volatile, transient_local, automatic, ... unknown) and
    durations as {sec, nsec}."""
    return {
        "history": str(history),
        "depth": int(depth),
        "reliability": str(reliability),
        "durability": str(durability),
        "deadline": duration_dict(deadline_ns),
        "lifespan": duration_dict(lifespan_ns),
        "liveliness": str(liveliness),
        "liveliness_lease_duration": duration_dict(liveliness_lease_duration_ns),
        "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions),
    }


def qos_profiles_yaml(profiles) -> str:
    """The YAML string rosbag2 stores in an MCAP channel's "offered_qos_profiles" metadata."""
    profiles = list(profiles)
    if not profiles:
        return ""
    return yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False).strip()


def yaml_profiles(text: str) -> list:
    """The profiles back from an "offered_qos_profiles" YAML string ([] for an empty string)."""
    if not text or not str(text).strip():
        return []
    try:
        profiles = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RecorderError(f"offered_qos_profiles is not YAML: {exc}") from None
    if not isinstance(profiles, list) or not all(isinstance(p, dict) for p in profiles):
        raise RecorderError(f"offered_qos_profiles must be a list of profiles, got {type(profiles).__name__}")
    return profiles


# --------------------------------------------------------------------------------------------
# metadata.yaml
# --------------------------------------------------------------------------------------------


@dataclass
class TopicRecord:
    """One recorded topic (an MCAP channel)."""

    name: str
    type: str
    channel_id: int
    offered_qos_profiles: list = field(default_factory=list)
    type_description_hash: str = ""
    message_count: int = 0


def bag_metadata(
    *,
    relative_file: str,
    topics,
    start_ns: int,
    end_ns: int,
    message_count: int,
    custom_data: dict | None = None,
    ros_distro: str = "jazzy",
) -> dict:
    """The content of metadata.yaml (rosbag2 format version 9) for one MCAP file."""
    duration = max(0, int(end_ns) - int(start_ns)) if message_count else 0
    start = int(start_ns) if message_count else 0
    info = {
        "version": ROSBAG2_METADATA_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": int(message_count),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name,
                    "type": t.type,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": list(t.offered_qos_profiles),
                    "type_description_hash": t.type_description_hash,
                },
                "message_count": int(t.message_count),
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [relative_file],
        "files": [
            {
                "path": relative_file,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": int(message_count),
            }
        ],
        "custom_data": {str(k): str(v) for k, v in (custom_data or {}).items()} or None,
        "ros_distro": ros_distro,
    }
    return {"rosbag2_bagfile_information": info}


def dump_metadata(metadata: dict) -> str:
    """metadata.yaml's text: the BagMetadata under its "rosbag2_bagfile_information" key."""
    return yaml.safe_dump(metadata, sort_keys=False, default_flow_style=False)


def serialized_bag_metadata(metadata: dict) -> str:
    """The "serialized_metadata" of the "rosbag2" metadata record in the .mcap: the BagMetadata
    itself at top level (version, storage_identifier, ...), as rosbag2's MetadataIo
    serializes it and its MCAP plugin reads it back; only metadata.yaml has the wrapper key.
    `ros2 bag info` and `ros2 bag play` can then open the .mcap file on its own."""
    return yaml.safe_dump(metadata["rosbag2_bagfile_information"], sort_keys=False, default_flow_style=False)


def metadata_from_record(serialized: str) -> dict:
    """metadata.yaml's content from a "rosbag2" record's serialized_metadata (the BagMetadata
    at top level; files of earlier versions of this recorder have the wrapper key too)."""
    info = yaml.safe_load(serialized)
    if isinstance(info, dict) and "rosbag2_bagfile_information" in info:
        info = info["rosbag2_bagfile_information"]
    if not isinstance(info, dict) or "relative_file_paths" not in info:
        raise ValueError("not a rosbag2 BagMetadata")
    return {"rosbag2_bagfile_information": info}


def write_metadata_yaml(bag_dir, metadata: dict) -> Path:
    """Write metadata.yaml atomically (temporary file, then rename) and return its path."""
    path = Path(bag_dir) / "metadata.yaml"
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(dump_metadata(metadata))
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------
# The MCAP writer
# --------------------------------------------------------------------------------------------


class BagWriter:
    """A rosbag2 bag (one MCAP file and metadata.yaml) written from serialized CDR messages.

    Not thread-safe: use it from one thread, or through ThreadedBagWriter.

    bag_dir: the bag folder; created; BagExistsError when it exists and is not empty.
    chunk_size: bytes of uncompressed records after which a chunk is closed (256 KiB).
    compression: "lz4" (default: fast, read by every MCAP reader), "zstd" or "none".
    relative_file: the MCAP file's name in the folder, as metadata.yaml and the "rosbag2"
        metadata record name it; default `<folder name>_0.mcap` (rosbag2's naming).
        `exo bag recover` gives the damaged file's name, since it writes the rebuilt file in a
        staging folder and moves it into the bag under that name.
    """

    def __init__(
        self,
        bag_dir,
        *,
        chunk_size: int = 256 * 1024,
        compression: str = "lz4",
        ros_distro: str | None = None,
        library: str = "exo_bringup recorder",
        fsync: bool = False,
        relative_file: str | None = None,
    ):
        from mcap.writer import CompressionType, Writer

        if compression not in COMPRESSIONS:
            raise RecorderError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if not (isinstance(chunk_size, int) and chunk_size > 0):
            raise RecorderError(f"chunk_size must be a positive int (bytes), got {chunk_size!r}")
        if relative_file is not None and (
            not str(relative_file).endswith(".mcap") or Path(str(relative_file)).name != str(relative_file)
        ):
            raise RecorderError(f"relative_file must be a file name ending in .mcap, got {relative_file!r}")
        bag_dir = Path(bag_dir)
        if bag_dir.exists() and (not bag_dir.is_dir() or any(bag_dir.iterdir())):
            raise BagExistsError(f"{bag_dir} exists and is not an empty folder; a recording never overwrites one")
        bag_dir.mkdir(parents=True, exist_ok=True)
        self.bag_dir = bag_dir
        name = bag_dir.resolve().name or "bag"
        self.relative_file = str(relative_file) if relative_file is not None else f"{name}_0.mcap"
        self.mcap_path = bag_dir / self.relative_file
        self.ros_distro = ros_distro or os.environ.get("ROS_DISTRO") or "jazzy"
        self._fsync = bool(fsync)
        self._file = open(self.mcap_path, "wb")  # noqa: SIM115 - closed in close()
        codec = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=codec[compression])
        self._writer.start(profile="ros2", library=library)
        self._schemas: dict[str, int] = {}
        self.topics: dict[int, TopicRecord] = {}
        self._by_name: dict[tuple[str, str], int] = {}
        self.message_count = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.closed = False
        self.metadata: dict | None = None

    def add_topic(
        self, topic: str, type_name: str, definition: str, offered_qos_profiles=(), type_description_hash: str = ""
    ) -> int:
        """Register a topic (one schema per type, one channel per topic and type); its channel id."""
        self._check_open()
        package, name = split_type_name(type_name)
        type_name = f"{package}/msg/{name}"
        if not topic.startswith("/"):
            raise RecorderError(f"topic names are fully qualified (start with '/'): {topic!r}")
        if (topic, type_name) in self._by_name:
            raise RecorderError(f"topic {topic} ({type_name}) is already registered")
        if not definition.strip():
            raise MessageDefinitionError(f"empty message definition for {type_name}")
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(name=type_name, encoding="ros2msg", data=definition.encode())
            self._schemas[type_name] = schema_id
        profiles = list(offered_qos_profiles)
        metadata = {"offered_qos_profiles": qos_profiles_yaml(profiles)}
        if type_description_hash:
            metadata["topic_type_hash"] = type_description_hash
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=schema_id, metadata=metadata
        )
        self.topics[channel_id] = TopicRecord(topic, type_name, channel_id, profiles, type_description_hash)
        self._by_name[(topic, type_name)] = channel_id
        return channel_id

    def add_offered_qos(self, channel_id: int, profiles) -> None:
        """Remember more offered profiles of a topic (publishers that appeared later) for metadata.yaml."""
        record = self._topic(channel_id)
        for profile in profiles:
            if profile not in record.offered_qos_profiles:
                record.offered_qos_profiles.append(profile)

    def write(self, channel_id: int, log_time_ns: int, data, publish_time_ns: int | None = None, sequence: int = 0):
        """Append one serialized (CDR) message."""
        self._check_open()
        record = self._topic(channel_id)
        if not isinstance(data, bytes | bytearray | memoryview):
            raise RecorderError(f"message data must be bytes (serialized CDR), got {type(data).__name__}")
        log_time_ns = int(log_time_ns)
        if log_time_ns < 0:
            raise RecorderError(f"negative log time {log_time_ns} ns on {record.name}")
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            data=bytes(data),
            publish_time=max(0, publish_time_ns),
            sequence=int(sequence) & 0xFFFFFFFF,
        )
        record.message_count += 1
        self.message_count += 1
        if self.start_ns is None or log_time_ns < self.start_ns:
            self.start_ns = log_time_ns
        if self.end_ns is None or log_time_ns > self.end_ns:
            self.end_ns = log_time_ns

    def flush(self) -> None:
        """Close the chunk in progress and push everything to the operating system."""
        self._check_open()
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def current_metadata(self, custom_data: dict | None = None) -> dict:
        return bag_metadata(
            relative_file=self.relative_file,
            topics=list(self.topics.values()),
            start_ns=self.start_ns or 0,
            end_ns=self.end_ns or 0,
            message_count=self.message_count,
            custom_data=custom_data,
            ros_distro=self.ros_distro,
        )

    def close(self, custom_data: dict | None = None) -> dict:
        """Finish the MCAP file (summary, indexes, footer), write metadata.yaml; the metadata."""
        if self.closed:
            return self.metadata
        metadata = self.current_metadata(custom_data)
        # rosbag2's MCAP plugin also keeps the bag metadata inside the file.
        self._writer.add_metadata("rosbag2", {"serialized_metadata": serialized_bag_metadata(metadata)})
        self._writer.finish()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._file.close()
        write_metadata_yaml(self.bag_dir, metadata)
        self.closed = True
        self.metadata = metadata
        return metadata

    def _topic(self, channel_id: int) -> TopicRecord:
        try:
            return self.topics[channel_id]
        except KeyError:
            raise WriterStateError(f"unknown channel id {channel_id!r}; register the topic with add_topic") from None

    def _check_open(self) -> None:
        if self.closed:
            raise WriterStateError(f"the bag {self.bag_dir} is closed")


# --------------------------------------------------------------------------------------------
# Loss detection and the writer thread
# --------------------------------------------------------------------------------------------


class SequenceGapDetector:
    """Messages lost before they reached the recorder, from the publisher's sequence numbers.

    observe(key, seq) returns how many numbers were skipped since the previous message of that
    key (0 for the first message, for consecutive numbers, and when the number goes down: a
    restarted publisher, or another publisher on the topic). DDS numbers each writer's samples
    1, 2, 3, ...; a reader whose history overflowed, or a best-effort sample lost on the wire,
    shows as a gap. With several publishers on one topic the numbers interleave, so the caller
    only counts gaps while a topic has a single publisher.
    """

    def __init__(self):
        self._last: dict = {}

    def observe(self, key, seq) -> int:
        if seq is None:
            return 0
        seq = int(seq)
        if seq <= 0:
            return 0
        last = self._last.get(key)
        self._last[key] = seq
        if last is None or seq <= last:
            return 0
        return seq - last - 1

    def forget(self, key) -> None:
        self._last.pop(key, None)


@dataclass
class RecorderStats:
    """Counts of a recording so far."""

    written: int
    dropped_queue: int
    lost_upstream: int
    queued: int
    per_topic_written: dict
    per_topic_dropped: dict

    @property
    def dropped(self) -> int:
        return self.dropped_queue + self.lost_upstream


class ThreadedBagWriter:
    """A BagWriter fed through a bounded queue and written by one background thread.

    enqueue() is what a subscription callback calls: an O(1) append, or a counted drop when
    `max_queued` messages are already waiting (the writer cannot keep up). The thread writes
    what is queued every `poll_s`, flushes every `flush_period_s`, and on close() writes
    everything still queued before finishing the file.
    """

    def __init__(
        self, writer: BagWriter, *, flush_period_s: float = FLUSH_PERIOD_S, max_queued: int = 100_000, poll_s=0.01
    ):
        if not (flush_period_s > 0.0):
            raise RecorderError(f"flush_period_s must be positive, got {flush_period_s!r}")
        if not (isinstance(max_queued, int) and max_queued > 0):
            raise RecorderError(f"max_queued must be a positive int, got {max_queued!r}")
        self.writer = writer
        self.flush_period_s = float(flush_period_s)
        self.max_queued = max_queued
        self._poll_s = float(poll_s)
        self._queue: deque = deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bag-writer", daemon=True)
        self._dropped: dict[int, int] = {}
        self._lost: dict[int, int] = {}
        self._error: BaseException | None = None
        self._started = False

    def start(self) -> None:
        if not self._started:
            self._started = True
            self._thread.start()

    def add_topic(self, *args, **kwargs) -> int:
        with self._lock:
            return self.writer.add_topic(*args, **kwargs)

    def add_offered_qos(self, channel_id: int, profiles) -> None:
        with self._lock:
            self.writer.add_offered_qos(channel_id, profiles)

    def enqueue(self, channel_id: int, data, log_time_ns: int, publish_time_ns: int | None = None, sequence=0) -> bool:
        """Queue one message for writing; False (and counted as dropped) when the queue is full."""
        if len(self._queue) >= self.max_queued or self._error is not None:
            self._dropped[channel_id] = self._dropped.get(channel_id, 0) + 1
            return False
        self._queue.append((channel_id, data, log_time_ns, publish_time_ns, sequence))
        return True

    def note_lost(self, channel_id: int, count: int) -> None:
        """Count messages known to be lost before they reached the recorder."""
        if count > 0:
            self._lost[channel_id] = self._lost.get(channel_id, 0) + int(count)

    def stats(self) -> RecorderStats:
        with self._lock:
            per_topic = {t.name: t.message_count for t in self.writer.topics.values()}
            names = {cid: t.name for cid, t in self.writer.topics.items()}
            written = self.writer.message_count
        dropped = {}
        for source in (dict(self._dropped), dict(self._lost)):
            for cid, n in source.items():
                name = names.get(cid, str(cid))
                dropped[name] = dropped.get(name, 0) + n
        return RecorderStats(
            written=written,
            dropped_queue=sum(self._dropped.values()),
            lost_upstream=sum(self._lost.values()),
            queued=len(self._queue),
            per_topic_written=per_topic,
            per_topic_dropped=dropped,
        )

    @property
    def error(self) -> BaseException | None:
        """The exception that stopped the writer thread (disk full, ...), or None."""
        return self._error

    def _drain(self) -> None:
        queue = self._queue
        with self._lock:
            while queue:
                channel_id, data, log_ns, pub_ns, seq = queue.popleft()
                self.writer.write(channel_id, log_ns, data, pub_ns, seq)

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_period_s
        try:
            while True:
                stopping = self._stop.is_set()
                self._drain()
                now = time.monotonic()
                if now >= next_flush:
                    with self._lock:
                        self.writer.flush()
                    next_flush = now + self.flush_period_s
                if stopping:
                    return
                self._stop.wait(self._poll_s)
        except BaseException as exc:  # kept and reported by the node; the queue then drops
            self._error = exc

    def close(self, custom_data: dict | None = None) -> dict:
        """Write what is queued, finish the MCAP file and metadata.yaml; the metadata."""
        self._stop.set()
        if self._started:
            self._thread.join()
        if self._error is None:
            self._drain()
        with self._lock:
            return self.writer.close(custom_data)
