"""fpga_sim keeps an instrument's clock: a stalled subscriber does not slow it, and a
consumer that joins late still learns the run it joined."""

from __future__ import annotations

import json
import sys
import time

import pytest

from afm_core import keys, pipeline
from afm_core import messages as m
from afm_core.transport import Session, TransportConfig, free_endpoint
from tests.helpers import Tap, log_of, spawn
from tests.integration.test_record import RECORDER
from tests.integration.test_stream import stop

#: a tenth of the real rate, so the test's own peers do not load a CI machine
FS = 25e6
FPGA = [sys.executable, "-m", pipeline.FPGA_SIM.module, "-q", "--log-level", "WARNING"]
FPGA += ["--sample-rate", str(FS), "--chunk", "65536", "--start-hz", "165000"]
FPGA += ["--stop-hz", "167000", "--step-hz", "1000", "--dwell", "0.02"]


class Reader:
    """A full subscriber of raw that checks every chunk it takes: intact (its checksum
    matches), and its seq after the one before (a gap is loss, never a reordering)."""

    def __init__(self, ep: str, shm_mib: int) -> None:
        cfg = TransportConfig(connect=[ep], listen=["tcp/127.0.0.1:0"], shm_pool_mib=shm_mib)
        self.session = Session(cfg)
        self.taken, self.corrupt, self.backwards, self._last = 0, 0, 0, -1
        self.session.subscribe(keys.key("sim0", keys.RAW), self._on)

    def _on(self, key: str, payload: bytes) -> None:
        self.taken += 1
        if not m.intact(payload):
            self.corrupt += 1
            return
        seq = m.decode(payload).msg.seq
        self.backwards += seq <= self._last
        self._last = seq


@pytest.mark.parametrize("shm_mib", [256, 0], ids=["shared-memory", "tcp"])
def test_a_stalled_subscriber_does_not_slow_the_sample_clock(shm_mib: int) -> None:
    """A peer subscribes to raw and never reads: its channel fills and its link backs up.
    fpga_sim's clock goes on at its rate; the stalled peer loses chunks (it sees the seq
    gaps); two full readers beside it get most chunks, each intact and in order."""
    ep = free_endpoint()
    fpga = spawn([*FPGA, "-l", ep, "--shm-mib", str(shm_mib)], stdout=None)
    cfg = TransportConfig(connect=[ep], listen=["tcp/127.0.0.1:0"], shm_pool_mib=shm_mib)
    stalled = Session(cfg)
    inbox = stalled.inbox(keys.key("sim0", keys.RAW), maxsize=2)  # never read
    readers = [Reader(ep, shm_mib) for _ in range(2)]
    tap = Tap(ep, "status/fpga_sim")
    try:
        tap.wait(
            lambda t: (st := t.status("fpga_sim")) is not None and st.uptime_s > 0,
            60,
            "a status from fpga_sim",
            detail=lambda: log_of(fpga),
        )
        time.sleep(4.0)  # the clock runs while the subscriber stalls: what is measured
        first = tap.status("fpga_sim").counters
        time.sleep(3.0)
        c = tap.status("fpga_sim").counters
        published = c["samples_published"] - first["samples_published"]
        # blocked by the stalled link, the clock would have run on and the loop overrun:
        # it handed over >= 90 % of ~3 s of samples (a loaded machine may still drop a
        # little, counted)
        lost = c.get("overrun_samples", 0) - first.get("overrun_samples", 0)
        assert published >= 0.9 * FS * 2.0, (published, c)
        assert lost <= 0.05 * published, c
        assert c["raw_published"] > inbox.received + 10  # the stalled peer lost chunks
        for r in readers:
            assert r.corrupt == 0 and r.backwards == 0, vars(r)
            # most chunks, and what a reader misses is its own counted seq gap (over TCP on
            # a loaded CI machine a full reader took 81 % once: its link, not the source)
            assert r.taken >= 0.5 * c["raw_published"], (r.taken, c["raw_published"])
    finally:
        tap.close()
        stalled.close()
        for r in readers:
            r.session.close()
        assert stop(fpga) == 0


def test_a_recorder_that_joins_a_run_under_way_records_its_start(tmp_path) -> None:
    """The run started before the recorder existed; fpga_sim's state carries its RunStart,
    so the recording still has it, once."""
    from replay import mcap_io

    ep = free_endpoint()
    fpga = spawn([*FPGA, "-l", ep], stdout=None)
    tap = Tap(ep, "status/*")
    rec = None
    try:
        tap.wait(
            lambda t: (st := t.status("fpga_sim")) is not None and st.state == "running",
            60,
            "fpga_sim running",
        )
        run_id = tap.status("fpga_sim").run_id
        rec = spawn([*RECORDER, "-e", ep, "--out", str(tmp_path), "--raw", "off"])
        tap.wait(
            lambda t: t.counter("recorder", "written") > 0,
            60,
            "the recorder writing",
            detail=lambda: log_of(rec),
        )
        assert stop(rec) == 0
        (path,) = tmp_path.glob("*.mcap")
        starts = [m.decode(r.data).msg for r in mcap_io.read_messages(path, ["*/run/start"])]
        assert [s.run_id for s in starts] == [run_id]
        counts = json.loads(rec.stdout.read().strip().splitlines()[-1])
        assert counts["run_start_from_state"] == 1
    finally:
        tap.close()
        for p in (rec, fpga):
            if p is not None and p.poll() is None:
                p.kill()
