"""recorder: every message of ``afm/<instrument>/**`` (or the keys named), bytes as
received, into rotating MCAP files.

    python -m services.recorder --help     (or: afm record --help)

A Zenoh callback only stamps the receive time and appends to the recorder's own
bounded buffer; the main thread writes. The publisher never waits on the recorder:
when the buffer is full a message is dropped and counted, never lost silently. The
status beat carries every count, and at any moment

    received = written + pending + dropped_buffer_full + dropped_write_error
               + raw_skipped + corrupt + run_start_duplicates

(written: in a closed chunk in a file; pending: in the buffer or an open chunk; corrupt
and run_start_duplicates are not messages to record). SIGINT/SIGTERM: stop listening,
write what is buffered, finish the file, exit 0.

A write error (a full disk) does not stop the recorder, nor make it try a file a
message: the file is given up (``Recording.fail``: finished with what reached it if
the disk takes a footer, removed if it holds nothing, else renamed
``*.abandoned.mcap``), and for ``--retry-s`` (5 s) every message is counted as
``dropped_write_error`` without touching the disk; then the next message tries one new
file. So a full disk costs one file attempt and one ERROR line an interval, the state
reads ``write failing: <error>`` until a file opens again, and the summary printed at
exit lists good ``paths`` apart from ``abandoned`` ones, with ``write_errors`` and
``last_write_error``.

One recorder a directory (``.recorder.lock``). A recorder started on a directory
subscribes first, then finishes the files a killed one left there on a thread of its own
(``Repair``: a 1.8 GB file takes about 28 s, and nothing may go unrecorded meanwhile),
so every file ends valid; it touches only files that were there before it claimed the
directory. From the newest of those files it also learns where each key's record stops,
so that ``messages_before_join`` counts what no file holds (a restart's outage, or a
late join's run so far), not the whole run (``Recorder._track`` says exactly what).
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
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator

from afm_core import foxglove_views as views
from afm_core import keys
from afm_core import messages as m
from afm_core.about import software_version
from afm_core.transport import Session, TransportConfig
from replay import mcap_io
from services._runner import (
    RejectLog,
    StatusBeat,
    Stopper,
    add_transport_args,
    raw_policy,
    service_cli,
)
from services._settings import add_settings, settings_of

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
    compression_raw: Annotated[
        mcap_io.Compression, Field(description="Raw chunks (zstd: 1.23x on noisy int16)")
    ] = "none"
    compression_json: Annotated[
        mcap_io.Compression, Field(description="Everything but raw: JSON and featurizer frames")
    ] = "zstd"
    chunk_mb: Annotated[float, Field(description="Raw chunk size, MiB", gt=0)] = 4.0
    max_chunk_s: Annotated[float, Field(description="A chunk closes at this age, s", gt=0)] = 1.0
    rotate_mb: Annotated[float, Field(description="Next file at MiB (0: never)", ge=0)] = 4096
    rotate_s: Annotated[float, Field(description="Next file after s (0: never)", ge=0)] = 0
    buffer_mb: Annotated[float, Field(description="Receive buffer, MiB", gt=0)] = 512.0
    retry_s: Annotated[
        float, Field(description="After a write error, s before the next file is tried", gt=0)
    ] = 5.0
    views: Annotated[
        bool,
        Field(
            description="Write beside raw, periods, windows, pred and modes the views the "
            "live Foxglove bridge shows (deflection envelope, frequency response, orbits, "
            "flags), so that the file shows in Foxglove"
        ),
    ] = True

    @field_validator("raw")
    @classmethod
    def _raw(cls, v: str) -> str:
        return raw_policy(v)

    def policies(self) -> dict[str, mcap_io.ChunkPolicy]:
        return {
            "raw": mcap_io.ChunkPolicy(
                self.compression_raw, int(self.chunk_mb * (1 << 20)), self.max_chunk_s
            ),
            "other": mcap_io.ChunkPolicy(self.compression_json, 1 << 20, self.max_chunk_s),
            "view": mcap_io.ChunkPolicy(self.compression_json, 1 << 20, self.max_chunk_s),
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
    """The writer side: raw policy, MCAP files, the counts of everything.

    ``clock``: monotonic seconds, for the back-off after a write error (tests pass
    their own). ``learn_from(repair)``: judge ``messages_before_join`` against where
    the directory's files stop (see ``_track``) once ``repair`` has read them.
    """

    def __init__(
        self,
        settings: RecorderSettings,
        instrument: str,
        metadata: dict[str, str],
        clock: Callable[[], float] = time.monotonic,
    ):
        self.settings, self.instrument = settings, instrument
        self.intake = Intake(int(settings.buffer_mb * (1 << 20)))
        self.counters: Counter[str] = Counter()
        every = settings.raw.partition(":")[2]
        self.raw_every = 0 if settings.raw == "off" else int(every or 1)
        self.recording = mcap_io.Recording(
            settings.out,
            instrument,
            # the settings in every file: afm inspect reads the raw thinning from them
            {**metadata, "recorder": settings.model_dump_json()},
            settings.policies(),
            mcap_io.RotationPolicy(int(settings.rotate_mb * (1 << 20)), settings.rotate_s),
            library=f"modewatch/{metadata.get('software_version', '')}",
        )
        self.state = "recording"
        self.last_write_error = ""
        self._clock = clock
        self._retry_at: float | None = None  # while failing: when the next file may be tried
        self._failing_since = 0.0
        self._dropped_at_failure = 0  # dropped_write_error when the failing began
        self._raw_topic_suffix = "/" + keys.RAW
        self._seq: dict[str, tuple[str, mcap_io.SeqTrack]] = {}  # key -> (run id, its track)
        self._joined: set[str] = set()
        self._joins: list[tuple[str, str, int]] = []  # (key, run id, first seq) not yet judged
        self._repair: Repair | None = None
        self._started: set[str] = set()  # runs whose RunStart is recorded
        self.views = views.Previews(instrument) if settings.views else None
        self.view_rejects = RejectLog(log, "view")

    def learn_from(self, repair: Repair) -> None:
        """Judge each key's join against ``repair.history`` once ``repair.done``."""
        self._repair = repair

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
        if self._joins:
            self._settle_joins()
        if key.endswith(self._raw_topic_suffix) and (
            self.raw_every == 0 or (info is not None and info.seq % self.raw_every)
        ):
            self.counters["raw_skipped"] += 1
            return
        if info is None:
            self.counters["unparsed"] += 1
        if self._backing_off():
            self.counters["dropped_write_error"] += 1
            return
        if info is not None and info.schema == "afm.RunStart":
            self._note_run(payload)
            if self._backing_off():  # its metadata record could not be written: nor can it
                self.counters["dropped_write_error"] += 1
                return
        self._write(key, payload, t_ns, info)

    def _track(self, key: str, info: mcap_io.Peek) -> None:
        """What never reached the recorder, from each key's sequence numbers, counted
        per run as ``afm inspect`` counts a file (``mcap_io.SeqTrack``: holes, restarts,
        steps back; a stray number such as a forged 2**62 is ``seq_implausible`` and
        never the mark later messages are judged by), and where the key was joined.

        ``messages_before_join``: the messages of the run a key was first seen in that
        were published before this recorder listened and are in none of this
        directory's files: what a consumer of the directory lacks because the recorder
        was not running. A key first seen at seq s: if the directory's newest files
        (``Repair.history``) hold that key of that run up to seq p (this recorder
        restarted mid-run), s - p - 1, the outage (0 if s <= p); otherwise s, the run
        so far (a recorder that joined late). Counted once the files are read, not
        before (``keys_resumed``: the keys counted from a previous record). Holes after
        the join are ``seq_missing``, not this."""
        entry = self._seq.get(key)
        if entry is None or entry[0] != info.run_id:
            if entry is not None:
                entry[1].finish(self.counters)
            entry = self._seq[key] = (info.run_id, mcap_io.SeqTrack())
        track = entry[1]
        track.step(self.counters, info.seq)
        if track.first is not None and key not in self._joined:
            self._joined.add(key)
            self._joins.append((key, info.run_id, track.first))

    def _settle_joins(self) -> None:
        repair = self._repair
        if repair is not None and not repair.done.is_set():
            return  # the directory's files are not read yet: judged later, not guessed
        history = repair.history if repair is not None else {}
        for key, run, first in self._joins:
            got = history.get(key)
            last = got[1] if got is not None and got[0] == run else -1
            if last >= 0:
                self.counters["keys_resumed"] += 1
            self.counters["messages_before_join"] += max(0, first - last - 1)
        self._joins.clear()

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

    def _write(self, key: str, payload: bytes, t_ns: int, info: mcap_io.Peek | None) -> None:
        f = self.recording.file
        before = f.messages if f is not None else 0
        try:
            self.recording.write(key, payload, t_ns, info)
        except OSError as exc:
            f = self.recording.file
            taken = f is not None and f.messages > before  # then it is among the pending
            self._write_failed(exc, 0 if taken else 1)
            return
        if self._retry_at is not None:
            self._resumed()
        if self.views is not None and info is not None:
            views = self.views
            self._write_views(key, lambda: views.add(key, payload, info.t_ns))

    def _write_views(self, what: str, make: Callable[[], list]) -> None:
        """The views ``make()`` gives (of a message just recorded, or the open ones at
        close), written; none of its own: a message is recorded whatever they make of it,
        and one that cannot be shown is counted ``view_rejected_<reason>``."""
        try:
            points = make()
        except ValueError as exc:  # MessageError, or a view pydantic refuses
            reason = getattr(exc, "reason", "unshowable")
            self.counters[f"view_rejected_{reason}"] += 1
            self.view_rejects(reason, f"{what}: {exc}")
            return
        self._write_points(points)

    def _write_points(self, points) -> None:
        try:
            for topic, t_ns, view in points:
                self.recording.write_view(topic, t_ns, view)
        except OSError as exc:
            self._write_failed(exc, 0)

    def _backing_off(self) -> bool:
        return self._retry_at is not None and self._clock() < self._retry_at

    def _write_failed(self, exc: OSError, this_message: int) -> None:
        """Give the file up, count what it lost, and touch the disk again only after
        ``retry_s``: one file attempt and one log line an interval, not one a message."""
        lost = self.recording.fail() + this_message
        c = self.counters
        c["dropped_write_error"] += lost
        c["write_errors"] += 1
        now = self._clock()
        error = exc.strerror or str(exc)
        self.last_write_error = f"{error} ({type(exc).__name__}, errno {exc.errno})"
        retry = self.settings.retry_s
        if self._retry_at is None:
            self._failing_since = now
            self._dropped_at_failure = c["dropped_write_error"] - lost
            log.error(
                "write failed (%s): %d messages lost; no new file for %g s, what arrives "
                "meanwhile is counted as dropped_write_error",
                exc,
                lost,
                retry,
            )
        else:
            log.error(
                "write still failing (%s) after %.0f s: %d messages dropped so far; next "
                "try in %g s",
                exc,
                now - self._failing_since,
                c["dropped_write_error"] - self._dropped_at_failure,
                retry,
            )
        self._retry_at = now + retry
        self.state = f"write failing: {error}"

    def _resumed(self) -> None:
        f = self.recording.file
        log.warning(
            "writing again (%s) after %.0f s of write errors: %d messages dropped",
            f.path.name if f is not None else "",
            self._clock() - self._failing_since,
            self.counters["dropped_write_error"] - self._dropped_at_failure,
        )
        self._retry_at = None
        if self.state.startswith("write failing"):
            self.state = "recording"

    def idle(self) -> None:
        if self._joins:
            self._settle_joins()
        try:
            self.recording.idle()
        except OSError as exc:
            self._write_failed(exc, 0)

    def counts(self) -> dict[str, int]:
        c = Counter(
            dict.fromkeys(
                (
                    "dropped_buffer_full",
                    "dropped_write_error",
                    "write_errors",
                    "raw_skipped",
                    "unparsed",
                    "corrupt",
                    "messages_before_join",
                ),
                0,
            )
        )
        # copies first (one C-level step under the GIL): the status thread reads while
        # Zenoh's and the writer's threads add keys, and iterating a dict that grows raises
        c.update(dict(self.intake.counters))
        c.update(dict(self.counters))
        if self._repair is not None:
            c.update(self._repair.counters())
        queued, queued_bytes = self.intake.queued
        views_written = self.recording.flushed_views
        c["written"] = self.recording.flushed_messages - views_written
        c["views_written"] = views_written
        c["written_bytes"] = self.recording.flushed_bytes
        c["pending"] = queued + self.recording.pending_messages - self.recording.pending_views
        c["buffer_bytes"] = queued_bytes
        c["files"] = len(self.recording.paths)
        c["files_abandoned"] = len(self.recording.abandoned)
        return dict(c)

    def gauges(self) -> dict[str, float]:
        """For a status line beside the counts (whose rates give MB/s written and
        drops a second): how full the buffer is, how long writes have failed, and the
        old files still to finish."""
        _, queued_bytes = self.intake.queued
        failing = self._retry_at is not None
        return {
            "buffer_fill": queued_bytes / self.intake.capacity,
            "write_failing_s": self._clock() - self._failing_since if failing else 0.0,
            "repair_pending_files": float(self._repair.pending) if self._repair else 0.0,
        }

    def summary(self) -> dict:
        """The counts, with the files: ``paths`` finished and good, ``abandoned`` given up
        after a write error without a footer (recover them), and the last write error."""
        return {
            **self.counts(),
            "last_write_error": self.last_write_error,
            "paths": [str(p) for p in self.recording.paths],
            "abandoned": [str(p) for p in self.recording.abandoned],
        }

    def run(self, stopper: Stopper) -> None:
        while not stopper.stopped:
            item = self.intake.get(timeout=0.2)
            if item is None:
                self.idle()
            else:
                self.handle(*item)

    def drain_and_close(self) -> None:
        """Write what is buffered and finish the file. While writes fail, the buffer
        gets one more file attempt now rather than being dropped for the rest of the
        back-off."""
        self.state = "stopping"
        if self._retry_at is not None:
            self._retry_at = self._clock()
        while (item := self.intake.get(timeout=0)) is not None:
            self.handle(*item)
        if self.views is not None and not self._backing_off():
            self._write_views("at close", self.views.flush)  # the file is finished anyway
        try:
            self.recording.close()
        except OSError as exc:
            self._write_failed(exc, 0)
        for _, track in self._seq.values():
            track.finish(self.counters)
        if self._joins and self._repair is not None and not self._repair.done.is_set():
            # stopped before the old files were read: these keys' joins are not judged
            self.counters["joins_unjudged"] += len(self._joins)
            self._joins.clear()
        self._settle_joins()


