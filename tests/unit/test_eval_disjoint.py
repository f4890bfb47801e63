"""The disjointness check catches what the first evaluation did (a grid that shares
calibration steps, orbits identical to calibration ones) and passes disjoint sweeps."""

from __future__ import annotations

import numpy as np

from afm_core.model.evaluate import disjoint
from afm_core.sim.params import preset
from afm_core.sim.sweep import run_sweep


def _sweep(omegas, **update):
    p = preset("dataset1").model_copy(update={"steps_per_period": 300, **update})
    return run_sweep(p, np.asarray(omegas), "forward", 32)


def test_a_shifted_grid_that_shares_steps_is_not_disjoint() -> None:
    cal = {"cal": _sweep([0.98, 0.99, 1.0, 1.01])}
    shifted = {"a": _sweep([0.985, 0.99, 1.005, 1.01])}  # two calibration steps
    out = disjoint.check(cal, shifted)
    assert not out["disjoint"]
    assert out["per_condition"]["a"]["shared_steps"] == 2
    assert out["per_condition"]["a"]["orbits_within_tolerance"] >= 2


def test_an_orbit_identical_to_a_calibration_one_is_caught_without_a_shared_step() -> None:
    cal = {"cal": _sweep([0.98, 0.99, 1.0])}
    # the same orbit under another name: parameters spelt differently, same physics
    same = {"b": _sweep([0.99], preset="renamed")}
    out = disjoint.check(cal, same)
    assert out["per_condition"]["b"]["shared_steps"] == 0
    assert out["per_condition"]["b"]["orbits_within_tolerance"] == 1
    assert not out["disjoint"]


def test_another_drive_amplitude_on_another_grid_is_disjoint() -> None:
    cal = {"cal": _sweep([0.98, 0.99, 1.0])}
    other = {"c": _sweep([0.983, 0.995], y=0.004)}
    out = disjoint.check(cal, other)
    assert out["disjoint"], out
    assert out["per_condition"]["c"]["min_relative_distance"] > 1e-2
