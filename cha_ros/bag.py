"""rosbag2-compatible MCAP bags without rosbag2: a writer, a reader and type metadata.

A bag is a directory `<dir>/metadata.yaml` + `<dir>/<dir name>_0.mcap` (rosbag2 format
version 9): MCAP profile ros2, schemas `ros2msg` (the .msg text, then each dependency after a
line of 80 '=' and `MSG: pkg/Type`), messages CDR, zstd-compressed chunks, RIHS01 type hashes.
Each topic carries its offered QoS ('default' = reliable volatile, 'latched' = reliable
transient_local) in metadata.yaml and in its MCAP channel metadata, so a bag whose
metadata.yaml is missing still replays latched topics as latched.

Crash safety: the writer closes a chunk and flushes it to the file at least every
`flush_interval_s` and refreshes metadata.yaml after each flush, so a writer killed with
SIGKILL leaves a bag that `BagReader` reads up to its last complete chunk.
"""
from __future__ import annotations

import functools
import heapq
import io
import os
import struct
import sys
import time
from pathlib import Path
from typing import Iterator

import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_FORMAT_VERSION = 9
QOS_KINDS = ("default", "latched")
_REPO_MSGS = Path(__file__).resolve().parent.parent / "msgs"
_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE as rosbag2 writes it


def normalize_type(type_name: str) -> str:
    """'pkg/Type' or 'pkg/msg/Type' -> 'pkg/msg/Type' (the rosbag2 spelling)."""
    parts = type_name.strip("/").split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and parts[1] == "msg":
        return type_name.strip("/")
    raise ValueError(f"not a message type name: {type_name!r}")


def qos_profile_dict(qos: str) -> dict:
    """rosbag2 v9 `offered_qos_profiles` entry for 'default' or 'latched'."""
    if qos not in QOS_KINDS:
        raise ValueError(f"qos must be one of {QOS_KINDS}, got {qos!r}")
    latched = qos == "latched"
    return {"history": "keep_last", "depth": 1 if latched else 100, "reliability": "reliable",
            "durability": "transient_local" if latched else "volatile",
            "deadline": dict(_INFINITE), "lifespan": dict(_INFINITE), "liveliness": "automatic",
            "liveliness_lease_duration": dict(_INFINITE), "avoid_ros_namespace_conventions": False}


def qos_kind(profiles) -> str:
    """'latched' when any offered profile is transient_local (YAML text or list), else 'default'."""
    if isinstance(profiles, str):
        profiles = yaml.safe_load(profiles) if profiles.strip() else []
    for profile in profiles or []:
        durability = profile.get("durability")
        if durability in ("transient_local", 1):
            return "latched"
    return "default"


class TypeRegistry:
    """Message definitions and RIHS01 hashes from rosbags' Jazzy typestore plus the project's
    messages (msgs/<pkg>/msg/*.msg, else `<prefix>/share/<pkg>/msg`), registered per package."""

    def __init__(self):
        self._store = get_typestore(Stores.ROS2_JAZZY)
        self._loaded_packages: set[str] = set()

    def _register_package(self, package: str) -> None:
        self._loaded_packages.add(package)
        for root in (_REPO_MSGS / package / "msg", Path(sys.prefix) / "share" / package / "msg"):
            files = sorted(root.glob("*.msg"))
            if files:
                types = {}
                for msg_file in files:
                    types.update(get_types_from_msg(msg_file.read_text(), f"{package}/msg/{msg_file.stem}"))
                self._store.register(types)
                return

    def _ensure(self, type_name: str) -> str:
        type_name = normalize_type(type_name)
        package = type_name.split("/")[0]
        if type_name not in self._store.fielddefs and package not in self._loaded_packages:
            self._register_package(package)
        if type_name not in self._store.fielddefs:
            raise KeyError(f"unknown message type {type_name}")
        return type_name

    def definition(self, type_name: str) -> str:
        return self._store.generate_msgdef(self._ensure(type_name), ros_version=2)[0]

    def rihs01(self, type_name: str) -> str:
        return self._store.hash_rihs01(self._ensure(type_name))


