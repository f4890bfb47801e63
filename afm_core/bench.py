"""Benchmarks behind ``afm bench``: each returns what it measured, beside its baseline
measured in the same run, as a plain dict for JSON."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

import numpy as np

from afm_core.sim.params import SimParams, preset
from afm_core.sim.sweep import run_sweep

#: Time marching stops when the orbit repeats within this (gap units): what a plain
#: time-stepping simulator can reach (the damping switch leaves about 1e-6 of
#: period-to-period noise without event location).
BASELINE_TOL = 1e-6


def machine() -> dict:
    import numba

    return {
        "cpus": os.cpu_count(),
        "numba_threads": numba.get_num_threads(),
        "python": platform.python_version(),
        "processor": platform.machine(),
    }


def bench_sim(
    steps: int = 200,
    points_per_period: int = 1500,
    params: SimParams | None = None,
    baseline: bool = True,
    progress: Callable[[str, int], Callable[[int], None]] | None = None,
) -> dict:
    """Time a forward-and-backward sweep of ``steps`` frequencies from 0.97 to 1.07.

    progress(label, total) returns a per-step callback (or None for silence).
    Baseline: the same sweep by time marching alone, to ``BASELINE_TOL``.
    """
    params = params or preset("dataset1")
    omegas = np.linspace(0.97, 1.07, steps)
    t0 = time.perf_counter()
    run_sweep(params, omegas[:2], "forward", points_per_period)  # compile or load cache
    warm = time.perf_counter() - t0

    def timed(label: str, **kw):
        cb = progress(label, 2 * steps) if progress else None
        t = time.perf_counter()
        r = run_sweep(params, omegas, "both", points_per_period, progress=cb, **kw)
        return r, time.perf_counter() - t

    fast, fast_s = timed("newton")
    out: dict = {
        "benchmark": "sim",
        "sweep": f"{params.preset} y={params.y:g}, Omega 0.97..1.07, {steps} steps "
        f"forward then backward ({2 * steps} steady states), {points_per_period} points "
        f"a period, {fast.steps_per_period} RK4 steps a period",
        "seconds": round(fast_s, 3),
        "ms_per_steady_state": round(1e3 * fast_s / (2 * steps), 3),
        "drive_periods_integrated": int(fast.periods_integrated.sum()),
        "unresolved_steps": int(np.sum(fast.period == 0)),
        "warmup_seconds": round(warm, 3),
        "target_seconds": 30.0,
        "meets_target": fast_s <= 30.0,
        "machine": machine(),
    }
    if baseline:
        slow, slow_s = timed("time marching", method="march", march_tol=BASELINE_TOL)
        out["baseline"] = {
            "method": f"time marching until the orbit repeats within {BASELINE_TOL:g}",
            "seconds": round(slow_s, 3),
            "drive_periods_integrated": int(slow.periods_integrated.sum()),
            "unresolved_steps": int(np.sum(slow.period == 0)),
            "speedup": round(slow_s / fast_s, 2),
            "max_abs_u_difference": float(np.max(np.abs(slow.u - fast.u))),
        }
    return out
