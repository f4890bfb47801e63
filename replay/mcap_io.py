"""MCAP in and out: the only module that imports mcap.

A recording is MCAP with one channel per key (topic = the Zenoh key, e.g.
``afm/sim0/raw``) and one schema per message type:

- JSON messages (run start/stop, truth, status): schema encoding ``jsonschema`` with
  the model's JSON Schema, message encoding ``json``; Foxglove reads them as they are.
- Binary frames (raw chunks, period scalars, period windows): schema encoding
  ``afm.binary-frame`` (ours, not in the MCAP registry), whose data is the frame layout
  in words followed by the header's JSON Schema; message encoding ``afm.binary-frame``.
  ``afm_core.messages.decode`` reads them.
- Views (``afm_core.foxglove_views``: the deflection envelope, frequency response, mode
  flags and orbits the live Foxglove bridge shows), written by the recorder beside the
  binary topics they are made of, on the bridge's own topics (``/afm/sim0/raw/envelope``:
  "/" first, never a Zenoh key, so ``afm replay`` leaves them): JSON with their JSON
  Schema, so every recorded stream can be looked at in Foxglove.
- A payload that is not a message of ours is still recorded, bytes as received, on a
  channel of its key with no schema (schema id 0, encoding ``application/octet-stream``).

Every message keeps its bytes as received. log_time is the receive time (ns since the
epoch), publish_time the message's own ``t_ns``, sequence its ``seq`` (mod 2^32).

Why a writer of our own on mcap's record classes rather than ``mcap.writer.Writer``: the
library's writer compresses every chunk the same way and copies each payload three
times into its chunk buffer. Here raw chunks and everything else go to separate chunks
with their own compression (raw uncompressed by default: zstd does 146 MB/s for a 1.23
ratio on noisy int16, MEASUREMENTS.md §3; JSON zstd), and an uncompressed chunk is
written with ``os.writev`` straight from the received payloads. Every chunk goes to the
file descriptor as soon as it closes (no user-space buffer), so a SIGKILL loses at most
the chunks still open: at most ``chunk_bytes`` or ``max_chunk_s`` of each kind.
``recover`` salvages every complete record of a file without a footer.

A write error (a full disk) leaves a file that is still whole up to its last complete
record: each ``os.writev`` of records either reaches the file or does not count (``pos``
moves only past whole records, a chunk and its message index go in one write), so
``McapFile.salvage`` cuts off a torn write and finishes the file with what it holds.
"""

from __future__ import annotations

import contextlib
import fnmatch
import itertools
import json
import os
import struct
import threading
import time
import zlib
from collections import Counter
from collections.abc import Iterator, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader, breakup_chunk

from afm_core import foxglove_views as views
from afm_core import keys
from afm_core import messages as m
from afm_core.config import UserError, input_file
from afm_core.streams import RESYNC_AFTER

Compression = Literal["none", "lz4", "zstd"]
COMPRESSIONS: tuple[str, ...] = ("none", "lz4", "zstd")
MAGIC = b"\x89MCAP0\r\n"
FRAME_ENCODING = "afm.binary-frame"
JSON_ENCODING = "json"
OPAQUE_ENCODING = "application/octet-stream"
PROFILE = ""  # no MCAP well-known profile fits; the encodings above say what is inside

_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MSG_FIXED = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_IOV_MAX = 512


# --- schemas ----------------------------------------------------------------------------


def schema_for(name: str) -> tuple[str, bytes, str]:
    """(schema encoding, schema data, message encoding) of a message type or a view."""
    view = views.BY_SCHEMA.get(name)
    if view is not None:  # the Foxglove bridge's JSON, its schema titled with its name
        return "jsonschema", json.dumps(view.json_schema(), sort_keys=True).encode(), JSON_ENCODING
    cls = m.BY_SCHEMA[name]
    js = json.dumps(cls.model_json_schema(), sort_keys=True)
    if issubclass(cls, m.BinaryMessage):
        text = f"{m.FRAME_LAYOUT}\nHeader JSON Schema ({name} v{cls.VERSION}):\n{js}\n"
        return FRAME_ENCODING, text.encode(), FRAME_ENCODING
    return "jsonschema", js.encode(), JSON_ENCODING


@dataclass(frozen=True)
class Peek:
    """What the recorder reads of a payload: its type, sequence and publish time."""

    schema: str
    seq: int
    t_ns: int
    run_id: str


def peek(payload: bytes | bytearray | memoryview) -> Peek | None:
    """The header fields of a message of ours, without validating it (None if it is not
    one). A few microseconds: no pydantic, no arrays."""
    try:
        obj = json.loads(bytes(m.raw_header(payload)))
        name = obj["schema_name"]
        if name not in m.BY_SCHEMA:
            return None
        t_ns = int(obj["t_ns"])
        if not 0 <= t_ns < 1 << 63:  # what decode accepts (and fits MCAP's uint64)
            return None
        return Peek(name, int(obj["seq"]), t_ns, str(obj.get("run_id", "")))
    except (ValueError, KeyError, TypeError, OverflowError, RecursionError, struct.error):
        return None  # MessageError is a ValueError


def kind_of(topic: str) -> str:
    """Which chunk stream a topic goes to: ``raw`` (the ADC stream), ``view`` (the views
    beside the recorded messages) or ``other``."""
    if views.is_view_topic(topic):
        return "view"
    try:
        return "raw" if keys.name_of(topic)[1] == keys.RAW else "other"
    except ValueError:
        return "other"


