"""The population sampler: seeded, its held-out family outside the calibration ranges,
every member's grid crossing its own 17:1 peak."""

from __future__ import annotations

import numpy as np

from afm_core.model import population as pop


def test_the_same_seed_gives_the_same_members_and_another_seed_others() -> None:
    a, b = pop.sample(pop.CALIBRATION, 4, 0), pop.sample(pop.CALIBRATION, 4, 0)
    c = pop.sample(pop.CALIBRATION, 4, 1)
    assert [m.params for m in a] == [m.params for m in b]
    assert all(np.array_equal(x.omegas, y.omegas) for x, y in zip(a, b, strict=True))
    assert {m.params.K for m in a}.isdisjoint({m.params.K for m in c})


def test_members_lie_in_their_ranges_and_the_held_out_family_outside_calibration() -> None:
    cal, held = pop.sample(pop.CALIBRATION, 20, 3), pop.sample(pop.HELDOUT, 20, 3)
    for members, r in ((cal, pop.CALIBRATION), (held, pop.HELDOUT)):
        for m in members:
            assert r.K2[0] <= m.params.K[1] <= r.K2[1]
            assert r.K3[0] <= m.params.K[2] <= r.K3[1]
            assert r.y[0] <= m.params.y <= r.y[1]
            assert r.noise_percent[0] <= m.noise_percent <= r.noise_percent[1]
    assert max(m.params.K[1] for m in held) < min(m.params.K[1] for m in cal)
    assert min(m.params.K[2] for m in held) > max(m.params.K[2] for m in cal)


def test_a_members_grid_is_ascending_and_fine_across_its_17_to_1_peak() -> None:
    for m in pop.sample(pop.HELDOUT, 3, 0):
        w = m.omegas
        assert np.all(np.diff(w) > 0)
        peak = np.sqrt(m.params.K[2]) / 17
        near = w[np.abs(w - peak) < 0.003]
        assert near.size >= 25 and np.diff(near).max() < 3e-4
        assert 0.97 <= w[0] < 0.973 and w[-1] > 1.065
