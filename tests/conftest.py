"""Shared fixtures: sweeps computed once per session (the simulator is deterministic)."""

from __future__ import annotations

import numpy as np
import pytest

from afm_core.sim.params import preset
from afm_core.sim.sweep import SweepResult, run_sweep, sweep_omegas

TAPPING_GRID = sweep_omegas(0.97, 1.07, 0.001)


@pytest.fixture(autouse=True)
def _own_state_dir(tmp_path_factory, monkeypatch) -> None:
    """Each test's services keep their run positions (services/_resume.py) apart from
    every other test's and from a user's live instrument."""
    monkeypatch.setenv("AFM_STATE_DIR", str(tmp_path_factory.mktemp("state")))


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


@pytest.fixture(scope="session")
def small_table():
    """Steady orbits of a short dataset1 sweep around the tapping branch."""
    from afm_core.messages import SweepPlan
    from afm_core.sim.fpga import build_table

    plan = SweepPlan(start_hz=165e3, stop_hz=167e3, step_hz=500, dwell_s=1e-3, repeats=1)
    return plan, build_table(preset("dataset1"), plan, 1500)


def raw_payloads(table, plan, n_chunks=None, **adc):
    """Encoded raw chunks of the emulator playing ``table`` (all of its plan by default)."""
    from afm_core import keys
    from afm_core.messages import encode
    from afm_core.sim.fpga import AdcConfig, FpgaEmulator

    emu = FpgaEmulator(table, AdcConfig(**{"chunk_samples": 65536, **adc}), plan, "sim0", "run1")
    out = []
    while not emu.done and (n_chunks is None or len(out) < n_chunks):
        for name, msg, arrays in emu.step(0):
            if name == keys.RAW:
                out.append((msg, arrays, encode(msg, arrays)))
    return out
