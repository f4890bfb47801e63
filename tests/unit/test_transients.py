"""The emulator plays the motion after every frequency step: integrated from where the
previous step left the cantilever, continuous across the step, on the steady orbit once
settled (exactly, sample for sample), with truth saying how long it rang."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.sim import dynamics
from afm_core.sim import transients as tr
from afm_core.sim.fpga import (
    AdcConfig,
    FpgaEmulator,
    build_table,
    check_sweep,
    table_transients,
)
from afm_core.sim.params import preset
from afm_core.sim.sweep import integration_grid, run_sweep

#: twelve steps forward up the tapping branch and off it (the jump at Omega 1.054-1.060)
JUMP = m.SweepPlan(
    start_hz=165e3, stop_hz=176e3, step_hz=1000, dwell_s=4e-3, direction="forward", repeats=1
)
ADC = AdcConfig(chunk_samples=65536, snr_db=None)


@pytest.fixture(scope="module")
def jump():
    table = build_table(preset("dataset1"), JUMP, 300, adc=ADC)
    steady = replace(table)
    steady.transients = None
    return table, steady


def play(table, plan=JUMP, adc=ADC):
    emu = FpgaEmulator(table, adc, plan, "sim0", "r")
    samples, truth = [], []
    while not emu.done:
        for name, msg, arrays in emu.step(0):
            if name == keys.RAW:
                samples.append(arrays["samples"].astype(np.int32))
            else:
                truth.append(msg)
    return np.concatenate(samples), truth


def test_transients_are_the_simulators_own_transient_periods() -> None:
    # run_sweep integrates its transient periods from the previous step's steady state
    # at drive phase 0; the emulator's chain must be the same motion
    params = preset("dataset1")
    omegas = np.array([1.050, 1.052, 1.054])
    r = run_sweep(params, omegas, "forward", 300, transient_periods=40)
    spp = np.full(3, 1500.0)
    got = tr.compute_transients(r, np.full(3, 2000.0), spp, 1.0, 1e-2, repeats=1)
    assert got.first[0] is None
    assert got.first[1].settles  # so step 2 starts from step 1's steady orbit too
    for s in (1, 2):
        t = got.first[s]
        u = r.transient_q[s].sum(axis=1) * r.nm_per_unit  # (40, 300), nm
        dev = u - r.u[s] * r.nm_per_unit
        # samples at 1500 a period: every fifth lies on one of the 300 points
        ours = t.samples[: 40 * 1500 : 5].astype(float) * t.scale
        np.testing.assert_allclose(ours, dev.ravel()[: ours.size], atol=3 * t.scale + 1e-9)
        assert np.abs(dev).max() > 100 * t.scale  # a real transient, not rounding


def test_a_jump_rings_for_hundreds_of_periods_a_small_step_less(jump) -> None:
    table, _ = jump
    trs = table.transients
    amp = table.result.amplitude * table.result.nm_per_unit
    jumps = np.flatnonzero(np.abs(np.diff(amp)) > 5) + 1
    assert jumps.size == 1, "the plan crosses dataset1's jump once"
    j = int(jumps[0])
    ring = trs.first[j]
    assert ring.periods >= 500
    # the small steps up the branch (the first one, onto it, is not small)
    others = [trs.first[s].periods for s in range(2, table.result.n_steps) if s != j]
    assert max(others) < ring.periods


def test_playback_is_continuous_and_settles_onto_the_steady_orbit(jump) -> None:
    table, steady = jump
    ringing, truth = play(table)
    plain, truth_plain = play(steady)
    lsb = ADC.volts_per_lsb * ADC.nm_per_volt
    slope = np.abs(np.diff(plain)).max()  # the steepest the steady signal gets, counts
    for t, tp in zip(truth, truth_plain, strict=True):
        a, n = t.first_sample, t.n_samples
        assert tp.transient_samples == 0
        if a:
            # across the step: no jump beyond what the signal does in a sample (+ 2 LSB)
            assert abs(ringing[a] - ringing[a - 1]) <= slope + 2, t.step
        if t.step == 0:
            assert t.transient_samples == 0
            continue
        assert t.transient_samples > 0
        end = a + t.transient_samples
        if t.settles:
            # settled: the steady orbit itself, sample for sample (noise off)
            np.testing.assert_array_equal(ringing[end : a + n], plain[end : a + n])
            assert not np.array_equal(ringing[a:end], plain[a:end])
        else:
            assert t.transient_samples == n
    # without transients the jump is a step of nanometres between two samples
    j = next(t for t in truth_plain if t.amplitude_nm < 2).first_sample
    assert j > 0 and abs(plain[j] - plain[j - 1]) * lsb > 1.0
    assert abs(ringing[j] - ringing[j - 1]) <= slope + 2


def test_the_steps_after_an_unsettled_one_ring_from_where_it_ended() -> None:
    # a dwell shorter than the jump's ringing: the next step starts from the motion the
    # jump left, not from the steady orbit it never reached
    plan = JUMP.model_copy(update={"dwell_s": 5e-4})
    table = build_table(preset("dataset1"), plan, 300)
    trs = table_transients(table, ADC, plan)
    r = table.result
    unsettled = [s for s in range(1, r.n_steps - 1) if not trs.first[s].settles]
    assert unsettled, "a 0.5 ms dwell is shorter than the jump's ringing"
    s = unsettled[0]
    nm = r.nm_per_unit
    steps, _ = integration_grid(r.params, r.points_per_period)
    from_steady, _, _ = tr._ring(
        tr._phase0_state(r, s),
        float(r.omega[s + 1]),
        r.u[s + 1] * nm,
        1000,
        trs.tol_nm,
        dynamics.pack(r.params),
        steps,
        nm,
    )
    chained = trs.first[s + 1]
    spp = 250e6 / (r.omega[s + 1] * r.f0_hz)
    first_period = np.abs(chained.samples[: int(spp)] * chained.scale).max() * (
        ADC.volts_per_lsb * ADC.nm_per_volt
    )
    assert abs(first_period - np.abs(from_steady[0]).max()) > 0.1 * first_period


def test_later_repeats_ring_from_the_end_of_the_sweep() -> None:
    # forward only: every repeat after the first starts with the jump back from the top
    # frequency to the bottom one, which the first repeat never plays
    plan = JUMP.model_copy(update={"repeats": 2, "dwell_s": 1e-3})
    table = build_table(preset("dataset1"), plan, 300, adc=ADC)
    trs = table.transients
    assert trs.first[0] is None
    assert trs.later[0] is not None and trs.later[0].periods > 50
    _, truth = play(table, plan)
    firsts = [t for t in truth if t.step % table.result.n_steps == 0]
    assert [t.repeat for t in firsts] == [0, 1]
    assert firsts[0].transient_samples == 0
    assert firsts[1].transient_samples > 0


def test_a_sweep_whose_transients_do_not_fit_is_refused_before_anything_is_computed() -> None:
    params = preset("dataset1")
    plan = m.SweepPlan(start_hz=160e3, stop_hz=178e3, step_hz=100, dwell_s=0.05)
    budget = 512 << 20
    check_sweep(params, AdcConfig(), plan, budget)  # steady orbits alone fit
    with pytest.raises(ValueError, match="shorter dwell"):
        check_sweep(params, AdcConfig(), plan, budget, transients=True)


def test_ring_states_are_the_sweeps_transient_periods_for_as_long_as_asked() -> None:
    r = run_sweep(
        preset("dataset1"), np.array([1.050, 1.052]), "forward", 300, transient_periods=10
    )
    q, qdot = tr.ring_states(r, 1, 25)
    assert q.shape == (25, 3, 300)
    np.testing.assert_array_equal(q[:10], r.transient_q[1])
    np.testing.assert_array_equal(qdot[:10], r.transient_qdot[1])
    with pytest.raises(ValueError, match="step before it"):
        tr.ring_states(r, 0, 5)
