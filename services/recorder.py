"""recorder: every message of ``afm/<instrument>/**`` (or the keys named), bytes as
received, into rotating MCAP files.

    python -m services.recorder --help     (or: afm record --help)

A Zenoh callback only stamps the receive time and appends to the recorder's own
bounded buffer; the main thread writes. The publisher never waits on the recorder:
when the buffer is full a message is dropped and counted, never lost silently. The
status beat carries every count, and at any moment

    received = written + pending + dropped_buffer_full + dropped_write_error + raw_skipped

(written: in a closed chunk in a file; pending: in the buffer or an open chunk).
SIGINT/SIGTERM: stop listening, write what is buffered, finish the file, exit 0. One
recorder a directory (``.recorder.lock``); a recorder started on a directory first
finishes the files a killed one left there (``finish_torn``), so every file is valid.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator

from afm_core import keys
from afm_core import messages as m
from afm_core.transport import Session, TransportConfig
from replay import mcap_io
from services._runner import (
    StatusBeat,
    Stopper,
    add_transport_args,
    service_cli,
)

log = logging.getLogger("afm.recorder")
SERVICE = "recorder"


class RecorderSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    out: Annotated[str, Field(description="Directory of the MCAP files")] = "recordings"
    names: Annotated[
        list[str], Field(description="Key names under afm/<instrument>/ to record ('**': all)")
    ] = ["**"]
    raw: Annotated[str, Field(description="Raw chunks: all, off, or every:N (seq % N == 0)")] = (
        "all"
    )
    compression_raw: mcap_io.Compression = "none"
    compression_json: Annotated[
        mcap_io.Compression, Field(description="Everything but raw: JSON and featurizer frames")
    ] = "zstd"
    chunk_mb: Annotated[float, Field(description="Raw chunk size, MiB", gt=0)] = 4.0
    max_chunk_s: Annotated[float, Field(description="A chunk closes at this age, s", gt=0)] = 1.0
    rotate_mb: Annotated[float, Field(description="Next file at MiB (0: never)", ge=0)] = 4096
    rotate_s: Annotated[float, Field(description="Next file after s (0: never)", ge=0)] = 0
    buffer_mb: Annotated[float, Field(description="Receive buffer, MiB", gt=0)] = 512.0

    @field_validator("raw")
    @classmethod
    def _raw(cls, v: str) -> str:
        if v in ("all", "off") or re.fullmatch(r"every:[1-9][0-9]*", v):
            return v
        raise ValueError(f"--raw must be all, off or every:N, not {v!r}")

    def policies(self) -> dict[str, mcap_io.ChunkPolicy]:
        return {
            "raw": mcap_io.ChunkPolicy(
                self.compression_raw, int(self.chunk_mb * (1 << 20)), self.max_chunk_s
            ),
            "other": mcap_io.ChunkPolicy(self.compression_json, 1 << 20, self.max_chunk_s),
        }


class Intake:
    """The recorder's own bounded buffer, filled on Zenoh's thread, emptied by the writer.

    ``put`` never blocks: past ``capacity`` bytes the message is dropped and counted.
    log_time is the receive time made strictly increasing, so log-time order is
    arrival order.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.counters: Counter[str] = Counter()
        self._q: deque[tuple[str, bytes, int]] = deque()
        self._bytes = 0
        self._last_t = 0
        self._cv = threading.Condition()

    def put(self, key: str, payload: bytes) -> None:
        n = len(payload)
        with self._cv:
            t = max(time.time_ns(), self._last_t + 1)
            self._last_t = t
            c = self.counters
            c["received"] += 1
            c["received_bytes"] += n
            if self._bytes + n > self.capacity:
                c["dropped_buffer_full"] += 1
                c["dropped_buffer_full_bytes"] += n
                return
            self._q.append((key, payload, t))
            self._bytes += n
            c["buffer_high_water_bytes"] = max(c["buffer_high_water_bytes"], self._bytes)
            self._cv.notify()

    def get(self, timeout: float) -> tuple[str, bytes, int] | None:
        with self._cv:
            if not self._q and not self._cv.wait_for(lambda: bool(self._q), timeout):
                return None
            item = self._q.popleft()
            self._bytes -= len(item[1])
            return item

    @property
    def queued(self) -> tuple[int, int]:
        with self._cv:
            return len(self._q), self._bytes


