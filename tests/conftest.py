"""Shared fixtures: sweeps computed once per session (the simulator is deterministic)."""

from __future__ import annotations

import numpy as np
import pytest

from afm_core.sim.params import preset
from afm_core.sim.sweep import SweepResult, run_sweep, sweep_omegas

TAPPING_GRID = sweep_omegas(0.97, 1.07, 0.001)


@pytest.fixture(scope="session")
def d1_sweep() -> SweepResult:
    """dataset1, y = 0.0063, forward then backward, 200 points a period."""
    return run_sweep(preset("dataset1"), TAPPING_GRID, "both", 200)


@pytest.fixture(scope="session")
def d1_free_air() -> SweepResult:
    """The same cantilever and drive with the sample removed (linear limit)."""
    params = preset("dataset1").model_copy(update={"tip_sample": False})
    return run_sweep(params, TAPPING_GRID, "forward", 200)


def forward(r: SweepResult) -> np.ndarray:
    return np.flatnonzero(r.direction == 1)


def backward(r: SweepResult) -> np.ndarray:
    """Backward steps, reordered to ascending frequency like the forward ones."""
    return np.flatnonzero(r.direction == -1)[::-1]
