"""Recorder, replay and recover with real processes over Zenoh on loopback."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict

import pytest

from afm_core import keys, pipeline
from afm_core import messages as m
from afm_core.transport import TransportConfig
from replay import mcap_io
from services.bench import stream_commands
from tests.foxglove_check import foxglove_readable
from tests.helpers import Tap, log_of
from tests.integration.test_stream import SWEEP, free_endpoint, start, stop

RECORDER = [sys.executable, "-m", pipeline.RECORDER.module, "--log-level", "WARNING"]


@pytest.fixture
def live(tmp_path, request):
    """fpga_sim (idle, pace max) -> featurizer, a recorder, and a tap on every key;
    ``request.param``: extra fpga_sim flags."""
    ep = free_endpoint()
    cmds = stream_commands(ep, [*SWEEP, *getattr(request, "param", [])], 131072)
    procs = {
        "fpga_sim": start(cmds["fpga_sim"]),
        "featurizer": start([*cmds["featurizer"], "--thin", "10"]),
        "recorder": start([*RECORDER, "-e", ep, "--out", str(tmp_path / "rec"), "--chunk-mb", "1"]),
    }
    tap = Tap(ep)
    try:
        tap.wait(lambda t: all(t.status(s) for s in procs), 60, "services up")
        yield tap, procs, tmp_path
    finally:
        tap.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()


def _run_to_the_end(tap: Tap) -> None:
    assert tap.control(command="start").ok
    tap.wait(lambda t: t.count(keys.RUN_STOP), 60, "the run's stop")
    n_raw = tap.count(keys.RAW)
    # the featurizer's last periods are out, and the recorder has taken all of it in
    tap.wait(lambda t: t.counter("featurizer", "chunks_ok") == n_raw, 30, f"{n_raw} chunks_ok")
    n_data = sum(tap.count(n) for n in tap.names() if not n.startswith("status/"))
    tap.wait(lambda t: t.counter("recorder", "received") >= n_data, 30, f"{n_data} received")


def _not_status(topic: str) -> bool:
    return "/status/" not in topic


def _same_statuses(recorded: list[bytes], tapped: list[bytes]) -> bool:
    """Status beats run all the time and the tap joined later than the recorder: every
    recorded beat from the tap's first one on is one the tap has, bytes equal (none, when
    the service had stopped beating before the tap joined: fpga_sim.orbits, the beat of
    its start-up computation)."""
    if not tapped:
        return True
    first = json.loads(tapped[0])["seq"]
    later = [p for p in recorded if json.loads(p)["seq"] >= first]
    return set(later) <= set(tapped)


def test_a_live_run_is_recorded_byte_for_byte(live) -> None:
    tap, procs, tmp_path = live
    _run_to_the_end(tap)
    rc = stop(procs["recorder"])
    out, _ = procs["recorder"].communicate()
    assert rc == 0, log_of(procs["recorder"])[-3000:]
    final = json.loads(out.strip().splitlines()[-1])
    (path,) = final["paths"]
    recorded = defaultdict(list)
    for r in mcap_io.read_messages(path):
        recorded[r.topic].append(r)
    # every message of the run, on its key, in order, bytes identical to what the tap got
    data_keys = {keys.key("sim0", n) for n in tap.names() if not n.startswith("status/")}
    assert {k for k in recorded if _not_status(k)} == data_keys
    assert {keys.name_of(k)[1] for k in data_keys} >= {"raw", "periods", "windows", "truth"}
    for k in data_keys:
        tapped = tap.payloads(keys.name_of(k)[1])
        assert [r.data for r in recorded[k]] == tapped, k
        assert [r.sequence for r in recorded[k]] == list(range(len(tapped)))
    # status messages: the ones both saw are the same bytes
    for k, recs in recorded.items():
        if not _not_status(k):
            assert _same_statuses([r.data for r in recs], tap.payloads(keys.name_of(k)[1])), k
    # the recorder's own counts agree with the file
    s = mcap_io.summarize(path)
    assert s["complete"] and s["messages"] == final["written"] == final["received"]
    assert final["dropped_buffer_full"] == final["dropped_write_error"] == 0
    assert final["pending"] == 0
    assert all(t["seq_gaps"] == 0 for t in s["topics"])
    # and the whole file shows in Foxglove: raw, periods and windows through their views
    shown = foxglove_readable(path, tmp_path)
    for name in ("raw/envelope", "periods/response", "windows/orbit"):
        assert shown[f"/afm/sim0/{name}"] > 0, name
    meta = s["metadata"]
    assert meta["modewatch"]["software_version"] and meta["modewatch"]["instrument"] == "sim0"
    (run,) = [v for k, v in meta.items() if k.startswith("run ")]
    assert json.loads(run["config"])["sweep"]["step_hz"] == 500
    # afm inspect prints the same summary
    cli = subprocess.run(
        [sys.executable, "-m", "services.cli", "inspect", path], capture_output=True, text=True
    )
    assert cli.returncode == 0 and json.loads(cli.stdout)["messages"] == s["messages"]
    for name in ("fpga_sim", "featurizer"):
        assert stop(procs[name]) == 0


#: a replayed message arrives within these of its original spacing (÷ rate), counted from
#: the first message, over a recording of several seconds. Measured on this 2-core
#: machine: quiet, max 0.015-0.026 s; with other work at load 6-10, single stalls of up
#: to 0.72 s and a spread (p95) up to 0.21 s, once 0.62 s, and once a median lag of
#: 0.504 s. Replay at rate 2 or max would be seconds off (a median near -1.5 s).
REPLAY_LAG_TOLERANCE_S = 1.0
REPLAY_SPREAD_P95_S = 0.8
REPLAY_MAX_TOLERANCE_S = 1.0


def _replayed(rec: mcap_io.Record) -> bool:
    """A message of the replay, not the second recorder's own status: payloads keep
    the instrument that recorded them."""
    return _not_status(rec.topic) or json.loads(rec.data)["instrument"] == "sim0"


@pytest.mark.slow  # replays the whole recording (~6 s of status beats) in real time
def test_replay_into_a_second_recorder_gives_the_same_messages_in_order(live) -> None:
    tap, procs, tmp = live
    _run_to_the_end(tap)
    assert stop(procs["recorder"]) == 0
    out, _ = procs["recorder"].communicate()
    (path,) = json.loads(out.strip().splitlines()[-1])["paths"]
    original = list(mcap_io.read_messages(path))

    ep2 = free_endpoint()
    # the test listens to the second recorder's status only: the recorder is then the one
    # subscriber whose matching the replay waits for before its first message
    tap2 = Tap(TransportConfig(listen=[ep2]), "status/recorder", instrument="sim0-replay")
    rec2 = start([*RECORDER, "-e", ep2, "-i", "sim0-replay", "--out", str(tmp / "rec2")])
    try:
        tap2.wait(lambda t: t.status("recorder"), 30, "the second recorder up")
        rate = 1.0
        play = subprocess.run(
            [sys.executable, "-m", "services.cli", "replay", path, "-e", ep2, "--rate", "1"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert play.returncode == 0, play.stderr
        n = len(original)
        assert json.loads(play.stdout)["published"] == n

        def taken_in(t: Tap) -> int:
            """Messages the recorder received, less its own beats (the one with seq k
            comes after k of them)."""
            st = t.status("recorder")
            return st.counters["received"] - st.seq if st else 0

        tap2.wait(
            lambda t: taken_in(t) >= n, 30, f"{n} taken in", detail=lambda: (taken_in(tap2), n)
        )
        assert stop(rec2) == 0
        out2, _ = rec2.communicate()
    finally:
        tap2.close()
        if rec2.poll() is None:
            rec2.kill()
    (path2,) = json.loads(out2.strip().splitlines()[-1])["paths"]
    again = [r for r in mcap_io.read_messages(path2) if _replayed(r)]
    # the same messages in the same order, on the replay instrument's keys, bytes unchanged
    assert [r.data for r in again] == [r.data for r in original]
    assert [r.topic for r in again] == [
        r.topic.replace("afm/sim0/", "afm/sim0-replay/", 1) for r in original
    ]
    # and with the original spacing (divided by the rate): a median lag, the spread
    # about it, and the worst single message
    t0, u0 = original[0].log_time, again[0].log_time
    errors = [
        ((b.log_time - u0) - (a.log_time - t0) / rate) / 1e9
        for a, b in zip(original, again, strict=True)
    ]
    lag = sorted(errors)[len(errors) // 2]
    spread = sorted(abs(e - lag) for e in errors)
    p95 = spread[int(0.95 * len(spread))]
    assert abs(lag) <= REPLAY_LAG_TOLERANCE_S, errors
    assert p95 <= REPLAY_SPREAD_P95_S, errors
    assert max(map(abs, errors)) <= REPLAY_MAX_TOLERANCE_S, errors
    span = (original[-1].log_time - t0) / 1e9
    assert span > 3  # seconds of recording: the timing checks above mean something


@pytest.mark.parametrize("live", [["--dwell", "0.04"]], indirect=True)  # a longer run
def test_sigkill_mid_run_then_recover_keeps_everything_up_to_the_last_chunk(live) -> None:
    tap, procs, tmp = live
    raw = keys.key("sim0", keys.RAW)
    assert tap.control(command="start").ok

    # kill mid-run, once the file holds several raw chunks (1 MiB MCAP chunks)
    def file_size(_) -> int:
        files = list((tmp / "rec").glob("*.mcap"))
        return files[0].stat().st_size if files else 0

    tap.wait(lambda t: file_size(t) > 8e6, 30, "8 MB in the recording")
    # what the file held before the kill: its complete records (a chunk being written at
    # that instant is not yet one; the file's size alone counted its torn half)
    (live_file,) = (tmp / "rec").glob("*.mcap")
    shutil.copyfile(live_file, tmp / "snapshot.mcap")
    seen = mcap_io.recover(tmp / "snapshot.mcap", tmp / "snapshot-fixed.mcap").salvaged_bytes
    procs["recorder"].send_signal(signal.SIGKILL)
    procs["recorder"].wait(timeout=10)
    assert not tap.count(keys.RUN_STOP), "killed after the run"
    (crashed,) = (tmp / "rec").glob("*.mcap")
    with pytest.raises(mcap_io.McapError):
        list(mcap_io.read_messages(crashed))
    fixed = tmp / "fixed.mcap"
    cli = subprocess.run(
        [sys.executable, "-m", "services.cli", "mcap", "recover", str(crashed), "-o", str(fixed)],
        capture_output=True,
        text=True,
    )
    assert cli.returncode == 0, cli.stderr
    report = json.loads(cli.stdout)
    assert not report["complete_source"]
    got = defaultdict(list)
    for r in mcap_io.read_messages(fixed):
        got[r.topic].append(r.data)
    # at least everything that was in the file before the kill
    assert report["salvaged_bytes"] >= seen
    assert report["messages"] == sum(map(len, got.values())) > 0
    assert got[raw]
    # per data key: exactly the first messages the tap received, byte for byte
    for k, payloads in got.items():
        tapped = tap.payloads(keys.name_of(k)[1])
        if _not_status(k):
            assert payloads == tapped[: len(payloads)], k
        else:
            assert _same_statuses(payloads, tapped), k
    s = mcap_io.summarize(fixed)
    assert s["complete"] and s["metadata"]["modewatch"]["instrument"] == "sim0"
    tap.wait(lambda t: t.count(keys.RUN_STOP), 60, "the run's stop")
    for name in ("fpga_sim", "featurizer"):
        assert stop(procs[name]) == 0


def test_up_with_record_adds_the_recorder_and_finishes_its_file(tmp_path) -> None:
    port = free_endpoint().rsplit(":", 1)[1]
    cmd = [sys.executable, "-m", "services.cli", "up", "--port", port, "--duration", "4"]
    out = subprocess.run(
        [*cmd, "--record", str(tmp_path), "-q"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    (path,) = tmp_path.glob("sim0-*.mcap")
    s = mcap_io.summarize(path)  # stopped by afm up: a finished file
    assert s["complete"] and not s["stopped"]
    assert "afm/sim0/status/recorder" in {t["topic"] for t in s["topics"]}
    # fpga_sim started the run once the recorder listened: its start is in the file (raw
    # chunks the recorder's link could not take at 500 MB/s are lost to it, as counted)
    (start,) = [m.decode(r.data).msg for r in mcap_io.read_messages(path, ["*/run/start"])]
    raw = [mcap_io.peek(r.data) for r in mcap_io.read_messages(path, ["*/raw"])]
    assert raw and {r.run_id for r in raw} == {start.run_id}


@pytest.mark.slow
def test_bench_record_prints_the_recorder_beside_the_disk(tmp_path) -> None:
    cmd = [sys.executable, "-m", "services.cli", "bench", "record", "--seconds", "0.3"]
    out = subprocess.run(
        [*cmd, "--dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert len(d["disk_mb_per_s"]) == len(d["recorder_mb_per_s"]) + 1 == 4
    for run in d["recorder_runs"]:
        # 0.3 s of 500 MB/s fits the recorder's buffer: every chunk is in the file
        assert run["messages_in_files"] == run["chunks_published"] == 286
        assert run["lost"] == 0 and run["mb_per_s"] > 0
    assert d["lossless"] and d["writer_alone"]["mb_per_s"] > 0
    assert not any(tmp_path.rglob("*.mcap"))  # cleaned up after itself


def _first_and_last(path) -> tuple[dict[str, tuple[str, int]], dict[str, tuple[str, int]]]:
    """Per topic, (run id, seq) of the first and of the last message of ours in a file."""
    first: dict[str, tuple[str, int]] = {}
    last: dict[str, tuple[str, int]] = {}
    for r in mcap_io.read_messages(path):
        info = mcap_io.peek(r.data)
        if info is not None:
            first.setdefault(r.topic, (info.run_id, info.seq))
            last[r.topic] = (info.run_id, info.seq)
    return first, last


def test_a_recorder_restarted_mid_run_counts_the_outage_not_the_run(tmp_path) -> None:
    """A recorder killed mid-run and another started on its directory: the new one
    finishes the torn file (beside recording), and its messages_before_join is what
    neither file holds, key by key: the outage, not the run so far as before."""
    ep = free_endpoint()
    # real time at 20 MS/s (the least this cantilever allows), sweeping until stopped: the
    # run outlasts a recorder's restart however loaded the machine
    sweep = ["--start-hz", "165500", "--stop-hz", "166500", "--step-hz", "500"]
    sweep += ["--dwell", "0.2", "--sample-rate", "20e6", "--repeats", "0"]
    sim = start(stream_commands(ep, sweep, 65536, pace="realtime")["fpga_sim"])
    out = tmp_path / "rec"
    recorder = [*RECORDER, "-e", ep, "--out", str(out), "--chunk-mb", "0.25"]
    first = start(recorder)
    tap = Tap(ep)
    second = None
    try:
        tap.wait(lambda t: t.status("fpga_sim") and t.status("recorder"), 60, "services up")
        assert tap.control(command="start").ok
        tap.wait(lambda t: t.counter("recorder", "written") > 40, 30, "40 written")
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        (torn,) = out.glob("*.mcap")
        assert not mcap_io.is_finished(torn)
        second = start(recorder)
        tap.wait(lambda t: t.counter("recorder", "files_recovered") == 1, 60, "the torn file")
        tap.wait(lambda t: t.counter("recorder", "written") > 20, 30, "20 written")
        assert tap.control(command="stop").ok
        tap.wait(lambda t: t.count(keys.RUN_STOP), 60, "the run's stop")
        ended = time.time_ns()
        tap.wait(lambda t: t.status("recorder").t_ns > ended, 30, "a later status")  # taken in
        assert stop(second) == 0, log_of(second)[-3000:]
        final = json.loads(second.communicate()[0].strip().splitlines()[-1])
        assert stop(sim) == 0
    finally:
        tap.close()
        for p in (sim, first, second):
            if p is not None and p.poll() is None:
                p.kill()
    (mine,) = map(type(tmp_path), final["paths"])
    assert final["files_recovered"] == 1 and mcap_io.summarize(torn)["complete"]
    assert final["dropped_buffer_full"] == 0 and final["abandoned"] == []
    _, before = _first_and_last(torn)
    after, _ = _first_and_last(mine)
    raw = keys.key("sim0", keys.RAW)
    outage = {
        topic: max(0, seq - before[topic][1] - 1)
        if topic in before and before[topic][0] == run
        else seq
        for topic, (run, seq) in after.items()
    }
    assert 0 < outage[raw] < after[raw][1]  # raw chunks the first file holds are not missed
    assert final["messages_before_join"] == sum(outage.values())
    # the keys counted from the first file (JSON in its last chunk died with the recorder:
    # those keys are counted whole, as no file holds them)
    resumed = [t for t, (run, _) in after.items() if t in before and before[t][0] == run]
    assert raw in resumed and final["keys_resumed"] == len(resumed)


def _file_limit(nbytes: int):
    """A child's preexec: files it writes stop at ``nbytes`` (RLIMIT_FSIZE; SIGXFSZ
    ignored, so a write past it fails with EFBIG, as a full disk fails with ENOSPC)."""
    import resource

    def preexec() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return preexec


def test_a_recorder_that_cannot_write_backs_off_and_every_file_it_lists_is_whole(
    tmp_path,
) -> None:
    """Row 6 of the report, with a real process and real write errors: each file may hold
    only 3 MiB while 40 MB/s of raw arrive. The recorder goes on, tries one file every
    --retry-s (not one a message: 12 505 empty files in 30 s before), says it is failing on
    status, and at stop lists only whole files as outputs, the rest apart."""
    ep = free_endpoint()
    sweep = ["--start-hz", "165500", "--stop-hz", "166500", "--step-hz", "500"]
    sweep += ["--dwell", "0.2", "--sample-rate", "20e6", "--repeats", "0"]
    sim = start(stream_commands(ep, sweep, 65536, pace="realtime")["fpga_sim"])
    out = tmp_path / "rec"
    argv = [*RECORDER, "-e", ep, "--out", str(out), "--chunk-mb", "0.25", "--retry-s", "2"]
    log = open(tmp_path / "rec.err", "w+")  # noqa: SIM115 (closed below)
    rec = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=log, text=True, preexec_fn=_file_limit(3 << 20)
    )
    tap = Tap(ep)
    states: set[str] = set()
    try:
        tap.wait(lambda t: t.status("fpga_sim") and t.status("recorder"), 60, "services up")
        assert tap.control(command="start").ok
        t0 = time.monotonic()

        def failing(t) -> bool:
            states.add(t.status("recorder").state)
            return t.counter("recorder", "write_errors") >= 3

        tap.wait(failing, 60, "3 write errors")
        elapsed = time.monotonic() - t0
        assert rec.poll() is None, "the recorder exited on a write error"
        rec.send_signal(signal.SIGTERM)
        final = json.loads(rec.communicate(timeout=30)[0].strip().splitlines()[-1])
        assert stop(sim) == 0
    finally:
        tap.close()
        for p in (sim, rec):
            if p.poll() is None:
                p.kill()
    log.seek(0)
    errors = [line for line in log.read().splitlines() if " ERROR " in line]
    attempts = len(final["paths"]) + len(final["abandoned"])
    assert attempts <= elapsed / 2 + 3, (attempts, elapsed, final)  # one a retry interval
    assert len(errors) <= final["write_errors"] <= attempts, (errors, final)
    assert any(s.startswith("write failing") for s in states), states
    assert "File too large" in final["last_write_error"]
    assert final["dropped_write_error"] > 0
    for path in final["paths"]:
        assert mcap_io.summarize(path)["complete"], path
    on_disk = sorted(str(p) for p in out.glob("*.mcap"))
    assert on_disk == sorted(final["paths"] + final["abandoned"])  # no stray empty file
