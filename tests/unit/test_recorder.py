"""The recorder's buffer and writer without a network: drops are counted, counts add up."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from replay import mcap_io as io
from services.recorder import Intake, Recorder, RecorderSettings
from tests.unit.test_mcap_io import RAW, STATUS, raw_payload, status_payload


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
    rec = Recorder(settings, "sim0", {"software_version": "1"})
    for i in range(12):
        rec.intake.put(RAW, raw_payload(i))
        rec.intake.put(STATUS, status_payload(i))
    rec.intake.put(STATUS, b"garbage")
    rec.drain_and_close()
    c = rec.counts()
    accounted = (
        c["written"] + c["pending"] + c["dropped_buffer_full"] + c["dropped_write_error"]
    ) + c["raw_skipped"]
    assert c["received"] == 25 == accounted
    assert c["dropped_buffer_full"] > 0  # 50 KiB of buffer for ~110 KiB offered
    assert c["unparsed"] == 1 and c["pending"] == 0
    (path,) = rec.recording.paths
    raw_seqs = [r.sequence for r in io.read_messages(path, [RAW]) if r.schema]
    assert raw_seqs and all(s % 3 == 0 for s in raw_seqs)
    assert io.summarize(path)["messages"] == c["written"]


def test_bad_raw_policy_is_refused() -> None:
    for bad in ("every:0", "some", "every:x"):
        with pytest.raises(ValidationError, match="--raw"):
            RecorderSettings(raw=bad)


def test_a_write_error_loses_only_what_was_not_on_disk_and_says_so(tmp_path, monkeypatch) -> None:
    import errno
    import os

    settings = RecorderSettings(out=str(tmp_path), chunk_mb=0.02)  # ~2 raw chunks a chunk
    rec = Recorder(settings, "sim0", {"software_version": "1"})
    real = os.writev
    calls = {"n": 0}

    def flaky(fd, pieces):
        if sum(map(len, pieces)) > 16384:  # a raw chunk record
            calls["n"] += 1
            if calls["n"] == 4:  # the disk is full, once
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, pieces)

    monkeypatch.setattr(io.os, "writev", flaky)
    for i in range(30):
        rec.intake.put(RAW, raw_payload(i))
    rec.drain_and_close()
    c = rec.counts()
    assert c["dropped_write_error"] == 3 and c["files"] == 2  # the chunk that failed
    assert c["received"] == c["written"] + c["dropped_write_error"] == 30
    # the first file keeps what reached it before the error (recover it); the second is whole
    first, second = rec.recording.paths
    fixed = io.recover(first, tmp_path / "fixed.mcap")
    assert fixed.messages + io.summarize(second)["messages"] == c["written"]


def test_one_recorder_a_directory_and_a_dead_ones_torn_file_is_finished(tmp_path) -> None:
    """The lock refuses a second recorder; finish_torn rewrites a file with no footer in
    place, keeping every complete record, and leaves finished files alone."""
    import os
    from collections import Counter

    from services.recorder import DirectoryInUseError, claim_directory, finish_torn

    fd = claim_directory(tmp_path)
    with pytest.raises(DirectoryInUseError):
        claim_directory(tmp_path)
    os.close(fd)  # what the kernel does when a recorder dies
    os.close(claim_directory(tmp_path))

    settings = RecorderSettings(out=str(tmp_path), chunk_mb=0.01)
    rec = Recorder(settings, "sim0", {"software_version": "1"})
    for i in range(40):
        rec.intake.put(RAW, raw_payload(i))
    rec.drain_and_close()
    (done,) = rec.recording.paths
    torn = tmp_path / "sim0-torn-000.mcap"
    data = done.read_bytes()
    torn.write_bytes(data[: len(data) * 2 // 3])  # killed mid-file: no footer, a cut chunk
    assert io.is_finished(done) and not io.is_finished(torn)
    before = done.stat().st_mtime_ns

    counters: Counter[str] = Counter()
    assert finish_torn(tmp_path, counters) == [torn]
    s = io.summarize(torn)
    assert s["complete"] and 0 < s["messages"] < 40
    assert counters["files_recovered"] == 1 and counters["messages_recovered"] == s["messages"]
    assert counters["bytes_torn"] > 0
    assert done.stat().st_mtime_ns == before  # a finished file is not touched
    assert finish_torn(tmp_path, Counter()) == []  # and a finished torn file is finished


def test_what_never_reached_the_recorder_is_counted_from_sequence_numbers(tmp_path) -> None:
    """Joined mid-run at raw seq 3, a hole of 2, a publisher restarted at 0; status from 0."""
    rec = Recorder(RecorderSettings(out=str(tmp_path)), "sim0", {"software_version": "1"})
    for seq in (3, 4, 7, 8, 0, 1):
        rec.handle(RAW, raw_payload(seq), 1)
    for seq in range(3):
        rec.handle(STATUS, status_payload(seq), 1)
    rec.drain_and_close()
    c = rec.counts()
    assert c["messages_before_join"] == 3
    assert c["seq_missing"] == 2
    assert c["seq_restarts"] == 1
    assert c.get("seq_out_of_order", 0) == 0
    assert c["written"] == 9  # counted, and every message still recorded