# --- writing ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ChunkPolicy:
    """How one kind of data is chunked and compressed."""

    compression: Compression = "none"
    chunk_bytes: int = 4 << 20  # a chunk closes when its records pass this size...
    max_chunk_s: float = 1.0  # ...or when its first message is this old


DEFAULT_POLICIES = {
    "raw": ChunkPolicy("none", 4 << 20, 1.0),
    "other": ChunkPolicy("zstd", 1 << 20, 1.0),
    "view": ChunkPolicy("zstd", 1 << 20, 1.0),
}


class _OpenChunk:
    """Records of one chunk in memory (payloads referenced, not copied) until it closes."""

    def __init__(self) -> None:
        self.pieces: list = []
        self.size = 0
        self.crc = 0
        self.start = 0
        self.end = 0
        self.messages = 0
        self.opened_ns = 0
        self.index: dict[int, list[tuple[int, int]]] = {}

    def add(self, channel_id: int, log_time: int, publish_time: int, seq: int, data) -> None:
        if self.messages == 0:
            self.start = self.end = log_time
            self.opened_ns = time.monotonic_ns()
        self.start, self.end = min(self.start, log_time), max(self.end, log_time)
        head = _MSG_HEAD.pack(
            Opcode.MESSAGE,
            _MSG_FIXED + len(data),
            channel_id,
            seq & 0xFFFFFFFF,
            log_time,
            publish_time,
        )
        self.index.setdefault(channel_id, []).append((log_time, self.size))
        self.crc = zlib.crc32(data, zlib.crc32(head, self.crc))
        self.pieces += (head, data)
        self.size += len(head) + len(data)
        self.messages += 1


