"""The recorder's buffer and writer without a network: drops are counted, counts add up,
a full disk is survived, a killed recorder's files are finished beside recording."""

from __future__ import annotations

import errno
import json
import logging
import os
import threading

import numpy as np
import pytest
from pydantic import ValidationError

from afm_core import messages as m
from replay import mcap_io as io
from services.recorder import (
    DirectoryInUseError,
    Intake,
    Recorder,
    RecorderSettings,
    Repair,
    claim_directory,
    finish_torn,
    survey,
)
from tests.foxglove_check import foxglove_readable
from tests.unit.test_mcap_io import (
    RAW,
    STATUS,
    raw_payload,
    run_start_payload,
    run_stop_payload,
    status_payload,
)

META = {"software_version": "1"}


def accounted(c: dict[str, int]) -> int:
    """The right-hand side of the module docstring's identity."""
    parts = ("written", "pending", "dropped_buffer_full", "dropped_write_error", "raw_skipped")
    return sum(c[k] for k in parts) + c["corrupt"] + c.get("run_start_duplicates", 0)


def test_a_full_buffer_drops_and_counts_never_blocks() -> None:
    intake = Intake(capacity=3 * len(raw_payload(0)))
    for i in range(5):
        intake.put(RAW, raw_payload(i))
    c = intake.counters
    assert (c["received"], c["dropped_buffer_full"]) == (5, 2)
    got = [intake.get(0) for _ in range(4)]
    assert [g is not None for g in got] == [True, True, True, False]
    times = [g[2] for g in got[:3]]
    assert times == sorted(set(times))  # strictly increasing receive times


def test_counts_add_up_and_raw_is_thinned_by_sequence(tmp_path) -> None:
    settings = RecorderSettings(out=str(tmp_path), raw="every:3", buffer_mb=0.05)
    rec = Recorder(settings, "sim0", META)
    start = "afm/sim0/run/start"
    rec.intake.put(start, run_start_payload("r1"))
    rec.intake.put(start, run_start_payload("r1"))  # learnt from the state too: once
    corrupt = bytearray(raw_payload(12, 16))
    corrupt[-20] ^= 1
    rec.intake.put(RAW, bytes(corrupt))
    for i in range(12):
        rec.intake.put(RAW, raw_payload(i))
        rec.intake.put(STATUS, status_payload(i))
    rec.intake.put(STATUS, b"garbage")
    rec.drain_and_close()
    c = rec.counts()
    assert c["received"] == 28 == accounted(c)
    assert c["corrupt"] == 1 and c["run_start_duplicates"] == 1
    assert c["dropped_buffer_full"] > 0  # 50 KiB of buffer for ~110 KiB offered
    assert c["unparsed"] == 1 and c["pending"] == 0
    (path,) = rec.recording.paths
    raw_seqs = [r.sequence for r in io.read_messages(path, [RAW]) if r.schema]
    assert raw_seqs and all(s % 3 == 0 for s in raw_seqs)
    assert io.summarize(path)["messages"] == c["written"]


def test_bad_raw_policy_is_refused() -> None:
    for bad in ("every:0", "some", "every:x"):
        with pytest.raises(ValidationError, match="raw recording must be all, off or every:N"):
            RecorderSettings(raw=bad)


class Disk:
    """os.writev through a disk that can be full: ``full`` refuses every write, ``nearly``
    only big ones (a chunk; a header, metadata or footer still fits). A refused write
    puts part of its first piece in the file first, as a real one may."""

    def __init__(self, monkeypatch) -> None:
        self.full = self.nearly = False
        self._real = os.writev
        monkeypatch.setattr(io.writer.os, "writev", self)

    def __call__(self, fd, pieces) -> int:
        if self.full or (self.nearly and sum(map(len, pieces)) > 16384):
            os.write(fd, bytes(pieces[0])[:10])
            raise OSError(errno.ENOSPC, "No space left on device")
        return self._real(fd, pieces)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def file_attempts(monkeypatch, clock: Clock) -> list[float]:
    """The times of every McapFile the recording tries to open."""
    attempts: list[float] = []

    class Counted(io.McapFile):
        def __init__(self, *a, **kw) -> None:
            attempts.append(clock())
            super().__init__(*a, **kw)

    monkeypatch.setattr(io.writer, "McapFile", Counted)
    return attempts


