"""Frequency sweeps at constant drive amplitude, forward and backward, with truth.

Each sweep step starts from the previous step's steady state, as a slow experimental
sweep does, so the two stable branches of the hardening response appear as the
hysteresis of the paper's Fig. 4(a). "both" sweeps forward and then backward from where
the forward sweep ended, the protocol of the paper's Appendix A.1.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import numpy as np

from afm_core.sim import dynamics
from afm_core.sim.params import SimParams
from afm_core.sim.steady import MARCH_TOL, Steady, find_steady

Direction = Literal["forward", "backward", "both"]
FORWARD, BACKWARD = 1, -1


def integration_grid(params: SimParams, points_per_period: int) -> tuple[int, int]:
    """(RK4 steps per period, record every m-th step) so the samples lie on the grid."""
    if points_per_period < 8:
        raise ValueError(f"points_per_period must be at least 8, got {points_per_period}")
    m = max(1, math.ceil(params.steps_per_period / points_per_period))
    return points_per_period * m, m


def linear_state(params: SimParams, omega: float) -> np.ndarray:
    """Free-air (linear) steady state at drive phase 0: the start of a sweep."""
    K = np.asarray(params.K)
    D = np.sqrt(K) / np.asarray(params.Q)
    F = np.asarray(params.B) * omega**2 * params.y
    # q = a sin + b cos:  (K - w^2) a - D w b = F,  D w a + (K - w^2) b = 0
    det = (K - omega**2) ** 2 + (D * omega) ** 2
    a = F * (K - omega**2) / det
    b = -F * D * omega / det
    return np.concatenate([b, a * omega])


@dataclass
class Orbit:
    """One steady orbit sampled at N points a drive period, starting at drive phase 0."""

    q: np.ndarray  # float64[3, N]: modal coordinates, gap units
    qdot: np.ndarray  # float64[3, N]: their velocities, gap units per unit tau
    min_gap: float
    max_gap: float
    rms_q: np.ndarray  # float64[3]: RMS of q_i about its mean, over all k periods


def sample_orbit(steady: Steady, omega: float, p: np.ndarray, steps: int, every: int) -> Orbit:
    """Integrate the steady state once more (k periods) and sample it."""
    k = max(steady.period, 1)
    n = steps // every
    rec = np.empty((k * n, dynamics.STATE))
    ext = np.empty(2)
    dynamics.integrate(steady.x, omega, p, k, steps, every, rec, ext)
    q = rec[:, :3].T
    rms = np.sqrt(np.mean((q - q.mean(axis=1, keepdims=True)) ** 2, axis=1))
    return Orbit(
        q=np.ascontiguousarray(q[:, :n]),
        qdot=np.ascontiguousarray(rec[:n, 3:].T),
        min_gap=float(ext[0]),
        max_gap=float(ext[1]),
        rms_q=rms,
    )


@dataclass
class SweepResult:
    """A sweep's orbits and truth, step by step (S steps, N points a period).

    Nondimensional arrays (gap units, tau = omega0 t); ``nm_per_unit`` and ``f0_hz``
    convert: u_nm = u * nm_per_unit, drive frequency in Hz = omega * f0_hz, sample j of
    step s lies at t = j / (N * drive_frequency_hz[s]) seconds after drive phase 0.
    u is the deflection q1 + q2 + q3 that the photodetector measures; the tip position
    is z = u + y sin(Omega tau) and the gap g = 1 + z.
    """

    omega: np.ndarray  # float64[S]: drive frequency Omega = f / f0
    direction: np.ndarray  # int8[S]: +1 forward, -1 backward
    drive_frequency_hz: np.ndarray  # float64[S]
    q: np.ndarray  # float64[S, 3, N]: q1..q3 over one period from drive phase 0
    qdot: np.ndarray  # float64[S, 3, N]: their tau-derivatives
    u: np.ndarray  # float64[S, N]: deflection q1 + q2 + q3
    udot: np.ndarray  # float64[S, N]: its tau-derivative
    rms_q: np.ndarray  # float64[S, 3]: RMS of each q_i about its mean
    amplitude: np.ndarray  # float64[S]: (max u - min u) / 2
    min_gap: np.ndarray  # float64[S]: smallest gap g over the orbit (< alpha0: contact)
    indentation: np.ndarray  # float64[S]: max(0, alpha0 - min_gap)
    period: np.ndarray  # int32[S]: 1 period-1, k period-k, 0 unresolved
    floquet_max: np.ndarray  # float64[S]: largest |Floquet multiplier| (nan: marched)
    periods_integrated: np.ndarray  # int32[S]: drive periods spent on the step
    transient_q: np.ndarray  # float64[S, K, 3, N]: the first K periods after the step
    transient_qdot: np.ndarray  # float64[S, K, 3, N]: their velocities (K = 0: none)
    y: float
    alpha0: float
    f0_hz: float
    nm_per_unit: float
    points_per_period: int
    steps_per_period: int
    params_json: str  # the effective SimParams, JSON

    @property
    def n_steps(self) -> int:
        return int(self.omega.shape[0])

    def ratio(self, mode: int) -> np.ndarray:
        """RMS(q_mode) / RMS(q1), mode in 1..3."""
        return self.rms_q[:, mode - 1] / self.rms_q[:, 0]

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        np.savez(path, **{f.name: getattr(self, f.name) for f in fields(self)})
        return path

    @classmethod
    def load(cls, path: str | Path) -> SweepResult:
        with np.load(path, allow_pickle=False) as data:
            values = {}
            for f in fields(cls):
                arr = data[f.name]
                values[f.name] = arr.item() if arr.ndim == 0 else arr
        values["params_json"] = str(values["params_json"])
        return cls(**values)

    @property
    def params(self) -> SimParams:
        return SimParams.model_validate_json(self.params_json)


def sweep_count(start: float, stop: float, step: float) -> int:
    """How many drive frequencies :func:`sweep_omegas` gives, without the array (a sweep
    of 1e12 steps is judged before anything is allocated)."""
    if step <= 0:
        raise ValueError(f"step must be positive, got {step}")
    if stop <= start:
        raise ValueError(f"stop ({stop}) must be above start ({start})")
    return math.floor((stop - start) / step + 1e-9) + 1


def sweep_omegas(start: float, stop: float, step: float) -> np.ndarray:
    """Drive frequencies from start to stop inclusive (within rounding) at ``step``."""
    return start + step * np.arange(sweep_count(start, stop, step))


def run_sweep(
    params: SimParams,
    omegas: Sequence[float] | np.ndarray,
    direction: Direction = "both",
    points_per_period: int = 1500,
    method: str = "newton",
    march_tol: float = MARCH_TOL,
    progress: Callable[[int], None] | None = None,
    transient_periods: int = 0,
) -> SweepResult:
    """Sweep the drive frequency over ``omegas`` (ascending) at constant ``params.y``.

    method: "newton" (default) or "march" (time marching to ``march_tol``, the slow
    reference). progress, when given, is called with 1 after every step.
    transient_periods: also record the first K periods of the motion after each
    frequency step, from the previous step's steady state (from the free-air state for
    the first step): what a real sweep shows before it settles, and what a forecaster
    must learn (steady orbits repeat exactly).
    """
    if transient_periods < 0:
        raise ValueError(f"transient_periods must be >= 0, got {transient_periods}")
    omegas = np.asarray(omegas, dtype=float)
    if omegas.ndim != 1 or omegas.size < 1 or np.any(np.diff(omegas) <= 0):
        raise ValueError("omegas must be a non-empty ascending 1-D sequence")
    if direction not in ("forward", "backward", "both"):
        raise ValueError(f"direction must be forward, backward or both, got {direction!r}")
    plan: list[tuple[float, int]] = []
    if direction in ("forward", "both"):
        plan += [(w, FORWARD) for w in omegas]
    if direction in ("backward", "both"):
        plan += [(w, BACKWARD) for w in omegas[::-1]]

    p = dynamics.pack(params)
    steps, every = integration_grid(params, points_per_period)
    n = points_per_period
    S = len(plan)
    q = np.empty((S, 3, n))
    qdot = np.empty((S, 3, n))
    rms = np.empty((S, 3))
    gmin = np.empty(S)
    period = np.empty(S, dtype=np.int32)
    floq = np.empty(S)
    used = np.empty(S, dtype=np.int32)
    K = transient_periods
    tq = np.empty((S, K, 3, n))
    tqdot = np.empty((S, K, 3, n))
    x = linear_state(params, plan[0][0])
    last: list[tuple[float, np.ndarray]] = []  # the last two steady states of this direction
    for s, (w, d) in enumerate(plan):
        if s > 0 and d != plan[s - 1][1]:
            last = []  # turning round: the previous branch does not extrapolate
        if K:
            rec = np.empty((K * n, dynamics.STATE))
            dynamics.integrate(x, w, p, K, steps, every, rec, np.empty(2))
            tq[s] = rec[:, :3].reshape(K, n, 3).transpose(0, 2, 1)
            tqdot[s] = rec[:, 3:].reshape(K, n, 3).transpose(0, 2, 1)
        guess = None
        if len(last) == 2:
            (w0, x0), (w1, x1) = last
            guess = x1 + (x1 - x0) * (w - w1) / (w1 - w0)  # secant predictor
        st = find_steady(
            x,
            w,
            p,
            steps,
            method=method,
            march_tol=march_tol,
            predicted=guess,
            previous_min_gap=gmin[s - 1] if s > 0 else None,
        )
        orbit = sample_orbit(st, w, p, steps, every)
        q[s], qdot[s], rms[s], gmin[s] = orbit.q, orbit.qdot, orbit.rms_q, orbit.min_gap
        period[s], floq[s], used[s] = st.period, st.floquet_max, st.periods_integrated
        x = st.x
        last = [*last[-1:], (w, x)]
        if progress is not None:
            progress(1)
    u = q.sum(axis=1)
    omega = np.array([w for w, _ in plan])
    return SweepResult(
        omega=omega,
        direction=np.array([d for _, d in plan], dtype=np.int8),
        drive_frequency_hz=omega * params.f0_hz,
        q=q,
        qdot=qdot,
        u=u,
        udot=qdot.sum(axis=1),
        rms_q=rms,
        amplitude=(u.max(axis=1) - u.min(axis=1)) / 2,
        min_gap=gmin,
        indentation=np.maximum(0.0, params.alpha_0 - gmin),
        period=period,
        floquet_max=floq,
        periods_integrated=used,
        transient_q=tq,
        transient_qdot=tqdot,
        y=params.y,
        alpha0=params.alpha_0,
        f0_hz=params.f0_hz,
        nm_per_unit=params.nm_per_unit,
        points_per_period=n,
        steps_per_period=steps,
        params_json=json.dumps(params.model_dump(mode="json")),
    )
