"""MCAP writer, reader, inspect and recover on synthetic messages (no network)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from afm_core import messages as m
from replay import mcap_io as io

RAW = "afm/sim0/raw"
STATUS = "afm/sim0/status/x"


def raw_payload(seq: int, n: int = 4096, run_id: str = "r1") -> bytes:
    msg = m.RawChunk.make(
        instrument="sim0",
        run_id=run_id,
        seq=seq,
        t_ns=1_000_000 + seq % (1 << 40),
        first_sample=seq * n if seq < 1 << 40 else 0,  # a forged seq: within the model's range
        n_samples=n,
        sample_rate_hz=250e6,
        adc_bits=14,
        volts_per_lsb=1e-4,
        nm_per_volt=10.0,
        drive_frequency_hz=166e3,
        drive_phase_rad=0.0,
        drive_amplitude_nm=0.1,
        sweep_step=0,
    )
    rng = np.random.default_rng(seq)
    return bytes(m.encode(msg, {"samples": rng.integers(-8000, 8000, n).astype(np.int16)}))


def status_payload(seq: int) -> bytes:
    st = m.Status.make(
        instrument="sim0",
        run_id="",
        seq=seq,
        t_ns=2_000_000 + seq,
        service="x",
        state="running",
        uptime_s=float(seq),
        counters={"n": seq},
    )
    return bytes(m.encode(st))


def run_start_payload(run_id: str) -> bytes:
    start = m.RunStart.make(
        instrument="sim0",
        run_id=run_id,
        seq=0,
        t_ns=500_000,
        software_version="1",
        sample_rate_hz=250e6,
        chunk_samples=4096,
        config={"sweep": {"step_hz": 500}},
    )
    return bytes(m.encode(start))


def run_stop_payload(run_id: str, chunks: int) -> bytes:
    stop = m.RunStop.make(
        instrument="sim0",
        run_id=run_id,
        seq=0,
        t_ns=3_000_000,
        status="completed",
        chunks=chunks,
        samples=chunks * 4096,
    )
    return bytes(m.encode(stop))


def synthetic(n: int = 60) -> list[tuple[str, bytes, int]]:
    """Raw chunks and status messages interleaved, a garbage payload, strictly rising log
    times."""
    out = []
    for i in range(n):
        out.append((RAW, raw_payload(i), 10_000 + 2 * i))
        if i % 3 == 0:
            out.append((STATUS, status_payload(i // 3), 10_001 + 2 * i))
    out.append((RAW, b"not a message", 10_000 + 2 * n))
    return out


POLICIES = {"raw": io.ChunkPolicy("none", 64 << 10), "other": io.ChunkPolicy("zstd", 1 << 10)}


@pytest.mark.parametrize("raw_compression", ["none", "lz4", "zstd"])
def test_written_file_is_valid_mcap_and_every_message_comes_back_byte_identical(
    tmp_path, raw_compression
) -> None:
    path = tmp_path / "a.mcap"
    sent = synthetic()
    policies = {**POLICIES, "raw": io.ChunkPolicy(raw_compression, 64 << 10)}
    f = io.McapFile(path, policies)
    f.add_metadata("modewatch", {"software_version": "9.9", "config": json.dumps({"a": 1})})
    for topic, payload, t in sent:
        f.write(topic, payload, t)
    f.close()
    # the library's own seeking reader, with CRCs checked on the way
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        got = [(c.topic, bytes(msg.data), msg.log_time) for _, c, msg in reader.iter_messages()]
        meta = list(reader.iter_metadata())
    assert got == sent
    assert summary.statistics.message_count == len(sent)
    assert len(summary.chunk_indexes) == f.chunk_count > 4  # chunked, not one blob
    comps = {ci.compression for ci in summary.chunk_indexes}
    assert comps == {"zstd", "" if raw_compression == "none" else raw_compression}
    assert meta[0].name == "modewatch" and meta[0].metadata["software_version"] == "9.9"
    # one schema per type, one channel per key and type; the garbage has no schema
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {"afm.RawChunk", "afm.Status"}
    assert schemas["afm.Status"].encoding == "jsonschema"
    assert json.loads(schemas["afm.Status"].data)["title"] == "Status"
    assert schemas["afm.RawChunk"].encoding == io.FRAME_ENCODING
    assert b'magic b"AFMB"' in schemas["afm.RawChunk"].data
    channels = {(c.topic, c.message_encoding, c.schema_id) for c in summary.channels.values()}
    assert (RAW, io.OPAQUE_ENCODING, 0) in channels and len(channels) == 3
    # publish time and sequence come from the message's own header
    with open(path, "rb") as fh:
        first = next(make_reader(fh).iter_messages(topics=[RAW]))[2]
    assert (first.publish_time, first.sequence) == (1_000_000, 0)
    # a strict sequential reader also reads it to its footer
    records = list(StreamReader(str(path), validate_crcs=True).records)
    assert type(records[-1]).__name__ == "Footer"


def test_read_messages_filters_topics_and_keeps_log_time_order(tmp_path) -> None:
    path = tmp_path / "a.mcap"
    sent = synthetic()
    with_io = io.McapFile(path, POLICIES)
    for topic, payload, t in sent:
        with_io.write(topic, payload, t)
    with_io.close()
    got = list(io.read_messages(path, ["*/status/*"]))
    assert [r.data for r in got] == [p for t, p, _ in sent if t == STATUS]
    assert [r.sequence for r in got] == list(range(len(got)))
    assert io.topics_of(path) == [RAW, STATUS]


def test_inspect_counts_rates_and_sequence_gaps(tmp_path) -> None:
    path = tmp_path / "a.mcap"
    f = io.McapFile(path, POLICIES)
    f.add_metadata("modewatch", {"software_version": "1"})
    # 3 and 4 missing, then the publisher restarts within the run (each borne out by the
    # RESYNC_AFTER numbers that follow it)
    seqs = [0, 1, 2, *range(5, 5 + io.RESYNC_AFTER), *range(io.RESYNC_AFTER)]
    for i, seq in enumerate(seqs):
        f.write(RAW, raw_payload(seq), 1_000_000_000 + 100_000_000 * len(f.channels) + i)
    for i in range(11):
        f.write(STATUS, status_payload(i), 2_000_000_000 + i * 100_000_000)  # 10 Hz for 1 s
    f.close()
    s = io.summarize(path)
    assert s["complete"] and s["messages"] == len(seqs) + 11 and s["metadata"]["modewatch"]
    by = {t["topic"]: t for t in s["topics"]}
    raw = by[RAW]
    counted = ("messages", "seq_gaps", "seq_missing", "seq_restarts", "seq_implausible")
    assert [raw[k] for k in counted] == [len(seqs), 1, 2, 1, 0]
    assert raw["seq_thinned"] == raw["run_changes"] == 0 and raw["seq_stride"] == 1
    assert by[STATUS]["rate_hz"] == pytest.approx(10.0)
    assert by[STATUS]["seq_gaps"] == 0
    assert s["duration_s"] == pytest.approx(2.0, abs=0.01)


def test_rotation_by_size_gives_valid_files_that_hold_everything(tmp_path) -> None:
    rec = io.Recording(
        tmp_path, "sim0", {"software_version": "1"}, POLICIES, io.RotationPolicy(200_000, 0)
    )
    sent = synthetic(120)
    for topic, payload, t in sent:
        rec.write(topic, payload, t)
    rec.close()
    assert len(rec.paths) >= 4
    got = []
    for p in rec.paths:
        assert io.summarize(p)["metadata"]["modewatch"]["file_index"] == str(rec.paths.index(p))
        got += [(r.topic, r.data, r.log_time) for r in io.read_messages(p)]
    assert got == sent
    assert rec.flushed_messages == len(sent)


WRITER = textwrap.dedent(
    """
    import sys, time
    from tests.unit.test_mcap_io import POLICIES, synthetic
    from replay import mcap_io as io
    f = io.McapFile(sys.argv[1], POLICIES)
    f.add_metadata("modewatch", {"software_version": "1"})
    sent = synthetic(400)
    for i, (topic, payload, t) in enumerate(sent):
        f.write(topic, payload, t)
        if i == len(sent) // 2:
            print(f.flushed_messages, flush=True)   # what has reached the file
            time.sleep(60)                          # killed here
    """
)


def test_sigkill_then_recover_salvages_every_flushed_message(tmp_path) -> None:
    path = tmp_path / "crashed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=os.getcwd(),
    )
    flushed = int(proc.stdout.readline())
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    # the crashed file has no footer: the seeking reader refuses it
    with pytest.raises(io.McapError):
        list(io.read_messages(path))
    report = io.recover(path, tmp_path / "fixed.mcap")
    assert not report.complete_source and report.metadata == 1
    got = [(r.topic, r.data, r.log_time) for r in io.read_messages(tmp_path / "fixed.mcap")]
    sent = synthetic(400)
    assert flushed > 100
    assert report.messages == len(got) == flushed
    # exactly what was in closed chunks: per topic, a prefix of what was sent, bytes equal
    for topic in (RAW, STATUS):
        mine = [x for x in got if x[0] == topic]
        assert mine == [x for x in sent if x[0] == topic][: len(mine)]
        assert mine


def test_recover_of_a_torn_last_chunk_stops_at_the_last_complete_one(tmp_path) -> None:
    path = tmp_path / "a.mcap"
    f = io.McapFile(path, POLICIES)
    sent = synthetic(40)
    for topic, payload, t in sent:
        f.write(topic, payload, t)
    f.flush()
    whole = f.pos
    n_whole = f.flushed_messages
    for i in range(40, 60):
        f.write(RAW, raw_payload(i), 20_000 + i)
    f.flush()
    f.abandon()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(path.read_bytes()[: whole + 5000])  # into the next chunk
    report = io.recover(torn, tmp_path / "fixed.mcap")
    assert report.messages == n_whole and report.salvaged_bytes == whole
    assert report.stopped
    back = [(r.topic, r.data, r.log_time) for r in io.read_messages(tmp_path / "fixed.mcap")]
    assert sorted(back, key=lambda x: x[2]) == sorted(sent, key=lambda x: x[2])


def test_peek_reads_both_forms_and_refuses_others() -> None:
    p = io.peek(raw_payload(7))
    assert (p.schema, p.seq, p.t_ns, p.run_id) == ("afm.RawChunk", 7, 1_000_007, "r1")
    assert io.peek(status_payload(3)).schema == "afm.Status"
    for bad in (b"", b"AFMB\xff\xff\xff\xff", b"{nope", b'{"schema_name": "x"}', b"\x00" * 9):
        assert io.peek(bad) is None


def _counted(seqs: list[int], stride: int = 1, finish: bool = True) -> dict[str, int]:
    from collections import Counter

    counts: Counter[str] = Counter()
    track = io.SeqTrack(stride)
    for seq in seqs:
        track.step(counts, seq)
    if finish:
        track.finish(counts)
    return {k: v for k, v in counts.items() if v}


def test_one_forged_number_is_a_stray_never_the_mark() -> None:
    """A single seq 2**62 in a stream: counted as implausible, and every later real
    number carries the stream on (it was taken as the mark: ~2**62 missing, then each
    later message a step back)."""
    assert _counted([*range(20), 1 << 62, *range(20, 100)]) == {"seq_implausible": 1}
    # the same behind the mark: a late or repeated message
    assert _counted([*range(20), 5, *range(20, 40)]) == {"seq_out_of_order": 1}
    # and as the very first number: never the base of later counts
    assert _counted([1 << 62, *range(3, 40)]) == {"seq_implausible": 1}


def test_a_new_stream_is_taken_after_resync_after_numbers_in_a_row() -> None:
    from collections import Counter

    n = io.RESYNC_AFTER
    # a publisher restarted at 0: taken on its n-th number, counted once, nothing stray
    counts: Counter[str] = Counter()
    track = io.SeqTrack()
    for seq in [*range(1000), *range(n - 1)]:
        track.step(counts, seq)
    assert counts["seq_restarts"] == 0  # not yet borne out
    track.step(counts, n - 1)
    assert counts["seq_restarts"] == 1 and track.last == n - 1
    for seq in range(n, 50):
        track.step(counts, seq)
    assert {k: v for k, v in counts.items() if v} == {"seq_restarts": 1}
    # a hole, borne out: counted as loss, with the holes inside the new stream
    assert _counted([*range(10), 13, 14, 16, *range(17, 30)]) == {"seq_gaps": 2, "seq_missing": 4}
    # a jump too far to be loss, borne out: a resync, no loss counted
    far = io.SEQ_JUMP_MAX + 100
    assert _counted([*range(10), *range(far, far + n + 5)]) == {"seq_resyncs": 1}
    # at the end of the data a candidate is taken as it stands; before it, it is pending
    assert _counted([*range(10), 0, 1]) == {"seq_restarts": 1}
    assert _counted([*range(10), 0, 1], finish=False) == {}


def test_a_thinned_stream_counts_what_it_skipped_apart_from_loss() -> None:
    """stride 10 (--raw every:10): 40 lost of 0, 10, ..., 90; the rest absent on purpose."""
    seqs = [0, 10, 20, 30, 50, 60, 70, 80, 90]
    assert _counted(seqs, stride=10) == {"seq_gaps": 1, "seq_missing": 1, "seq_thinned": 81}
    assert _counted(seqs) == {"seq_gaps": 8, "seq_missing": 82}  # read as unthinned


def test_inspect_takes_the_headers_seq_not_mcaps_32_bits(tmp_path) -> None:
    """MCAP keeps seq mod 2**32: a forged 2**62 is 0 there and read a restart (then a
    hole of 20 when the stream went on); inspect reads the header's own seq."""
    path = tmp_path / "a.mcap"
    f = io.McapFile(path, POLICIES)
    for i, seq in enumerate([*range(20), 1 << 62, *range(20, 40)]):
        f.write(RAW, raw_payload(seq), 1000 + i)
    f.close()
    (raw,) = io.summarize(path)["topics"]
    assert raw["seq_implausible"] == 1
    assert raw["seq_restarts"] == raw["seq_gaps"] == raw["seq_out_of_order"] == 0


