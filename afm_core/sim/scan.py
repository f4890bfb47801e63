"""A sample under the tip: a raster scan of a map of materials, the drive frequency set
freely while it scans (a closed-loop controller's knob), and every change played with
its transient.

The sample is a small map of materials (:class:`SampleSpec`: a generated pattern or an
image of digits), each material an effective modulus E* (and optionally a Hamaker
constant) of the three-mode model. The tip dwells a whole number of chunks on each
pixel and moves in a serpentine raster (even lines left to right, odd lines back), so
the material under it changes only where the map does.

What plays is precomputed (:func:`build_scan`), so the real-time budget of the sweep
player holds:

- **orbits**: for every material, the steady orbits of a forward and a backward sweep
  over the scan's frequency grid (the sweep plan's start/stop/step), each begun from
  the free-air state (so a low branch that a forward sweep never reaches at the top is
  found too). Where the two
  differ (the hysteresis of the hardening response) a frequency has two orbits, a
  *branch* each; a *node* is one orbit of one material at one grid frequency.
- **transitions**: from every node to the next grid frequency up and down and to every
  other material at the same frequency: where the motion lands and how it rings on the
  way. Each is integrated (the simulator's RK4, contact events located) from the node's
  state at drive phase 0 until it stays within half an ADC step of one of the target's
  orbits for three periods (that orbit is where it lands), or for
  :data:`RING_PERIODS` (then it lands on the orbit it is nearest, and the last
  :data:`TAPER_PERIODS` of the deviation are tapered to it: the one approximation, said
  in the truth as ``settles: false``). So the branch the tip follows depends on its
  history, as on a real cantilever: from the tapping branch a small step keeps it
  while the branch exists, a step past its end drops it to the low branch, and only a
  sweep back below the low branch's end brings it back.
- A drive command further than one grid step lands on the target's orbit nearest the
  one it leaves (in the orbit's shape, nm) and plays no transient: the truth says so
  (``cause: drive_jump``). Controllers step through the grid when the branch matters.

A transient is kept as its deviation from the landing orbit at :data:`RING_POINTS`
phases a period (int16 with a scale of its own), read at the ADC's samples chunk by
chunk (:func:`upsample`): a sixth of the memory of keeping it at 250 MS/s, with the 40th
harmonic still six points a cycle.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from typing import Annotated, Literal

import numba as nb
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from afm_core.messages import MAX_PIXELS
from afm_core.sim import dynamics
from afm_core.sim.params import SimParams
from afm_core.sim.sweep import SweepResult, integration_grid, run_sweep
from afm_core.sim.transients import SETTLED_PERIODS
from afm_core.sim.truth import TruthRule, default_rule

#: phases a period a transient is kept at
RING_POINTS = 250
#: longest transient of a scan transition, drive periods (7 ms at 166 kHz)
RING_PERIODS = 1200
#: periods over which an unsettled transient's deviation is tapered to its landing orbit
TAPER_PERIODS = 60
#: two orbits of one frequency closer than this (nm, anywhere over the period) are one
SAME_ORBIT_NM = 1e-3
#: periods integrated between two checks of the deviation
_BLOCK = 16


class Material(BaseModel):
    """One material of the sample: what the tip-sample force sees."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: Annotated[str, Field(description="Its name", min_length=1, max_length=32)]
    modulus_gpa: Annotated[float, Field(description="Effective modulus E*, GPa", gt=0, le=1e3)]
    hamaker_j: Annotated[
        float | None,
        Field(description="Hamaker constant H, J (null: the simulator's)", ge=0, le=1e-17),
    ] = None

    def params(self, base: SimParams) -> SimParams:
        """``base`` with this material's constants."""
        update: dict = {"modulus_gpa": self.modulus_gpa}
        if self.hamaker_j is not None:
            update["hamaker_j"] = self.hamaker_j
        return base.model_copy(update=update)


#: a stiff and a soft material: their mode-2 bands do not overlap (docs/scan.md), so no
#: single drive frequency keeps mode 2 active over both
DEFAULT_MATERIALS = (
    Material(name="stiff", modulus_gpa=11.0),
    Material(name="soft", modulus_gpa=2.0),
)


class SampleSpec(BaseModel):
    """The sample a scan plays: its materials, their map, the raster."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    materials: Annotated[
        list[Material], Field(description="The materials, indexed from 0", min_length=1)
    ] = list(DEFAULT_MATERIALS)
    pattern: Annotated[
        Literal["halves", "stripes", "disc", "image"],
        Field(
            description="The map: halves (material 0 left, 1 right), stripes (vertical, "
            "alternating), disc (material 1 in a centred disc on 0), image (the digits "
            "of --sample-image)"
        ),
    ] = "halves"
    image: Annotated[
        list[str],
        Field(description="The map for pattern image: one string a line, a digit a pixel"),
    ] = []
    pixels: Annotated[
        tuple[int, int], Field(description="Pixels of the raster: columns and lines")
    ] = (16, 8)
    stripes: Annotated[int, Field(description="Stripes of pattern stripes", ge=2, le=64)] = 4
    pixel_s: Annotated[
        float, Field(description="Dwell on each pixel, s (rounded up to whole chunks)", gt=0)
    ] = 4e-3
    frames: Annotated[int, Field(description="Frames to scan; 0: until stopped", ge=0)] = 0
    start_hz: Annotated[
        float | None,
        Field(description="Drive frequency at the start, Hz (null: the grid's lowest)", gt=0),
    ] = None
    grid_hz: Annotated[
        tuple[float, float, float] | None,
        Field(
            description="The frequencies the drive may be set to: lowest, highest, step, Hz "
            "(null: the sweep's start, stop and step; the highest is the last step at or "
            "below it). The default spans both default materials' bands from below their "
            "hysteresis"
        ),
    ] = (165_000.0, 177_600.0, 332.0)

    @field_validator("grid_hz")
    @classmethod
    def _grid(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is not None and not (0 < v[0] < v[1] and 0 < v[2] <= v[1] - v[0]):
            raise ValueError(f"{v}: give lowest < highest and a step above 0 that fits")
        return v

    @field_validator("pixels")
    @classmethod
    def _pixels(cls, v: tuple[int, int]) -> tuple[int, int]:
        top = MAX_PIXELS
        if not (1 <= v[0] <= top and 1 <= v[1] <= top):
            raise ValueError(f"{v}: give 1-{top} columns and 1-{top} lines")
        return v

    @model_validator(mode="after")
    def _map(self) -> SampleSpec:
        material_map(self)  # raises on an image that does not fit
        return self


def material_map(spec: SampleSpec) -> np.ndarray:
    """int8[lines, columns]: the material index of every pixel."""
    nx, ny = spec.pixels
    x = (np.arange(nx) + 0.5) / nx
    y = (np.arange(ny) + 0.5) / ny
    if spec.pattern == "halves":
        out = np.broadcast_to(x >= 0.5, (ny, nx)).astype(np.int8)
    elif spec.pattern == "stripes":
        out = np.broadcast_to((x * spec.stripes).astype(int) % 2, (ny, nx)).astype(np.int8)
    elif spec.pattern == "disc":
        r2 = (x[None, :] - 0.5) ** 2 + (y[:, None] - 0.5) ** 2
        out = (r2 <= 0.3**2).astype(np.int8)
    else:
        rows = spec.image
        if len(rows) != ny or any(len(r) != nx for r in rows):
            raise ValueError(f"image: {ny} lines of {nx} digits wanted (pixels = {nx}, {ny})")
        if any(c not in "0123456789" for r in rows for c in r):
            raise ValueError("image: digits only, one a pixel (the material's index)")
        out = np.array([[int(c) for c in r] for r in rows], dtype=np.int8)
    if out.max() >= len(spec.materials):
        raise ValueError(f"the map uses material {int(out.max())}; {len(spec.materials)} are given")
    return np.ascontiguousarray(out)


def raster(spec: SampleSpec, index: int) -> tuple[int, int]:
    """(column, line) of the ``index``-th pixel of a frame (serpentine)."""
    nx, ny = spec.pixels
    line = (index // nx) % ny
    col = index % nx
    return (col if line % 2 == 0 else nx - 1 - col), line


@dataclass(frozen=True)
class Ring:
    """A transition's transient: ``samples[j] * scale`` (nm) is the deviation from the
    landing orbit at phase j / RING_POINTS of period j // RING_POINTS after a change at
    drive phase 0."""

    samples: np.ndarray  # int16[periods * RING_POINTS]
    scale: float  # nm a unit
    periods: int
    settles: bool

    @property
    def nbytes(self) -> int:
        return self.samples.nbytes


@dataclass
class ScanTable:
    """Every node's orbit and truth, and where each transition lands (with its ring).

    Node k is orbit ``step[k]`` of material ``material[k]``'s sweep at grid frequency
    ``grid[k]``. ``landing[k, 0]`` / ``landing[k, 1]``: the node a step one grid
    frequency down / up lands on (-1: off the grid); ``landing[k, 2 + m]``: the node a
    change to material m lands on (k itself for its own material).
    """

    omega: np.ndarray  # float64[G]: the grid, Omega = f / f0, ascending
    materials: list[Material]
    sweeps: list[SweepResult]  # one a material, direction both (2G steps)
    rule: TruthRule
    material: np.ndarray  # int16[K]
    grid: np.ndarray  # int32[K]
    step: np.ndarray  # int32[K]: the orbit's step in its material's sweep
    orbit_nm: np.ndarray  # float32[K, N]: deflection u at drive phases j / N, nm
    landing: np.ndarray  # int32[K, 2 + M]
    rings: dict[tuple[int, int], Ring]  # (node, transition column) -> its transient
    tol_nm: float
    active: np.ndarray = field(init=False, repr=False)  # bool[K, 2]
    score: np.ndarray = field(init=False, repr=False)  # float[K, 2]

    def __post_init__(self) -> None:
        act = [self.rule.active_steps(r) for r in self.sweeps]
        sc = [self.rule.score(r) for r in self.sweeps]
        self.active = np.array([act[m][s] for m, s in zip(self.material, self.step, strict=True)])
        self.score = np.array([sc[m][s] for m, s in zip(self.material, self.step, strict=True)])

    @property
    def n_nodes(self) -> int:
        return int(self.material.shape[0])

    @property
    def f0_hz(self) -> float:
        return self.sweeps[0].f0_hz

    def nodes_at(self, material: int, grid: int) -> np.ndarray:
        return np.flatnonzero((self.material == material) & (self.grid == grid))

    def nearest(self, node: int, material: int, grid: int) -> int:
        """The orbit of ``material`` at ``grid`` nearest node's (a jump's landing)."""
        cands = self.nodes_at(material, grid)
        d = [np.abs(self.orbit_nm[c] - self.orbit_nm[node]).max() for c in cands]
        return int(cands[int(np.argmin(d))])

    def start_node(self, material: int, grid: int) -> int:
        """Where a scan starts: the lowest-amplitude orbit (the tip approached at rest)."""
        cands = self.nodes_at(material, grid)
        amp = [np.ptp(self.orbit_nm[c]) for c in cands]
        return int(cands[int(np.argmin(amp))])

    @property
    def nbytes(self) -> int:
        return self.orbit_nm.nbytes + sum(r.nbytes for r in self.rings.values())

    def summary(self) -> dict:
        periods = np.array([r.periods for r in self.rings.values()] or [0])
        return {
            "materials": [m.name for m in self.materials],
            "grid_points": int(self.omega.shape[0]),
            "nodes": self.n_nodes,
            "transitions": len(self.rings),
            "never_settled": sum(not r.settles for r in self.rings.values()),
            "ring_periods_median": float(np.median(periods)),
            "mib": self.nbytes / 2**20,
        }


def _join(a: SweepResult, b: SweepResult) -> SweepResult:
    """Two sweeps as one, a's steps first (a forward and a backward sweep each from the
    free-air state at its start: unlike run_sweep's "both", the backward one does not
    begin where the forward one ended, so a branch the forward sweep never reaches at
    the top is found too)."""
    values = {}
    for f in fields(SweepResult):
        x, y = getattr(a, f.name), getattr(b, f.name)
        values[f.name] = np.concatenate([x, y]) if isinstance(x, np.ndarray) else x
    return SweepResult(**values)


def _nodes(sweeps: list[SweepResult], G: int) -> tuple[np.ndarray, ...]:
    """(material, grid, step) of every distinct orbit, forward first."""
    mat, grid, step = [], [], []
    for m, r in enumerate(sweeps):
        gap = r.nm_per_unit
        for i in range(G):
            f, b = i, 2 * G - 1 - i
            mat.append(m), grid.append(i), step.append(f)
            if np.abs(r.u[f] - r.u[b]).max() * gap > SAME_ORBIT_NM:
                mat.append(m), grid.append(i), step.append(b)
    return (
        np.array(mat, dtype=np.int16),
        np.array(grid, dtype=np.int32),
        np.array(step, dtype=np.int32),
    )


def _at_ring_points(u: np.ndarray) -> np.ndarray:
    """An orbit (float[..., N] at phases j / N) at RING_POINTS phases, periodic linear."""
    n = u.shape[-1]
    at = np.arange(RING_POINTS) * (n / RING_POINTS)
    j = at.astype(int)
    frac = at - j
    return u[..., j] * (1 - frac) + u[..., (j + 1) % n] * frac


def ring_to(
    x0: np.ndarray,
    omega: float,
    p: np.ndarray,
    refs: np.ndarray,
    tol_nm: float,
    nm: float,
    steps: int,
) -> tuple[int, Ring]:
    """(which of ``refs`` the motion from state ``x0`` lands on, its Ring): integrated
    from drive phase 0 at ``omega`` (parameters ``p``) until it stays within ``tol_nm``
    of one of ``refs`` (float[C, RING_POINTS], nm) for SETTLED_PERIODS periods, or for
    RING_PERIODS (then the nearest, tapered)."""
    n = RING_POINTS
    every = steps // n
    rec = np.empty((_BLOCK * n, dynamics.STATE))
    ext = np.empty(2)
    x = np.asarray(x0, dtype=float)
    parts: list[np.ndarray] = []  # u over the periods, nm
    calm = np.zeros(len(refs), dtype=int)
    done = 0
    while done < RING_PERIODS:
        nb_ = min(_BLOCK, RING_PERIODS - done)
        x, _ = dynamics.integrate(x, omega, p, nb_, steps * 1, every, rec[: nb_ * n], ext)
        u = rec[: nb_ * n, :3].sum(axis=1).reshape(nb_, n) * nm
        parts.append(u)
        dev = np.abs(u[:, None, :] - refs[None]).max(axis=2)  # [periods, C]
        for i in range(nb_):
            small = dev[i] < tol_nm
            calm = np.where(small, calm + 1, 0)
            hit = np.flatnonzero(calm >= SETTLED_PERIODS)
            if hit.size:
                c = int(hit[0])
                end = done + i + 1 - SETTLED_PERIODS
                u_all = np.concatenate(parts)[:end]
                return c, _pack(u_all - refs[c], True)
        done += nb_
    u_all = np.concatenate(parts)
    last = np.abs(u_all[-SETTLED_PERIODS:, None, :] - refs[None]).max(axis=(0, 2))
    c = int(np.argmin(last))
    dev = u_all - refs[c]
    taper = np.ones(len(dev))
    taper[-TAPER_PERIODS:] = 0.5 * (1 + np.cos(np.linspace(0, np.pi, TAPER_PERIODS)))
    return c, _pack(dev * taper[:, None], False)


def _pack(dev: np.ndarray, settles: bool) -> Ring:
    flat = dev.ravel()
    peak = float(np.abs(flat).max()) if flat.size else 0.0
    scale = peak / 32767 if peak > 0 else 1.0
    return Ring(np.rint(flat / scale).astype(np.int16), scale, dev.shape[0], settles)


def scan_work(grid_points: int, materials: int) -> int:
    """Progress units :func:`build_scan` counts: one a sweep step of every material, one
    a transition of as many nodes as there could be (two a frequency; those that are not
    are counted at the end)."""
    return 2 * grid_points * materials + transitions(2 * grid_points * materials, materials)


def build_scan(
    params: SimParams,
    omegas: np.ndarray,
    spec: SampleSpec,
    tol_nm: float,
    points: int = 1500,
    progress: Callable[[int], None] | None = None,
    rule: TruthRule | None = None,
    workers: int = 1,
) -> ScanTable:
    """Every material's sweep over ``omegas`` (forward and backward), the distinct
    orbits, and every transition's landing and transient (settled within ``tol_nm``),
    on ``workers`` threads. progress is called with 1 after each sweep step and each
    transition."""
    if params.c_d is not None or (params.c_v is not None and spec.materials[0].hamaker_j):
        raise ValueError("a scanned sample sets E* (and H): give physical constants, not c_d/c_v")
    if points % RING_POINTS:
        raise ValueError(f"orbit points ({points}) must be a multiple of {RING_POINTS}")
    mats = spec.materials
    mparams = [mt.params(params) for mt in mats]
    omegas = np.asarray(omegas, dtype=float)
    G = omegas.shape[0]
    with ThreadPoolExecutor(max(1, workers)) as pool:
        halves = list(
            pool.map(
                lambda job: run_sweep(job[0], omegas, job[1], points, progress=progress),
                [(mp, d) for mp in mparams for d in ("forward", "backward")],
            )
        )
    sweeps = [_join(halves[2 * k], halves[2 * k + 1]) for k in range(len(mats))]
    material, grid, step = _nodes(sweeps, G)
    K, M = material.shape[0], len(mats)
    gap = params.nm_per_unit
    orbit = np.stack([sweeps[m].u[s] for m, s in zip(material, step, strict=True)]) * gap
    refs = _at_ring_points(orbit)
    state0 = np.stack(
        [
            np.concatenate([sweeps[m].q[s, :, 0], sweeps[m].qdot[s, :, 0]])
            for m, s in zip(material, step, strict=True)
        ]
    )
    packed = [dynamics.pack(mp) for mp in mparams]
    steps, _ = integration_grid(params, RING_POINTS)
    by_cell: dict[tuple[int, int], np.ndarray] = {}
    for k in range(K):
        by_cell.setdefault((int(material[k]), int(grid[k])), []).append(k)
    by_cell = {c: np.array(v) for c, v in by_cell.items()}

    jobs: list[tuple[int, int, int, int]] = []  # (node, column, target material, grid)
    for k in range(K):
        m, i = int(material[k]), int(grid[k])
        for col, (tm, ti) in enumerate([(m, i - 1), (m, i + 1)]):
            if 0 <= ti < G:
                jobs.append((k, col, tm, ti))
        for tm in range(M):
            if tm != m:
                jobs.append((k, 2 + tm, tm, i))

    def one(job: tuple[int, int, int, int]) -> tuple[int, int, int, Ring]:
        k, col, tm, ti = job
        cands = by_cell[(tm, ti)]
        c, ring = ring_to(state0[k], float(omegas[ti]), packed[tm], refs[cands], tol_nm, gap, steps)
        if progress is not None:
            progress(1)
        return k, col, int(cands[c]), ring

    if progress is not None:  # the nodes there could have been and are not
        progress(scan_work(G, M) - 2 * G * M - len(jobs))
    landing = np.full((K, 2 + M), -1, dtype=np.int32)
    landing[np.arange(K), 2 + material] = np.arange(K)
    rings: dict[tuple[int, int], Ring] = {}
    with ThreadPoolExecutor(max(1, workers)) as pool:
        try:
            for k, col, to, ring in pool.map(one, jobs):
                landing[k, col] = to
                rings[(k, col)] = ring
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    if not all(math.isfinite(r.scale) for r in rings.values()):
        raise ValueError("a transition's motion is not finite (no orbit to land on)")
    return ScanTable(
        omega=omegas,
        materials=list(mats),
        sweeps=sweeps,
        rule=rule or default_rule(),
        material=material,
        grid=grid,
        step=step,
        orbit_nm=orbit.astype(np.float32),
        landing=landing,
        rings=rings,
        tol_nm=tol_nm,
    )


def transitions(table_nodes: int, materials: int) -> int:
    """Transitions :func:`build_scan` integrates for ``table_nodes`` nodes (at most)."""
    return table_nodes * (2 + materials - 1)


@nb.njit(cache=True, nogil=True)
def upsample(ring, start, rate, out):
    """out[i] = ring read linearly at ``start + i * rate`` (ring's points), rounded, for
    the samples before its end; returns how many (the rest are left as they were).

    The count first, then a loop without a branch: it vectorises (0.06 ms a
    262 144-sample chunk here, against 0.9 ms with a test and Python's round a sample).
    """
    last = ring.shape[0] - 1
    if last < 1 or start >= last:
        return 0
    n = min(out.shape[0], math.ceil((last - start) / rate))
    while n > 0 and start + (n - 1) * rate >= last:  # the ceiling's rounding
        n -= 1
    for i in range(n):
        x = start + i * rate
        j = int(x)
        f = x - j
        v = ring[j] * (1.0 - f) + ring[j + 1] * f
        out[i] = np.int16(math.floor(v + 0.5))
    return n


def ring_bytes_estimate(grid_points: int, materials: int) -> int:
    """What the transitions of a scan may hold at most (every node a branch pair, every
    transient its longest), bytes."""
    nodes = 2 * grid_points * materials
    return transitions(nodes, materials) * RING_PERIODS * RING_POINTS * 2


def check_scan(
    spec: SampleSpec,
    grid_hz: np.ndarray,
    budget_bytes: int,
    sample_rate_hz: float,
    chunk_samples: int,
) -> None:
    """Refuse, before anything is computed, a scan that cannot be played: transitions
    that would not fit ``budget_bytes``, a start off the grid (``grid_hz``, its
    frequencies), a pixel of more samples than a clock counts."""
    need = ring_bytes_estimate(grid_hz.shape[0], len(spec.materials))
    if need > budget_bytes:
        raise ValueError(
            f"a scan of {len(spec.materials)} materials over {grid_hz.shape[0]} frequencies "
            f"may hold {need / 2**20:.0f} MiB of transients, over the "
            f"{budget_bytes / 2**20:.0f} MiB allowed (fewer materials or frequencies)"
        )
    half = 0.5 * (grid_hz[1] - grid_hz[0]) if grid_hz.shape[0] > 1 else 1.0
    lo, hi = grid_hz[0] - half, grid_hz[-1] + half
    if spec.start_hz is not None and not lo <= spec.start_hz <= hi:
        raise ValueError(
            f"sample.start_hz = {spec.start_hz:.6g}: outside the grid's "
            f"{grid_hz[0]:.6g}..{grid_hz[-1]:.6g} Hz"
        )
    if math.ceil(spec.pixel_s * sample_rate_hz / chunk_samples) * chunk_samples >= 2**62:
        raise ValueError(f"sample.pixel_s = {spec.pixel_s}: more samples than a clock counts")
