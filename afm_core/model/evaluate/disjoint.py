"""The check that calibration and evaluation never share data: no step (geometry, drive
amplitude and frequency) in common, and no evaluated steady orbit within ``tolerance``
of a calibration orbit (max |u - u_cal| over the period, relative to the peak-to-peak of
u). The first version's "held-out frequencies" failed both: its grid was the
calibration grid shifted by 5e-4, 72 of its 184 steps were calibration steps and 14 of
its 15 mode-3 positives were orbits identical to calibration ones (max |du| 5e-11).

The tolerance, 1e-4 of the peak-to-peak, is some 30x below the 1 % noise a window
carries: closer than that an orbit is the calibration's own. Different cantilevers far
from every resonance (free air, Omega near 0.97) do give orbits within 1e-3 of each
other; those are counted too (``orbits_within_1e-3``), not hidden."""

from __future__ import annotations

import numpy as np

from afm_core.sim.sweep import SweepResult

TOLERANCE = 1e-4


def _steps(r: SweepResult) -> set[tuple[str, float]]:
    return {(r.params_json, round(float(w), 9)) for w in r.omega}


def orbit_distance(cal: np.ndarray, test: np.ndarray, block: int = 1024) -> np.ndarray:
    """Per orbit of test (T, N): max |test - cal| to its nearest calibration orbit (C, N)
    (nearest in RMS, found by dot products; the max taken on that one) over the test
    orbit's peak-to-peak."""
    cal = np.asarray(cal, np.float64)
    cn = (cal**2).sum(axis=1)
    out = np.empty(len(test))
    for a in range(0, len(test), block):
        t = np.asarray(test[a : a + block], np.float64)
        d2 = cn[None] + (t**2).sum(axis=1)[:, None] - 2 * t @ cal.T
        near = np.argmin(d2, axis=1)
        out[a : a + block] = np.abs(t - cal[near]).max(axis=1) / np.ptp(t, axis=1)
    return out


def check(
    calibration: dict[str, SweepResult],
    evaluation: dict[str, SweepResult],
    tolerance: float = TOLERANCE,
) -> dict:
    """Shared steps and near-identical orbits of every evaluation sweep against the whole
    calibration set; ``disjoint`` is true when there are none."""
    steps = set().union(*(_steps(r) for r in calibration.values()))
    cal_u = np.concatenate([r.u for r in calibration.values()])
    per = {}
    for name, r in evaluation.items():
        shared = len(_steps(r) & steps)
        d = orbit_distance(cal_u, r.u)
        per[name] = {
            "near_steps": [int(i) for i in np.flatnonzero(d <= tolerance)],
            "steps": r.n_steps,
            "shared_steps": shared,
            "orbits_within_tolerance": int(np.sum(d <= tolerance)),
            "orbits_within_1e-3": int(np.sum(d <= 1e-3)),
            "min_relative_distance": float(d.min()),
        }
    ok = all(v["shared_steps"] == 0 and v["orbits_within_tolerance"] == 0 for v in per.values())
    return {"disjoint": bool(ok), "tolerance": tolerance, "per_condition": per}


def drop_steps(r: SweepResult, steps: list[int]) -> SweepResult:
    """``r`` without the given steps (every per-step array cut the same way)."""
    if not steps:
        return r
    from dataclasses import fields, replace

    keep = np.ones(r.n_steps, bool)
    keep[steps] = False
    cut = {
        f.name: getattr(r, f.name)[keep]
        for f in fields(r)
        if isinstance(getattr(r, f.name), np.ndarray)
        and getattr(r, f.name).shape[:1] == (r.n_steps,)
    }
    return replace(r, **cut)
