"""What a real sweep shows after every frequency step: the motion ringing from where the
previous step left the cantilever until it settles on the new step's orbit.

A step's transient is integrated (the simulator's RK4, events located) from the state the
previous step ended in, at the new drive frequency, for as long as the step dwells or
until the motion stays within ``tol_nm`` of the new steady orbit for
:data:`SETTLED_PERIODS` whole periods, whichever is first. A jump off the tapping branch
rings for hundreds of periods, a small step near resonance for a hundred or so, a
period-k orbit never settles onto the period-1 table orbit (it is played as integrated,
the whole step). What is kept is the deviation from the steady orbit at the ADC's
samples: it decays to nothing, so the player adds it to the step's periodic buffer while
it lasts (:class:`Transient`).

Time is counted from the step at drive phase 0, as :func:`~afm_core.sim.sweep.run_sweep`
does for its transient periods (the training data's). The emulator changes frequency
phase-continuously at whatever phase its chunk ends on and reads the transient from the
sample nearest that phase on: the motion a fraction of a period after a step at phase 0
is the motion at that phase of the previous orbit, to within what less than one period
at the new frequency changes (exact in the slow-flow limit the resonance lives in).

The chain carries what each step really ends in: a step that has not settled when its
dwell ends hands its integrated state on, so a long jump that outlasts its step goes on
ringing into the next.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from afm_core.sim import dynamics
from afm_core.sim.sweep import SweepResult, integration_grid

#: whole periods the motion must stay within tolerance to count as settled
SETTLED_PERIODS = 3
#: longest transient integrated, drive periods (24 ms at 166 kHz, 14 decay times of a
#: Q = 900 mode); past it the steady orbit plays and truth says the step never settled
MAX_PERIODS = 4000
#: periods integrated between two checks of the deviation
_BLOCK = 16


@dataclass(frozen=True)
class Transient:
    """One step's deviation from its steady orbit at the ADC's samples, from the step on.

    ``samples[i] * scale`` is u(transient) - u(steady) in ADC counts at sample ``i`` after
    a step at drive phase 0 (int16 with a scale of its own: a quarter of the memory of
    float64 at a resolution of 1/32767 of its largest value, far below an ADC step).
    The player adds it to the step's periodic buffer while it lasts, a vector add.
    """

    samples: np.ndarray  # int16[n]
    scale: float  # counts per unit of ``samples``
    periods: int  # periods it covers: until settled, or the dwell's when it never does
    settles: bool  # False: still ringing when the step ended (period-k, a long jump)

    @property
    def nbytes(self) -> int:
        return self.samples.nbytes


@dataclass(frozen=True)
class SweepTransients:
    """Every step's transient in the order a run plays them.

    ``first[s]``: step s in the first repeat (step 0 has none: a run starts on the
    orbit the tip was approached with). ``later``: the steps that differ in every repeat
    after the first (step 0 rings from where the last step ended, and any that follow
    before the chain settles back onto the first repeat's); the rest are the same.
    """

    first: list[Transient | None]
    later: dict[int, Transient | None]
    tol_nm: float
    dwell_periods: np.ndarray  # float64[S]: whole periods each step dwells

    def of(self, step: int, repeat: int) -> Transient | None:
        if repeat > 0 and step in self.later:
            return self.later[step]
        return self.first[step]

    @property
    def nbytes(self) -> int:
        parts = [*self.first, *self.later.values()]
        return sum(t.nbytes for t in parts if t is not None)

    def summary(self) -> dict:
        """Counts a person reads: how long steps ring, how many never settle."""
        played = [t for t in self.first if t is not None]
        periods = np.array([t.periods for t in played]) if played else np.zeros(0)
        return {
            "steps": len(self.first),
            "with_transient": int(np.sum(periods > 0)),
            "never_settled": sum(not t.settles for t in played),
            "periods_median": float(np.median(periods)) if periods.size else 0.0,
            "periods_max": int(periods.max()) if periods.size else 0,
            "mib": self.nbytes / 2**20,
        }


def _phase0_state(r: SweepResult, s: int) -> np.ndarray:
    return np.concatenate([r.q[s, :, 0], r.qdot[s, :, 0]])


def ring_states(r: SweepResult, s: int, periods: int) -> tuple[np.ndarray, np.ndarray]:
    """(q, qdot), each float64[periods, 3, N]: the motion over the first ``periods``
    periods after step ``s`` of ``r`` from step s - 1's steady orbit at drive phase 0, at
    the sweep's N points a period (what :func:`run_sweep` records as its transient
    periods, for as long as asked: a mode that an internal resonance pumps up takes
    hundreds of periods to reach its steady share)."""
    if not 1 <= s < r.n_steps:
        raise ValueError(f"step {s}: a transient needs a step before it (1..{r.n_steps - 1})")
    n = r.points_per_period
    steps, every = integration_grid(r.params, n)
    rec = np.empty((periods * n, dynamics.STATE))
    x0 = _phase0_state(r, s - 1)
    dynamics.integrate(
        x0, float(r.omega[s]), dynamics.pack(r.params), periods, steps, every, rec, np.empty(2)
    )
    states = rec.reshape(periods, n, dynamics.STATE).transpose(0, 2, 1)
    return states[:, :3], states[:, 3:]


def _to_samples(dev: np.ndarray, samples_per_period: float, counts_per_nm: float) -> tuple:
    """(int16 samples, scale): deviation ``dev`` (periods x N, nm, at drive phases j / N)
    read linearly at every ADC sample, in counts."""
    n_pts = dev.shape[1]
    flat = np.append(dev.ravel(), 0.0)  # ends on the steady orbit (settled) or beyond
    n = math.floor(dev.shape[0] * samples_per_period)
    at = np.arange(n) * (n_pts / samples_per_period)
    counts = np.interp(at, np.arange(flat.size), flat) * counts_per_nm
    peak = float(np.abs(counts).max()) if n else 0.0
    scale = peak / 32767 if peak > 0 else 1.0
    return np.rint(counts / scale).astype(np.int16), scale


def _ring(
    x0: np.ndarray,
    omega: float,
    ref: np.ndarray,
    dwell: int,
    tol_nm: float,
    p: np.ndarray,
    steps: int,
    nm: float,
) -> tuple[np.ndarray, bool, np.ndarray | None]:
    """(deviation periods x N nm, settles, the state the step ends in when it never
    settles: None when it does, the steady orbit's) of the motion from state ``x0``."""
    n_pts = ref.shape[0]
    limit = min(dwell, MAX_PERIODS)
    rec = np.empty((_BLOCK * n_pts, dynamics.STATE))
    ext = np.empty(2)
    parts: list[np.ndarray] = []
    x = np.asarray(x0, dtype=float)
    done, calm = 0, 0
    every = steps // n_pts

    def deviation(x: np.ndarray, periods: int) -> tuple[np.ndarray, np.ndarray]:
        """Integrate ``periods`` from ``x``: (the state after, their u - ref, nm)."""
        x, _ = dynamics.integrate(x, omega, p, periods, steps, every, rec[: periods * n_pts], ext)
        u = rec[: periods * n_pts, :3].sum(axis=1).reshape(periods, n_pts) * nm
        return x, u - ref

    while done < limit:
        nb = min(_BLOCK, limit - done)
        x, dev = deviation(x, nb)
        small = np.abs(dev).max(axis=1) < tol_nm
        for i in range(nb):
            calm = calm + 1 if small[i] else 0
            if calm == SETTLED_PERIODS:
                end = done + i + 1 - SETTLED_PERIODS  # the first of the calm periods
                parts.append(dev)
                return np.concatenate(parts)[:end], True, None
        parts.append(dev)
        done += nb
    # never settled within the step: two periods more, so a step that starts late in a
    # period still has its deviation to its last sample; the chain goes on from ``x``
    parts.append(deviation(x, 2)[1])
    return np.concatenate(parts), False, x


def compute_transients(
    r: SweepResult,
    dwell_periods: np.ndarray,
    samples_per_period: np.ndarray,
    counts_per_nm: float,
    tol_nm: float,
    repeats: int = 0,
    progress: Callable[[int], None] | None = None,
    workers: int = 1,
) -> SweepTransients:
    """The transients of sweep ``r`` played with each step dwelling ``dwell_periods[s]``
    drive periods (rounded to whole ones) of ``samples_per_period[s]`` ADC samples,
    settled within ``tol_nm``, kept in ADC counts (``counts_per_nm``).

    repeats: the plan's (0: until stopped); the steps of later repeats that differ from
    the first are computed when there are any. progress, when given, is called with 1
    after each step of the first repeat (from the threads). workers: threads integrating
    at once (the integrator releases the GIL; 1 where the other core is busy).
    """
    S = r.n_steps
    dwell = np.maximum(1, np.rint(np.asarray(dwell_periods, dtype=float))).astype(int)
    spp = np.asarray(samples_per_period, dtype=float)
    if dwell.shape != (S,) or spp.shape != (S,):
        raise ValueError(f"dwell_periods and samples_per_period need one value a step ({S})")
    if not math.isfinite(tol_nm) or tol_nm <= 0:
        raise ValueError(f"tol_nm must be a positive number, got {tol_nm}")
    params = r.params
    p = dynamics.pack(params)
    steps, _ = integration_grid(params, r.points_per_period)
    ref = r.u * r.nm_per_unit  # float64[S, N]: the steady orbits, nm
    nm = r.nm_per_unit

    def one(s: int, x: np.ndarray) -> tuple[Transient, np.ndarray | None]:
        w = float(r.omega[s])
        dev, settles, x_end = _ring(x, w, ref[s], int(dwell[s]), tol_nm, p, steps, nm)
        periods = dev.shape[0] if settles else int(min(dwell[s], MAX_PERIODS))
        samples, scale = _to_samples(dev, float(spp[s]), counts_per_nm)
        return Transient(samples, scale, periods, settles), x_end

    # Every step from its predecessor's steady orbit, the usual case, on ``workers``
    # threads (the integrator releases the GIL); then, in order, the steps after one
    # that never settled again, from the state it really ended in.
    if progress is not None:
        progress(1)  # step 0 of the first repeat: on its orbit from the start

    def from_steady(s: int) -> tuple[Transient, np.ndarray | None]:
        out = one(s, _phase0_state(r, s - 1))
        if progress is not None:
            progress(1)
        return out

    with ThreadPoolExecutor(max(1, workers)) as pool:
        try:
            done = list(pool.map(from_steady, range(1, S)))
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    first: list[Transient | None] = [None, *(t for t, _ in done)]
    ends: list[np.ndarray | None] = [None, *(x for _, x in done)]
    for s in range(2, S):
        if ends[s - 1] is not None:  # rings on from a step that never settled
            first[s], ends[s] = one(s, ends[s - 1])
    later: dict[int, Transient | None] = {}
    if repeats != 1:
        x = ends[S - 1] if ends[S - 1] is not None else _phase0_state(r, S - 1)
        later[0], x = one(0, x)
        s = 1
        while s < S and x is not None:
            later[s], x = one(s, x)
            s += 1
    return SweepTransients(first, later, tol_nm, dwell.astype(float))