def feed(rec: Recorder, key: str, payload: bytes) -> None:
    """One message through the intake (counted as received) and the writer."""
    rec.intake.put(key, payload)
    rec.handle(*rec.intake.get(0))


def test_a_full_disk_costs_one_file_attempt_an_interval_then_recording_resumes(
    tmp_path, monkeypatch, caplog
) -> None:
    """10 messages a second: 1 s on a good disk, 20 s on a full one, 3 s after it is
    freed. Not a file (or an ERROR line) a message as before, but one an interval of
    retry_s; the file the error tore is kept, renamed abandoned, never listed as an
    output; no empty file is left; the counts still add up; the resumed file is whole."""
    clock, disk = Clock(), Disk(monkeypatch)
    attempts = file_attempts(monkeypatch, clock)
    settings = RecorderSettings(out=str(tmp_path), chunk_mb=0.02, retry_s=5)  # 3 raw a chunk
    rec = Recorder(settings, "sim0", META, clock=clock)
    states = []
    caplog.set_level(logging.WARNING, "afm.recorder")
    for seq in range(240):
        clock.now = seq / 10
        disk.full = 10 <= seq < 210
        feed(rec, RAW, raw_payload(seq))
        states.append(rec.state)
    rec.drain_and_close()
    c, summary = rec.counts(), rec.summary()

    # the first file, torn at t = 1.1 s (the chunk of seq 9-11); then t = 6.1, 11.1,
    # 16.1 (refused), and 21.1, on the freed disk
    assert attempts == [0.0, 6.1, 11.1, 16.1, 21.1]
    assert c["write_errors"] == 4 == summary["write_errors"]
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 4 and "still failing" in errors[-1].getMessage()
    assert sum("writing again" in r.getMessage() for r in caplog.records) == 1
    assert states[11].startswith("write failing: No space left") and states[-1] == "recording"
    assert "No space left on device" in summary["last_write_error"]

    # the files: the torn one abandoned (no footer fitted), the resumed one good
    (abandoned,) = map(type(tmp_path), summary["abandoned"])
    (resumed,) = map(type(tmp_path), summary["paths"])
    assert abandoned.name.endswith(".abandoned.mcap") and not io.is_finished(abandoned)
    assert set(tmp_path.iterdir()) == {abandoned, resumed}  # no empty file per attempt
    kept = io.recover(abandoned, tmp_path / "fixed.mcap").messages
    assert kept == 9  # seq 0-8: the chunks closed before the error
    back = [io.peek(r.data).seq for r in io.read_messages(resumed)]
    assert back == list(range(211, 240))  # from the message that opened it to the end
    assert io.summarize(resumed)["complete"]

    # everything received is accounted for, and what is lost is dropped_write_error
    assert c["received"] == 240 == accounted(c)
    assert c["written"] == kept + len(back)
    assert c["dropped_write_error"] == 240 - kept - len(back)
    assert c["files"] == 1 and c["files_abandoned"] == 1


def test_a_file_the_disk_can_still_finish_is_closed_with_its_footer(tmp_path, monkeypatch) -> None:
    """Nearly full: chunks fail, a footer fits. The torn file is finished with what
    reached it and stays an output; the retries, whose chunks fail too, hold nothing and
    are removed; the back-off holds."""
    clock, disk = Clock(), Disk(monkeypatch)
    settings = RecorderSettings(out=str(tmp_path), chunk_mb=0.02, retry_s=5)
    rec = Recorder(settings, "sim0", META, clock=clock)
    for seq in range(240):
        clock.now = seq / 10
        disk.nearly = 10 <= seq < 210
        feed(rec, RAW, raw_payload(seq))
    rec.drain_and_close()
    c = rec.counts()
    first, resumed = rec.recording.paths
    assert rec.recording.abandoned == [] and set(tmp_path.iterdir()) == {first, resumed}
    assert [io.peek(r.data).seq for r in io.read_messages(first)] == list(range(9))
    assert io.peek(next(io.read_messages(resumed)).data).seq > 200
    assert c["write_errors"] == 4 and c["received"] == accounted(c) == 240


