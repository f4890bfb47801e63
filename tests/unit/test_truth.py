"""The truth rules: the old RMS-ratio cut ("ratio") and the modal amplification at the
internal resonances ("resonance"), on small forward sweeps of dataset1 (a few seconds)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.stats import spearmanr

from afm_core.sim.params import preset
from afm_core.sim.sweep import SweepResult, run_sweep, sweep_omegas
from afm_core.sim.truth import (
    RULES,
    ModeRule,
    ResonanceRule,
    orbit_force,
    rule,
    sweep_summary,
    tip_force,
)

#: onto the tapping branch from below, through the 17:1 (fine) and on towards 6:1
GRID = np.union1d(
    np.round(sweep_omegas(0.99, 1.03, 0.002), 6), np.round(sweep_omegas(1.004, 1.014, 0.0005), 6)
)
PEAK_17 = math.sqrt(294.0) / 17  # where the 17th harmonic meets mode 3 (free air)


def _sweep(**update) -> SweepResult:
    return run_sweep(preset("dataset1").model_copy(update=update), GRID, "forward", 300)


@pytest.fixture(scope="module")
def d1() -> SweepResult:
    return _sweep()


@pytest.fixture(scope="module")
def d1_low_drive() -> SweepResult:
    return _sweep(y=0.0041)


@pytest.fixture(scope="module")
def low_q() -> SweepResult:
    return _sweep(Q=(250.0, 500.0, 750.0))


def _at(r: SweepResult, omega: float) -> int:
    i = int(np.argmin(np.abs(r.omega - omega)))
    assert abs(r.omega[i] - omega) < 1e-9, (omega, r.omega[i])
    return i


def test_the_registry_names_both_rules() -> None:
    assert set(RULES) == {"ratio", "resonance"}
    assert rule("ratio") == ModeRule()
    assert rule("resonance") == ResonanceRule()
    assert rule("resonance", mode3_gain=8.0).mode3_gain == 8.0
    with pytest.raises(ValueError, match="unknown truth rule 'rms'"):
        rule("rms")
    with pytest.raises(ValidationError):
        ResonanceRule(mode2_gain=0.5)  # an amplification below 1 is no resonance
    with pytest.raises(ValidationError):
        ResonanceRule().mode3_gain = 3.0  # frozen, like ModeRule
    assert "gain 5 for mode 2, 5 for mode 3" in ResonanceRule().describe()


def test_the_orbit_force_is_the_simulators_force(d1) -> None:
    p = d1.params
    g = np.array([1.0, 0.5, 0.031, p.alpha_0, 0.0, -0.1])
    np.testing.assert_allclose(tip_force(p, g), [p.force(x) for x in g], rtol=1e-12)
    F = orbit_force(d1)
    assert F.shape == (d1.n_steps, d1.points_per_period)
    # on the tapping branch the tip is pushed back (F > 0) at some phase of every period
    tapping = d1.min_gap <= d1.alpha0
    assert tapping.sum() > 20
    assert (F[tapping].max(axis=1) > 0).all() and (F[~tapping] < 0).all()


def test_free_air_has_nothing_to_amplify() -> None:
    r = run_sweep(
        preset("dataset1").model_copy(update={"tip_sample": False}),
        sweep_omegas(0.99, 1.01, 0.005),
        "forward",
        300,
    )
    assert (ResonanceRule().score(r) == 0).all()
    assert not ResonanceRule().active_steps(r).any()


def test_mode3_is_active_at_the_17_to_1_peak_and_only_there(d1) -> None:
    A3 = ResonanceRule().score(d1)[:, 1]
    i = int(np.argmax(A3))
    assert abs(d1.omega[i] - PEAK_17) < 0.003
    assert A3[i] > 15  # amplified far above quasi-static (1) ...
    for w in (0.998, 1.02, 1.03):  # ... and the mode follows the force off the peak
        assert 0 < A3[_at(d1, w)] < 2.5, w
    active = ResonanceRule().active_steps(d1)[:, 1]
    w = d1.omega[active]
    assert active[i] and w.min() > 1.003 and w.max() < 1.014
    assert np.all(np.diff(np.flatnonzero(active)) == 1)  # one span


def test_mode2_is_active_towards_6_to_1(d1) -> None:
    A2 = ResonanceRule().score(d1)[:, 0]
    active = ResonanceRule().active_steps(d1)[:, 0]
    assert 3 < A2[_at(d1, 1.0)] < 5 and not active[_at(d1, 1.0)]
    assert A2[_at(d1, 1.03)] > 6 and active[_at(d1, 1.03)]
    # the dominant harmonic of q2 on the tapping branch is the 6th (6 Omega ~ sqrt(K2))
    _, dominant, resonant = ResonanceRule().analyse(d1)
    tapping = d1.min_gap <= d1.alpha0
    assert (dominant[tapping, 0] == 6).all() and (resonant[tapping, 0] == 6).all()


def test_the_score_does_not_scale_with_the_drive(d1, d1_low_drive) -> None:
    """At the same Omega on the tapping branch, y 0.0063 -> 0.0041 changes the old ratio
    by 4-14 % but the amplification by under 3 %, and always by less than half as
    much (the tip force is on both sides of the amplification)."""
    old, new = ModeRule(), ResonanceRule()
    for w in (1.006, 1.012, 1.02):
        a, b = _at(d1, w), _at(d1_low_drive, w)
        assert d1.min_gap[a] <= d1.alpha0 and d1_low_drive.min_gap[b] <= d1.alpha0
        r_old = old.score(d1)[a, 0] / old.score(d1_low_drive)[b, 0]
        r_new = new.score(d1)[a, 0] / new.score(d1_low_drive)[b, 0]
        assert r_old > 1.04, (w, r_old)
        assert abs(r_new - 1) < 0.03 and abs(r_new - 1) < (r_old - 1) / 2, (w, r_old, r_new)


def test_mode3_score_does_not_track_the_amplitude(d1) -> None:
    tapping = d1.min_gap <= d1.alpha0
    rho_old = spearmanr(ModeRule().score(d1)[tapping, 0], d1.amplitude[tapping])[0]
    rho_new = spearmanr(ResonanceRule().score(d1)[tapping, 1], d1.amplitude[tapping])[0]
    assert rho_old > 0.99  # the old mode-2 ratio is the amplitude, ranked
    assert abs(rho_new) < 0.6


def test_a_low_q_cantilevers_17_to_1_peak_counts(d1, low_q) -> None:
    A3 = ResonanceRule().score(low_q)[:, 1]
    i = int(np.argmax(A3))
    assert abs(low_q.omega[i] - PEAK_17) < 0.003 and A3[i] > 10
    active = ResonanceRule().active_steps(low_q)[:, 1]
    # the same span as the Q = 300/600/900 cantilever's, within one fine step each side
    w_low, w_d1 = low_q.omega[active], d1.omega[ResonanceRule().active_steps(d1)[:, 1]]
    assert abs(w_low.min() - w_d1.min()) <= 0.0005 + 1e-9
    assert abs(w_low.max() - w_d1.max()) <= 0.0005 + 1e-9


def test_the_resonant_harmonic_dominates_wherever_the_gain_is_crossed(d1, low_q) -> None:
    """The dominance check never overrules the gain on these sweeps: above the gain the
    mode's largest harmonic is already its resonant one."""
    rr = ResonanceRule()
    for r in (d1, low_q):
        score, dominant, resonant = rr.analyse(r)
        above = score >= rr.thresholds()
        assert above[:, 1].any()
        assert (dominant[above] == resonant[above]).all()
        np.testing.assert_array_equal(rr.active_steps(r), above)


def test_the_ratio_rule_is_unchanged(d1) -> None:
    old = ModeRule()
    np.testing.assert_array_equal(old.active_steps(d1), old.active(d1.rms_q))
    np.testing.assert_allclose(old.score(d1)[:, 1], d1.ratio(3))


def test_sweep_summary_takes_either_rule(d1) -> None:
    for r in (ModeRule(), ResonanceRule()):
        s = sweep_summary(d1, r)
        assert s["rule"] == r.describe()
        active = r.active_steps(d1)
        for mode in (2, 3):
            spans = s["forward"][f"mode{mode}_active"]
            flagged = sum(int(np.sum((d1.omega >= lo) & (d1.omega <= hi))) for lo, hi in spans)
            assert flagged == active[:, mode - 2].sum()