def test_last_seqs_reads_where_each_key_stops_from_the_end(tmp_path) -> None:
    path = tmp_path / "a.mcap"
    f = io.McapFile(path, POLICIES)
    for i in range(200):
        f.write(RAW, raw_payload(i, 1024, run_id="r1" if i < 150 else "r2"), 1000 + i)
        if i % 50 == 0:
            f.write(STATUS, status_payload(i // 50), 1000 + i)
    f.write(RAW, b"not a message", 2000)  # the newest on its topic: not ours, passed over
    f.close()
    assert f.chunk_count > 5
    assert io.last_seqs(path) == {RAW: ("r2", 199), STATUS: ("", 3)}
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(io.McapError):
        io.last_seqs(torn)


def _disk_full(fd, pieces) -> int:
    """os.writev on a full disk: part of the first piece reaches the file, then ENOSPC."""
    import errno

    os.write(fd, bytes(pieces[0])[:10])
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_write_error_mid_record_leaves_a_file_salvage_can_finish(tmp_path, monkeypatch) -> None:
    """A chunk torn by ENOSPC: pos stays at the last whole record, and once the disk takes
    a few KiB again salvage cuts the torn bytes, drops the open chunks and writes the
    footer: a valid file holding exactly what was flushed, its statistics agreeing."""
    path = tmp_path / "a.mcap"
    f = io.McapFile(path, POLICIES)
    sent = synthetic(40)
    for topic, payload, t in sent:
        f.write(topic, payload, t)
    f.flush()
    whole, flushed = f.pos, f.flushed_messages
    monkeypatch.setattr(io.writer.os, "writev", _disk_full)
    with pytest.raises(OSError, match="No space"):
        for i in range(40, 80):
            f.write(RAW, raw_payload(i), 20_000 + i)
    assert f.pos == whole < os.path.getsize(path)  # the torn bytes are there, not counted
    assert f.pending_messages > 0
    monkeypatch.undo()
    assert f.salvage() and io.is_finished(path)
    back = [(r.topic, r.data, r.log_time) for r in io.read_messages(path)]
    assert sorted(back, key=lambda x: x[2]) == sorted(sent, key=lambda x: x[2])
    with open(path, "rb") as fh:
        stats = make_reader(fh, validate_crcs=True).get_summary().statistics
    assert stats.message_count == flushed == len(sent)
    assert stats.message_end_time == max(t for _, _, t in sent)


def test_a_file_the_disk_refuses_a_footer_ends_at_its_last_whole_record(
    tmp_path, monkeypatch
) -> None:
    path = tmp_path / "a.mcap"
    f = io.McapFile(path, POLICIES)
    for topic, payload, t in synthetic(40):
        f.write(topic, payload, t)
    f.flush()
    whole, flushed = f.pos, f.flushed_messages
    f.write(RAW, raw_payload(99), 30_000)  # into an open chunk
    monkeypatch.setattr(io.writer.os, "writev", _disk_full)
    with pytest.raises(OSError):
        f.flush()
    assert not f.salvage()  # no footer fits
    monkeypatch.undo()
    assert os.path.getsize(path) == whole and not io.is_finished(path)
    assert io.recover(path, tmp_path / "fixed.mcap").messages == flushed


def test_a_file_whose_header_cannot_be_written_is_not_left_behind(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(io.writer.os, "writev", _disk_full)
    with pytest.raises(OSError, match="No space"):
        io.McapFile(tmp_path / "a.mcap")
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []
