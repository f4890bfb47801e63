"""What ``afm inspect`` says of a file: counts, rates, runs, and sequence numbers counted
the one way the recorder counts them (``SeqTrack``)."""

from __future__ import annotations

import itertools
import json
from collections.abc import MutableMapping
from pathlib import Path

from mcap.records import (
    Metadata,
)

from afm_core import foxglove_views as views
from afm_core.streams import RESYNC_AFTER
from replay.mcap_io.format import Peek, kind_of, peek
from replay.mcap_io.reader import Scan, scan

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
