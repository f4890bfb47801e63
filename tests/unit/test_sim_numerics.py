"""The integrator is honest: converged in the step, events located, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from afm_core.sim import dynamics
from afm_core.sim.params import preset
from afm_core.sim.steady import find_steady
from afm_core.sim.sweep import SweepResult, run_sweep, sweep_omegas

BRANCH = sweep_omegas(0.995, 1.05, 0.005)


def _rel_rms(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((a - b) ** 2, axis=-1)) / np.sqrt(np.mean(b**2, axis=-1))


def test_halving_the_step_changes_the_orbit_by_less_than_0p1_percent() -> None:
    base = preset("dataset1")
    runs = [
        run_sweep(base.model_copy(update={"steps_per_period": s}), BRANCH, "forward", 300)
        for s in (1500, 3000)
    ]
    assert np.all(runs[0].min_gap < base.alpha_0)  # all on the tapping branch
    assert _rel_rms(runs[0].u, runs[1].u).max() < 1e-3
    # mode 3 is the smallest contribution: even it moves by less than 0.1 %
    assert _rel_rms(runs[0].q[:, 2], runs[1].q[:, 2]).max() < 1e-3


def test_contact_transitions_are_located_twice_a_period() -> None:
    params = preset("dataset1")
    p = dynamics.pack(params)
    st = find_steady(np.zeros(6), 1.0, p, 1500, max_periods=20000)  # from rest: taps
    assert st.period == 1
    ext = np.empty(2)
    _, events = dynamics.integrate(st.x, 1.0, p, 10, 1500, 1, np.empty((1500, 6)), ext)
    assert events == 20  # one impact and one release each period
    assert ext[0] < params.alpha_0 < ext[1]


def test_newton_agrees_with_plain_time_marching() -> None:
    params = preset("dataset1")
    grid = np.array([1.0, 1.009, 1.03])
    newton = run_sweep(params, grid, "forward", 100)
    march = run_sweep(params, grid, "forward", 100, method="march", march_tol=1e-10)
    assert np.all(march.period == 1)
    np.testing.assert_allclose(newton.u, march.u, atol=1e-7)
    assert np.max(newton.periods_integrated) < np.min(march.periods_integrated)


def test_steady_state_is_a_fixed_point_of_the_period_map() -> None:
    p = dynamics.pack(preset("dataset1"))
    st = find_steady(np.zeros(6), 1.02, p, 1500, max_periods=20000)
    y, _ = dynamics.integrate(st.x, 1.02, p, 1, 1500, 1, np.empty((0, 6)), np.empty(2))
    assert np.max(np.abs(y - st.x)) < 1e-9


def test_same_parameters_give_identical_arrays(tmp_path) -> None:
    grid = sweep_omegas(1.0, 1.06, 0.01)
    a = run_sweep(preset("dataset1"), grid, "both", 100)
    b = run_sweep(preset("dataset1"), grid, "both", 100)
    for name in ("q", "qdot", "u", "udot", "rms_q", "min_gap", "period"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    path = a.save(tmp_path / "s.npz")
    c = SweepResult.load(path)
    assert np.array_equal(a.q, c.q) and c.params == a.params


def test_bad_sweeps_are_refused() -> None:
    with pytest.raises(ValueError, match="ascending"):
        run_sweep(preset("dataset1"), [1.0, 0.99], "forward", 100)
    with pytest.raises(ValueError, match="points_per_period"):
        run_sweep(preset("dataset1"), [1.0], "forward", 4)
    with pytest.raises(ValueError, match="stop"):
        sweep_omegas(1.0, 0.9, 0.01)


@pytest.mark.slow
def test_whole_sweep_follows_the_same_branches_as_time_marching(d1_sweep) -> None:
    """Newton's shortcuts never land on a branch that the motion itself would not reach."""
    grid = sweep_omegas(0.97, 1.07, 0.002)
    params = preset("dataset1")
    newton = run_sweep(params, grid, "both", 100)
    march = run_sweep(params, grid, "both", 100, method="march", march_tol=1e-7)
    assert np.all(march.period == 1)
    # marching to 1e-7 a period leaves ~1e-5 (1e-7 / (1 - 0.99)) of its own error
    assert np.max(np.abs(newton.u - march.u)) < 1e-4


def test_transient_periods_lead_from_the_last_orbit_to_the_new_one() -> None:
    grid = sweep_omegas(0.995, 1.07, 0.005)  # forward along and off the tapping branch
    r = run_sweep(preset("dataset1"), grid, "forward", 100, transient_periods=200)
    assert r.transient_q.shape == (r.n_steps, 200, 3, 100)
    u_t = r.transient_q.sum(axis=2)  # (S, K, N)
    dist = np.sqrt(np.mean((u_t - r.u[:, None, :]) ** 2, axis=-1))  # to the steady orbit
    # the first transient period starts where the previous steady orbit ended
    np.testing.assert_allclose(r.transient_q[1:, 0, :, 0], r.q[:-1, :, 0], atol=1e-9)
    # a step along the branch excites a transient that then settles (not monotonically:
    # the drive's phase has to slip to the new orbit's first)
    assert np.all(dist[1:, -1] < 0.5 * dist[1:].max(axis=1))
    # after the jump off the branch the transient is a whole gap wide
    jump = int(np.argmax(np.abs(np.diff(r.amplitude)))) + 1
    assert r.omega[jump] > 1.05 and dist[jump, 0] > 0.5
