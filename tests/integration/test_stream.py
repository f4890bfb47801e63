"""fpga_sim and featurizer as processes over real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.transport import QueryError, Session, TransportConfig, free_endpoint
from services.bench import stream_commands
from tests.helpers import Tap, log_of, poll, spawn

SWEEP = ["--start-hz", "165000", "--stop-hz", "167000", "--step-hz", "500", "--dwell", "0.004"]


def start(cmd: list[str]) -> subprocess.Popen:
    return spawn(cmd)


def stop(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.fixture
def pipeline(request):
    """fpga_sim (idle, pace max) and featurizer, connected; yields (listener, procs)."""
    extra = getattr(request, "param", [])
    ep = free_endpoint()
    cmds = stream_commands(ep, [*SWEEP, *extra], 131072)
    fpga = start(cmds["fpga_sim"])
    feat = start([*cmds["featurizer"], "--thin", "10"])
    listener = Tap(ep)
    try:
        listener.wait(lambda s: s.status("fpga_sim") and s.status("featurizer"), 60, "services up")
        yield listener, {"fpga_sim": fpga, "featurizer": feat}
    finally:
        listener.close()
        for p in (fpga, feat):
            if p.poll() is None:
                p.kill()


def _cat(parts: list[m.Decoded], name: str) -> np.ndarray:
    return np.concatenate([d.arrays[name] for d in parts])


def test_every_period_accounted_for_across_processes(pipeline) -> None:
    listener, procs = pipeline
    reply = listener.control(command="start")
    assert reply.ok and reply.state == "running"
    listener.wait(lambda s: s.count(keys.RUN_STOP), 60, "the run's stop")
    total = None
    # the featurizer has every chunk the emulator published: wait for its last periods
    listener.wait(
        lambda s: s.counter("featurizer", "chunks_ok") == s.count(keys.RAW) > 0,
        30,
        "the featurizer's chunks_ok at the raw chunks heard",
    )
    raw = sorted((d.msg for d in listener.messages(keys.RAW)), key=lambda c: c.seq)
    assert [c.seq for c in raw] == list(range(len(raw)))
    total = sum(c.n_samples for c in raw)
    index = _cat(listener.messages(keys.PERIODS), "period_index")
    index.sort()
    np.testing.assert_array_equal(index, np.arange(index[0], index[0] + index.size))
    # periods in the samples sent: whole drive cycles, less the first (no left margin)
    # and the one still open at the end
    cycles = sum(c.n_samples * c.drive_frequency_hz / c.sample_rate_hz for c in raw)
    assert abs(index.size - cycles) <= 3
    windows = _cat(listener.messages(keys.WINDOWS), "period_index")
    np.testing.assert_array_equal(np.sort(windows), index[index % 10 == 0])
    status = listener.status("featurizer")
    assert status.counters.get("gaps", 0) == 0 and status.counters.get("rejected", 0) == 0
    assert status.counters["samples_in"] == total
    # how many came through shared memory is counted (afm bench stream reports it) but not
    # asserted: Zenoh sets its pool up lazily and, on a loaded machine, a short run can end
    # before it carries anything (seen in CI: 0 of 80, where alone 78 of 80)
    assert 0 <= status.counters["raw_via_shm"] <= len(raw)
    for name, proc in procs.items():
        assert stop(proc) == 0, (name, log_of(proc)[-3000:])


@pytest.mark.parametrize("pipeline", [["--drop-chunk", "7"]], indirect=True)
def test_a_dropped_chunk_is_reported_and_no_window_spans_it(pipeline) -> None:
    listener, procs = pipeline
    assert listener.control(command="start").ok
    listener.wait(lambda s: s.count(keys.RUN_STOP), 60, "the run's stop")
    listener.wait(lambda s: s.counter("featurizer", "gaps") == 1, 30, "one gap at the featurizer")
    raw = {d.msg.seq: d.msg for d in listener.messages(keys.RAW)}
    assert 7 not in raw and 6 in raw and 8 in raw
    hole = (raw[6].first_sample + raw[6].n_samples, raw[8].first_sample)
    starts = _cat(listener.messages(keys.WINDOWS), "start_sample")
    assert not np.any((starts + 1600 > hole[0]) & (starts < hole[1]))
    pstarts = _cat(listener.messages(keys.PERIODS), "start_sample")
    assert not np.any((pstarts + 1600 > hole[0]) & (pstarts < hole[1]))
    assert listener.status("featurizer").counters["samples_lost"] == hole[1] - hole[0]
    for proc in procs.values():
        assert stop(proc) == 0


def test_control_commands_and_clear_errors(pipeline) -> None:
    listener, procs = pipeline
    state = listener.control(command="state")
    assert state.ok and state.state == "idle"
    bad = listener.control(command="set_sweep")
    assert not bad.ok and "needs a sweep" in bad.error
    new = m.SweepPlan(start_hz=166e3, stop_hz=166.5e3, step_hz=500, dwell_s=0.001, repeats=1)
    changed = listener.control(command="set_sweep", sweep=new.model_dump())
    assert changed.ok and changed.pending_sweep == new  # answered at once, then computed
    assert poll(lambda: listener.control(command="state").sweep == new, 30, 0.1), (
        "the sweep set was not in force within 30 s",
        listener.control(command="state"),
    )
    refused = listener.control(command="stop")
    assert not refused.ok and "not running" in refused.error
    with pytest.raises(QueryError, match="bad request"):
        garbled = listener.session.query(keys.key("sim0", keys.CONTROL), b"{nonsense")
        reply = m.ControlReply.model_validate_json(garbled[0])
        if not reply.ok:
            raise QueryError(reply.error)
    assert listener.control(command="start").ok
    listener.wait(lambda s: s.count(keys.RUN_STOP), 60, "the run's stop")
    for proc in procs.values():
        assert stop(proc) == 0


def test_malformed_payloads_over_the_wire_are_counted_and_survived(pipeline) -> None:
    from tests.unit.test_messages import MALFORMED

    listener, procs = pipeline
    pub = listener.session.publisher(keys.key("sim0", keys.RAW))
    for make in MALFORMED.values():
        pub.put(make())
    listener.wait(
        lambda s: s.counter("featurizer", "rejected") == len(MALFORMED),
        30,
        f"the featurizer's {len(MALFORMED)} rejected",
    )
    counters = listener.status("featurizer").counters
    assert len([k for k in counters if k.startswith("rejected_")]) >= 6
    # still alive and working: a real run goes through afterwards
    assert procs["featurizer"].poll() is None
    assert listener.control(command="start").ok
    listener.wait(lambda s: s.count(keys.RUN_STOP), 60, "the run's stop")
    listener.wait(lambda s: s.count(keys.PERIODS) > 0, 30, "periods after the malformed")
    for proc in procs.values():
        assert stop(proc) == 0


def test_alert_client_state_waits_for_an_instrument_still_starting() -> None:
    """A controller started before the instrument: state() asks again within its timeout
    (a single query found nobody and raised TimeoutError in the first seconds)."""
    from afm_core.client import AlertClient

    ep = free_endpoint()
    client = AlertClient(TransportConfig(connect=[ep], listen=["tcp/127.0.0.1:0"]))
    fpga = None
    try:
        t0 = time.monotonic()
        fpga = start(stream_commands(ep, SWEEP, 131072)["fpga_sim"])
        reply = client.state(timeout=90)
        assert reply.ok and reply.state == "idle", reply
        assert time.monotonic() - t0 > 0.5  # it did have to wait for fpga_sim
    finally:
        client.close()
        if fpga is not None:
            assert stop(fpga) == 0


def test_every_sample_says_its_schema_and_carries_a_timestamp() -> None:
    """What a plain Zenoh client sees: the encoding names the schema of the key's message
    (JSON or a binary frame), and the publisher's timestamp is on the sample."""
    import zenoh

    from afm_core.messages import json_schemas

    ep = free_endpoint()
    ours = Session(TransportConfig(listen=[ep]))
    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    plain = zenoh.open(conf)
    got: dict[str, tuple[str, object]] = {}
    sub = plain.declare_subscriber(
        "afm/**", lambda s: got.setdefault(str(s.key_expr), (str(s.encoding), s.timestamp))
    )
    try:
        names = [keys.RAW, keys.WINDOWS, keys.ALERTS, "status/featurizer", keys.RUN_START]
        pubs = {n: ours.publisher(keys.key("sim0", n)) for n in names}
        assert poll(lambda: all(p.matched for p in pubs.values()), 30, 0.05), "no route"
        for p in pubs.values():
            p.put(b"{}")
        assert poll(lambda: len(got) == len(names), 30, 0.05), got
    finally:
        sub.undeclare()
        plain.close()
        ours.close()
    schemas = json_schemas()
    for name in names:
        encoding, stamp = got[keys.key("sim0", name)]
        schema = keys.SCHEMAS["status" if name.startswith("status/") else name]
        base = "application/octet-stream" if name in keys.BINARY else "application/json"
        assert encoding == f"{base};{schema}" and schema in schemas, (name, encoding)
        assert stamp is not None, name
