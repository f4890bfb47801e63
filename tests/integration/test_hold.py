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
PIXEL_S = 8.0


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
