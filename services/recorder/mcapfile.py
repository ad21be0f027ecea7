"""MCAP files for the bus: the writer the recorder uses, a reader that survives truncation, recovery.

Layout of a recording (services/recorder/README.md):

- one channel per Zenoh key (topic = key) and encoding. A payload whose Zenoh encoding is
  ``application/json;<Model>`` with a model from :data:`common.messages.MODELS_BY_NAME` goes on a
  ``json`` channel whose schema is that model's JSON Schema (schema encoding ``jsonschema``, schema
  name = model name); other JSON goes on a schemaless ``json`` channel; anything that is not JSON
  goes on a raw channel (message encoding ``application/octet-stream``, no schema). The original
  Zenoh encoding is kept in the channel metadata (``zenoh_encoding``) so replay restores it exactly.
- log_time = mission time: the message ``stamp`` (simulated time under the simulator, the robot's
  clock on the robot), so Foxglove's timeline and ``hpr replay --rate`` run on mission time;
  publish_time = the receive time (wall ns) — kept in every record. A payload without a usable
  stamp gets the mission time at its receipt: its receive time minus the (receive − stamp) offset
  of the latest stamped message (its receive time before any).
- derived channels for Foxglove (channel metadata ``derived = "true"``; replay skips them), the live
  view's own (services/viewer/derive.py ``DERIVATIONS``, foxglove-sdk's schemas, protobuf):
  ``foxglove.LocationFix`` from every ``gps/fix``, ``foxglove.Log`` from every ``*/events``,
  ``foxglove.FrameTransforms`` (``foxglove/hpr/<robot>/tf``) from ``motion/state`` and
  ``foxglove.SceneUpdate`` (``foxglove/hpr/<robot>/scene``: the mission path and the robot's body) from
  ``motion/mission`` — a file opened in Foxglove shows the robot in the 3D panel.
- zstd chunks; :meth:`BusMcapWriter.flush` closes the chunk in progress and fsyncs, so a file cut
  short by kill -9 is readable sequentially up to the last flush (:func:`read_recording`).
- metadata records ``hpr`` (robot id, software version, host, start time, key filters) and
  ``config`` (the robot configuration as JSON).

Hostile input (a process on the bus can publish anything): every record is checked before it is
written, so a file never holds a record the reader cannot read back. A stamp that does not fit
MCAP's unsigned 64-bit time (negative, ≥ 2^64, NaN, a float) is replaced by the mission time of its
receipt and counted (``bad_stamps``); JSON too deep for the parser is recorded raw. MCAP channel ids are 16-bit:
past :data:`MAX_CHANNELS` channels in one file part, new keys go to the single aggregate channel
:data:`OVERFLOW_TOPIC` (message encoding :data:`OVERFLOW_ENCODING`, each message framed by
:func:`pack_overflow`) and are counted (``overflow``); replay unpacks them to their own keys.
"""

from __future__ import annotations

import io
import json
import os
import re
import socket
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from pydantic import ValidationError

from common.messages import MODELS_BY_NAME, json_schema

JSON_PREFIX = "application/json"
ZENOH_JSON = "application/json;"
RAW_ENCODING = "application/octet-stream"
PROFILE = ""  # no ROS profile: plain JSON + jsonschema (Foxglove reads it natively)
LIBRARY = "hpr-recorder"
MCAP_MAGIC = b"\x89MCAP0\r\n"  # MCAP specification, "Magic"

DERIVED_PREFIX = "foxglove/"  # services/viewer/derive.py: the live view uses the same topics
DERIVED_ENCODING = "protobuf"  # foxglove-sdk's well-known schemas (FileDescriptorSet, protobuf messages)

UINT64_MAX = (1 << 64) - 1  # MCAP specification: log_time and publish_time are uint64 (ns)
CHANNEL_ID_MAX = (1 << 16) - 1  # MCAP specification: channel ids are uint16, 0 is reserved
# Own channels per file part: the rest of the id space is for the aggregate channel and a margin
# for the two Foxglove channels a key may derive.
MAX_CHANNELS = CHANNEL_ID_MAX - 16
OVERFLOW_TOPIC = "hpr-recorder/overflow"
OVERFLOW_ENCODING = "hpr-overflow"  # payload framing: see pack_overflow
_OVERFLOW_HEAD = struct.Struct("<II")  # key length, encoding length (bytes, UTF-8)


