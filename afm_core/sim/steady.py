"""Steady-state orbits: time marching until the motion commits, then Newton.

At each drive frequency the attractor reached from a given state (the previous step's
steady state, in a sweep) is what a slow experimental sweep would see. Time marching
finds it faithfully but converges at the rate of the slowest Floquet multiplier, about
0.99 a period at Q1 = 300: several hundred periods a step. So:

0. Newton on P(x) - x = 0 (P: the map over one drive period) from the secant
   prediction of the branch through the last two steps, the Jacobian by finite
   differences computed in parallel, accepted when it lands on a stable orbit (every
   Floquet multiplier inside the unit circle) within ``MAX_DIRECT_JUMP`` of the
   prediction and away from grazing (``GRAZE_MARGIN``) with the same contact state
   as before: the usual small step along a smooth branch;
1. otherwise march until the orbit repeats (whole period-k cycles, k = 1..8) within
   ``COMMIT_TOL`` from one period to the next: with a multiplier mu the state is then
   within about COMMIT_TOL / (1 - mu) of the attractor it is falling into. After a
   small frequency step that takes two periods; after a jump, a few hundred;
2. polish with Newton on P^k(x) - x = 0, accepting only a correction up to
   ``MAX_NEWTON_JUMP`` to a stable orbit. Otherwise march on.

Newton alone, allowed a large correction, converged near a grazing bifurcation to a
stable orbit whose basin does not hold the start, a branch an experiment would not
follow (seen at Omega = 0.9946 on dataset1, a 0.1-gap correction); the small-jump rule
and steps 1-2 prevent that while keeping the cheap path for the small steps that are
most of a sweep. A sweep computed this way agrees with plain time marching at every
step to within the marching's own tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from afm_core.sim import dynamics

#: Newton residual ||P(x) - x||_inf accepted as converged (gap units).
NEWTON_TOL = 1e-10
#: Largest correction accepted from Newton started directly at the given state.
MAX_DIRECT_JUMP = 0.01
#: A direct step landing this close (gap units) to grazing contact is not trusted.
GRAZE_MARGIN = 0.05
#: Period-to-period change (gap units) below which the motion has committed to an
#: attractor and Newton may finish the job.
COMMIT_TOL = 1e-4
#: Largest Newton correction accepted, gap units: beyond it the orbit found is not the
#: one the motion is falling into, and time marching decides.
MAX_NEWTON_JUMP = 0.05
#: Period-to-period change accepted as steady by time marching alone.
MARCH_TOL = 1e-9
MARCH_BLOCK = 50
MAX_PERIOD_MULTIPLE = 8


@dataclass(frozen=True)
class Steady:
    """A steady state at one drive frequency: the state at drive phase 0 and its type."""

    x: np.ndarray  # float64[6]: q1..q3, q1'..q3' at drive phase 0
    period: int  # 1: period-1 orbit; k > 1: period-k; 0: not resolved within max_periods
    periods_integrated: int  # drive periods spent finding it (finite differences included)
    floquet_max: float  # largest |Floquet multiplier| (nan if not computed)
    residual: float  # ||P^k(x) - x||_inf at the accepted state
    method: str  # "newton" or "march"


class _Newton(NamedTuple):
    x: np.ndarray
    residual: float
    floquet_max: float
    used: int  # drive periods integrated
    ok: bool  # converged to a stable orbit within the allowed jump
    min_gap: float  # smallest gap over the last period integrated from x


def _newton(x, omega, p, steps, k, max_jump=MAX_NEWTON_JUMP, max_iter=8) -> _Newton:
    """Newton on P^k(x) = x, the Jacobian by finite differences in parallel."""
    start = x.copy()
    used = 0
    eye = np.eye(dynamics.STATE)
    for _ in range(max_iter):
        eps = 1e-7 * max(1.0, float(np.max(np.abs(x))))
        X = np.repeat(x[None, :], dynamics.STATE + 1, axis=0)
        X[1:] += eps * eye
        Y, gmin = dynamics.integrate_batch(X, omega, p, k, steps)
        used += k * (dynamics.STATE + 1)
        r = Y[0] - x
        res = float(np.max(np.abs(r)))
        M = (Y[1:] - Y[0]).T / eps  # dP^k/dx, columns = perturbed directions
        if res < NEWTON_TOL:
            mu = float(np.max(np.abs(np.linalg.eigvals(M))))
            return _Newton(x, res, mu, used, mu < 1.0, float(gmin[0]))
        try:
            dx = np.linalg.solve(M - eye, -r)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(dx)) or np.max(np.abs(x + dx - start)) > max_jump:
            break
        x = x + dx
    return _Newton(x, res, np.nan, used, False, float(gmin[0]))


def _march(x, omega, p, steps, n):
    """n periods of time marching; returns the Poincare section states, float64[n + 1, 6]."""
    out = np.empty((n + 1, dynamics.STATE))
    out[0] = x
    empty = np.empty((0, dynamics.STATE))
    ext = np.empty(2)
    for i in range(n):
        out[i + 1], _ = dynamics.integrate(out[i], omega, p, 1, steps, 1, empty, ext)
    return out


def _repeats(history: np.ndarray, k: int, tol: float) -> bool:
    """True when the last k section states repeat those k periods before, within tol.

    The whole cycle must repeat, and for k > 1 consecutive periods must differ by far
    more than tol: a transient whose Floquet multipliers rotate by about 2 pi / k
    nearly repeats after k periods while it is still converging to a period-1 orbit.
    """
    if history.shape[0] < 2 * k + 1:
        return False
    tail = history[-2 * k - 1 :]
    if float(np.max(np.abs(tail[k:] - tail[:-k]))) >= tol:
        return False
    return k == 1 or float(np.max(np.abs(tail[1:] - tail[:-1]))) > 100 * tol


def find_steady(
    x_guess: np.ndarray,
    omega: float,
    p: np.ndarray,
    steps: int,
    max_periods: int = 6000,
    method: str = "newton",
    march_tol: float = MARCH_TOL,
    predicted: np.ndarray | None = None,
    previous_min_gap: float | None = None,
) -> Steady:
    """The steady state reached from ``x_guess`` at drive frequency ``omega``.

    predicted: where the branch through the previous steps extrapolates to (a secant
    predictor); the direct Newton step starts there and must land within
    ``MAX_DIRECT_JUMP`` of it. The motion itself always starts from ``x_guess``.
    previous_min_gap: the smallest gap of the orbit ``x_guess`` lies on; a direct step
    that changes the contact state, or lands within ``GRAZE_MARGIN`` of grazing, is not
    trusted (basins are thin near grazing) and the motion decides.

    method "newton" (default): march until committed, then Newton; "march": time
    marching only, until the orbit repeats within ``march_tol`` (the slow reference).
    """
    if method not in ("newton", "march"):
        raise ValueError(f"unknown method {method!r}")
    x = np.asarray(x_guess, dtype=float)
    used = 0
    if method == "newton":
        start = x if predicted is None else np.asarray(predicted, dtype=float)
        nt = _newton(start, omega, p, steps, 1, max_jump=MAX_DIRECT_JUMP)
        used = nt.used
        a0 = dynamics.contact_gap(p)
        smooth = abs(nt.min_gap - a0) > GRAZE_MARGIN and (
            previous_min_gap is None or (previous_min_gap <= a0) == (nt.min_gap <= a0)
        )
        if nt.ok and smooth:
            return Steady(nt.x, 1, used, nt.floquet_max, nt.residual, "newton")
    tol = COMMIT_TOL if method == "newton" else march_tol
    history = _march(x, omega, p, steps, 2)
    used += 2
    keep = 2 * MAX_PERIOD_MULTIPLE + 1
    while True:
        for k in range(1, MAX_PERIOD_MULTIPLE + 1):
            if not _repeats(history, k, tol):
                continue
            last = history[-1]
            if method == "march":
                drift = float(np.max(np.abs(last - history[-1 - k])))
                return Steady(last, k, used, np.nan, drift, "march")
            nt = _newton(last, omega, p, steps, k)
            used += nt.used
            if nt.ok:
                return Steady(nt.x, k, used, nt.floquet_max, nt.residual, "newton")
            break  # the nearest repetition did not close on a stable orbit; march on
        if used >= max_periods:
            break
        block = _march(history[-1], omega, p, steps, MARCH_BLOCK)
        used += MARCH_BLOCK
        history = np.concatenate([history, block[1:]])[-keep:]
    drift = float(np.max(np.abs(history[-1] - history[-2])))
    return Steady(history[-1], 0, used, np.nan, drift, method)
