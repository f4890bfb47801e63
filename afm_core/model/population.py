"""A population of cantilevers and samples to calibrate (and later train) on, and a family
of geometries held out of it: seeded draws of :class:`~afm_core.sim.params.SimParams`,
each with its own sweep grid and noise level.

Every member draws K2, K3, the three out-of-contact Q's, the sample's effective modulus
E*, the drive amplitude y and a photodetector noise level (percent of a one-gap sine's
RMS) from :data:`CALIBRATION`'s ranges. The held-out family (:data:`HELDOUT`) draws the
same quantities except K2 and K3, which lie *outside* the calibration ranges, beyond
dataset2's side: both internal resonances (6:1 at Omega ~ sqrt(K2)/6 and 17:1 at
sqrt(K3)/17) move to frequencies no calibration geometry has, and close up on each other
(the paper's "almost collide"). dataset2 (K2 = 37.739, K3 = 300) is a member of it.

A member's grid: coarse steps of 0.002 over Omega 0.97-1.07 at a random offset, and a
stretch of 2e-4 steps across its own 17:1 peak at a random offset, so that mode 3 has
enough positive steps and no two members share a frequency by construction.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from afm_core.sim.params import SimParams, preset


@dataclass(frozen=True)
class Ranges:
    """Uniform ranges (log-uniform for E*, y and the noise) a member is drawn from."""

    name: str
    K2: tuple[float, float] = (38.3, 40.7)
    K3: tuple[float, float] = (288.0, 297.0)
    Q1: tuple[float, float] = (200.0, 450.0)
    Q2_over_Q1: tuple[float, float] = (1.5, 2.5)
    Q3_over_Q1: tuple[float, float] = (2.5, 3.5)
    modulus_gpa: tuple[float, float] = (5.0, 25.0)
    y: tuple[float, float] = (0.0035, 0.0065)
    noise_percent: tuple[float, float] = (0.5, 2.0)

    def describe(self) -> str:
        return (
            f"{self.name}: K2 {self.K2[0]:g}-{self.K2[1]:g}, K3 {self.K3[0]:g}-{self.K3[1]:g}, "
            f"Q1 {self.Q1[0]:g}-{self.Q1[1]:g} (Q2 = {self.Q2_over_Q1[0]:g}-"
            f"{self.Q2_over_Q1[1]:g} Q1, Q3 = {self.Q3_over_Q1[0]:g}-{self.Q3_over_Q1[1]:g} Q1), "
            f"E* {self.modulus_gpa[0]:g}-{self.modulus_gpa[1]:g} GPa, "
            f"y {self.y[0]:g}-{self.y[1]:g}, noise {self.noise_percent[0]:g}-"
            f"{self.noise_percent[1]:g} %"
        )


#: the calibration ranges: around dataset1 (K = 1, 39.739, 294), not reaching dataset2
CALIBRATION = Ranges("calibration")
#: held out: K2 and K3 beyond the calibration ranges (6:1 at Omega 1.022-1.031, 17:1 at
#: 1.017-1.027, against 1.031-1.063 and 0.998-1.014 in calibration); the rest as there
HELDOUT = Ranges("heldout", K2=(37.6, 38.3), K3=(299.0, 305.0))


@dataclass(frozen=True)
class Member:
    """One cantilever and sample of a population, its sweep grid and its noise level."""

    name: str
    family: str
    params: SimParams
    omegas: np.ndarray = field(compare=False)
    noise_percent: float

    def describe(self) -> dict:
        p = self.params
        return {
            "name": self.name,
            "family": self.family,
            "K": list(p.K),
            "Q": list(p.Q),
            "modulus_gpa": p.modulus_gpa,
            "y": p.y,
            "noise_percent": self.noise_percent,
            "omega_range": [float(self.omegas[0]), float(self.omegas[-1])],
            "frequencies": int(self.omegas.size),
        }


def member_grid(
    params: SimParams,
    rng: np.random.Generator,
    coarse: tuple[float, float, float] = (0.97, 1.07, 0.002),
    fine_step: float = 2e-4,
    fine_halfwidth: float = 0.004,
) -> np.ndarray:
    """Ascending drive frequencies: a coarse grid and a fine stretch across the 17:1 peak,
    each at a random offset below its step."""
    lo, hi, step = coarse
    c = lo + rng.uniform(0, step) + step * np.arange(int(np.floor((hi - lo) / step)))
    centre = float(np.sqrt(params.K[2]) / 17) + 0.0005  # the 17:1 peak, hardened a little
    n = round(2 * fine_halfwidth / fine_step)
    f = centre - fine_halfwidth + rng.uniform(0, fine_step) + fine_step * np.arange(n)
    grid = np.unique(np.round(np.concatenate([c, f]), 7))
    keep = np.r_[True, np.diff(grid) > fine_step / 4]  # no two frequencies closer than that
    return grid[keep]


def _uniform(rng: np.random.Generator, r: tuple[float, float], log: bool = False) -> float:
    if log:
        return float(np.exp(rng.uniform(np.log(r[0]), np.log(r[1]))))
    return float(rng.uniform(*r))


def sample(ranges: Ranges, n: int, seed: int, prefix: str | None = None) -> list[Member]:
    """``n`` members drawn from ``ranges`` with ``seed`` (the same seed, the same list)."""
    rng = np.random.default_rng([seed, zlib.crc32(ranges.name.encode())])
    base = preset("dataset1")
    out = []
    for i in range(n):
        q1 = _uniform(rng, ranges.Q1)
        params = base.model_copy(
            update={
                "preset": "population",
                "K": (1.0, round(_uniform(rng, ranges.K2), 4), round(_uniform(rng, ranges.K3), 3)),
                "Q": (
                    round(q1, 1),
                    round(q1 * _uniform(rng, ranges.Q2_over_Q1), 1),
                    round(q1 * _uniform(rng, ranges.Q3_over_Q1), 1),
                ),
                "modulus_gpa": round(_uniform(rng, ranges.modulus_gpa, log=True), 3),
                "y": round(_uniform(rng, ranges.y, log=True), 6),
                "y_values": (),
            }
        )
        noise = round(_uniform(rng, ranges.noise_percent, log=True), 3)
        name = f"{prefix or ranges.name}{i:02d}"
        out.append(Member(name, ranges.name, params, member_grid(params, rng), noise))
    return out
