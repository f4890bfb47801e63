"""The simulated FPGA: phase-continuous orbits, calibrated 14-bit counts, truth per step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_core import keys
from afm_core.sim.fpga import AdcConfig, FpgaEmulator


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
    phase = 0.0
    for parts in steps:
        name, chunk, arrays = parts[-1]
        assert name == keys.RAW
        assert chunk.drive_phase_rad == pytest.approx(phase, abs=1e-9)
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
        assert np.max(np.abs(got - expect)) <= 0.5 * lsb + 1e-6  # quantisation only
        phase = math.fmod(
            phase + 2 * np.pi * chunk.drive_frequency_hz * chunk.n_samples / chunk.sample_rate_hz,
            2 * np.pi,
        )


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
    plan, table = small_table
    _, clean = play(table, plan, 2, snr_db=None)
    emu, noisy = play(table, plan, 2, snr_db=40.0)
    _, again = play(table, plan, 2, snr_db=40.0)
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
