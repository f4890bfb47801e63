"""The sweeps ``afm eval`` scores a model on and calibrates its probes with: population
members (:mod:`afm_core.model.population`) and the paper's conditions, simulated once
and cached by content (``~/.cache/modewatch``), or read from a file of ``afm sim sweep``
and resampled to the model's points a period; the noise unit; each sweep's steady orbits
as the featurizer's windows carry them."""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from afm_core.config import UserError, input_file
from afm_core.model.data import channels, featurizer_noise
from afm_core.model.population import Member
from afm_core.sim.params import SimParams, preset
from afm_core.sim.sweep import SweepResult, run_sweep, sweep_omegas

ONE_GAP_RMS_NM = 7.07  # RMS of a sine of one gap (10 nm) amplitude: the noise unit
NOISE_PERCENT = 1.0  # the noise of the headline numbers


@dataclass(frozen=True)
class Condition:
    """A simulated sweep: a preset, its drive amplitude, optional overrides, the grid."""

    name: str
    description: str
    preset: str
    y: float
    overrides: dict = field(default_factory=dict)
    coarse: tuple[float, float, float] = (0.97, 1.07, 0.002)
    fine_step: float = 1e-4
    fine_halfwidth: float = 0.004

    def params(self) -> SimParams:
        base = preset(self.preset)
        return base.model_copy(update={"y": self.y, **self.overrides})

    def omegas(self) -> np.ndarray:
        p = self.params()
        centre = float(np.sqrt(p.K[2]) / 17) + 0.0005  # the 17:1 peak, hardened a little
        coarse = sweep_omegas(*self.coarse)
        half = self.fine_halfwidth
        fine = sweep_omegas(centre - half, centre + half, self.fine_step)
        return np.union1d(np.round(coarse, 6), np.round(fine, 6))

    def key(self, points: int, transient: int) -> str:
        text = json.dumps([asdict(self), points, transient], sort_keys=True, default=str)
        return hashlib.sha1(text.encode()).hexdigest()[:12]


#: the paper's conditions, scored beside the population (with the shipped probes):
#: dataset2 is a member of the held-out family; dataset1 at y = 0.0026 lies inside the
#: calibration geometries at a drive amplitude below the calibration range. The old
#: "(a) dataset1 held-out frequencies" is gone: its grid was the calibration grid shifted
#: by 5e-4 (72 of 184 steps were calibration steps), so it was not held out.
EVAL_CONDITIONS = (
    Condition(
        "d2", "dataset2 y=0.0062 (other material; in the held-out family)", "dataset2", 0.0062
    ),
    Condition("d1_other_y", "dataset1 y=0.0026 (other drive amplitude)", "dataset1", 0.0026),
)


def member_key(m: Member, points: int, transient: int) -> str:
    """A population member's cache key: its parameters, grid, points and transients."""
    text = json.dumps(
        [m.params.model_dump(mode="json"), np.round(m.omegas, 9).tolist(), points, transient],
        sort_keys=True,
    )
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def _cached_sweep(
    name: str,
    key: str,
    params: SimParams,
    omegas: np.ndarray,
    points: int,
    transient: int,
    cache: Path | None,
    progress: Callable[[str, int], Callable[[int], None] | None],
) -> SweepResult:
    """A sweep forward then backward, read from ``cache`` when it holds ``name-key``."""
    path = cache / f"{name}-{key}.npz" if cache else None
    if path is not None and path.exists():
        return SweepResult.load(path)
    r = run_sweep(
        params,
        omegas,
        "both",
        points,
        progress=progress(name, 2 * omegas.size),
        transient_periods=transient,
    )
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        r.save(path)
    return r


def simulate_member(
    m: Member,
    points: int,
    transient: int = 0,
    cache: Path | None = None,
    progress: Callable[[str, int], Callable[[int], None] | None] = lambda label, n: None,
) -> SweepResult:
    """A population member's sweep (forward then backward), cached by content."""
    key = member_key(m, points, transient)
    return _cached_sweep(m.name, key, m.params, m.omegas, points, transient, cache, progress)


def sweeps_of(members, points: int, transient: int, cache: Path | None, progress) -> dict:
    return {m.name: simulate_member(m, points, transient, cache, progress) for m in members}


def simulate(
    c: Condition,
    points: int,
    transient: int = 8,
    cache: Path | None = None,
    progress: Callable[[str, int], Callable[[int], None] | None] = lambda label, n: None,
) -> SweepResult:
    """The condition's sweep (forward then backward), cached in ``cache`` by content."""
    key = c.key(points, transient)
    return _cached_sweep(c.name, key, c.params(), c.omegas(), points, transient, cache, progress)


def sweeps_for(conditions, points: int, transient: int, cache: Path | None, progress):
    return {c.name: simulate(c, points, transient, cache, progress) for c in conditions}


def resample_sweep(r: SweepResult, points: int) -> SweepResult:
    """A sweep at another number of points a period (FFT resampling of periodic orbits)."""
    if r.points_per_period == points:
        return r
    from dataclasses import replace

    from scipy.signal import resample

    def rs(a: np.ndarray) -> np.ndarray:
        return resample(a, points, axis=-1) if a.size else np.zeros((*a.shape[:-1], points))

    q, qdot = rs(r.q), rs(r.qdot)
    return replace(
        r,
        q=q,
        qdot=qdot,
        u=q.sum(axis=1),
        udot=qdot.sum(axis=1),
        transient_q=rs(r.transient_q),
        transient_qdot=rs(r.transient_qdot),
        points_per_period=points,
    )


def cache_dir() -> Path:
    """Where simulated evaluation sweeps are kept ($AFM_CACHE, else ~/.cache/modewatch)."""
    import os

    return Path(os.environ.get("AFM_CACHE", Path.home() / ".cache" / "modewatch")) / "sweeps"


def load_sweep(path: str | Path) -> SweepResult:
    """A sweep file of ``afm sim sweep``; UserError if ``path`` is not one."""
    input_file(path, "a sweep (.npz of afm sim sweep)", ".npz")
    try:
        if not zipfile.is_zipfile(path):
            raise ValueError("not an .npz archive")
        return SweepResult.load(path)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        why = str(exc).split(". ")[0].strip() or type(exc).__name__
        raise UserError(
            f"{path}: not a sweep of afm sim sweep ({why}); make one with afm sim sweep --out"
        ) from None


def steady_windows(r: SweepResult) -> np.ndarray:
    """float32 (S, N, 2): every step's steady orbit as the featurizer sees it (u nm, u-dot nm/s)."""
    p = r.params
    return channels(r.q, r.qdot, p.gap_nm, p.omega0_rad_s)


def noisy_runs(clean: np.ndarray, k: int, noise_nm: float, rng: np.random.Generator) -> np.ndarray:
    """(S, k, N, 2): k consecutive periods of each steady orbit with independent noise."""
    runs = np.repeat(clean[:, None], k, axis=1)
    if noise_nm > 0:
        runs = runs + featurizer_noise(runs.shape[:-1], noise_nm, rng)
    return runs