def test_at_stop_a_failing_recorder_gives_its_buffer_one_more_try(tmp_path, monkeypatch) -> None:
    clock, disk = Clock(), Disk(monkeypatch)
    rec = Recorder(RecorderSettings(out=str(tmp_path), retry_s=5), "sim0", META, clock=clock)
    disk.full = True
    feed(rec, RAW, raw_payload(0))  # no file opens: backing off until t = 5 s
    assert rec.state.startswith("write failing")
    clock.now, disk.full = 1.0, False
    for seq in range(1, 5):
        rec.intake.put(RAW, raw_payload(seq))  # buffered, during the back-off
    rec.drain_and_close()
    (path,) = rec.recording.paths
    assert [io.peek(r.data).seq for r in io.read_messages(path)] == [1, 2, 3, 4]
    assert rec.counts()["dropped_write_error"] == 1


def test_one_recorder_a_directory_and_a_dead_ones_torn_file_is_finished(tmp_path) -> None:
    """The lock refuses a second recorder; finish_torn rewrites a file with no footer in
    place, keeping every complete record; survey finds only unfinished files."""
    fd = claim_directory(tmp_path)
    with pytest.raises(DirectoryInUseError, match=f"another recorder \\(pid {os.getpid()}\\)"):
        claim_directory(tmp_path)
    os.close(fd)  # what the kernel does when a recorder dies
    os.close(claim_directory(tmp_path))

    settings = RecorderSettings(out=str(tmp_path), chunk_mb=0.01)
    rec = Recorder(settings, "sim0", META)
    for i in range(40):
        rec.intake.put(RAW, raw_payload(i))
    rec.drain_and_close()
    (done,) = rec.recording.paths
    torn = tmp_path / "sim0-torn-000.mcap"
    data = done.read_bytes()
    torn.write_bytes(data[: len(data) * 2 // 3])  # killed mid-file: no footer, a cut chunk
    (tmp_path / (done.name + ".recovering")).write_bytes(b"a repair killed half way")
    assert io.is_finished(done) and not io.is_finished(torn)
    before = done.stat().st_mtime_ns

    found, recent = survey(tmp_path, "sim0")
    assert found == [torn] and recent == [done]  # torn's name is not a recording's
    assert not (tmp_path / (done.name + ".recovering")).exists()
    counters = finish_torn(torn)
    s = io.summarize(torn)
    assert s["complete"] and 0 < s["messages"] < 40
    assert counters["files_recovered"] == 1 and counters["messages_recovered"] == s["messages"]
    assert counters["bytes_torn"] > 0
    assert done.stat().st_mtime_ns == before  # a finished file is not touched
    assert survey(tmp_path, "sim0")[0] == []  # and a finished torn file is finished


def _torn_recording(tmp_path, seqs, run_id: str = "r1"):
    """A recording of raw ``seqs`` left by a recorder killed mid-file; returns the path
    and the last raw seq it still holds whole."""
    rec = Recorder(RecorderSettings(out=str(tmp_path), chunk_mb=0.01), "sim0", META)
    for i, seq in enumerate(seqs):
        rec.handle(RAW, raw_payload(seq, run_id=run_id), 1000 + i)
    rec.drain_and_close()
    (path,) = rec.recording.paths
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    s = io.Scan()
    kept = [m.sequence for m in io.scan(path, s)]
    return path, max(kept)


def test_a_restarted_recorder_records_while_it_repairs_and_counts_only_the_outage(
    tmp_path, monkeypatch
) -> None:
    """The repair of a killed recorder's file held up (as a 1.8 GB one takes 28 s): the
    new recorder records all the while, into a file of its own the repair never
    touches; once the old file is finished, messages_before_join is the outage after
    the last seq it holds, not the run so far."""
    old, last = _torn_recording(tmp_path, range(40))
    torn, recent = survey(tmp_path, "sim0")
    assert torn == [old] and recent == [old]
    entered, release = threading.Event(), threading.Event()
    recover = io.recover

    def held_up(src, dst, *a):
        entered.set()
        assert release.wait(30)
        return recover(src, dst, *a)

    monkeypatch.setattr(io, "recover", held_up)
    settings = RecorderSettings(out=str(tmp_path), chunk_mb=0.01, views=False)
    rec = Recorder(settings, "sim0", META)
    repair = Repair(torn, recent)
    rec.learn_from(repair)
    repair.start()
    assert entered.wait(30)
    for i, seq in enumerate(range(60, 80)):  # the run goes on: 40 .. 59 missed
        rec.handle(RAW, raw_payload(seq), 5000 + i)
    rec.idle()
    own = rec.recording.file
    assert own is not None and own.messages == 20 and own.path != old  # recorded meanwhile
    c = rec.counts()
    assert c["messages_before_join"] == 0 and "files_recovered" not in c  # not judged yet
    assert rec.gauges()["repair_pending_files"] == 1

    release.set()
    assert repair.done.wait(30)
    rec.idle()
    c = rec.counts()
    assert c["files_recovered"] == 1 and io.summarize(old)["complete"]
    assert c["messages_before_join"] == 60 - last - 1 and c["keys_resumed"] == 1
    rec.drain_and_close()
    (mine,) = rec.recording.paths
    assert [io.peek(r.data).seq for r in io.read_messages(mine)] == list(range(60, 80))
    assert rec.counts()["messages_before_join"] == 60 - last - 1  # once


def test_messages_before_join_is_the_run_so_far_unless_the_directory_holds_it(tmp_path) -> None:
    """A key the directory's files hold for this run: counted from their last seq; a
    key they do not (or hold for another run): its seq, the run so far."""
    rec = Recorder(RecorderSettings(out=str(tmp_path)), "sim0", META)
    for seq in range(50):
        rec.handle(RAW, raw_payload(seq), 1000 + seq)
    for seq in range(10):
        rec.handle(STATUS, status_payload(seq), 2000 + seq)
    rec.drain_and_close()
    other = "afm/sim0/status/y"
    rec = Recorder(RecorderSettings(out=str(tmp_path)), "sim0", META)
    repair = Repair(*survey(tmp_path, "sim0"))
    rec.learn_from(repair)
    repair.run()  # on this thread: done
    rec.handle(RAW, raw_payload(55), 3000)  # 50 .. 54 missed
    rec.handle(STATUS, status_payload(12), 3001)  # 10, 11
    rec.handle(other, status_payload(7), 3002)  # never recorded here: 0 .. 6
    rec.handle("afm/sim0/periods", raw_payload(3, run_id="r2"), 3003)  # another run: 0 .. 2
    c = rec.counts()
    assert c["messages_before_join"] == 5 + 2 + 7 + 3 and c["keys_resumed"] == 2
    rec.drain_and_close()


def test_what_never_reached_the_recorder_is_counted_from_sequence_numbers(tmp_path) -> None:
    """Joined mid-run at raw seq 3 (a fresh directory: the run so far), a hole of 2,
    then the publisher restarted at 0; status from 0."""
    rec = Recorder(RecorderSettings(out=str(tmp_path)), "sim0", META)
    n = io.RESYNC_AFTER
    raw = [3, 4, *range(7, 7 + n), *range(n)]
    for seq in raw:
        rec.handle(RAW, raw_payload(seq), 1)
    for seq in range(3):
        rec.handle(STATUS, status_payload(seq), 1)
    rec.drain_and_close()
    c = rec.counts()
    assert c["messages_before_join"] == 3
    assert c["seq_missing"] == 2
    assert c["seq_restarts"] == 1
    assert c.get("seq_out_of_order", 0) == c.get("seq_implausible", 0) == 0
    assert c["written"] == len(raw) + 3  # counted, and every message still recorded


def test_a_forged_seq_is_counted_once_and_the_stream_goes_on(tmp_path) -> None:
    """One raw chunk of the live run with seq 2**62: implausible, recorded, and not the
    mark: the 80 real ones after it are neither steps back nor restarts (before: a hole
    of ~2**62 missing, then a step back). A real restart is still taken after
    RESYNC_AFTER messages."""
    rec = Recorder(RecorderSettings(out=str(tmp_path)), "sim0", META)
    for seq in [*range(20), 1 << 62, *range(20, 100)]:
        rec.handle(RAW, raw_payload(seq), 1)
    c = rec.counts()
    assert c["seq_implausible"] == 1 and c["written"] + c["pending"] == 101
    for k in ("seq_missing", "seq_gaps", "seq_out_of_order", "seq_restarts"):
        assert k not in c, k
    for seq in range(io.RESYNC_AFTER):
        rec.handle(RAW, raw_payload(seq), 1)
    assert rec.counts()["seq_restarts"] == 1
    assert rec.counts()["seq_implausible"] == 1
    assert rec.counts()["messages_before_join"] == 0
    rec.drain_and_close()


def test_inspect_tells_thinning_run_changes_and_real_loss_apart(tmp_path) -> None:
    """A file the Recorder wrote with raw every:10 over two runs, two kept chunks (40
    and 70) lost on the way: inspect reads every:10 from the recorder's settings and
    reports the 99 chunks skipped on purpose as thinned, the 2 as missing, the second
    run as a run change (not a restart), and both runs' envelopes."""
    rec = Recorder(RecorderSettings(out=str(tmp_path), raw="every:10"), "sim0", META)
    sent = [("afm/sim0/run/start", run_start_payload("r1"))]
    sent += [(RAW, raw_payload(seq)) for seq in range(100) if seq not in (40, 70)]
    sent += [("afm/sim0/run/stop", run_stop_payload("r1", 100))]
    sent += [("afm/sim0/run/start", run_start_payload("r2"))]
    sent += [(RAW, raw_payload(seq, run_id="r2")) for seq in range(30)]
    for i, (key, payload) in enumerate(sent):
        rec.handle(key, payload, 1000 + i)
    rec.drain_and_close()
    assert rec.counts()["seq_missing"] == 2  # the recorder saw every chunk: the same loss
    (path,) = rec.recording.paths
    s = io.summarize(path)
    (raw,) = [t for t in s["topics"] if t["topic"] == RAW]
    assert raw["seq_stride"] == 10 == s["raw_every"]
    assert (raw["seq_missing"], raw["seq_gaps"], raw["seq_thinned"]) == (2, 2, 81 + 18)
    assert raw["run_changes"] == 1 and raw["seq_restarts"] == raw["seq_out_of_order"] == 0
    assert s["sequence"]["seq_missing"] == 2 and s["sequence"]["seq_thinned"] == 99
    assert s["runs"] == [
        {"run_id": "r1", "messages": 1 + 8 + 1, "run_start": True, "run_stop": "completed"},
        {"run_id": "r2", "messages": 1 + 3, "run_start": True, "run_stop": ""},
    ]


def test_main_listens_before_it_repairs(tmp_path, monkeypatch, capsys) -> None:
    """The order that recorded nothing for the 28 s a 1.8 GB torn file took: main
    subscribes, then starts the repair."""
    import json
    import types

    import services.recorder as recorder
    from afm_core.transport import TransportConfig

    events: list[str] = []
    repairs: list[Repair] = []

    class Session:
        def __init__(self, config) -> None:
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc) -> None:
            pass

        def publisher(self, key, **kw):
            return types.SimpleNamespace(put=lambda payload: None)

        def subscribe(self, key, callback) -> None:
            events.append("subscribe")

        def query(self, *a, **kw):
            raise TimeoutError("no fpga_sim")

    start = Repair.start

    def started(self):
        events.append("repair")
        repairs.append(self)
        return start(self)

    monkeypatch.setattr(recorder, "Session", Session)
    monkeypatch.setattr(recorder, "Stopper", lambda: types.SimpleNamespace(stopped=True))
    monkeypatch.setattr(Repair, "start", started)
    old, _ = _torn_recording(tmp_path, range(40))
    assert recorder.main(RecorderSettings(out=str(tmp_path)), "sim0", TransportConfig()) == 0
    assert events == ["subscribe", "repair"]
    assert repairs[0].done.wait(30) and io.is_finished(old)
    final = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert final["abandoned"] == [] and final["write_errors"] == 0


def _forecast_payload(seq: int, k: int = 32, kind=m.Forecast) -> bytes:
    phase = 2 * np.pi * np.arange(k) / k
    orbit = np.stack([10 * np.cos(phase), -1e7 * np.sin(phase)]).astype(np.float32)[None]
    common = dict(instrument="sim0", run_id="r1", seq=seq, t_ns=10**18 + seq * 10**8)
    arrays = {"period_index": np.array([100 * seq]), "drive_frequency_hz": np.array([166e3])}
    if kind is m.Forecast:
        msg = m.Forecast.make(**common, n_windows=1, points_per_period=k, method="m", model="tiny")
        arrays |= {"source_seq": np.array([seq]), "forecast": orbit}
    else:
        msg = m.PeriodWindows.make(
            **common, source_seq=seq, n_windows=1, points_per_period=k, thin=10, derivative="d"
        )
        arrays |= {"start_sample": np.array([1.5e3 * seq]), "windows": orbit}
    return bytes(m.encode(msg, arrays))


def test_views_are_written_beside_the_binary_topics_and_show_in_foxglove(tmp_path) -> None:
    """A file of raw, windows and pred has, beside them, the views the live bridge shows,
    on the bridge's topics; Foxglove's own reader and the SDK's declarations agree; the
    recorder's counts still add up and the views are counted apart."""
    out = tmp_path / "rec"
    rec = Recorder(RecorderSettings(out=str(out)), "sim0", META)
    rec.intake.put("afm/sim0/run/start", run_start_payload("r1"))
    for i in range(40):
        rec.intake.put(RAW, raw_payload(i, n=250_000))  # 1 ms of 250 MS/s each
        rec.intake.put("afm/sim0/windows", _forecast_payload(i, kind=m.PeriodWindows))
        rec.intake.put("afm/sim0/pred", _forecast_payload(i))
    rec.drain_and_close()
    c = rec.counts()
    assert c["received"] == 121 == accounted(c) and c["written"] == 121
    (path,) = rec.recording.paths
    s = io.summarize(path)
    assert s["messages"] == 121 and s["views"] == c["views_written"] > 0
    counts = foxglove_readable(path, tmp_path)
    assert counts["/afm/sim0/raw/envelope"] == 40  # one point per 1 ms chunk
    # orbits at most 10 a second of log time: 40 messages 0.1 s apart, all of them
    assert counts["/afm/sim0/windows/orbit"] == counts["/afm/sim0/pred/orbit"] == 40
    (first,) = [r for r in io.read_messages(path, ["/afm/sim0/pred/orbit"], with_views=True)][:1]
    orbit = json.loads(first.data)
    assert orbit["what"] == "forecast" and orbit["period_index"] == 1  # of window 0 + 1
    assert len(orbit["u_nm"]) == 32 and max(orbit["u_nm"]) == pytest.approx(10)
    # the views are not messages of the instrument: replay and analysis never see them
    assert not any(r.topic.startswith("/") for r in io.read_messages(path))


def test_a_message_that_cannot_be_viewed_is_recorded_and_counted(tmp_path) -> None:
    rec = Recorder(RecorderSettings(out=str(tmp_path)), "sim0", META)
    bad = _forecast_payload(0, k=2048)  # more points than a view takes
    rec.intake.put("afm/sim0/pred", bad)
    rec.drain_and_close()
    c = rec.counts()
    assert c["written"] == 1 and c["view_rejected_too_many_points"] == 1
    (path,) = rec.recording.paths
    assert [r.data for r in io.read_messages(path)] == [bad]


def test_no_views_when_asked(tmp_path) -> None:
    rec = Recorder(RecorderSettings(out=str(tmp_path), views=False), "sim0", META)
    rec.intake.put(RAW, raw_payload(0, n=250_000))
    rec.drain_and_close()
    (path,) = rec.recording.paths
    assert io.summarize(path)["views"] == 0


def test_a_view_refused_at_close_still_leaves_a_finished_file(tmp_path) -> None:
    """The envelope's last open bucket is sent at close; one pydantic refuses (a
    calibration that makes its values infinite) is counted, and the file is finished."""
    from afm_core import messages as msgs

    rec = Recorder(RecorderSettings(out=str(tmp_path)), "sim0", META)
    rec.intake.put(RAW, raw_payload(0, n=1000))
    bad = msgs.decode(raw_payload(1, n=1000))
    huge = bad.msg.model_copy(update={"volts_per_lsb": 1e300, "nm_per_volt": 1e300})
    rec.intake.put(RAW, bytes(msgs.encode(huge, {"samples": bad.arrays["samples"]})))
    rec.drain_and_close()
    (path,) = rec.recording.paths
    assert io.is_finished(path) and rec.counts()["written"] == 2
    assert sum(v for k, v in rec.counts().items() if k.startswith("view_rejected_")) >= 1