def pack_overflow(key: str, encoding: str, payload: bytes) -> bytes:
    """One aggregate-channel message: ``u32 len(key) | u32 len(encoding) | key | encoding | payload``."""
    k, e = key.encode(), encoding.encode()
    return _OVERFLOW_HEAD.pack(len(k), len(e)) + k + e + payload


def unpack_overflow(data: bytes) -> tuple[str, str, bytes] | None:
    """``(key, encoding, payload)`` of an aggregate-channel message (None if it is not one)."""
    if len(data) < _OVERFLOW_HEAD.size:
        return None
    nk, ne = _OVERFLOW_HEAD.unpack_from(data)
    start = _OVERFLOW_HEAD.size
    if start + nk + ne > len(data):
        return None
    try:
        key = data[start:start + nk].decode()
        encoding = data[start + nk:start + nk + ne].decode()
    except UnicodeDecodeError:
        return None
    return key, encoding, data[start + nk + ne:]


def valid_time(ns: Any) -> bool:
    """True for an integer time MCAP can store (uint64 ns); bools, floats and NaN are not."""
    return isinstance(ns, int) and not isinstance(ns, bool) and 0 <= ns <= UINT64_MAX


def inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
    """The schema with every local ``$ref`` to ``#/$defs/…`` replaced by its definition.

    pydantic puts nested models (SourceReading, SourceState, Waypoint) in ``$defs``; viewers that
    derive field lists from a channel's schema (Foxglove's topic/field browser) read a
    self-contained schema more reliably.
    """
    defs = schema.get("$defs", {})

    def walk(node: Any, depth: int = 0) -> Any:
        if depth > 32:
            raise ValueError("schema nests too deep (recursive $ref?)")
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/") and ref[8:] in defs:
                merged = {**defs[ref[8:]], **{k: v for k, v in node.items() if k != "$ref"}}
                return walk(merged, depth + 1)
            return {k: walk(v, depth + 1) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [walk(v, depth + 1) for v in node]
        return node

    return walk(schema)


def derived_topic(key: str) -> str:
    return DERIVED_PREFIX + key


_HEADER = re.compile(rb'\{"stamp":(\d{1,20}),"seq":(\d{1,20})[,}]')


def fast_header(payload: bytes) -> tuple[int, int] | None:
    """``(stamp, seq)`` of a payload written by pydantic (``{"stamp":N,"seq":M,…``), else None.

    Our publishers serialise with ``model_dump_json`` whose first two fields are always stamp and seq
    (common/messages.py, ``Message``), so the header is read without parsing the whole JSON.
    """
    mt = _HEADER.match(payload)
    return (int(mt[1]), int(mt[2])) if mt else None


def parse_stamp(obj: Any) -> tuple[int, int] | None:
    """``(stamp, seq)`` of a parsed payload (seq −1 when absent or invalid); None without a valid stamp."""
    if isinstance(obj, dict):
        stamp, seq = obj.get("stamp"), obj.get("seq")
        if valid_time(stamp):
            return stamp, seq if valid_time(seq) else -1
    return None


NOT_JSON = object()


def _loads(payload: bytes) -> Any:
    """Parsed JSON, or :data:`NOT_JSON` when it is not JSON or nests deeper than the parser's recursion limit."""
    try:
        return json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return NOT_JSON


@dataclass
class ChannelInfo:
    channel_id: int
    kind: str  # "model", "json", "raw"
    derived_id: int = 0  # foxglove channel fed from this one (0: none)
    derive: Any = None  # (model, services.viewer.derive.Derivation) of that channel


@dataclass
class WriterStats:
    written: int = 0
    raw: int = 0
    schemaless: int = 0
    derived: int = 0
    files: int = 0
    bytes_closed: int = 0  # size of the files already closed (splits)
    seq_gaps: int = 0
    flushed: int = 0  # messages written out (and fsynced) at the last flush: safe from a crash
    bad_stamps: int = 0  # stamp unusable as an MCAP time (or off the mission's time base): recorded at the
    # mission time of its receipt instead
    overflow: int = 0  # written to the aggregate channel (channel ids used up in the part)


class _CountingFile(io.RawIOBase):
    """Raw file whose position we can read without a syscall (split-by-size checks)."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.position = 0

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:  # type: ignore[override]
        view = memoryview(b)
        total = 0
        while total < len(view):
            total += os.write(self._fd, view[total:])
        self.position += total
        return total

    def tell(self) -> int:
        return self.position

    def seekable(self) -> bool:
        return False

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if not self.closed:
            os.close(self._fd)
        super().close()


def split_path(base: Path, index: int) -> Path:
    """``run.mcap`` → ``run_000.mcap`` (the names of split parts)."""
    return base.with_name(f"{base.stem}_{index:03d}{base.suffix or '.mcap'}")


class BusMcapWriter:
    """Writes received bus samples to one MCAP file or a sequence of split parts.

    Not thread-safe: one writer thread owns it (services/recorder/recorder.py).
    """

    def __init__(self, path: str | Path, *, metadata: dict[str, dict[str, str]] | None = None,
                 chunk_size: int = 1 << 20, split_size: int = 0, split_duration_ns: int = 0,
                 fsync: bool = True, foxglove: bool = True,
                 clock_ns: Callable[[], int] = time.time_ns,
                 stamp_limit_ns: Callable[[], int] | None = None) -> None:
        self.base = Path(path)
        # under the simulator: stamps past this are on another time base (the simulator's own diagnostics
        # are stamped with the host's wall clock) and are recorded at the mission time of their receipt
        self.stamp_limit_ns = stamp_limit_ns
        self.metadata = metadata or {}
        self.chunk_size = chunk_size
        self.split_size = split_size
        self.split_duration_ns = split_duration_ns
        self.do_fsync = fsync
        self.foxglove = foxglove
        self.clock_ns = clock_ns
        self.stats = WriterStats()
        self.paths: list[Path] = []
        self._writer: Writer | None = None
        self._file: _CountingFile | None = None
        self._buffer: io.BufferedWriter | None = None
        self._channels: dict[tuple[str, str], ChannelInfo] = {}
        self._derived_ids: dict[str, int] = {}  # derived topic → its channel in this part (tf/scene: one per robot)
        self._derived_from: dict[str, int] = {}  # key → hash of the content its last changes-only derivation had
        self._schemas: dict[str, int] = {}
        self._n_channels = 0  # ids used in the current part (own, derived, aggregate)
        self._overflow_id = 0
        self._opened_ns = 0
        self._last_seq: dict[str, int] = {}
        self._offset = 0  # receive time − stamp of the latest stamped message (mission time of stampless ones)
        self._open_part()

    # --- files --------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        return self.paths[-1]

    @property
    def splitting(self) -> bool:
        return self.split_size > 0 or self.split_duration_ns > 0

    def _open_part(self) -> None:
        path = split_path(self.base, len(self.paths)) if self.splitting else self.base
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = _CountingFile(path)
        self._buffer = io.BufferedWriter(self._file, buffer_size=1 << 16)
        self._writer = Writer(self._buffer, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        for name, data in self.metadata.items():
            self._writer.add_metadata(name, data)
        self._channels.clear()
        self._schemas.clear()
        self._derived_ids.clear()
        self._derived_from.clear()  # a new part carries its own scene
        self._n_channels = 0
        self._overflow_id = 0
        self._opened_ns = self.clock_ns()
        self.paths.append(path)
        self.stats.files = len(self.paths)

    def _close_part(self) -> None:
        assert self._writer is not None and self._buffer is not None and self._file is not None
        self._writer.finish()
        self._buffer.flush()
        if self.do_fsync:
            self._file.fsync()
        self.stats.bytes_closed += self._file.position
        self.stats.flushed = self.stats.written
        self._buffer.close()
        self._writer = None

    @property
    def size(self) -> int:
        """Bytes written out so far over every part (up to the last flush)."""
        return self.stats.bytes_closed + (self._file.position if self._file else 0)

    def maybe_split(self) -> bool:
        """Start a new part if the current one is over the size or duration limit."""
        if not self.splitting or self._writer is None:
            return False
        over_size = self.split_size > 0 and self._file is not None and self._file.position >= self.split_size
        over_time = self.split_duration_ns > 0 and self.clock_ns() - self._opened_ns >= self.split_duration_ns
        if over_size or over_time:
            self._close_part()
            self._open_part()
            return True
        return False

    def flush(self) -> None:
        """Close the chunk in progress, write it out and fsync (crash-safety point)."""
        if self._writer is None:
            return
        self._writer.flush()
        if self.do_fsync:
            self._file.fsync()  # type: ignore[union-attr]
        self.stats.flushed = self.stats.written
        self.maybe_split()

    def close(self) -> None:
        if self._writer is not None:
            self._close_part()

    # --- channels -----------------------------------------------------------------------
    def _schema_id(self, name: str, schema: dict[str, Any]) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            assert self._writer is not None
            sid = self._writer.register_schema(name=name, encoding="jsonschema",
                                               data=json.dumps(schema, separators=(",", ":")).encode())
            self._schemas[name] = sid
        return sid

    def _sdk_schema_id(self, schema: Any) -> int:
        """A foxglove-sdk schema (``foxglove.Schema``: name, encoding, data) registered once per part."""
        sid = self._schemas.get(schema.name)
        if sid is None:
            assert self._writer is not None
            sid = self._writer.register_schema(name=schema.name, encoding=schema.encoding, data=bytes(schema.data))
            self._schemas[schema.name] = sid
        return sid

    def _register(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        assert self._writer is not None
        cid = self._writer.register_channel(topic, message_encoding, schema_id, metadata)
        self._n_channels += 1
        return cid

    def _overflow_channel(self) -> int:
        if not self._overflow_id:
            self._overflow_id = self._register(OVERFLOW_TOPIC, OVERFLOW_ENCODING, 0, {"aggregate": "true"})
        return self._overflow_id

    def _channel(self, key: str, encoding: str, payload: bytes) -> ChannelInfo | None:
        """The channel of a new (key, encoding); None once the part has no channel ids left."""
        assert self._writer is not None
        if self._n_channels >= MAX_CHANNELS:
            return None
        model = None
        if encoding.startswith(ZENOH_JSON):
            model = MODELS_BY_NAME.get(encoding[len(ZENOH_JSON):])
        is_json = encoding.split(";", 1)[0] in (JSON_PREFIX, "text/json") or _looks_like_json(payload)
        meta = {"zenoh_encoding": encoding}
        if model is not None:
            sid = self._schema_id(model.__name__, inline_refs(json_schema(model)))
            info = ChannelInfo(self._register(key, "json", sid, meta), "model")
        elif is_json:
            info = ChannelInfo(self._register(key, "json", 0, meta), "json")
        else:
            info = ChannelInfo(self._register(key, RAW_ENCODING, 0, meta), "raw")
        if self.foxglove and info.kind != "raw":
            from services.viewer import derive

            found = derive.for_key(key)  # the live view's derived channels: map, log, tf, scene
            if found is not None:
                topic = found[1].topic(key)
                info.derive = found
                info.derived_id = self._derived_ids.get(topic) or self._register(
                    topic, DERIVED_ENCODING, self._sdk_schema_id(found[1].schema),
                    {"derived": "true", "source_topic": key})
                self._derived_ids[topic] = info.derived_id
        self._channels[(key, encoding)] = info
        return info

    # --- messages -----------------------------------------------------------------------
    def mission_time(self, received: int) -> int:
        """The mission time at a receive time: minus the offset of the latest stamped message (≥ 0)."""
        return max(0, received - self._offset)

    def write(self, key: str, payload: bytes, encoding: str, received: int) -> None:
        """Record one sample received at ``received`` (wall ns) exactly as received.

        Its log time is its stamp (mission time), its publish time ``received``. Everything is
        computed and checked before the first record goes into the chunk, so an exception can never
        leave half a record in the file.
        """
        writer = self._writer
        assert writer is not None
        if not valid_time(received):
            raise ValueError(f"receive time {received!r} is not a uint64 ns time")
        info = self._channels.get((key, encoding))
        if info is None:
            info = self._channel(key, encoding, payload)
            if info is None:
                self._write_overflow(key, payload, encoding, received)
                return
        header = fast_header(payload) if info.kind != "raw" else None
        obj: Any = None
        if info.kind == "raw":
            self.stats.raw += 1
        elif header is None or info.derived_id:
            obj = _loads(payload)
            if obj is NOT_JSON:
                obj = None
                # Declared JSON but is not (or nests too deep): keep the bytes on a raw channel of this key.
                raw = self._channels.get((key, "\x00raw")) or self._raw_channel(key, encoding)
                if raw is None:
                    self._write_overflow(key, payload, encoding, received)
                    return
                info = raw
                self.stats.raw += 1
            if header is None and obj is not None:
                header = parse_stamp(obj)
        if info.kind == "json":
            self.stats.schemaless += 1
        if header is not None and valid_time(header[0]) and (
                self.stamp_limit_ns is None or header[0] <= self.stamp_limit_ns()):
            stamp = header[0]
            self._offset = received - stamp
            self._count_gap(key, header[1])
        else:
            stamp = self.mission_time(received)
            if header is not None or (isinstance(obj, dict) and "stamp" in obj):
                self.stats.bad_stamps += 1
        derived = None
        if info.derived_id and obj is not None and self._derive_again(info, key, payload):
            try:
                derived = derive_message(info.derive, obj, key)
            except (ValueError, TypeError, OverflowError, RecursionError):
                derived = None  # a foreign payload the Foxglove view cannot show: the message itself is kept
        writer.add_message(info.channel_id, stamp, payload, received, 0)
        self.stats.written += 1
        if self.split_size and self._file.position >= self.split_size:  # type: ignore[union-attr]
            if self.maybe_split() and derived is not None:
                writer = self._writer
                info = self._channels.get((key, encoding)) or self._channel(key, encoding, payload)
                if info is None or not info.derived_id:
                    derived = None
        if derived is not None:
            writer.add_message(info.derived_id, stamp, derived, received, 0)
            self.stats.derived += 1

    def _derive_again(self, info: ChannelInfo, key: str, payload: bytes) -> bool:
        """False for a payload whose derived message the file already has (``changes_only``: the same
        content as the key's last one, its stamp and seq aside)."""
        if not info.derive[1].changes_only:
            return True
        head = _HEADER.match(payload)
        body = hash(payload[head.end():] if head else payload)
        if self._derived_from.get(key) == body:
            return False
        if len(self._derived_from) > 2 * MAX_CHANNELS:  # keys of earlier split parts: bounded memory
            self._derived_from.clear()
        self._derived_from[key] = body
        return True

    def _write_overflow(self, key: str, payload: bytes, encoding: str, received: int) -> None:
        """A sample whose key found no channel id left: the aggregate channel, at the mission time of its receipt."""
        assert self._writer is not None
        self._writer.add_message(self._overflow_channel(), self.mission_time(received),
                                 pack_overflow(key, encoding, payload), received, 0)
        self.stats.written += 1
        self.stats.overflow += 1
        if self.split_size and self._file.position >= self.split_size:  # type: ignore[union-attr]
            self.maybe_split()

    def _raw_channel(self, key: str, encoding: str) -> ChannelInfo | None:
        if self._n_channels >= MAX_CHANNELS:
            return None
        info = ChannelInfo(self._register(key, RAW_ENCODING, 0, {"zenoh_encoding": encoding}), "raw")
        self._channels[(key, "\x00raw")] = info
        return info

    def _count_gap(self, key: str, seq: int) -> None:
        if seq < 0:
            return
        if len(self._last_seq) > 2 * MAX_CHANNELS:  # keys of earlier split parts: bounded memory
            self._last_seq.clear()
        last = self._last_seq.get(key)
        if last is not None and seq > last + 1:
            self.stats.seq_gaps += seq - last - 1
        self._last_seq[key] = seq


def _looks_like_json(payload: bytes) -> bool:
    head = payload[:1]
    if head not in (b"{", b"["):
        return False
    return _loads(payload) is not NOT_JSON


def derive_message(found: Any, obj: Any, key: str) -> bytes | None:
    """The derived Foxglove message of a decoded payload (None for a foreign payload or nothing to show);
    ``found``: the (model, Derivation) of services/viewer/derive.py ``for_key``."""
    model, derivation = found
    if not derivation.admit(obj):
        return None
    try:
        msg = model.model_validate(obj)
    except ValidationError:
        return None
    return derivation.make(msg, key)


def default_metadata(robot: str, version: str, config_json: str, keys: list[str],
                     exclude: list[str]) -> dict[str, dict[str, str]]:
    return {
        "hpr": {"robot_id": robot, "software_version": version, "host": socket.gethostname(),
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "keys": " ".join(keys), "exclude": " ".join(exclude)},
        "config": {"robot_config_json": config_json},
    }


# --- reading --------------------------------------------------------------------------------
@dataclass
class Recording:
    """Everything read from one MCAP file, in file order."""

    path: Path
    complete: bool = True
    error: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def iter_recording(path: str | Path, rec: Recording | None = None, *,
                   log_time_order: bool = False) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Messages of ``path`` in file order; survives a file cut short (kill -9).

    A complete file is read through its summary (the seeking reader); a file without a valid
    summary is read sequentially record by record and everything up to the first damaged record
    is kept — ``rec.complete`` turns False and ``rec.error`` says what stopped the read (a
    sequential read is in file order, which is receive order for files this writer made).
    """
    rec = rec if rec is not None else Recording(Path(path))
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(head):  # cut short inside the magic: an empty recording
                rec.complete = False
                rec.error = f"truncated ({len(head)} bytes, inside the file magic)"
                return
            raise ValueError(f"{path}: not an MCAP file (bad magic)")
        f.seek(0)
        summary = None
        try:
            from mcap.reader import SeekingReader

            reader = SeekingReader(f)
            summary = reader.get_summary()
            if summary is not None and summary.chunk_indexes:
                metadata = {md.name: dict(md.metadata) for md in reader.iter_metadata()}
        except Exception as exc:  # truncated: no footer/summary
            summary = None
            rec.complete = False
            rec.error = f"no summary ({type(exc).__name__})"
        if summary is not None and summary.chunk_indexes:
            rec.schemas.update(summary.schemas)
            rec.channels.update(summary.channels)
            rec.metadata.update(metadata)
            messages = reader.iter_messages(log_time_order=log_time_order)
            while True:
                try:
                    item = next(messages)
                except StopIteration:
                    return
                except Exception as exc:  # a summary but a damaged chunk: keep what was read
                    rec.complete = False
                    rec.error = f"damaged chunk ({type(exc).__name__})"
                    return
                yield item
        f.seek(0)
        yield from _iter_sequential(f, rec)


def _iter_sequential(f, rec: Recording) -> Iterator[tuple[Schema | None, Channel, Message]]:
    records = StreamReader(f, record_size_limit=1 << 30).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except Exception as exc:  # the cut: a partial record or chunk
            rec.complete = False
            rec.error = rec.error or f"truncated ({type(exc).__name__})"
            if "truncated" not in rec.error:
                rec.error += f"; truncated ({type(exc).__name__})"
            return
        if isinstance(record, Schema):
            rec.schemas[record.id] = record
        elif isinstance(record, Channel):
            rec.channels[record.id] = record
        elif isinstance(record, Metadata):
            rec.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message):
            channel = rec.channels.get(record.channel_id)
            if channel is None:
                continue
            yield rec.schemas.get(channel.schema_id), channel, record


def recover(src: str | Path, dst: str | Path) -> tuple[int, Recording]:
    """Rewrite ``src`` (possibly truncated) as a complete, indexed MCAP ``dst``; returns messages kept."""
    rec = Recording(Path(src))
    tmp = Path(str(dst) + ".tmp")
    try:
        count = _recover_into(src, tmp, rec)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, dst)
    return count, rec


def _recover_into(src: str | Path, tmp: Path, rec: Recording) -> int:
    count = 0
    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        schema_map: dict[int, int] = {}
        channel_map: dict[int, int] = {}
        metadata_done: set[str] = set()
        for schema, channel, msg in iter_recording(src, rec):
            for name, md in rec.metadata.items():
                if name not in metadata_done:
                    writer.add_metadata(name, md)
                    metadata_done.add(name)
            cid = channel_map.get(channel.id)
            if cid is None:
                sid = 0
                if schema is not None:
                    sid = schema_map.get(schema.id, 0)
                    if sid == 0:
                        sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                        schema_map[schema.id] = sid
                cid = writer.register_channel(channel.topic, channel.message_encoding, sid, dict(channel.metadata))
                channel_map[channel.id] = cid
            writer.add_message(cid, msg.log_time, msg.data, msg.publish_time, msg.sequence)
            count += 1
        for name, md in rec.metadata.items():
            if name not in metadata_done:
                writer.add_metadata(name, md)
        md = {"source": str(src), "complete": str(rec.complete).lower(), "error": rec.error, "messages": str(count)}
        writer.add_metadata("recovered", md)
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    return count