LOCK_NAME = ".recorder.lock"
RECOVERING_SUFFIX = ".recovering"
#: files whose last records say where a restarted recorder's keys stop: a killed
#: recorder's last file, or the one before if it had just rotated
HISTORY_FILES = 2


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
        holder = os.read(fd, 32).decode(errors="replace").strip()
        os.close(fd)
        who = f" (pid {holder})" if holder.isdigit() else ""
        msg = (
            f"another recorder{who} is writing {out} ({LOCK_NAME} is held): stop it, or "
            "record to another directory (--out)"
        )
        raise DirectoryInUseError(msg) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd


def survey(out: Path, prefix: str) -> tuple[list[Path], list[Path]]:
    """What a recorder that has just claimed ``out`` finds there, before it writes a file
    of its own (so neither list ever holds one): every unfinished ``*.mcap`` (a killed
    recorder's), and the newest ``HISTORY_FILES`` of this instrument's recordings,
    newest first (where its keys stop). A repair's temporary file left by a recorder
    killed while repairing is removed (the file it was repairing is still there,
    untouched)."""
    for tmp in out.glob("*.mcap" + RECOVERING_SUFFIX):
        tmp.unlink(missing_ok=True)
    name = re.compile(
        re.escape(prefix) + r"-(\d{8}T\d{6}Z)-(\d+)(?:\.(\d+))?(?:\.abandoned)?\.mcap"
    )
    torn, named = [], []
    for path in sorted(out.glob("*.mcap")):
        try:
            if not mcap_io.is_finished(path):
                torn.append(path)
        except OSError as exc:
            log.warning("cannot read %s: %s", path, exc)
        if match := name.fullmatch(path.name):
            stamp, index, again = match.groups()  # Recording's names: in time order
            named.append(((stamp, int(index), int(again or 0)), path))
    recent = [path for _, path in sorted(named, reverse=True)[:HISTORY_FILES]]
    return torn, recent