class Recorder:
    """The writer side: raw policy, MCAP files, the counts of everything."""

    def __init__(self, settings: RecorderSettings, instrument: str, metadata: dict[str, str]):
        self.settings, self.instrument = settings, instrument
        self.intake = Intake(int(settings.buffer_mb * (1 << 20)))
        self.counters: Counter[str] = Counter()
        every = settings.raw.partition(":")[2]
        self.raw_every = 0 if settings.raw == "off" else int(every or 1)
        self.recording = mcap_io.Recording(
            settings.out,
            instrument,
            metadata,
            settings.policies(),
            mcap_io.RotationPolicy(int(settings.rotate_mb * (1 << 20)), settings.rotate_s),
            library=f"modewatch/{metadata.get('software_version', '')}",
        )
        self.state = "recording"
        self._lost_in_files = 0
        self._raw_topic_suffix = "/" + keys.RAW
        self._last_seq: dict[str, tuple[str, int]] = {}  # key -> (run id, seq)
        self._started: set[str] = set()  # runs whose RunStart is recorded

    def handle(self, key: str, payload: bytes, t_ns: int) -> None:
        if payload[:4] == m.MAGIC and not m.intact(payload):
            # bytes other than those published (checksum mismatch): not a message; its
            # sequence number (if any) shows up as a hole in what follows
            self.counters["corrupt"] += 1
            return
        info = mcap_io.peek(payload)
        if info is not None and info.schema == "afm.RunStart":
            if info.run_id in self._started:  # live and from the state: once
                self.counters["run_start_duplicates"] += 1
                return
            self._started.add(info.run_id)
        if info is not None:
            self._track(key, info)
        if key.endswith(self._raw_topic_suffix) and (
            self.raw_every == 0 or (info is not None and info.seq % self.raw_every)
        ):
            self.counters["raw_skipped"] += 1
            return
        if info is None:
            self.counters["unparsed"] += 1
        elif info.schema == "afm.RunStart":
            self._note_run(payload)
        f = self.recording.file
        before = f.messages if f is not None else 0
        try:
            self.recording.write(key, payload, t_ns, info)
        except OSError as exc:
            f = self.recording.file
            taken = f is not None and f.messages > before  # then it is among the pending
            self._write_failed(exc, 0 if taken else 1)

    def _track(self, key: str, info: mcap_io.Peek) -> None:
        """What never reached the recorder, from each key's sequence numbers, counted as
        ``afm inspect`` counts a file (``mcap_io.count_seq_step``: holes within a run,
        restarts, steps back), and ``messages_before_join`` (a key first seen mid-run:
        the recorder started, or restarted, late)."""
        prev = self._last_seq.get(key)
        self._last_seq[key] = (info.run_id, info.seq)
        if prev is None and info.seq > 0:
            self.counters["messages_before_join"] += info.seq
        elif prev is not None and prev[0] == info.run_id:
            mcap_io.count_seq_step(self.counters, prev[1], info.seq)

    def _note_run(self, payload: bytes) -> None:
        """A run's start, as a metadata record too (config and software version)."""
        try:
            obj = json.loads(payload)
            self.recording.add_metadata(
                f"run {obj['run_id']}",
                {
                    "run_id": obj["run_id"],
                    "software_version": obj["software_version"],
                    "config": json.dumps(obj["config"], sort_keys=True),
                    "sample_rate_hz": repr(obj["sample_rate_hz"]),
                    "chunk_samples": str(obj["chunk_samples"]),
                },
            )
        except (ValueError, KeyError, TypeError):
            pass  # the message itself is recorded either way
        except OSError as exc:
            self._write_failed(exc, 0)

    def _write_failed(self, exc: OSError, this_message: int) -> None:
        lost = self.recording.abandon() + this_message
        self._lost_in_files += lost
        log.error("write failed (%s): %d messages lost; starting a new file", exc, lost)

    def idle(self) -> None:
        try:
            self.recording.idle()
        except OSError as exc:
            self._write_failed(exc, 0)

    def counts(self) -> dict[str, int]:
        c = Counter(dict.fromkeys(("dropped_buffer_full", "raw_skipped", "unparsed", "corrupt"), 0))
        c.update(self.intake.counters)
        c.update(self.counters)
        queued, queued_bytes = self.intake.queued
        c["written"] = self.recording.flushed_messages
        c["written_bytes"] = self.recording.flushed_bytes
        c["pending"] = queued + self.recording.pending_messages
        c["buffer_bytes"] = queued_bytes
        c["dropped_write_error"] = self._lost_in_files
        c["files"] = len(self.recording.paths)
        return dict(c)

    def run(self, stopper: Stopper) -> None:
        while not stopper.stopped:
            item = self.intake.get(timeout=0.2)
            if item is None:
                self.idle()
            else:
                self.handle(*item)

    def drain_and_close(self) -> None:
        self.state = "stopping"
        while (item := self.intake.get(timeout=0)) is not None:
            self.handle(*item)
        try:
            self.recording.close()
        except OSError as exc:
            self._write_failed(exc, 0)