@functools.lru_cache(maxsize=1)
def type_registry() -> TypeRegistry:
    return TypeRegistry()


class BagWriter:
    """Writes a rosbag2 MCAP directory.

    Example:
        writer = BagWriter("bags/run1", {"/camera/image": ("sensor_msgs/msg/Image", "default")})
        writer.write_message("/camera/image", image_msg, log_time_ns)
        writer.close()
    """

    def __init__(self, path: str | os.PathLike, topics: dict[str, tuple[str, str]] | None = None,
                 chunk_bytes: int = 4 * 1024 * 1024, flush_interval_s: float = 1.0,
                 overwrite: bool = False):
        self.path = Path(path)
        if self.path.exists() and any(self.path.iterdir()) and not overwrite:
            raise FileExistsError(f"bag directory {self.path} exists and is not empty")
        self.path.mkdir(parents=True, exist_ok=True)
        for old in self.path.glob("*.mcap"):
            old.unlink()
        self.mcap_path = self.path / f"{self.path.name}_0.mcap"
        self._stream = open(self.mcap_path, "wb")
        # Chunks are closed here (size or time), not by mcap's own size threshold.
        self._writer = Writer(self._stream, chunk_size=2**62, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="cha_ros.bag")
        self._chunk_bytes = chunk_bytes
        self._flush_interval_s = flush_interval_s
        self._topics: dict[str, dict] = {}
        self._schema_ids: dict[str, int] = {}
        self._pending_bytes = 0
        self._last_flush = time.monotonic()
        self._flushed_counts: dict[str, int] = {}
        self._flushed_times: tuple[int, int] | None = None
        self._counts: dict[str, int] = {}
        self._times: tuple[int, int] | None = None
        self._closed = False
        for topic, (type_name, qos) in (topics or {}).items():
            self.add_topic(topic, type_name, qos)
        self._write_metadata()

    @property
    def topics(self) -> dict[str, tuple[str, str]]:
        return {topic: (info["type"], info["qos"]) for topic, info in self._topics.items()}

    @property
    def message_count(self) -> int:
        return sum(self._counts.values())

    def add_topic(self, topic: str, type_name: str, qos: str = "default") -> None:
        type_name = normalize_type(type_name)
        if topic in self._topics:
            if self._topics[topic]["type"] != type_name:
                raise ValueError(f"{topic} already has type {self._topics[topic]['type']}")
            return
        registry = type_registry()
        type_hash = registry.rihs01(type_name)
        if type_name not in self._schema_ids:
            self._schema_ids[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=registry.definition(type_name).encode())
        qos_yaml = yaml.safe_dump([qos_profile_dict(qos)], sort_keys=False)
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schema_ids[type_name],
            metadata={"offered_qos_profiles": qos_yaml, "topic_type_hash": type_hash})
        self._topics[topic] = {"type": type_name, "qos": qos, "hash": type_hash, "channel": channel_id}
        self._counts[topic] = 0
        self._write_metadata()

    def write(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Append one CDR-serialized message."""
        if self._closed:
            raise ValueError("bag is closed")
        if topic not in self._topics:
            raise KeyError(f"{topic} was not added (add_topic)")
        log_time_ns = int(log_time_ns)
        self._writer.add_message(channel_id=self._topics[topic]["channel"], log_time=log_time_ns,
                                 data=bytes(data), publish_time=log_time_ns,
                                 sequence=self._counts[topic])
        self._counts[topic] += 1
        low, high = self._times or (log_time_ns, log_time_ns)
        self._times = (min(low, log_time_ns), max(high, log_time_ns))
        self._pending_bytes += len(data) + 1
        if (self._pending_bytes >= self._chunk_bytes
                or time.monotonic() - self._last_flush >= self._flush_interval_s):
            self.flush()

    def write_message(self, topic: str, msg, log_time_ns: int) -> None:
        from rclpy.serialization import serialize_message
        self.write(topic, serialize_message(msg), log_time_ns)

    def flush_if_due(self) -> None:
        """Flush buffered messages older than flush_interval_s (call periodically when idle)."""
        if self._pending_bytes and time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk, push it to the OS and refresh metadata.yaml."""
        if self._closed:
            return
        self._writer.flush()
        self._pending_bytes = 0
        self._last_flush = time.monotonic()
        self._flushed_counts = dict(self._counts)
        self._flushed_times = self._times
        self._write_metadata()

    def close(self) -> None:
        if self._closed:
            return
        self.flush()
        self._writer.finish()
        self._stream.close()
        self._closed = True

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _write_metadata(self) -> None:
        start, end = self._flushed_times or (0, 0)
        count = sum(self._flushed_counts.values())
        info = {
            "version": BAG_FORMAT_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": end - start},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": info["type"], "serialization_format": "cdr",
                                    "offered_qos_profiles": [qos_profile_dict(info["qos"])],
                                    "type_description_hash": info["hash"]},
                 "message_count": self._flushed_counts.get(topic, 0)}
                for topic, info in self._topics.items()],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.mcap_path.name],
            "files": [{"path": self.mcap_path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": end - start}, "message_count": count}],
            "custom_data": None,
            "ros_distro": "jazzy",
        }
        temporary = self.path / "metadata.yaml.tmp"
        # libyaml's dumper when PyYAML has it: the pure-Python one took 23 ms per rewrite (a third of the writer's time)
        dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
        temporary.write_text(yaml.dump({"rosbag2_bagfile_information": info}, Dumper=dumper, sort_keys=False))
        os.replace(temporary, self.path / "metadata.yaml")


class BagReader:
    """Reads a bag directory (with or without metadata.yaml) or a single .mcap file.

    A file without summary (writer killed) is read record by record up to its last complete
    chunk. Messages come in log-time order: through the chunk index when the file has one;
    otherwise chunks are merged on the assumption that chunk start times increase through the
    file, which holds for every bag a recorder writes.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if self.path.is_dir():
            self._metadata = self._load_metadata()
            if self._metadata is not None:
                files = [self.path / name for name in self._metadata.get("relative_file_paths", [])]
            else:
                files = []
            self.mcap_files = [f for f in files if f.exists()] or sorted(self.path.glob("*.mcap"))
        elif self.path.is_file():
            self._metadata = None
            self.mcap_files = [self.path]
        else:
            raise FileNotFoundError(f"no bag at {self.path}")
        if not self.mcap_files:
            raise FileNotFoundError(f"no .mcap file in {self.path}")
        self._topics: dict[str, tuple[str, str]] | None = None

    def _load_metadata(self) -> dict | None:
        metadata_path = self.path / "metadata.yaml"
        if not metadata_path.exists():
            return None
        return (yaml.safe_load(metadata_path.read_text()) or {}).get("rosbag2_bagfile_information")

    def topics(self) -> dict[str, tuple[str, str]]:
        """{topic: (type_name 'pkg/msg/Type', qos 'default'|'latched')}."""
        if self._topics is None:
            topics: dict[str, tuple[str, str]] = {}
            for mcap_path in self.mcap_files:
                for channel, schema in _channels(mcap_path):
                    topics.setdefault(channel.topic, (
                        normalize_type(schema.name) if schema else "",
                        qos_kind(channel.metadata.get("offered_qos_profiles", ""))))
            for entry in (self._metadata or {}).get("topics_with_message_count", []):
                meta = entry["topic_metadata"]
                topics.setdefault(meta["name"], (normalize_type(meta["type"]),
                                                 qos_kind(meta.get("offered_qos_profiles", []))))
            self._topics = topics
        return dict(self._topics)

    def message_counts(self) -> dict[str, int] | None:
        """{topic: message count} from metadata.yaml (None without one)."""
        if self._metadata is None:
            return None
        return {entry["topic_metadata"]["name"]: int(entry["message_count"])
                for entry in self._metadata.get("topics_with_message_count", [])}

    def messages(self, topics=None) -> Iterator[tuple[str, str, int, bytes]]:
        """Yield (topic, type_name, log_time_ns, raw CDR bytes) in log-time order."""
        wanted = None if topics is None else set([topics] if isinstance(topics, str) else topics)
        streams = [_file_messages(mcap_path, wanted) for mcap_path in self.mcap_files]
        if len(streams) == 1:
            yield from streams[0]
        else:
            yield from heapq.merge(*streams, key=lambda item: item[2])

    @staticmethod
    def deserialize(type_name: str, raw: bytes):
        from rclpy.serialization import deserialize_message

        from cha_ros.conversions import get_message
        return deserialize_message(raw, get_message(type_name))


def _summary(mcap_path: Path):
    """The file's summary, or None when the file has no complete footer/summary."""
    with open(mcap_path, "rb") as stream:
        stream.seek(0, io.SEEK_END)
        if stream.tell() < 2 * len(MCAP_MAGIC) + 29:
            return None
        stream.seek(-len(MCAP_MAGIC), io.SEEK_END)
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return None
        stream.seek(0)
        return make_reader(stream).get_summary()


def _records(mcap_path: Path) -> Iterator:
    """Top-level records of a file, stopping at the footer or at the first incomplete record."""
    with open(mcap_path, "rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ValueError(f"{mcap_path} is not an MCAP file")
        while True:
            head = stream.read(9)
            if len(head) < 9:
                return
            opcode, length = struct.unpack("<BQ", head)
            body = stream.read(length)
            if len(body) < length:
                return
            record_stream = ReadDataStream(io.BytesIO(body))
            if opcode == Opcode.CHUNK:
                yield Chunk.read(record_stream)
            elif opcode == Opcode.SCHEMA:
                yield Schema.read(record_stream)
            elif opcode == Opcode.CHANNEL:
                yield Channel.read(record_stream)
            elif opcode == Opcode.MESSAGE:
                yield Message.read(record_stream, length)
            elif opcode in (Opcode.FOOTER, Opcode.DATA_END):
                return


def _flat_records(mcap_path: Path) -> Iterator:
    """Schema, Channel and Message records in file order, chunks opened."""
    for record in _records(mcap_path):
        if isinstance(record, Chunk):
            yield from breakup_chunk(record, validate_crc=True)
        else:
            yield record


def _channels(mcap_path: Path) -> list[tuple[Channel, Schema | None]]:
    summary = _summary(mcap_path)
    if summary is not None:
        return [(channel, summary.schemas.get(channel.schema_id)) for channel in summary.channels.values()]
    schemas: dict[int, Schema] = {}
    channels = []
    for record in _flat_records(mcap_path):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels.append((record, schemas.get(record.schema_id)))
    return channels


def _file_messages(mcap_path: Path, wanted: set[str] | None) -> Iterator[tuple[str, str, int, bytes]]:
    summary = _summary(mcap_path)
    if summary is not None and summary.chunk_indexes:
        with open(mcap_path, "rb") as stream:
            topics = None if wanted is None else list(wanted)
            for schema, channel, message in make_reader(stream).iter_messages(topics=topics,
                                                                              log_time_order=True):
                yield channel.topic, normalize_type(schema.name), message.log_time, message.data
        return
    yield from _scan_messages(mcap_path, wanted)


def _scan_messages(mcap_path: Path, wanted: set[str] | None) -> Iterator[tuple[str, str, int, bytes]]:
    """Linear read without index: a heap holds messages until no later chunk can precede them."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    pending: list[tuple[int, int, str, str, bytes]] = []
    order = 0

    def add(records) -> None:
        nonlocal order
        for record in records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels[record.channel_id]
                if wanted is None or channel.topic in wanted:
                    type_name = normalize_type(schemas[channel.schema_id].name)
                    heapq.heappush(pending, (record.log_time, order, channel.topic, type_name, record.data))
                    order += 1

    for record in _records(mcap_path):
        if isinstance(record, Chunk):
            while pending and pending[0][0] < record.message_start_time:
                log_time, _, topic, type_name, data = heapq.heappop(pending)
                yield topic, type_name, log_time, data
            add(breakup_chunk(record, validate_crc=True))
        else:
            add([record])
    while pending:
        log_time, _, topic, type_name, data = heapq.heappop(pending)
        yield topic, type_name, log_time, data