class McapFile:
    """One MCAP file being written. Low level: ``register_schema``, ``register_channel``,
    ``add_message``; high level: ``write(topic, payload, log_time_ns)``.

    ``flushed_messages`` / ``flushed_bytes`` count what has reached the file (closed
    chunks); messages in open chunks are ``pending_messages``. A file whose first
    record cannot be written is removed (the constructor raises): a write error never
    leaves an empty file behind.
    """

    def __init__(
        self,
        path: str | Path,
        policies: dict[str, ChunkPolicy] | None = None,
        library: str = "",
        fsync_on_close: bool = True,
    ) -> None:
        self.path = Path(path)
        self.policies = {**DEFAULT_POLICIES, **(policies or {})}
        self.fsync_on_close = fsync_on_close
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._fd_open = True
        self.pos = 0
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[tuple[str, str], int] = {}
        self._chunks: dict[str, _OpenChunk] = {k: _OpenChunk() for k in self.policies}
        self._kind_of_channel: dict[int, str] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: Counter[int] = Counter()
        self.first_log_ns: int | None = None
        self.last_log_ns = 0
        self.messages = 0
        self.flushed_messages = 0
        self.flushed_by_kind: Counter[str] = Counter()
        self.chunk_count = 0
        self.closed = False
        self.finished = False  # its footer is written
        from mcap import __version__

        lib = f"{library} mcap-python/{__version__}".strip()
        try:
            self._write_records(MAGIC, Header(profile=PROFILE, library=lib))
        except OSError:
            self.discard()
            raise

    # -- plumbing
    def _write(self, pieces: list) -> None:
        """Write ``pieces`` (whole records) at ``pos``. ``pos`` moves only once all of them
        are written: after an OSError it still marks the end of the last whole record,
        where ``salvage`` cuts the file."""
        written = 0
        for i in range(0, len(pieces), _IOV_MAX):
            batch = pieces[i : i + _IOV_MAX]
            want = sum(len(p) for p in batch)
            done = os.writev(self._fd, batch)
            if done != want:  # a short write (rare on files): finish it the plain way
                rest = memoryview(b"".join(bytes(p) for p in batch))[done:]
                while rest:
                    rest = rest[os.write(self._fd, rest) :]
            written += want
        self.pos += written

    def _write_records(self, *records) -> None:
        rb = RecordBuilder()
        prefix = b""
        for r in records:
            if isinstance(r, bytes):
                prefix += r
            else:
                r.write(rb)
        self._write([prefix + rb.end()])

    @property
    def flushed_bytes(self) -> int:
        return self.pos

    @property
    def pending_messages(self) -> int:
        return sum(c.messages for c in self._chunks.values())

    @property
    def pending_views(self) -> int:
        return self._chunks["view"].messages if "view" in self._chunks else 0

    # -- low level
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self.schemas) + 1
        self.schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._write_records(self.schemas[sid])
        return sid

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
        kind: str | None = None,
    ) -> int:
        cid = len(self.channels) + 1
        self.channels[cid] = Channel(
            id=cid,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=metadata or {},
        )
        self._kind_of_channel[cid] = kind or kind_of(topic)
        self._write_records(self.channels[cid])
        return cid

    def add_message(
        self, channel_id: int, log_time: int, publish_time: int, sequence: int, data
    ) -> None:
        kind = self._kind_of_channel[channel_id]
        chunk = self._chunks[kind]
        chunk.add(channel_id, log_time, publish_time, sequence, data)
        self._channel_counts[channel_id] += 1
        self.messages += 1
        if self.first_log_ns is None:
            self.first_log_ns = log_time
        self.first_log_ns = min(self.first_log_ns, log_time)
        self.last_log_ns = max(self.last_log_ns, log_time)
        if chunk.size >= self.policies[kind].chunk_bytes:
            self._close_chunk(kind)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        record = Metadata(name=name, metadata={k: str(v) for k, v in data.items()})
        offset = self.pos
        self._write_records(record)
        self._metadata_indexes.append(
            MetadataIndex(offset=offset, length=self.pos - offset, name=name)
        )

    # -- high level
    def channel_for(self, topic: str, schema: str | None) -> int:
        """The channel of (topic, message type), registered (with its schema) on first use."""
        cid = self._channel_ids.get((topic, schema or ""))
        if cid is not None:
            return cid
        if schema is None:
            cid = self.register_channel(topic, OPAQUE_ENCODING, 0)
        else:
            sid = self._schema_ids.get(schema)
            encoding, data, msg_encoding = schema_for(schema)
            if sid is None:
                sid = self._schema_ids[schema] = self.register_schema(schema, encoding, data)
            cid = self.register_channel(topic, msg_encoding, sid)
        self._channel_ids[(topic, schema or "")] = cid
        return cid

    def write(self, topic: str, payload, log_time_ns: int, info: Peek | None = None) -> None:
        """Record ``payload`` (bytes as received) on ``topic``; ``info`` is its ``peek``
        (computed here when not given). Unparseable payloads go to a schema-less channel."""
        info = info if info is not None else peek(payload)
        cid = self.channel_for(topic, info.schema if info else None)
        pub, seq = (info.t_ns, info.seq) if info else (log_time_ns, 0)
        self.add_message(cid, log_time_ns, pub, seq, payload)

    def close_stale(self) -> None:
        """Close every open chunk older than its policy's max_chunk_s (call when idle)."""
        now = time.monotonic_ns()
        for kind, chunk in self._chunks.items():
            age = self.policies[kind].max_chunk_s * 1e9
            if chunk.messages and now - chunk.opened_ns >= age:
                self._close_chunk(kind)

    def flush(self) -> None:
        """Close every open chunk: everything added so far is in the file."""
        for kind in self._chunks:
            self._close_chunk(kind)

    def _close_chunk(self, kind: str) -> None:
        chunk = self._chunks[kind]
        if chunk.messages == 0:
            return
        compression = self.policies[kind].compression
        if compression == "none":
            body, label = chunk.pieces, ""
            body_len = chunk.size
        else:
            raw = b"".join(chunk.pieces)
            data = zstandard.compress(raw) if compression == "zstd" else lz4.frame.compress(raw)
            body, label, body_len = [data], compression, len(data)
        comp = label.encode()
        length = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + body_len
        head = _CHUNK_HEAD.pack(
            Opcode.CHUNK, length, chunk.start, chunk.end, chunk.size, chunk.crc
        ) + struct.pack(f"<I{len(comp)}sQ", len(comp), comp, body_len)
        start = self.pos
        index_start = start + len(head) + body_len
        rb = RecordBuilder()
        offsets = {}
        for cid, entries in chunk.index.items():
            offsets[cid] = index_start + rb.count
            MessageIndex(channel_id=cid, records=entries).write(rb)
        index = rb.end()
        # the chunk and its index in one write: both are in the file, or neither counts
        # (the chunk stays open, its messages pending) and salvage cuts what was written
        self._write([head, *body, index])
        self.flushed_messages += chunk.messages
        self.flushed_by_kind[kind] += chunk.messages
        self.chunk_count += 1
        self._chunks[kind] = _OpenChunk()
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.start,
                message_end_time=chunk.end,
                chunk_start_offset=start,
                chunk_length=index_start - start,
                message_index_offsets=offsets,
                message_index_length=len(index),
                compression=label,
                compressed_size=body_len,
                uncompressed_size=chunk.size,
            )
        )

    def close(self, background_sync: bool = False) -> threading.Thread | None:
        """Close the open chunks, write the summary and footer, fsync, close the file.
        ``background_sync``: fsync and close on a thread of its own (returned), so that a
        rotation does not stall the writer while gigabytes of dirty pages reach the disk."""
        if self.closed:
            return None
        self.flush()
        data_end = self.pos
        try:
            return self._finish(background_sync)
        except OSError:
            if not self.finished:  # no footer: the end of the data is where salvage cuts
                self.pos = data_end
            raise

    def _finish(self, background_sync: bool) -> threading.Thread | None:
        self._write_records(DataEnd(data_section_crc=0))
        summary_start = self.pos
        sb = RecordBuilder()
        groups = []

        def group(opcode: int, records) -> None:
            begin = sb.count
            for r in records:
                r.write(sb)
            groups.append(SummaryOffset(opcode, summary_start + begin, sb.count - begin))

        stats = Statistics(
            attachment_count=0,
            channel_count=len(self.channels),
            channel_message_counts=dict(self._channel_counts),
            chunk_count=self.chunk_count,
            message_count=self.messages,
            message_end_time=self.last_log_ns,
            message_start_time=self.first_log_ns or 0,
            metadata_count=len(self._metadata_indexes),
            schema_count=len(self.schemas),
        )
        group(Opcode.SCHEMA, self.schemas.values())
        group(Opcode.CHANNEL, self.channels.values())
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offsets_start = summary_start + sb.count
        for g in groups:
            g.write(sb)
        summary = sb.end()
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start),
            zlib.crc32(summary),
        )
        rb = RecordBuilder()
        Footer(summary_start, offsets_start, crc).write(rb)
        self._write([summary, rb.end(), MAGIC])
        self.closed = self.finished = True
        if background_sync:
            t = threading.Thread(target=self._sync_and_close, name="mcap-fsync", daemon=True)
            t.start()
            return t
        self._sync_and_close()
        return None

    def _sync_and_close(self) -> None:
        try:
            if self.fsync_on_close:
                os.fsync(self._fd)
        finally:
            self._close_fd()

    def _close_fd(self) -> None:
        if self._fd_open:
            self._fd_open = False
            with contextlib.suppress(OSError):
                os.close(self._fd)

    def abandon(self) -> None:
        """Close the descriptor without a footer; ``recover`` the file."""
        if not self.closed:
            self.closed = True
            self._close_fd()

    def discard(self) -> None:
        """Close the descriptor and remove the file."""
        self.abandon()
        with contextlib.suppress(OSError):
            self.path.unlink()

    def salvage(self) -> bool:
        """After a write error: keep what reached the file and finish it if the disk still
        takes a summary and footer (a few KiB, often there once the torn write is cut).

        The open chunks are dropped: their messages (``pending_messages`` before the call)
        are lost, and the statistics count only what is in the file. The file is cut back
        to its last whole record, then closed as usual. True if it is finished; False if
        even that failed: it then ends at a whole record without a footer (``recover``
        reads all of it)."""
        if self.closed:
            return self.finished
        for chunk in self._chunks.values():
            self.messages -= chunk.messages
            for cid, entries in chunk.index.items():
                self._channel_counts[cid] -= len(entries)
        self._chunks = {k: _OpenChunk() for k in self.policies}
        self.first_log_ns = min((c.message_start_time for c in self._chunk_indexes), default=None)
        self.last_log_ns = max((c.message_end_time for c in self._chunk_indexes), default=0)
        try:
            os.ftruncate(self._fd, self.pos)
            os.lseek(self._fd, self.pos, os.SEEK_SET)  # a failed write moved the offset
            self.close()
            return True
        except OSError:
            if self.finished:  # the footer is written; its fsync failed
                return True
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self.pos)
            self.abandon()
            return False