def finish_torn(path: Path) -> Counter[str]:
    """Finish a file a killed recorder left (no footer, a torn last chunk): it is
    rewritten in place with every complete record it holds (``mcap_io.recover``, then an
    atomic rename). What the torn tail held is lost; it is counted (``bytes_torn``) and
    shows as a sequence gap in ``afm inspect``. Call it only while holding the directory
    (``claim_directory``), on a file from before (``survey``)."""
    counters: Counter[str] = Counter()
    tmp = path.with_name(path.name + RECOVERING_SUFFIX)
    try:
        report = mcap_io.recover(path, tmp)
        os.replace(tmp, path)
    except (OSError, mcap_io.McapError) as exc:
        counters["files_unrecoverable"] += 1
        log.error("cannot finish %s, left as it is: %s", path, exc)
        tmp.unlink(missing_ok=True)
        return counters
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
    return counters


class Repair:
    """A killed recorder's files, finished on a thread of its own while this recorder
    records (``finish_torn`` on each of ``torn``), then ``history``: topic -> (run id,
    last seq) over ``recent``, newest file first, where each key's record in this
    directory stops (``mcap_io.last_seqs``), for the recorder's ``messages_before_join``.
    ``done`` is set when both are, or when either failed (then ``history`` is what was
    read: a key missing from it counts as never recorded)."""

    def __init__(self, torn: list[Path], recent: list[Path]) -> None:
        self.torn, self.recent = torn, recent
        self.history: dict[str, tuple[str, int]] = {}
        self.done = threading.Event()
        self._counters: Counter[str] = Counter()
        self._pending = len(torn)
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self.run, name="recorder-repair", daemon=True)

    def start(self) -> Repair:
        if self.torn:
            log.warning("finishing %d files a killed recorder left, while recording", self._pending)
        self._thread.start()
        return self

    def run(self) -> None:
        try:
            for path in self.torn:
                got = finish_torn(path)
                with self._lock:
                    self._counters.update(got)
                    self._pending -= 1
            history: dict[str, tuple[str, int]] = {}
            for path in self.recent:
                try:
                    for topic, last in mcap_io.last_seqs(path).items():
                        history.setdefault(topic, last)
                except (OSError, mcap_io.McapError) as exc:
                    log.warning("cannot read where %s stops: %s", path.name, exc)
            self.history = history
        except Exception:  # never the recorder's end: its joins count as never recorded
            log.exception("repairing the directory failed")
        finally:
            self.done.set()

    @property
    def pending(self) -> int:
        """Files still to finish."""
        with self._lock:
            return self._pending

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)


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
    stopper = Stopper()
    try:
        lock = claim_directory(Path(settings.out))
    except DirectoryInUseError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr)
        return 2
    metadata = {
        "software_version": software_version(),
        "instrument": instrument,
        "transport": transport.model_dump_json(),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    # what is in the directory before this recorder writes a file: the only files repaired
    torn, recent = survey(Path(settings.out), instrument)
    rec = Recorder(settings, instrument, metadata)
    repair = Repair(torn, recent)
    rec.learn_from(repair)
    with (
        Session(transport) as session,
        StatusBeat(session, instrument, SERVICE, rec.counts, lambda: rec.state, gauges=rec.gauges),
    ):
        for name in settings.names:
            session.subscribe(keys.key(instrument, name), rec.intake.put)
        repair.start()  # after subscribing: nothing goes unrecorded while it runs
        join_run(session, instrument, rec)
        rec.run(stopper)
    rec.drain_and_close()  # the session is closed: nothing more arrives
    summary = rec.summary()
    log.info("recorded: %s", json.dumps(summary, sort_keys=True))
    if repair.pending:
        log.warning("stopped while finishing old files: the next recorder finishes them")
    cpu = os.times()
    print(json.dumps({**summary, "cpu_s": round(cpu.user + cpu.system, 3)}), flush=True)
    os.close(lock)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm record",
        description="Record every message of afm/<instrument>/** (or the keys named), bytes "
        "as received, to MCAP with schemas; rotates files; a SIGKILL loses at most the "
        "open chunks ('afm mcap recover' repairs the file).",
    )
    add_settings(p, RecorderSettings, SERVICE, flags=FLAGS)
    add_transport_args(p)
    return p


#: flags whose field name reads badly on a command line
FLAGS = {"names": "--keys"}


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "recorder",
        build_parser(),
        argv,
        lambda a: settings_of(a, RecorderSettings, SERVICE),
        lambda a, settings, transport: main(settings, a.instrument, transport),
    )


if __name__ == "__main__":
    sys.exit(cli())