LOCK_NAME = ".recorder.lock"


class DirectoryInUseError(RuntimeError):
    """Another live recorder writes this directory."""


def claim_directory(out: Path) -> int:
    """Hold ``out/.recorder.lock`` for the rest of this process (the kernel lets go when it
    dies, SIGKILL included): one recorder a directory, and a torn file in a directory
    nobody holds is a dead recorder's. Returns the lock's descriptor."""
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        msg = f"another recorder is writing {out} ({LOCK_NAME} is held)"
        raise DirectoryInUseError(msg) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd


def finish_torn(out: Path, counters: Counter[str]) -> list[Path]:
    """Finish every file a killed recorder left in ``out`` (no footer, a torn last chunk):
    each is rewritten in place with every complete record it holds (``mcap_io.recover``,
    then an atomic rename). What the torn tail held is lost; it is counted here
    (``bytes_torn``) and shows as a sequence gap in ``afm inspect``. Call it only while
    holding the directory (``claim_directory``)."""
    done = []
    for path in sorted(out.glob("*.mcap")):
        if mcap_io.is_finished(path):
            continue
        tmp = path.with_name(path.name + ".recovering")
        try:
            report = mcap_io.recover(path, tmp)
            os.replace(tmp, path)
        except (OSError, mcap_io.McapError) as exc:
            counters["files_unrecoverable"] += 1
            log.error("cannot finish %s, left as it is: %s", path, exc)
            tmp.unlink(missing_ok=True)
            continue
        torn = report.source_bytes - report.salvaged_bytes
        counters["files_recovered"] += 1
        counters["messages_recovered"] += report.messages
        counters["bytes_torn"] += torn
        log.warning(
            "finished %s, left unfinished by a recorder that died: %d messages kept, "
            "%d torn bytes lost",
            path.name,
            report.messages,
            torn,
        )
        done.append(path)
    return done


def join_run(session: Session, instrument: str, rec: Recorder, timeout: float = 2.0) -> None:
    """A recorder that joins a run under way still records its run/start: fpga_sim's
    read-only state carries it (the live one, if it also arrives, is recorded once)."""
    try:
        replies = session.query(keys.key(instrument, keys.STATE), b"", timeout=timeout)
        for raw in replies:
            start = m.ControlReply.model_validate_json(raw).run_start
            if start is not None:
                rec.counters["run_start_from_state"] += 1
                rec.intake.put(keys.key(instrument, keys.RUN_START), m.encode(start))
    except Exception as exc:  # no fpga_sim yet, or a reply of another shape: nothing missed
        log.info("no run under way learnt from %s: %s", keys.STATE, exc)


