"""``recover``: every complete record of a file without a footer, copied into a valid one."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from replay.mcap_io.reader import Scan, scan
from replay.mcap_io.writer import ChunkPolicy, McapFile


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
