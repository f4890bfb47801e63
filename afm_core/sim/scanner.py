"""The simulated FPGA scanning a sample: raw chunks of the tip over a map of materials
while a controller sets the drive frequency, as a pure node (time in, messages out).

It plays a :class:`~afm_core.sim.scan.ScanTable` as :class:`~afm_core.sim.fpga.FpgaEmulator`
plays a sweep, through the same :class:`~afm_core.sim.fpga.Digitiser` (noise, ADC,
frames), at the same cost a chunk: one node's periodic buffer read circularly, and while
a transition rings its deviation read at the ADC's samples (:func:`~afm_core.sim.scan.upsample`)
and added. A pixel is whole chunks; the material under the tip changes at the first drive-period
start of a pixel's first chunk, a drive command (:meth:`ScanEmulator.set_drive`) at the
next chunk's first sample.
A Truth is published where each pixel begins (``cause: pixel``) and where a drive
change lands within one (``drive``, ``drive_jump``).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import ClassVar

import numba as nb
import numpy as np

from afm_core import keys
from afm_core import messages as m
from afm_core.pipeline import FPGA_SIM, Stage
from afm_core.sim import scan as sc
from afm_core.sim.fpga import (
    _NO_RING,
    AdcConfig,
    Decoded,
    Digitiser,
    Frame,
    cycle,
    orbit_truth,
    phase_table,
    step_signal,
    whole_chunks,
    with_samples,
)


@dataclass(frozen=True)
class _Playing:
    """A transient playing: ``adc[i] * scale`` counts at sample ``first + i``."""

    adc: np.ndarray  # int16
    first: int
    scale: float
    settles: bool


@nb.njit(cache=True, nogil=True)
def _accumulate(out, ring, scale):
    """out += ring * scale (float32; rings that overlap)."""
    for i in range(out.shape[0]):
        out[i] += np.float32(ring[i]) * scale


#: a chunk's header for the compile at construction (nothing is published)
_WARM_HEADER = {
    "instrument": "warm", "run_id": "warm", "seq": 0, "t_ns": 0, "first_sample": 0,
    "drive_frequency_hz": 1.0, "drive_phase_rad": 0.0, "sweep_step": 0,
    "overrun_samples": 0,
}  # fmt: skip


def chunks_per_pixel(adc: AdcConfig, spec: sc.SampleSpec) -> int:
    """Whole chunks the tip dwells on a pixel."""
    return whole_chunks(adc, spec.pixel_s)


class ScanEmulator:
    """Plays a scan: see the module. ``frames`` / ``skip`` / ``done`` as the sweep
    player's, and :meth:`set_drive` for the drive command."""

    STAGE: ClassVar[Stage] = FPGA_SIM

    def __init__(
        self,
        table: sc.ScanTable,
        adc: AdcConfig,
        spec: sc.SampleSpec,
        instrument: str,
        run_id: str,
        seed: int | None = None,
    ) -> None:
        self.table, self.adc, self.spec = table, adc, spec
        self.instrument, self.run_id = instrument, run_id
        self.map = sc.material_map(spec)
        self._chunks_per_pixel = chunks_per_pixel(adc, spec)
        self.adc_side = Digitiser(adc, table.sweeps[0].params, seed)
        self.seed, self.noise_rms_nm = self.adc_side.seed, self.adc_side.noise_rms_nm
        fs, f0 = adc.sample_rate_hz, table.f0_hz
        counts = self.adc_side.counts(phase_table(table.orbit_nm))
        self._signals = [
            step_signal(counts[k], fs / (table.omega[table.grid[k]] * f0))
            for k in range(table.n_nodes)
        ]
        self.sample = 0
        self.chunk = 0
        self.overrun_samples = 0
        self._lost = 0
        self._pixel = 0  # pixels begun since the run started (all frames)
        self._left = 0  # chunks left on the current pixel (0: the next begins)
        material = int(self.map[0, 0])
        grid = 0
        if spec.start_hz is not None:
            grid = self.grid_index(spec.start_hz)
        self._node = table.start_node(material, grid)
        self._at = 0
        self._phase = 0.0
        self._pending: int | None = None  # grid index a drive command asked for
        self._rings: list[_Playing] = []  # the transients playing, summed
        #: rings read at the ADC's samples, by transition, newest last (LRU, bounded)
        self._cache: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._cache_bytes = 0
        self._prewarm()
        # compile now, not on the clock: rings that overlap are summed in float32
        acc = np.zeros(1, np.float32)
        _accumulate(acc, np.zeros(1, np.int16), np.float32(1.0))
        self.adc_side.chunk([(self._signals[self._node], 0, acc, 1.0, 0, 1)], **_WARM_HEADER)
        self._state_first = 0
        self._cause = "pixel"
        self._truth_due = True
        self._truth_seq = 0
        self._state_count = 0
        self.jumps = 0  # drive changes of more than one grid step (no transient played)

    # --- the drive -------------------------------------------------------------------
    @property
    def grid_hz(self) -> float:
        w = self.table.omega
        return float((w[1] - w[0]) * self.table.f0_hz) if w.shape[0] > 1 else 0.0

    @property
    def range_hz(self) -> tuple[float, float]:
        return (self.frequency_hz(0), self.frequency_hz(self.table.omega.shape[0] - 1))

    def grid_index(self, hz: float) -> int:
        """The grid frequency nearest ``hz``; ValueError outside the grid's range (half a
        step's margin)."""
        f = self.table.omega * self.table.f0_hz
        half = 0.5 * (self.grid_hz or 1.0)
        if not (math.isfinite(hz) and f[0] - half <= hz <= f[-1] + half):
            raise ValueError(f"{hz:.6g} Hz: outside the scan's {f[0]:.6g}..{f[-1]:.6g} Hz")
        return int(np.argmin(np.abs(f - hz)))

    def set_drive(self, hz: float) -> tuple[float, int]:
        """Ask for drive frequency ``hz`` from the next chunk on: (the frequency that will
        play, the sample it plays from). ValueError outside the range."""
        i = self.grid_index(hz)
        self._pending = i
        return self.frequency_hz(i), self.sample

    def drive(self, req: m.DriveRequest | None) -> m.DriveReply:
        """The drive queryable's answer: a request (None: a read) carried out at once,
        in force from the next chunk's first sample."""
        lo, hi = self.range_hz
        out = {"run_id": self.run_id, "grid_hz": self.grid_hz, "range_hz": [lo, hi]}
        if req is None:
            i = self._pending if self._pending is not None else int(self.table.grid[self._node])
            return m.DriveReply(
                ok=True, drive_hz=self.frequency_hz(i), applies_at_sample=self.sample, **out
            )
        try:
            hz, at = self.set_drive(req.drive_hz)
        except ValueError as exc:
            return m.DriveReply(ok=False, requested_hz=req.drive_hz, error=str(exc), **out)
        return m.DriveReply(
            ok=True, requested_hz=req.drive_hz, drive_hz=hz, applies_at_sample=at, **out
        )

    def frequency_hz(self, grid: int | None = None) -> float:
        """The drive frequency a grid point really plays (P fs / L of its buffer), Hz;
        the one playing now by default."""
        if grid is None:  # the buffer read once: the status thread asks too
            return self._signals[self._node].hz(self.adc.sample_rate_hz)
        P, L = cycle(self._spp(grid))
        return P * self.adc.sample_rate_hz / L

    def _spp(self, grid: int) -> float:
        return self.adc.sample_rate_hz / (self.table.omega[grid] * self.table.f0_hz)

    @property
    def drive_pending(self) -> bool:
        return self._pending is not None

    # --- the raster --------------------------------------------------------------------
    @property
    def chunks_per_step(self) -> int:  # what a run's log says of its pace
        return self._chunks_per_pixel

    @property
    def done(self) -> bool:
        frames = self.spec.frames
        return frames > 0 and self._pixel >= frames * self.map.size and self._left == 0

    @property
    def pixel(self) -> tuple[int, int]:
        """(column, line) under the tip."""
        return sc.raster(self.spec, max(0, self._pixel - 1))

    @property
    def node(self) -> int:
        return self._node

    @property
    def phase(self) -> float:
        return 2 * math.pi * self._phase

    #: the most the rings read at the ADC's samples may hold, bytes
    CACHE_BYTES = 192 << 20

    def _adc_rate(self, key: tuple[int, int]) -> float:
        """Ring points a sample of transition ``key``'s ring, played on the node it lands
        on (the key names it: no caller can pair a ring with another node's rate)."""
        node = int(self.table.landing[key])
        return sc.RING_POINTS / self._spp(int(self.table.grid[node]))

    def _adc_samples(self, key: tuple[int, int]) -> int:
        """Samples transition ``key``'s ring lasts at the ADC's rate."""
        return int((self.table.rings[key].samples.shape[0] - 1) / self._adc_rate(key)) + 1

    def _adc_ring(self, key: tuple[int, int]) -> np.ndarray:
        """Transition ``key``'s ring at its node's ADC samples from phase 0 (int16, its
        scale): read once a transition and kept (a chunk then adds a slice of it, as the
        sweep player does; reading 250 points a period at every sample costs 0.5-0.9 ms
        a chunk)."""
        got = self._cache.get(key)
        if got is not None:
            self._cache.move_to_end(key)
            return got
        out = np.empty(self._adc_samples(key), np.int16)
        out = out[: sc.upsample(self.table.rings[key].samples, 0.0, self._adc_rate(key), out)]
        self._cache[key] = out
        self._cache_bytes += out.nbytes
        while self._cache_bytes > self.CACHE_BYTES and len(self._cache) > 1:
            self._cache_bytes -= self._cache.popitem(last=False)[1].nbytes
        return out

    def _prewarm(self) -> None:
        """Read the rings a climb plays (one grid step up), then those of a change of
        material, at the ADC's samples before the clock starts, as far as the cache
        holds them (0.3 s for the default sample's 133 steps up): a climb through
        transitions read on the clock ran at 0.4-0.7x real time, one read (2.5 ms) a
        step."""
        t = self.table
        for key in sorted(t.rings, key=lambda key: (key[1] != 1, key[1] == 0, key)):
            if t.rings[key].periods == 0:
                continue
            if self._cache_bytes + 2 * self._adc_samples(key) > self.CACHE_BYTES:
                break
            self._adc_ring(key)

    def _ring_of(self, key: tuple[int, int] | None, first: int) -> None:
        """Add transition ``key``'s ring, its sample 0 at ``first``; the rings already
        playing go on (their sum is the motion's deviation, to first order: so a change
        made while the last still rings is continuous)."""
        ring = self.table.rings.get(key) if key is not None else None
        if ring is None or ring.periods == 0:
            return
        self._rings.append(_Playing(self._adc_ring(key), first,
                                    ring.scale * self.adc_side.counts_per_nm,
                                    ring.settles))  # fmt: skip

    def _go(self, node: int, cause: str, at_sample: int, phase: float) -> None:
        """Play ``node`` from sample ``at_sample``, where the drive phase is ``phase``."""
        self._node = node
        sig = self._signals[node]
        self._at = sig.position_at(phase)
        self._phase = sig.phase_at(self._at)
        self._state_first = at_sample
        self._cause = cause
        self._truth_due = True

    def _begin_chunk(self) -> tuple[int, int, tuple[int, int]] | None:
        """What changes in this chunk: a drive asked for, at its first sample (its ring
        read from the phase reached, as the sweep player does); then, where a pixel
        begins, the material, at the chunk's first drive-period start (its ring was
        integrated from phase 0, and the tip must not meet the new material before its
        ring says so). Returns the material change, (samples into the chunk, node,
        transition), for the caller to play; the drive's is in force."""
        t = self.table
        if self._pending is not None:
            j, self._pending = self._pending, None
            i = int(t.grid[self._node])
            if j == i + 1 or j == i - 1:
                key = (self._node, 1 if j > i else 0)
                self._go(int(t.landing[key]), "drive", self.sample, self._phase)
                sig = self._signals[self._node]
                self._ring_of(key, self.sample - sig.samples_into_period(self._phase))
            elif j != i:
                self.jumps += 1
                near = t.nearest(self._node, int(t.material[self._node]), j)
                self._go(near, "drive_jump", self.sample, self._phase)
        if self._left != 0:
            return None
        x, y = sc.raster(self.spec, self._pixel)
        self._pixel += 1
        self._left = self._chunks_per_pixel
        mat = int(self.map[y, x])
        if mat == int(t.material[self._node]):
            self._state_first, self._cause, self._truth_due = self.sample, "pixel", True
            return None
        spp = self._spp(int(t.grid[self._node]))
        k = 0 if self._phase == 0 else math.ceil((1.0 - self._phase) * spp)
        if k >= self.adc.chunk_samples:  # a chunk shorter than a period: at its start
            k = 0
        key = (self._node, 2 + mat)
        return k, int(t.landing[key]), key

    def _change_material(self, k: int, node: int, key: tuple[int, int]) -> None:
        """The material change of :meth:`_begin_chunk`, ``k`` samples into the chunk."""
        old = self._signals[self._node]
        phase = old.phase_at((self._at + k) % old.L)
        self._go(node, "pixel", self.sample + k, phase)
        self._ring_of(key, self.sample + k)
        # the pixel, and its truth, begin with the chunk: the tip meets the new material
        # at its next contact, which the first period start precedes
        self._state_first = self.sample

    def _advance(self, played: int) -> None:
        """The chunk is over; ``played`` of its samples were the current node's."""
        sig = self._signals[self._node]
        self._at = (self._at + played) % sig.L
        self._phase = sig.phase_at(self._at)
        self.sample += self.adc.chunk_samples
        self._left -= 1
        self._rings = [r for r in self._rings if r.first + r.adc.shape[0] > self.sample]

    def _ring_over(self, start: int, n: int) -> tuple[np.ndarray, float]:
        """The rings' deviation over samples start .. start + n (the first len(ring) of
        them; counts = ring * scale), or none."""
        parts = []
        for r in self._rings:
            a = start - r.first
            seg = r.adc[max(a, 0) : max(a + n, 0)]
            if seg.shape[0]:
                parts.append((max(-a, 0), seg, r.scale))
        if not parts:
            return _NO_RING, 1.0
        if len(parts) == 1 and parts[0][0] == 0:
            return parts[0][1], parts[0][2]
        out = np.zeros(max(o + seg.shape[0] for o, seg, _ in parts), np.float32)
        for o, seg, scale in parts:
            _accumulate(out[o : o + seg.shape[0]], seg, np.float32(scale))
        return out, 1.0

    @property
    def ringing(self) -> bool:
        """Whether a transient plays (one or more)."""
        return bool(self._rings)

    def ring_samples(self) -> int:
        """Samples of the current state that ring: from its first to where the last of
        its transients ends (all of the pixel's rest when one never settles)."""
        if not self._rings:
            return 0
        end = max(r.first + r.adc.shape[0] for r in self._rings)
        return max(0, min(self._pixel_end(), end) - self._state_first)

    def _pixel_end(self) -> int:
        return self.sample + self._left * self.adc.chunk_samples

    def _truth(self, t_ns: int) -> m.Truth:
        t, k = self.table, self._node
        mat = int(t.material[k])
        x, y = self.pixel
        r = t.sweeps[mat]
        s = int(t.step[k])
        truth = m.Truth.make(
            instrument=self.instrument,
            run_id=self.run_id,
            seq=self._truth_seq,
            t_ns=t_ns,
            step=self._state_count,
            direction=int(r.direction[s]),
            repeat=(self._pixel - 1) // self.map.size,
            first_sample=self._state_first,
            n_samples=max(1, self._pixel_end() - self._state_first),
            drive_frequency_hz=self.frequency_hz(),
            **orbit_truth(r, s, t.active[k], t.score[k]),
            rule=t.rule.describe(),
            transient_samples=self.ring_samples(),
            settles=all(r.settles for r in self._rings),
            cause=self._cause,
            pixel_x=x,
            pixel_y=y,
            material=t.materials[mat].name,
        )
        self._truth_seq += 1
        self._state_count += 1
        return truth

    def skip(self, chunks: int) -> None:
        """An overrun: ``chunks`` chunks taken and never handed over (the tip goes on
        scanning and the drive on changing)."""
        for _ in range(chunks):
            if self.done:
                return
            change = self._begin_chunk()
            played = self.adc.chunk_samples
            if change is not None:
                self._change_material(*change)
                played -= change[0]
            self._lost += self.adc.chunk_samples
            self.overrun_samples += self.adc.chunk_samples
            self._advance(played)

    def frames(self, t_ns: int) -> list[Frame]:
        """The messages of the next chunk: a Truth where a state begins, the RawChunk."""
        if self.done:
            return []
        n = self.adc.chunk_samples
        change = self._begin_chunk()
        phase = self.phase  # the chunk's drive phase at its first sample
        segments = []
        start = 0
        if change is not None:
            k = change[0]
            if k > 0:
                ring, scale = self._ring_over(self.sample, k)
                segments.append((self._signals[self._node], self._at, ring, scale, 0, k))
            self._change_material(*change)
            start = k
        ring, scale = self._ring_over(self.sample + start, n - start)
        segments.append((self._signals[self._node], self._at, ring, scale, start, n))
        out: list[Frame] = []
        if self._truth_due:
            truth = self._truth(t_ns)
            out.append((keys.TRUTH, truth, m.encode(truth)))
            self._truth_due = False
        chunk, payload = self.adc_side.chunk(
            segments,
            instrument=self.instrument,
            run_id=self.run_id,
            seq=self.chunk,
            t_ns=t_ns,
            first_sample=self.sample,
            drive_frequency_hz=self.frequency_hz(),
            drive_phase_rad=phase,
            sweep_step=self._state_count - 1,
            overrun_samples=self._lost,
        )
        out.append((keys.RAW, chunk, payload))
        self.chunk += 1
        self._lost = 0
        self._advance(n - start)
        return out

    def step(self, t_ns: int) -> list[Decoded]:
        """:meth:`frames` with each raw chunk's samples as an array (tests, offline use)."""
        return with_samples(self.frames(t_ns))