@dataclass(frozen=True)
class RotationPolicy:
    """When a recording starts its next file (0: never)."""

    max_bytes: int = 0
    max_seconds: float = 0.0


ABANDONED_SUFFIX = ".abandoned.mcap"


class Recording:
    """A directory of MCAP files ``<prefix>-<UTC time>-<nnn>.mcap``, rotated by size or
    duration; every file opens with the ``modewatch`` metadata record given here.

    ``paths``: the files written, each finished (or, while open, being written).
    ``abandoned``: files given up after a write error that could not be finished,
    renamed ``*.abandoned.mcap``: whole records without a footer (``fail``).
    """

    def __init__(
        self,
        directory: str | Path,
        prefix: str,
        metadata: dict[str, str],
        policies: dict[str, ChunkPolicy] | None = None,
        rotation: RotationPolicy = RotationPolicy(),
        library: str = "",
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.prefix, self.metadata = prefix, metadata
        self.policies, self.rotation, self.library = policies, rotation, library
        self.file: McapFile | None = None
        self.paths: list[Path] = []
        self.abandoned: list[Path] = []
        self._done_messages = 0
        self._done_views = 0
        self._done_bytes = 0
        self._opened = 0.0
        self._extra_metadata: list[tuple[str, dict[str, str]]] = []
        self._syncs: list[threading.Thread] = []
        self._view_seq: Counter[str] = Counter()

    def _open(self) -> McapFile:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        path = self.directory / f"{self.prefix}-{stamp}-{len(self.paths):03d}.mcap"
        n = 1
        while path.exists():  # a recorder restarted within the second: never overwrite
            path = path.with_name(f"{self.prefix}-{stamp}-{len(self.paths):03d}.{n}.mcap")
            n += 1
        f = McapFile(path, self.policies, self.library)  # an OSError here leaves no file
        try:
            f.add_metadata("modewatch", {**self.metadata, "file_index": str(len(self.paths))})
            for name, data in self._extra_metadata:
                f.add_metadata(name, data)
        except OSError:
            f.discard()  # a file without its modewatch record is not one of ours
            raise
        self.file = f
        self.paths.append(path)
        self._opened = time.monotonic()
        return f

    def write(self, topic: str, payload, log_time_ns: int, info: Peek | None = None) -> None:
        f = self.file or self._open()
        f.write(topic, payload, log_time_ns, info)
        if self._due():
            self.rotate()

    def write_view(self, topic: str, log_time_ns: int, view: views.View) -> None:
        """Record a view's point (``afm_core.foxglove_views``) as JSON on its topic."""
        seq = self._view_seq[topic]
        self._view_seq[topic] += 1
        info = Peek(view.SCHEMA, seq, log_time_ns, getattr(view, "run_id", ""))
        self.write(topic, view.model_dump_json().encode(), log_time_ns, info)

    def add_metadata(self, name: str, data: dict[str, str], every_file: bool = False) -> None:
        """A metadata record in the current file (and, with ``every_file``, in each later
        file too)."""
        if every_file:
            self._extra_metadata.append((name, data))
        (self.file or self._open()).add_metadata(name, data)

    def _due(self) -> bool:
        f, r = self.file, self.rotation
        if f is None:
            return False
        return bool(
            (r.max_bytes and f.pos >= r.max_bytes)
            or (r.max_seconds and time.monotonic() - self._opened >= r.max_seconds)
        )

    def idle(self) -> None:
        """Called when nothing arrived for a while: close stale chunks, rotate if due."""
        if self.file is not None:
            self.file.close_stale()
            if self._due():
                self.rotate()

    def rotate(self, background_sync: bool = True) -> None:
        """Finish the current file (its fsync on a thread of its own); the next message
        opens the next file."""
        self._syncs = [t for t in self._syncs if t.is_alive()]
        if self.file is not None:
            t = self.file.close(background_sync)
            if t is not None:
                self._syncs.append(t)
            self._done_messages += self.file.flushed_messages
            self._done_views += self.file.flushed_by_kind["view"]
            self._done_bytes += self.file.flushed_bytes
            self.file = None

    def fail(self) -> int:
        """Give the current file up after a write error; returns the messages it still held
        in open chunks (lost; views not counted). What reached the file is kept and finished
        if the disk takes a footer (``McapFile.salvage``): then it stays in ``paths``. A
        file that holds no message is removed, whether or not it could be finished: on a
        full disk every retry would otherwise leave one. One that holds messages but no
        footer is renamed ``*.abandoned.mcap`` and moved from ``paths`` to ``abandoned``:
        never listed as a good output, and finished by the next recorder started on the
        directory (or ``afm mcap recover``)."""
        f = self.file
        if f is None:
            return 0
        self.file = None
        lost = f.pending_messages - f.pending_views  # views are made again, not lost
        finished = f.salvage()
        self._done_messages += f.flushed_messages
        self._done_views += f.flushed_by_kind["view"]
        if f.flushed_messages == 0:
            self.paths.remove(f.path)
            with contextlib.suppress(OSError):
                f.path.unlink()
            return lost
        self._done_bytes += f.flushed_bytes
        if not finished:
            self.paths.remove(f.path)
            dest = f.path.with_name(f.path.name.removesuffix(".mcap") + ABANDONED_SUFFIX)
            try:
                os.replace(f.path, dest)
            except OSError:
                dest = f.path  # listed as abandoned under its own name
            self.abandoned.append(dest)
        return lost

    def close(self) -> None:
        """Finish the current file and wait until every file is on disk."""
        self.rotate(background_sync=False)
        for t in self._syncs:
            t.join()
        self._syncs.clear()

    @property
    def flushed_messages(self) -> int:
        return self._done_messages + (self.file.flushed_messages if self.file else 0)

    @property
    def flushed_bytes(self) -> int:
        return self._done_bytes + (self.file.flushed_bytes if self.file else 0)

    @property
    def pending_messages(self) -> int:
        return self.file.pending_messages if self.file else 0

    @property
    def flushed_views(self) -> int:
        """Of ``flushed_messages``, the views (``write_view``)."""
        return self._done_views + (self.file.flushed_by_kind["view"] if self.file else 0)

    @property
    def pending_views(self) -> int:
        return self.file.pending_views if self.file else 0


# --- reading ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Record:
    """One message read back: its channel's topic and schema, times, sequence, bytes."""

    topic: str
    schema: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def read_messages(
    path: str | Path, topics: list[str] | None = None, with_views: bool = False
) -> Iterator[Record]:
    """Every message of a finished file in log-time order (``topics``: fnmatch patterns
    on the topic), without the views written beside them unless ``with_views``. A file
    without a footer raises McapError: ``recover`` it first."""
    with open(path, "rb") as f:
        reader, summary = _summary(f, path)
        wanted = None
        if topics or not with_views:
            wanted = [
                c.topic
                for c in summary.channels.values()
                if (with_views or not views.is_view_topic(c.topic))
                and (not topics or any(fnmatch.fnmatchcase(c.topic, p) for p in topics))
            ]
            if not wanted:
                return
        try:
            for schema, channel, msg in reader.iter_messages(topics=wanted, log_time_order=True):
                yield Record(
                    channel.topic,
                    schema.name if schema else "",
                    msg.log_time,
                    msg.publish_time,
                    msg.sequence,
                    msg.data,
                )
        except McapError:
            raise
        except Exception as exc:  # a corrupt chunk: struct, zstd, lz4, KeyError, ...
            raise McapError(f"{path}: corrupt ({type(exc).__name__}: {exc})") from exc


def check_finished(path: str | Path) -> Path:
    """``path`` if it names a finished MCAP file (its summary reads), else UserError
    saying what is wrong: what a command that reads a whole recording checks first."""
    p = input_file(path, "an MCAP recording", ".mcap")
    with open(p, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise UserError(f"{path}: not an MCAP file (it does not begin as one)")
        f.seek(0)
        try:
            _summary(f, p)
        except McapError as exc:
            raise UserError(str(exc)) from None
    return p


def topics_of(path: str | Path, patterns: list[str] | None = None) -> list[str]:
    """The topics of a finished file's channels (``patterns``: fnmatch), sorted."""
    with open(path, "rb") as f:
        _, summary = _summary(f, path)
    return sorted(
        {
            c.topic
            for c in summary.channels.values()
            if patterns is None or any(fnmatch.fnmatchcase(c.topic, p) for p in patterns)
        }
    )


def _summary(f, path):
    try:
        reader = make_reader(f)  # a file under 8 bytes: struct.error
        summary = reader.get_summary()
    except Exception as exc:  # McapError, or what a corrupt summary raises: struct, UTF-8, ...
        raise McapError(f"{path}: no summary ({exc}); run 'afm mcap recover' on it") from None
    if summary is None:
        raise McapError(f"{path}: no summary; run 'afm mcap recover' on it")
    return reader, summary


@dataclass
class Scan:
    """What a sequential read of a file found, up to its first incomplete record."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    header: Header | None = None
    chunks: int = 0
    chunk_compression: Counter[str] = field(default_factory=Counter)
    complete: bool = False  # a footer was reached
    good_bytes: int = 0  # end of the last complete record
    file_bytes: int = 0
    stopped: str = ""  # why the read ended early, if it did


def scan(path: str | Path, scan_out: Scan) -> Iterator[Message]:
    """Every message of every complete record in file order, fine with a crashed file
    (no footer, a torn last chunk). Fills ``scan_out`` as it goes: schemas, channels,
    metadata, and where and why it stopped."""
    s = scan_out
    s.file_bytes = os.path.getsize(path)
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=1 << 32)
        records = reader.records
        while True:
            try:
                r = next(records)
                if isinstance(r, Chunk):
                    body = breakup_chunk(r, validate_crc=True)
                    if r.compression == "" and len(r.data) != r.uncompressed_size:
                        raise McapError("chunk cut short")
            except StopIteration:
                return
            except Exception as exc:  # whatever a torn tail raises ends the scan there
                s.stopped = f"{type(exc).__name__}: {exc}"[:200] or type(exc).__name__
                return
            s.good_bytes = f.tell()
            if isinstance(r, Chunk):
                s.chunks += 1
                s.chunk_compression[r.compression or "none"] += 1
                for rec in body:
                    if isinstance(rec, Message):
                        if not _known(s, rec):
                            return
                        yield rec
                    elif isinstance(rec, Schema):
                        s.schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        s.channels[rec.id] = rec
            elif isinstance(r, Message):
                if not _known(s, r):
                    return
                yield r
            elif isinstance(r, Schema):
                s.schemas[r.id] = r
            elif isinstance(r, Channel):
                s.channels[r.id] = r
            elif isinstance(r, Metadata):
                s.metadata.append(r)
            elif isinstance(r, Header):
                s.header = r
            elif isinstance(r, DataEnd):
                s.complete = True  # the summary that follows repeats what we have
                return


def _known(s: Scan, msg: Message) -> bool:
    """Whether a message's channel (and its schema) came before it, as MCAP requires; if
    not, the file is corrupt from there on and the scan stops (``stopped`` says why)."""
    ch = s.channels.get(msg.channel_id)
    if ch is not None and (ch.schema_id == 0 or ch.schema_id in s.schemas):
        return True
    s.stopped = f"a message on channel {msg.channel_id}, which has no channel or schema record"
    return False


@dataclass(frozen=True)
class RecoverReport:
    messages: int
    chunks_read: int
    channels: int
    metadata: int
    complete_source: bool
    salvaged_bytes: int
    source_bytes: int
    stopped: str


def recover(
    src: str | Path, dst: str | Path, policies: dict[str, ChunkPolicy] | None = None
) -> RecoverReport:
    """Write every message of every complete record of ``src`` (typically a recording
    whose writer was killed: no footer, a torn last chunk) into a valid file ``dst``:
    same topics, schemas, metadata, times and sequence numbers, bytes unchanged."""
    s = Scan()
    out = McapFile(dst, policies, library="modewatch-recover")
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    n = 0
    meta_done = 0
    for msg in scan(src, s):
        for md in s.metadata[meta_done:]:
            out.add_metadata(md.name, md.metadata)
        meta_done = len(s.metadata)
        cid = channel_map.get(msg.channel_id)
        if cid is None:
            ch = s.channels[msg.channel_id]
            sid = 0
            if ch.schema_id:
                sid = schema_map.get(ch.schema_id, 0)
                if not sid:
                    sc = s.schemas[ch.schema_id]
                    sid = schema_map[ch.schema_id] = out.register_schema(
                        sc.name, sc.encoding, sc.data
                    )
            cid = channel_map[msg.channel_id] = out.register_channel(
                ch.topic, ch.message_encoding, sid, ch.metadata
            )
        out.add_message(cid, msg.log_time, msg.publish_time, msg.sequence, msg.data)
        n += 1
    for md in s.metadata[meta_done:]:
        out.add_metadata(md.name, md.metadata)
    out.close()
    return RecoverReport(
        messages=n,
        chunks_read=s.chunks,
        channels=len(channel_map),
        metadata=len(s.metadata),
        complete_source=s.complete,
        salvaged_bytes=s.good_bytes,
        source_bytes=s.file_bytes,
        stopped=s.stopped,
    )


SEQ_JUMP_MAX = 1 << 32  # 50 days of a 1 kHz key: a hole wider is not loss one could believe


class SeqTrack:
    """One publisher's sequence numbers on one key within one run, counted the one way
    ``afm inspect`` and the recorder count them (into the ``counts`` given to each call).

    The number after the mark (the last one accepted) carries the stream on at once. Any
    other number (a hole, a step back, a restart, a jump) is believed only once the
    numbers after it bear it out: it opens a candidate, which is taken when
    ``RESYNC_AFTER`` numbers in a row go on from it (each 1 to ``SEQ_JUMP_MAX`` past the
    one before) while the mark's stream does not. So one forged or stray message (seq
    2**62 in the live run) never becomes the mark that every later real message is
    judged against: when the mark's stream goes on, the candidate's messages are strays,
    ``seq_implausible`` (ahead of the mark) or ``seq_out_of_order`` (behind it). A
    candidate taken is counted by where it starts: ahead of the mark, a hole
    (``seq_gaps``; ``seq_missing`` numbers missing), or ``seq_resyncs`` past
    ``SEQ_JUMP_MAX`` (no loss believable); at or behind it, a restarted publisher
    (``seq_restarts``). Its own holes count as holes. Counts of a hole therefore come up
    to ``RESYNC_AFTER`` messages after it; ``finish`` takes a candidate still open when
    the data end (nothing contradicted it).

    ``stride``: the recording kept only the multiples of it (the recorder's ``--raw
    every:N``); the numbers in between, which it never had, are ``seq_thinned``, not
    missing. ``first``: the first number accepted (None before).
    """

    def __init__(self, stride: int = 1) -> None:
        self.stride = max(1, stride)
        self.first: int | None = None
        self.last: int | None = None
        self._cand: list[int] = []

    def step(self, counts: MutableMapping[str, int], seq: int) -> None:
        last, cand = self.last, self._cand
        on_cand = bool(cand) and 0 < seq - cand[-1] <= SEQ_JUMP_MAX
        if last is None and not on_cand and 0 <= seq <= SEQ_JUMP_MAX:
            self._drop(counts)
            self.first = self.last = seq
            return
        if last is not None and seq > last and self._kept(last, seq) == 0:  # the next one
            self._drop(counts)
            self._hole(counts, last, seq)
            self.last = seq
            return
        if on_cand:
            cand.append(seq)
        else:
            self._drop(counts)
            self._cand = [seq]
        if len(self._cand) >= RESYNC_AFTER:
            self._take(counts)

    def finish(self, counts: MutableMapping[str, int]) -> None:
        """The data end: a candidate still open is taken."""
        if self._cand:
            self._take(counts)

    def _kept(self, a: int, b: int) -> int:
        """Numbers strictly between a and b (a < b) the recording would have kept."""
        return (b - 1) // self.stride - a // self.stride

    def _hole(self, counts: MutableMapping[str, int], a: int, b: int) -> None:
        missing = self._kept(a, b)
        if missing:
            counts["seq_gaps"] += 1
            counts["seq_missing"] += missing
        if b - a - 1 > missing:
            counts["seq_thinned"] += b - a - 1 - missing

    def _drop(self, counts: MutableMapping[str, int]) -> None:
        for seq in self._cand:
            ahead = self.last is None or seq > self.last
            counts["seq_implausible" if ahead else "seq_out_of_order"] += 1
        self._cand = []

    def _take(self, counts: MutableMapping[str, int]) -> None:
        cand, last = self._cand, self.last
        start = cand[0]
        if last is None or start - last > SEQ_JUMP_MAX:
            counts["seq_resyncs"] += 1
        elif start > last:
            self._hole(counts, last, start)
        else:
            counts["seq_restarts"] += 1
        for a, b in itertools.pairwise(cand):
            self._hole(counts, a, b)
        if self.first is None:
            self.first = start
        self.last, self._cand = cand[-1], []


SEQ_COUNTS = (
    "seq_gaps",
    "seq_missing",
    "seq_thinned",
    "seq_restarts",
    "seq_out_of_order",
    "seq_implausible",
    "seq_resyncs",
)


def raw_every(metadata: list[Metadata]) -> int:
    """N of the recorder's ``--raw every:N`` from a file's ``modewatch`` record (the
    recorder's settings as JSON); 1 if it kept every raw chunk or says nothing."""
    for md in metadata:
        if md.name != "modewatch":
            continue
        try:
            raw = json.loads(md.metadata.get("recorder", "{}")).get("raw", "all")
            every = int(raw.removeprefix("every:")) if raw.startswith("every:") else 1
        except (ValueError, TypeError, AttributeError, RecursionError):
            every = 1
        return max(every, 1)
    return 1


def summarize(path: str | Path) -> dict:
    """What ``afm inspect`` prints: topics with counts, rates and sequence counts,
    duration, runs, metadata, and whether the file is complete (a crashed file is read up
    to its tear).

    Sequence numbers are the messages' own (from their headers: MCAP keeps only the
    lower 32 bits), counted per channel and run with ``SeqTrack``: a new run on a topic
    is a ``run_changes``, not a restart or a hole, and on raw topics of a file the
    recorder thinned (``--raw every:N``, from its ``modewatch`` record) the chunks it
    skipped on purpose are ``seq_thinned``, apart from real loss (``seq_missing``).
    ``sequence`` sums these over the topics; ``runs`` lists the runs the messages
    belong to, with whether their RunStart and RunStop are in the file."""
    s = Scan()
    per: dict[int, dict] = {}
    tracks: dict[int, SeqTrack] = {}
    runs: dict[str, dict] = {}
    t_first, t_last = None, 0
    for msg in scan(path, s):
        info = peek(msg.data)
        seq, run = (info.seq, info.run_id) if info else (msg.sequence, "")
        c = per.get(msg.channel_id)
        if c is None:
            topic = s.channels[msg.channel_id].topic
            stride = raw_every(s.metadata) if kind_of(topic) == "raw" else 1
            c = per[msg.channel_id] = {
                "messages": 0,
                "bytes": 0,
                "first_ns": msg.log_time,
                "last_ns": msg.log_time,
                "seq_first": seq,
                "seq_last": seq,
                "seq_stride": stride,
                **dict.fromkeys(SEQ_COUNTS, 0),
                "run_changes": 0,
                "run_id": run,
            }
            tracks[msg.channel_id] = SeqTrack(stride)
        elif run != c["run_id"]:
            tracks[msg.channel_id].finish(c)
            tracks[msg.channel_id] = SeqTrack(c["seq_stride"])
            c["run_changes"] += 1
            c["run_id"] = run
        tracks[msg.channel_id].step(c, seq)
        c["seq_last"] = seq
        c["messages"] += 1
        c["bytes"] += len(msg.data)
        c["first_ns"] = min(c["first_ns"], msg.log_time)
        c["last_ns"] = max(c["last_ns"], msg.log_time)
        t_first = msg.log_time if t_first is None else min(t_first, msg.log_time)
        t_last = max(t_last, msg.log_time)
        if run:
            _note_run(runs, run, info, msg.data)
    for cid, track in tracks.items():
        track.finish(per[cid])
    duration = (t_last - t_first) / 1e9 if t_first is not None else 0.0
    topics = []
    for cid, c in sorted(per.items(), key=lambda kv: s.channels[kv[0]].topic):
        ch = s.channels[cid]
        span = (c.pop("last_ns") - c.pop("first_ns")) / 1e9
        c.pop("run_id")
        rate = (c["messages"] - 1) / span if span > 0 else 0.0
        schema = s.schemas[ch.schema_id].name if ch.schema_id in s.schemas else ""
        topics.append(
            {
                "topic": ch.topic,
                "schema": schema,
                "message_encoding": ch.message_encoding,
                **c,
                "rate_hz": round(rate, 3),
                "mb_per_s": round(c["bytes"] / duration / 1e6, 3) if duration > 0 else 0.0,
            }
        )
    return {
        "file": str(path),
        "bytes": s.file_bytes,
        "complete": s.complete,
        "readable_bytes": s.good_bytes,
        "stopped": s.stopped,
        "library": s.header.library if s.header else "",
        "start_ns": t_first or 0,
        "end_ns": t_last,
        "duration_s": round(duration, 6),
        "messages": sum(t["messages"] for t in topics if not views.is_view_topic(t["topic"])),
        # the views the recorder wrote beside them (Foxglove topics): not received messages
        "views": sum(t["messages"] for t in topics if views.is_view_topic(t["topic"])),
        "chunks": s.chunks,
        "chunk_compression": dict(s.chunk_compression),
        "raw_every": raw_every(s.metadata),
        "sequence": {k: sum(t[k] for t in topics) for k in (*SEQ_COUNTS, "run_changes")},
        "runs": list(runs.values()),
        "topics": topics,
        "metadata": {md.name: md.metadata for md in s.metadata},
    }


def _note_run(runs: dict[str, dict], run: str, info: Peek | None, data: bytes) -> None:
    r = runs.get(run)
    if r is None:
        r = runs[run] = {"run_id": run, "messages": 0, "run_start": False, "run_stop": ""}
    r["messages"] += 1
    if info is not None and info.schema == "afm.RunStart":
        r["run_start"] = True
    elif info is not None and info.schema == "afm.RunStop":
        try:
            r["run_stop"] = str(json.loads(data)["status"])
        except (ValueError, KeyError, TypeError, RecursionError):
            r["run_stop"] = "?"


def last_seqs(path: str | Path) -> dict[str, tuple[str, int]]:
    """Topic -> (run id, seq) of the last message of ours on it in a finished file: where
    each key's record in it stops. Reads the summary and, per topic, the chunks from the
    end until one holds a message of that topic (one or two chunks, not the file)."""
    out: dict[str, tuple[str, int]] = {}
    with open(path, "rb") as f:
        reader, summary = _summary(f, path)
        try:
            for topic in sorted({c.topic for c in summary.channels.values()}):
                msgs = reader.iter_messages(topics=[topic], reverse=True)
                for _, _, msg in itertools.islice(msgs, 64):  # past a few payloads not ours
                    info = peek(msg.data)
                    if info is not None:
                        out[topic] = (info.run_id, info.seq)
                        break
        except McapError:
            raise
        except Exception as exc:  # a corrupt chunk: struct, zstd, lz4, KeyError, ...
            raise McapError(f"{path}: corrupt ({type(exc).__name__}: {exc})") from exc
    return out


def is_finished(path: str | Path) -> bool:
    """Whether a file ends as a finished MCAP file does (its closing magic): a recording
    whose writer was killed does not. Reads 8 bytes, not the file."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(MAGIC):
            return False
        f.seek(-len(MAGIC), os.SEEK_END)
        return f.read(len(MAGIC)) == MAGIC
