"""The whole loop through real Zenoh processes: fpga_sim scanning a two-pixel sample
(stiff, then soft), the featurizer, and afm hold setting the drive; the truth says
whether mode 2 was active, and hold's status what it did."""

from __future__ import annotations

import sys

import pytest

from afm_core import keys
from afm_core import messages as m
from tests.helpers import Tap, log_of, poll
from tests.integration.test_stream import free_endpoint, start, stop

#: the grid: below both materials' hysteresis (one orbit below ~167 kHz) to above the
#: soft material's band (175.0-175.3 kHz)
GRID = ["--sample-grid-hz", "165996", "175624", "332"]
#: long enough for a climb on a loaded two-core machine: live, a step takes 0.05-0.8 s
PIXEL_S = 15.0


@pytest.mark.slow
def test_hold_acquires_mode_2_and_reacquires_it_after_the_boundary():
    ep = free_endpoint()
    common = ["-e", ep, "--log-level", "INFO"]
    fpga = start(
        [
            sys.executable, "-m", "services.fpga_sim", "-l", ep, "--log-level", "INFO", "-q",
            "--scan", *GRID, "--sample-pixels", "2", "1", "--sample-pixel-s", str(PIXEL_S),
            "--sample-frames", "1", "--snr-db", "40", "--seed", "3",
            "--wait-for", "featurizer", "hold", "--exit-when-done",
        ]
    )  # fmt: skip
    tap = Tap(ep, keys.TRUTH, keys.RUN_STOP, f"{keys.STATUS}/hold")
    feat = start([sys.executable, "-m", "services.featurizer", *common])
    hold = start([sys.executable, "-m", "services.hold", "--mode", "2", *common])
    procs = {"fpga_sim": fpga, "featurizer": feat, "hold": hold}
    try:
        # orbits and transitions (~10 s), then two pixels of PIXEL_S each
        done = poll(lambda: tap.count(keys.RUN_STOP) > 0, timeout=120 + 2 * PIXEL_S)
        logs = {n: log_of(p)[-1500:] for n, p in procs.items()}
        assert done, f"no run/stop within {120 + 2 * PIXEL_S:.0f} s; logs: {logs}"
        truths = [d.msg for d in tap.messages(keys.TRUTH)]
        status = tap.status("hold")
    finally:
        for p in procs.values():
            stop(p)
        tap.close()
    assert isinstance(status, m.Status), "hold never beat on status/hold"
    by_pixel: dict[int, list[m.Truth]] = {}
    for t in truths:
        by_pixel.setdefault(t.pixel_x, []).append(t)
    assert sorted(by_pixel) == [0, 1], f"truth of pixels {sorted(by_pixel)}; logs: {logs}"
    assert {t.material for t in by_pixel[0]} == {"stiff"}
    assert {t.material for t in by_pixel[1]} == {"soft"}
    drives = [t for t in truths if t.cause == "drive"]
    assert drives, f"hold never changed the drive; its log: {logs['hold']}"
    # acquired on the first material, then (the boundary drops the tip off its branch)
    # re-acquired on the second
    assert any(t.mode2_active for t in by_pixel[0]), (
        f"mode 2 never active on the stiff pixel (drive reached "
        f"{max(t.drive_frequency_hz for t in by_pixel[0]):.0f} Hz); hold: {logs['hold']}"
    )
    assert any(t.mode2_active for t in by_pixel[1]), (
        f"mode 2 not re-acquired on the soft pixel within {PIXEL_S} s; hold counters "
        f"{status.counters}; its log: {logs['hold']}"
    )
    c = status.counters
    assert c.get("lost", 0) >= 1 and c.get("holds", 0) >= 2, f"hold's counters: {c}"
    assert status.gauges.get("known_1_hz"), f"two held frequencies expected: {status.gauges}"


def test_the_drive_is_answered_at_once_and_in_force_from_the_next_chunk():
    """fpga_sim --scan's drive queryable through Zenoh: a read, a request (the next
    chunk plays it, and a truth says so), and requests it refuses (malformed, out of
    range, NaN), each answered, counted, and changing nothing."""
    ep = free_endpoint()
    fpga = start(
        [
            sys.executable, "-m", "services.fpga_sim", "-l", ep, "-q", "--log-level", "INFO",
            "--scan", "--sample-grid-hz", "165000", "167000", "500", "--sample-pixels", "4", "1",
            "--sample-pixel-s", "0.05", "--snr-db", "40",
        ]
    )  # fmt: skip
    tap = Tap(ep, keys.TRUTH, keys.RAW, f"{keys.STATUS}/fpga_sim", latest_only=(keys.RAW,))
    drive = keys.key(keys.DEFAULT_INSTRUMENT, keys.DRIVE)

    def ask(payload: bytes) -> m.DriveReply:
        (raw,) = tap.session.query(drive, payload, timeout=5.0)
        return m.DriveReply.model_validate_json(raw)

    try:
        assert poll(lambda: tap.count(keys.RAW) > 0, timeout=90), (
            f"no raw chunk within 90 s: {log_of(fpga)[-1500:]}"
        )
        read = ask(b"")
        assert read.ok and abs(read.grid_hz - 500) < 1e-6, read
        assert abs(read.range_hz[0] - 165000) < 1 and abs(read.range_hz[1] - 167000) < 2, read
        want = read.range_hz[0] + read.grid_hz  # one grid step: played with its transient
        reply = ask(m.DriveRequest(drive_hz=want + 40).model_dump_json().encode())
        assert reply.ok and reply.requested_hz == want + 40, reply
        assert abs(reply.drive_hz - want) < 1.0, f"the nearest grid frequency: {reply}"
        refused = {
            "malformed": ask(b'{"drive_hz": "fast"}'),
            "out of range": ask(b'{"drive_hz": 190000}'),
            "nan": ask(b'{"drive_hz": NaN}'),
            "unknown field": ask(b'{"drive_hz": 166000, "power": 9}'),
        }
        for what, r in refused.items():
            assert not r.ok and r.error, f"{what}: {r}"
        assert "165000..167000" in refused["out of range"].error, refused["out of range"]

        def played() -> list[m.Truth]:
            return [
                d.msg
                for d in tap.messages(keys.TRUTH)
                if d.msg.first_sample >= reply.applies_at_sample
            ]

        assert poll(lambda: any(t.cause == "drive" for t in played()), timeout=10), (
            f"no drive truth from sample {reply.applies_at_sample}: "
            f"{[(t.cause, t.first_sample) for t in played()][:10]}"
        )
        first = next(t for t in played() if t.cause == "drive")
        # in force from the first sample of the chunk after the reply, ringing
        assert first.first_sample == reply.applies_at_sample
        assert first.transient_samples > 0, first
        assert abs(first.drive_frequency_hz - reply.drive_hz) < 1e-6
        assert poll(
            lambda: (
                (s := tap.status("fpga_sim")) is not None
                and s.counters.get("drive_rejected", 0) >= 3
                and s.counters.get("drive_refused", 0) >= 1
            ),
            timeout=5,
        ), f"counters: {tap.status('fpga_sim').counters}"
    finally:
        stop(fpga)
        tap.close()
