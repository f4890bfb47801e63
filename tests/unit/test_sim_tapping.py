"""Tapping (dataset1, y = 0.0063): hardening, saturation, hysteresis, 6:1 and 17:1."""

from __future__ import annotations

import math

import numpy as np

from afm_core.sim.params import preset
from afm_core.sim.sweep import run_sweep, sweep_omegas
from afm_core.sim.truth import sweep_summary
from tests.conftest import backward, forward


def test_response_hardens(d1_sweep, d1_free_air) -> None:
    f = forward(d1_sweep)
    peak_tapping = d1_sweep.omega[f][np.argmax(d1_sweep.amplitude[f])]
    peak_free = d1_free_air.omega[np.argmax(d1_free_air.amplitude)]
    assert abs(peak_free - 1.0) < 0.002
    assert peak_tapping > peak_free + 0.03  # the peak moves up in frequency


def test_amplitude_saturates_near_the_gap(d1_sweep, d1_free_air) -> None:
    f = forward(d1_sweep)
    tapping = d1_sweep.min_gap[f] <= d1_sweep.alpha0
    amp = d1_sweep.amplitude[f][tapping]
    # Free air would swing to Q1 B1 y ~ 3 gaps; the sample holds it near one gap.
    assert d1_free_air.amplitude.max() > 2.5
    assert amp.min() > 0.95 and amp.max() < 1.35
    # Saturated: across a frequency range of 0.05 the amplitude grows by less than 30 %.
    w = d1_sweep.omega[f][tapping]
    assert w.max() - w.min() > 0.05
    assert amp.max() / amp.min() < 1.3


def test_forward_and_backward_differ_over_a_range(d1_sweep) -> None:
    f, b = forward(d1_sweep), backward(d1_sweep)
    np.testing.assert_array_equal(d1_sweep.omega[f], d1_sweep.omega[b])
    differ = np.abs(d1_sweep.amplitude[f] - d1_sweep.amplitude[b]) > 0.5
    w = d1_sweep.omega[f][differ]
    assert w.size > 20
    assert w.max() - w.min() > 0.04
    summary = sweep_summary(d1_sweep)
    spans = summary["hysteresis"]
    assert any(lo < 1.01 and hi > 1.05 for lo, hi in spans), spans
    # each span is a run of steps that all differ (the summary's 5 % of the largest
    # amplitude): none joins two disjoint regions
    af, ab = d1_sweep.amplitude[f], d1_sweep.amplitude[b]
    differs = np.abs(af - ab) > 0.05 * max(af.max(), ab.max())
    wf = d1_sweep.omega[f]
    for lo, hi in spans:
        assert differs[(wf >= lo) & (wf <= hi)].all(), (lo, hi)


def test_mode2_activates_on_the_saturated_branch(d1_sweep, d1_free_air) -> None:
    f = forward(d1_sweep)
    tapping = d1_sweep.min_gap[f] <= d1_sweep.alpha0
    ratio = d1_sweep.ratio(2)[f]
    free = d1_free_air.ratio(2)
    best = np.max(np.where(tapping, ratio / free, 0))
    assert best >= 5.0
    # The 6:1 resonance grows along the branch: highest near its end.
    i = int(np.argmax(np.where(tapping, ratio, 0)))
    assert d1_sweep.omega[f][i] > 1.04


def test_mode3_activates_near_17_to_1(d1_sweep, d1_free_air) -> None:
    f = forward(d1_sweep)
    ratio = d1_sweep.ratio(3)[f]
    free = d1_free_air.ratio(3)
    i = int(np.argmax(ratio))
    assert ratio[i] / free[i] >= 5.0
    # The peak lies where the 17th harmonic meets mode 3: Omega ~ sqrt(K3) / 17.
    assert abs(d1_sweep.omega[f][i] - math.sqrt(294) / 17) < 0.005
    # ... and it is a peak: well above its value 0.01 away on either side.
    w = d1_sweep.omega[f]
    for side in (-0.01, 0.01):
        j = int(np.argmin(np.abs(w - (w[i] + side))))
        assert ratio[i] > 3 * ratio[j]


def test_every_step_settles_to_a_stable_period_one_orbit(d1_sweep) -> None:
    assert np.all(d1_sweep.period == 1)
    assert np.all(d1_sweep.floquet_max < 1)


def test_dataset2_branch_ends_before_dataset1() -> None:
    """K2 = 37.739 puts the 6:1 resonance lower, so it ends the branch sooner."""
    grid = sweep_omegas(0.99, 1.07, 0.001)
    ends = {}
    for name in ("dataset1", "dataset2"):
        r = run_sweep(preset(name), grid, "forward", 64)
        tapping = r.omega[r.min_gap <= r.alpha0]
        ends[name] = tapping.max()
    assert ends["dataset2"] < ends["dataset1"] - 0.015