def main(settings: RecorderSettings, instrument: str, transport: TransportConfig) -> int:
    from afm_core.cli import software_version

    stopper = Stopper()
    try:
        lock = claim_directory(Path(settings.out))
    except DirectoryInUseError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        return 2
    metadata = {
        "software_version": software_version(),
        "instrument": instrument,
        "recorder": settings.model_dump_json(),
        "transport": transport.model_dump_json(),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    rec = Recorder(settings, instrument, metadata)
    finish_torn(Path(settings.out), rec.counters)
    with (
        Session(transport) as session,
        StatusBeat(session, instrument, SERVICE, rec.counts, lambda: rec.state),
    ):
        for name in settings.names:
            session.subscribe(keys.key(instrument, name), rec.intake.put)
        join_run(session, instrument, rec)
        rec.run(stopper)
    rec.drain_and_close()  # the session is closed: nothing more arrives
    counts = rec.counts()
    log.info("recorded: %s", json.dumps(counts, sort_keys=True))
    cpu = os.times()
    done = {**counts, "cpu_s": round(cpu.user + cpu.system, 3)}
    print(json.dumps({**done, "paths": [str(p) for p in rec.recording.paths]}), flush=True)
    os.close(lock)
    return 0


def build_parser() -> argparse.ArgumentParser:
    d = RecorderSettings()
    p = argparse.ArgumentParser(
        prog="afm record",
        description="Record every message of afm/<instrument>/** (or the keys named), bytes "
        "as received, to MCAP with schemas; rotates files; a SIGKILL loses at most the "
        "open chunks ('afm mcap recover' repairs the file).",
    )
    p.add_argument("--out", default=d.out, metavar="DIR", help="directory (default: %(default)s)")
    p.add_argument(
        "--keys",
        nargs="+",
        default=d.names,
        metavar="NAME",
        help="key names under afm/<instrument>/, e.g. raw periods 'status/*' (default: **)",
    )
    p.add_argument(
        "--raw",
        default=d.raw,
        help="raw chunks: all (default), off, or every:N (those with seq %% N == 0)",
    )
    p.add_argument("--compression-raw", choices=mcap_io.COMPRESSIONS, default=d.compression_raw)
    p.add_argument(
        "--compression-json",
        choices=mcap_io.COMPRESSIONS,
        default=d.compression_json,
        help="for everything but raw (default: %(default)s)",
    )
    p.add_argument("--chunk-mb", type=float, default=d.chunk_mb, help="raw chunk size, MiB")
    p.add_argument(
        "--max-chunk-s",
        type=float,
        default=d.max_chunk_s,
        help="a chunk is written at this age at the latest (default: %(default)s s)",
    )
    p.add_argument("--rotate-mb", type=float, default=d.rotate_mb, help="0: never")
    p.add_argument("--rotate-s", type=float, default=d.rotate_s, help="0: never (default)")
    p.add_argument(
        "--buffer-mb", type=float, default=d.buffer_mb, help="receive buffer (default: %(default)s)"
    )
    add_transport_args(p)
    return p


def settings_from_args(args: argparse.Namespace) -> RecorderSettings:
    return RecorderSettings(
        out=args.out,
        names=args.keys,
        raw=args.raw,
        compression_raw=args.compression_raw,
        compression_json=args.compression_json,
        chunk_mb=args.chunk_mb,
        max_chunk_s=args.max_chunk_s,
        rotate_mb=args.rotate_mb,
        rotate_s=args.rotate_s,
        buffer_mb=args.buffer_mb,
    )


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "recorder",
        build_parser(),
        argv,
        settings_from_args,
        lambda a, settings, transport: main(settings, a.instrument, transport),
    )


if __name__ == "__main__":
    sys.exit(cli())
