"""The hold controller: its features, its protocol with the drive queryable and the
periods it reads, and the closed loop on a scanned sample (in process, on the sample
clock)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.hold import HoldConfig, HoldNode, period_features
from afm_core.sim import scan as sc
from afm_core.sim.fpga import AdcConfig
from services import bench_hold as bh

STIFF, SOFT = sc.DEFAULT_MATERIALS
#: a coarse grid (18 points, about 7 s to build): it still holds the stiff material's
#: hysteresis and mode-2 band (169-175 kHz) and the soft one's band (175.0 kHz)
GRID_HZ = (165_000.0, 176_600.0, 664.0)
FS = 250e6
RANGE = [165_000.0, 176_288.0]


@pytest.fixture(scope="module")
def table() -> sc.ScanTable:
    return bh.scan_table(spec=sc.SampleSpec(materials=[STIFF, SOFT]), grid=GRID_HZ)


# --- period_features -------------------------------------------------------------


def test_period_features_are_log10_of_harmonics_6_and_17_and_their_rates() -> None:
    orders = [17, 1, 6, 2]  # any order of columns
    h = np.array([[0.02, 5.0, 0.3, 1.0], [0.001, 4.0, 0.05, 1.0]], np.float32)
    f = np.array([170e3, 171e3])
    got = period_features({"harmonics_nm": h, "drive_frequency_hz": f}, orders)
    u6, u17 = h[:, 2].astype(float), h[:, 0].astype(float)
    want = np.stack([u6, u17, u6 * 2 * math.pi * f * 6, u17 * 2 * math.pi * f * 17], axis=1)
    assert got.shape == (2, 4) and got.dtype == np.float64
    np.testing.assert_allclose(got, np.log10(want), rtol=1e-12)
    # a zero harmonic is a very small number, not -inf
    h[0, 2] = 0.0
    assert np.isfinite(period_features({"harmonics_nm": h, "drive_frequency_hz": f}, orders)).all()


@pytest.mark.parametrize("orders", [[1, 2, 17], [1, 6], [1]])
def test_period_features_need_harmonics_6_and_17(orders) -> None:
    arrays = {
        "harmonics_nm": np.ones((3, len(orders)), np.float32),
        "drive_frequency_hz": np.full(3, 170e3),
    }
    with pytest.raises(ValueError, match="without harmonics 6 and 17"):
        period_features(arrays, orders)


# --- the protocol ----------------------------------------------------------------


def reply(drive_hz: float = RANGE[0], at: int = 0, **kw) -> m.DriveReply:
    return m.DriveReply(
        ok=True,
        run_id="r1",
        drive_hz=drive_hz,
        applies_at_sample=at,
        grid_hz=664.0,
        range_hz=RANGE,
        **kw,
    )


def periods(
    run_id: str,
    seq: int,
    first: float,
    n: int,
    hz: float,
    h1: float = 5.0,
    h6: float = 0.05,
    amp: float = 11.0,
) -> bytes:
    """A periods payload: ``n`` periods at ``hz`` from sample ``first``."""
    orders = [1, 2, 6, 17]
    msg = m.PeriodScalars.make(
        instrument="sim0",
        run_id=run_id,
        seq=seq,
        t_ns=0,
        source_seq=seq,
        n_periods=n,
        sample_rate_hz=FS,
        harmonic_orders=orders,
        cut="drive_phase",
    )
    h = np.zeros((n, len(orders)), np.float32)
    h[:, 0], h[:, 1], h[:, 2], h[:, 3] = h1, 0.5, h6, 0.01
    f32 = np.zeros(n, np.float32)
    return m.encode(
        msg,
        {
            "period_index": np.arange(n),
            "start_sample": first + np.arange(n) * FS / hz,
            "drive_frequency_hz": np.full(n, hz),
            "amplitude_nm": np.full(n, amp, np.float32),
            "min_deflection_nm": f32,
            "mean_deflection_nm": f32,
            "harmonics_nm": h,
        },
    )


def run_start(run_id: str) -> bytes:
    return m.encode(
        m.RunStart.make(
            instrument="sim0",
            run_id=run_id,
            seq=0,
            t_ns=0,
            software_version="test",
            sample_rate_hz=FS,
            chunk_samples=262144,
            config={},
        )
    )


def climbing() -> HoldNode:
    """A node that has read the drive and asked for the floor (not answered yet)."""
    node = HoldNode(HoldConfig())
    assert math.isnan(node.take_request())
    node.answered(reply())
    assert node.take_request() == RANGE[0]
    return node


def test_the_first_request_is_a_read_and_one_is_asked_at_a_time() -> None:
    node = HoldNode(HoldConfig())
    assert node.doing == "reading"
    assert math.isnan(node.take_request())
    assert node.take_request() is None  # waiting for the answer
    node.answered(reply())
    assert node.doing == "climb" and node.range_hz == tuple(RANGE) and node.grid_hz == 664.0
    assert node.counters["climbs_from_floor"] == 1 and node.counters["drive_set"] == 0
    assert node.take_request() == RANGE[0]  # the climb starts at the floor
    node.answered(reply(RANGE[0], at=1000))
    assert node.counters["drive_set"] == 1
    assert node.drive_hz == RANGE[0] and node.applies_at == 1000
    assert node.take_request() is None  # nothing more until it has measured


def test_an_unanswered_or_refused_request_is_counted_and_asked_again() -> None:
    node = HoldNode(HoldConfig())
    assert math.isnan(node.take_request())
    node.answered(None)
    assert node.counters["drive_unanswered"] == 1 and node.doing == "reading"
    assert math.isnan(node.take_request())  # the read again
    node.answered(reply())
    assert node.take_request() == RANGE[0]
    node.answered(
        m.DriveReply(ok=False, run_id="r1", requested_hz=RANGE[0], error="no", range_hz=RANGE)
    )
    assert node.counters["drive_refused"] == 1 and node.counters["drive_set"] == 0
    assert node.take_request() == RANGE[0]


def test_a_floor_outside_the_range_is_clamped_to_it() -> None:
    node = HoldNode(HoldConfig(floor_hz=100e3))
    node.take_request()
    node.answered(reply())
    assert node.take_request() == RANGE[0]


def state_of(node: HoldNode) -> tuple:
    return (
        node.doing,
        node.drive_hz,
        node.applies_at,
        node.asked,
        node.want,
        node.last,
        node.run_id,
        node.counters["measurements"],
        list(node.known),
    )


@pytest.mark.parametrize(
    "payload",
    [
        b"not a frame",
        b"",
        m.encode(
            m.RunStart.make(
                instrument="sim0",
                run_id="r1",
                seq=0,
                t_ns=0,
                software_version="t",
                sample_rate_hz=FS,
                chunk_samples=1024,
                config={},
            )
        ),
    ],
)
def test_a_malformed_periods_payload_is_rejected_and_changes_nothing(payload) -> None:
    node = climbing()
    node.answered(reply(RANGE[0]))
    before = state_of(node)
    rejected: list[str] = []
    node.on_reject = lambda reason, detail: rejected.append(reason)
    assert node.process(keys.PERIODS, payload, 0) == []
    assert node.counters["rejected"] == 1 and len(rejected) == 1
    assert node.counters[f"rejected_{rejected[0]}"] == 1
    assert state_of(node) == before


def test_a_good_payload_frame_with_a_corrupt_byte_is_rejected() -> None:
    node = climbing()
    node.answered(reply(RANGE[0]))
    before = state_of(node)
    good = bytearray(periods("r1", 0, 0.0, 200, RANGE[0]))
    good[len(good) // 2] ^= 0xFF
    node.process(keys.PERIODS, bytes(good), 0)
    assert node.counters["rejected"] == 1 and state_of(node) == before


def test_periods_of_a_forged_run_are_rejected_as_other_run() -> None:
    node = climbing()
    node.answered(reply(RANGE[0]))
    node.process(keys.PERIODS, periods("r1", 0, 0.0, 10, RANGE[0]), 0)
    assert node.run_id == "r1"
    before = state_of(node)
    assert node.process(keys.PERIODS, periods("forged", 5, 0.0, 200, RANGE[0]), 0) == []
    assert node.counters["rejected_other_run"] == 1 and node.counters["rejected"] == 1
    assert node.counters["runs"] == 0 and state_of(node) == before


def test_a_measurement_skips_the_settling_periods_then_steps_up() -> None:
    node = climbing()
    node.answered(reply(RANGE[0], at=10_000))
    cfg = node.config
    # periods of the previous frequency (or before the change applies) are not used
    node.process(keys.PERIODS, periods("r1", 0, 0.0, 500, RANGE[0] - 664), 0)
    node.process(keys.PERIODS, periods("r1", 1, 0.0, 5, RANGE[0]), 0)
    assert node.counters["measurements"] == 0
    # settle_periods skipped, then measure_periods averaged: one measurement
    n = cfg.settle_periods + cfg.measure_periods - 1
    node.process(keys.PERIODS, periods("r1", 2, 10_000.0, n, RANGE[0]), 0)
    assert node.counters["measurements"] == 0  # one period short
    node.process(keys.PERIODS, periods("r1", 3, 10_000.0 + n * FS / RANGE[0], 1, RANGE[0]), 0)
    assert node.counters["measurements"] == 1
    assert node.last.drive_hz == RANGE[0] and node.last.periods == cfg.measure_periods
    assert node.last.ratio == pytest.approx(0.05 / 5.0, rel=1e-6)
    assert node.last.amplitude_nm == pytest.approx(11.0)
    assert 0.0 <= node.last.probability <= 1.0
    assert node.doing == "climb" and node.take_request() == pytest.approx(RANGE[0] + 664)


def test_a_new_run_reads_the_drive_again() -> None:
    node = climbing()
    node.answered(reply(RANGE[0]))
    node.process(keys.PERIODS, periods("r1", 0, 0.0, 10, RANGE[0]), 0)
    node.process(keys.RUN_START, run_start("r2"), 0)
    node.process(keys.PERIODS, periods("r2", 0, 0.0, 10, RANGE[0]), 0)
    assert node.run_id == "r2" and node.counters["runs"] == 1 and node.doing == "reading"
    assert math.isnan(node.take_request())


def test_a_new_run_while_a_request_is_in_flight_reads_the_drive_again() -> None:
    node = climbing()  # the floor asked, not answered yet
    node.process(keys.PERIODS, periods("r1", 0, 0.0, 10, RANGE[0]), 0)
    node.process(keys.RUN_START, run_start("r2"), 0)
    node.process(keys.PERIODS, periods("r2", 0, 0.0, 10, RANGE[0]), 0)
    assert node.doing == "reading"
    node.answered(reply(RANGE[0]))  # the old request's answer comes in: a climb begins
    assert node.doing == "climb" and node.take_request() == RANGE[0]


# --- the closed loop -------------------------------------------------------------


def active_pixels(run: bh.ScanRun, frame: int = 1) -> int:
    return int(np.sum(bh.pixel_truth(run, 2, frame).active_fraction >= 0.5))


def test_the_loop_holds_mode_2_on_a_homogeneous_stiff_sample(table) -> None:
    spec = sc.SampleSpec(
        materials=[STIFF], pattern="image", image=["0" * 8], pixels=(8, 1), frames=2, pixel_s=8e-3
    )
    adc = AdcConfig(snr_db=40, seed=1)  # 1 % noise
    run = bh.closed_loop(table, adc, spec, HoldNode(HoldConfig(mode=2)), seed=1)
    assert active_pixels(run) >= 7
    assert run.counters["holds"] >= 1 and run.counters.get("lost", 0) == 0
    px = bh.pixel_truth(run, 2, 1)
    assert (px.material == 0).all() and len(px.first) == 8


@pytest.fixture(scope="module")
def halves(table) -> tuple[sc.SampleSpec, AdcConfig, bh.ScanRun]:
    spec = sc.SampleSpec(pattern="halves", pixels=(8, 2), frames=2, pixel_s=0.02)
    adc = AdcConfig(snr_db=40, seed=2)
    return spec, adc, bh.closed_loop(table, adc, spec, HoldNode(HoldConfig(mode=2)), seed=2)


def test_the_loop_reacquires_after_every_boundary_of_the_two_material_sample(halves) -> None:
    spec, _, run = halves
    px = bh.pixel_truth(run, 2, 1)
    np.testing.assert_array_equal(px.material, [0] * 4 + [1] * 8 + [0] * 4)  # serpentine
    times, missed = bh.reacquire_ms(run, 2, px)
    assert missed == 0 and len(times) == 2  # the two boundaries of the scored frame
    assert all(0 <= t < 1e3 * spec.pixel_s * 4 for t in times)
    assert run.counters["lost"] >= 1 and run.counters["holds"] >= 2
    assert active_pixels(run) >= 12


def test_a_fixed_drive_keeps_fewer_pixels_active_than_the_loop(table, halves) -> None:
    spec, adc, run = halves
    g = bh.first_material_frequency(table, 2)
    fixed = bh.closed_loop(table, adc, spec, None, fixed_hz=float(table.omega[g] * table.f0_hz))
    assert fixed.counters["drive_jumps"] == 0  # it stepped up one grid step a chunk
    assert active_pixels(fixed) < active_pixels(run)
    # the fixed drive is in the stiff band: the soft half is never active
    px = bh.pixel_truth(fixed, 2, 1)
    assert (px.active_fraction[px.material == 1] < 0.5).all()
