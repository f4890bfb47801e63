"""Reading MCAP back: messages in log-time order, topics, the checks a command makes
before it reads a whole file, and a sequential ``scan`` that reads a file up to its tear."""

from __future__ import annotations

import fnmatch
import itertools
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import (
    Channel,
    Chunk,
    DataEnd,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk

from afm_core import foxglove_views as views
from afm_core.config import UserError, input_file
from replay.mcap_io.format import MAGIC, peek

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
