"""Linear limit (sample far away): resonances where the linear theory puts them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_core.sim.params import preset
from afm_core.sim.sweep import run_sweep


@pytest.mark.parametrize("mode", [1, 2])
def test_free_air_resonance_peak_and_height(mode: int) -> None:
    params = preset("dataset1").model_copy(update={"tip_sample": False})
    k = params.K[mode - 1]
    omegas = math.sqrt(k) * np.linspace(0.995, 1.005, 101)
    r = run_sweep(params, omegas, "forward", 64)
    q = r.q[:, mode - 1, :]
    amp = (q.max(axis=1) - q.min(axis=1)) / 2
    i = int(np.argmax(amp))
    assert abs(r.omega[i] / math.sqrt(k) - 1) < 0.005
    expected = params.Q[mode - 1] * abs(params.B[mode - 1]) * params.y
    assert amp[i] == pytest.approx(expected, rel=0.01)
    assert np.all(r.period == 1)


def test_free_air_is_linear_in_drive() -> None:
    base = preset("dataset1").model_copy(update={"tip_sample": False})
    omegas = np.array([0.99, 1.0, 1.01])
    small = run_sweep(base.model_copy(update={"y": 0.001}), omegas, "forward", 32)
    large = run_sweep(base.model_copy(update={"y": 0.004}), omegas, "forward", 32)
    # Newton stops at a residual of 1e-10, so the states agree to about 1e-8.
    np.testing.assert_allclose(large.q, 4 * small.q, rtol=1e-6, atol=1e-7)
