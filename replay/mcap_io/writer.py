"""Writing MCAP: ``McapFile`` (one file: chunk streams of their own compression, written
with ``os.writev`` straight from the payloads) and ``Recording`` (a directory of rotating
files). The reasons are in the package's docstring."""

from __future__ import annotations

import contextlib
import os
import struct
import threading
import time
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from afm_core import foxglove_views as views
from replay.mcap_io.format import (
    MAGIC,
    OPAQUE_ENCODING,
    PROFILE,
    Compression,
    Peek,
    kind_of,
    peek,
    schema_for,
)

_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MSG_FIXED = 2 + 4 + 8 + 8
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_IOV_MAX = 512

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
            f, self.file = self.file, None  # then its counts: never counted twice
            self._done_messages += f.flushed_messages
            self._done_views += f.flushed_by_kind["view"]
            self._done_bytes += f.flushed_bytes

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
        lost = f.pending_messages - f.pending_views  # views lost are not messages lost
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
        f = self.file  # once: the status thread reads while the writer rotates
        return self._done_messages + (f.flushed_messages if f else 0)

    @property
    def flushed_bytes(self) -> int:
        f = self.file
        return self._done_bytes + (f.flushed_bytes if f else 0)

    @property
    def pending_messages(self) -> int:
        f = self.file
        return f.pending_messages if f else 0

    @property
    def flushed_views(self) -> int:
        """Of ``flushed_messages``, the views (``write_view``)."""
        f = self.file
        return self._done_views + (f.flushed_by_kind["view"] if f else 0)

    @property
    def pending_views(self) -> int:
        f = self.file
        return f.pending_views if f else 0
