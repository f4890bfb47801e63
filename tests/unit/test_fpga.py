"""The simulated FPGA: phase-continuous orbits, calibrated 14-bit counts, truth per step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_core import keys
from afm_core.sim.fpga import MAX_CYCLE, AdcConfig, FpgaEmulator, cycle


def play(table, plan, n, **adc):
    emu = FpgaEmulator(table, AdcConfig(**{"chunk_samples": 65536, **adc}), plan, "sim0", "r")
    out = [emu.step(1000 + i) for i in range(n)]
    return emu, out


def test_signal_is_the_orbit_at_each_samples_drive_phase(small_table) -> None:
    plan, table = small_table
    emu, steps = play(table, plan, 6, snr_db=None)
    # the table the emulator reads is the simulated orbit, resampled
    np.testing.assert_allclose(
        table.table_nm[:, : -1 : 2048 // 512][:, :1], table.orbit_nm[:, :1], atol=1e-4
    )
    lsb = emu.adc.volts_per_lsb * emu.adc.nm_per_volt
    phase, step = 0.0, 0
    for parts in steps:
        name, chunk, arrays = parts[-1]
        assert name == keys.RAW
        # exact within a step; a new step starts at its buffer's sample nearest the phase
        # reached (within half of one of its L samples' phase steps)
        tol = 1e-9 if chunk.sweep_step == step else math.pi / emu.cycle_samples(chunk.sweep_step)
        step = chunk.sweep_step
        assert abs((chunk.drive_phase_rad - phase + np.pi) % (2 * np.pi) - np.pi) <= tol
        phase = chunk.drive_phase_rad
        orbit = table.table_nm[chunk.sweep_step, :-1]
        n_tab = orbit.size
        i = np.arange(chunk.n_samples)
        pos = (
            phase / (2 * np.pi) * n_tab
            + i * chunk.drive_frequency_hz / chunk.sample_rate_hz * n_tab
        ) % n_tab
        j = np.floor(pos).astype(int)
        expect = orbit[j] + (pos - j) * (orbit[(j + 1) % n_tab] - orbit[j])
        got = arrays["samples"] * lsb
        # quantisation only (half an LSB, and float32 rounding of the sum: 1 % of one)
        assert np.max(np.abs(got - expect)) <= 0.51 * lsb
        phase = math.fmod(
            phase + 2 * np.pi * chunk.drive_frequency_hz * chunk.n_samples / chunk.sample_rate_hz,
            2 * np.pi,
        )


def test_each_step_plays_whole_periods_in_whole_samples_near_its_frequency(small_table):
    """The periodic buffer: P periods in L samples, within 10 ppm of the plan, coprime."""
    plan, table = small_table
    emu = FpgaEmulator(table, AdcConfig(chunk_samples=65536), plan, "sim0", "r")
    for i, st in enumerate(table.steps()):
        planned = st.omega * table.result.f0_hz
        assert emu.frequency_hz(i) == pytest.approx(planned, rel=1e-5)
        P, L = cycle(250e6 / planned)
        assert math.gcd(P, L) == 1 and L <= MAX_CYCLE
        assert emu.frequency_hz(i) == P * 250e6 / L


def test_an_overrun_is_a_jump_the_next_chunk_declares(small_table) -> None:
    """skip(): samples taken and never handed over; seq steps by one, first_sample by the
    chunk plus the lost samples, which the chunk states; the phase runs on."""
    plan, table = small_table
    emu = FpgaEmulator(table, AdcConfig(chunk_samples=65536), plan, "sim0", "r")
    ref = FpgaEmulator(table, AdcConfig(chunk_samples=65536), plan, "sim0", "r")
    a = emu.step(0)[-1][1]
    emu.skip(3)
    b = emu.step(0)[-1][1]
    ref_chunks = [p[-1][1] for p in (ref.step(0) for _ in range(5))]
    assert (a.seq, b.seq) == (0, 1)
    assert b.overrun_samples == 3 * 65536 and a.overrun_samples == 0
    assert b.first_sample == a.first_sample + 4 * 65536 == ref_chunks[4].first_sample
    assert b.drive_phase_rad == pytest.approx(ref_chunks[4].drive_phase_rad, abs=1e-9)
    assert emu.overrun_samples == 3 * 65536


def test_chunks_carry_their_place_and_calibration(small_table) -> None:
    plan, table = small_table
    emu, steps = play(table, plan, 10)
    chunks = [p[-1][1] for p in steps]
    assert [c.seq for c in chunks] == list(range(10))
    assert [c.first_sample for c in chunks] == [65536 * k for k in range(10)]
    assert emu.chunks_per_step == math.ceil(1e-3 * 250e6 / 65536)
    for c in chunks:
        assert c.volts_per_lsb == 1 / 8192 and c.nm_per_volt == 20.0 and c.adc_bits == 14
        assert c.drive_amplitude_nm == pytest.approx(0.063)
    # a truth message opens every step, and only then
    truths = [p[0][1] for p in steps if p[0][0] == keys.TRUTH]
    assert len(truths) == math.ceil(10 / emu.chunks_per_step)
    assert truths[1].first_sample == emu.chunks_per_step * 65536
    assert truths[1].drive_frequency_hz == pytest.approx(
        chunks[emu.chunks_per_step].drive_frequency_hz, rel=1e-9
    )


def test_noise_level_and_determinism(small_table) -> None:
    """The noise has its level, is the same for the same seed, and differs between seeds
    (each run draws its own)."""
    plan, table = small_table
    _, clean = play(table, plan, 2, snr_db=None)
    emu, noisy = play(table, plan, 2, snr_db=40.0, seed=7)
    _, again = play(table, plan, 2, snr_db=40.0, seed=7)
    _, other = play(table, plan, 2, snr_db=40.0, seed=8)
    assert not np.array_equal(noisy[1][-1][2]["samples"], other[1][-1][2]["samples"])
    lsb = emu.adc.volts_per_lsb * emu.adc.nm_per_volt
    diff = (noisy[1][-1][2]["samples"].astype(float) - clean[1][-1][2]["samples"]) * lsb
    expected = 10.0 / math.sqrt(2) / 100  # one-gap sine RMS at 40 dB
    assert diff.std() == pytest.approx(expected, rel=0.05)
    assert np.array_equal(noisy[1][-1][2]["samples"], again[1][-1][2]["samples"])


def test_counts_are_clipped_to_the_adc_range(small_table) -> None:
    plan, table = small_table
    _, steps = play(table, plan, 1, nm_per_volt=1.0, snr_db=None)  # 10 nm swings past 1 V
    s = steps[0][-1][2]["samples"]
    assert s.max() == 8191 and s.min() == -8192


def test_repeats_end_the_plan(small_table) -> None:
    plan, table = small_table
    emu = FpgaEmulator(table, AdcConfig(chunk_samples=65536), plan, "sim0", "r")
    n = 0
    while emu.step(0):
        n += 1
    assert emu.done and n == emu.chunks_per_step * table.result.n_steps


def test_an_snr_the_emulator_cannot_play_is_refused_at_once() -> None:
    """inf is no noise; NaN, -inf or thousands of dB were taken and failed only at run
    start (a division by zero or an overflow after the orbits were computed)."""
    import math

    from pydantic import ValidationError

    from afm_core.sim.fpga import AdcConfig

    assert AdcConfig(snr_db=math.inf).snr_db is None
    assert AdcConfig(snr_db=46.0).snr_db == 46.0
    for bad in (math.nan, -math.inf, -7000.0, 7000.0):
        with pytest.raises(ValidationError, match="give -40 to 300 dB"):
            AdcConfig(snr_db=bad)
