"""The simulated FPGA of the paper's Appendix A.1, as a pure node.

The cantilever is held at a fixed distance from the sample while the dither drive
frequency steps through a sweep at constant amplitude; the photodetector deflection is
sampled at 250 MS/s by a 14-bit ADC and delivered in chunks. Here the deflection at each
step is the simulator's steady orbit (computed once, :func:`build_table`), read at the
drive phase of every sample, so the signal is phase-continuous across chunks and steps;
white photodetector noise is added and the sum quantised.

The noise is drawn once into a table of 2^22 Gaussian samples (17 ms at 250 MS/s) that
each chunk reads from a random offset: a Gaussian generator per sample runs at about
100 MS/s here, below the real-time rate this emulator must beat.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated

import numba as nb
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.signal import resample

from afm_core import keys
from afm_core import messages as m
from afm_core.sim.params import SimParams
from afm_core.sim.sweep import SweepResult, run_sweep, sweep_omegas
from afm_core.sim.truth import ModeRule

NOISE_TABLE = 1 << 22
#: Orbit table length (a power of two) and the fixed-point drive phase: 32 fractional
#: bits of a table step, so sample positions are integer arithmetic without a modulo.
TABLE_BITS = 11
TABLE = 1 << TABLE_BITS
PHASE_BITS = TABLE_BITS + 32
PHASE_ONE = 1 << PHASE_BITS  # one drive period


class AdcConfig(BaseModel):
    """Acquisition: sample rate, chunking, ADC and calibration, noise."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sample_rate_hz: Annotated[float, Field(description="ADC sample rate, Hz", gt=0)] = 250e6
    chunk_samples: Annotated[int, Field(description="Samples per chunk", ge=1024)] = 262144
    adc_bits: Annotated[int, Field(description="ADC resolution, bits", ge=8, le=16)] = 14
    full_scale_v: Annotated[float, Field(description="ADC input range is +-full_scale_v", gt=0)] = (
        1.0
    )
    nm_per_volt: Annotated[
        float, Field(description="Deflection sensitivity (InvOLS), nm/V", gt=0)
    ] = 20.0
    snr_db: Annotated[
        float | None,
        Field(
            description="Photodetector noise: 20 log10 of the RMS of a sine of one gap's "
            "amplitude over the noise RMS (46 dB = 0.5 %); null for no noise"
        ),
    ] = 46.0
    orbit_points: Annotated[
        int, Field(description="Samples per period of the orbit table read at each phase", ge=64)
    ] = 1500
    seed: Annotated[int, Field(description="Noise seed")] = 0

    @property
    def volts_per_lsb(self) -> float:
        return self.full_scale_v / 2 ** (self.adc_bits - 1)


@dataclass(frozen=True)
class Step:
    """One sweep step as the emulator plays it."""

    index: int  # index into the table
    direction: int
    omega: float


@dataclass
class SweepTable:
    """Steady orbits of every frequency of a plan, forward and backward."""

    result: SweepResult
    orbit_nm: np.ndarray  # float32[S, N]: deflection u at drive phases 2 pi j / N, nm
    rule: ModeRule
    #: float32[S, TABLE + 1]: each orbit resampled (band-limited, by FFT) onto TABLE
    #: phases, with its phase-0 point repeated at the end: what the emulator reads
    table_nm: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        tab = resample(self.orbit_nm.astype(np.float64), TABLE, axis=1).astype(np.float32)
        self.table_nm = np.concatenate([tab, tab[:, :1]], axis=1)

    def steps(self) -> list[Step]:
        r = self.result
        return [Step(i, int(r.direction[i]), float(r.omega[i])) for i in range(r.n_steps)]


def plan_omegas(params: SimParams, plan: m.SweepPlan) -> np.ndarray:
    """The drive frequencies (Omega) of ``plan``, ascending, for these parameters' f0."""
    f0 = params.f0_hz
    return sweep_omegas(plan.start_hz / f0, plan.stop_hz / f0, plan.step_hz / f0)


def build_table(
    params: SimParams,
    plan: m.SweepPlan,
    points: int = 1500,
    progress: Callable[[int], None] | None = None,
    rule: ModeRule | None = None,
) -> SweepTable:
    """Compute the steady orbits of ``plan`` (the slow part of start-up)."""
    omegas = plan_omegas(params, plan)
    result = run_sweep(params, omegas, plan.direction, points, progress=progress)
    orbit = (result.u * result.nm_per_unit).astype(np.float32)
    return SweepTable(result, orbit, rule or ModeRule())


@nb.njit(cache=True, nogil=True, parallel=True)
def _synth(tab, pos0, dpos, noise, noise_offset, lo, hi, out):
    """out[i] = quantised(tab at phase pos0 + i dpos, linear, + noise), in ADC counts.

    tab: float32[TABLE + 1] in counts; pos0, dpos: fixed-point phases (PHASE_BITS per
    period). Integer phase, a contiguous noise read, no division: the loop vectorises
    (measured here: 1.2 GS/s on two threads, 0.8 with a float phase and a modulo).
    """
    mask = noise.shape[0] - 1
    pmask = PHASE_ONE - 1
    frac = np.float32(1.0 / 4294967296.0)
    for i in nb.prange(out.shape[0]):
        pos = (pos0 + i * dpos) & pmask
        j = pos >> 32
        fr = np.float32(pos & 0xFFFFFFFF) * frac
        a = tab[j]
        v = a + fr * (tab[j + 1] - a) + noise[(noise_offset + i) & mask]
        c = math.floor(v + np.float32(0.5))
        if c < lo:
            c = lo
        elif c > hi:
            c = hi
        out[i] = c


class FpgaEmulator:
    """Plays a sweep table as raw chunks. Pure: time comes in, messages go out.

    Each :meth:`step` returns the (key name, message, arrays) triples to publish for
    the next chunk: a Truth first when a sweep step begins, then the RawChunk; an empty
    list once the plan's repeats are done.
    """

    def __init__(
        self,
        table: SweepTable,
        adc: AdcConfig,
        plan: m.SweepPlan,
        instrument: str,
        run_id: str,
    ) -> None:
        self.table, self.adc, self.plan = table, adc, plan
        self.instrument, self.run_id = instrument, run_id
        self._steps = table.steps()
        self._chunks_per_step = max(
            1, math.ceil(plan.dwell_s * adc.sample_rate_hz / adc.chunk_samples)
        )
        rng = np.random.default_rng(adc.seed)
        params = table.result.params
        if adc.snr_db is None:
            sigma = 0.0
        else:
            sigma = params.gap_nm / math.sqrt(2) / 10 ** (adc.snr_db / 20)
        self.noise_rms_nm = sigma
        inv_lsb = 1.0 / (adc.volts_per_lsb * adc.nm_per_volt)
        # both tables in ADC counts, so a sample is a lookup, an add and a rounding
        self._noise = (rng.standard_normal(NOISE_TABLE) * sigma * inv_lsb).astype(np.float32)
        self._tab = (table.table_nm * inv_lsb).astype(np.float32)
        self._rng = rng
        self._lo, self._hi = -(2 ** (adc.adc_bits - 1)), 2 ** (adc.adc_bits - 1) - 1
        self._y_nm = params.y * params.gap_nm
        self._phase = 0  # drive phase at the next sample, fixed point (PHASE_ONE a period)
        self.sample = 0  # index of the next sample since run start
        self.chunk = 0  # chunks published
        self.repeat = 0
        self._pos = 0  # position in self._steps
        self._left = self._chunks_per_step
        self._truth_seq = 0
        self._step_count = 0

    @property
    def phase(self) -> float:
        """Drive phase at the next sample, rad in [0, 2 pi)."""
        return 2 * math.pi * self._phase / PHASE_ONE

    @property
    def chunks_per_step(self) -> int:
        return self._chunks_per_step

    @property
    def done(self) -> bool:
        return self.plan.repeats > 0 and self.repeat >= self.plan.repeats

    def _truth(self, step: Step, t_ns: int) -> m.Truth:
        r = self.table.result
        i = step.index
        gap = r.nm_per_unit
        active = self.table.rule.active(r.rms_q[i : i + 1])[0]
        truth = m.Truth.make(
            instrument=self.instrument,
            run_id=self.run_id,
            seq=self._truth_seq,
            t_ns=t_ns,
            step=self._step_count,
            direction=step.direction,
            repeat=self.repeat,
            first_sample=self.sample,
            n_samples=self._chunks_per_step * self.adc.chunk_samples,
            drive_frequency_hz=float(r.drive_frequency_hz[i]),
            omega=step.omega,
            rms_q_nm=[float(v * gap) for v in r.rms_q[i]],
            ratio_q2=float(r.ratio(2)[i]),
            ratio_q3=float(r.ratio(3)[i]),
            amplitude_nm=float(r.amplitude[i] * gap),
            min_gap_nm=float(r.min_gap[i] * gap),
            indentation_nm=float(r.indentation[i] * gap),
            period=int(r.period[i]),
            mode2_active=bool(active[0]),
            mode3_active=bool(active[1]),
            rule=self.table.rule.describe(),
        )
        self._truth_seq += 1
        return truth

    def step(self, t_ns: int) -> list[tuple[str, m.Message, dict[str, np.ndarray] | None]]:
        """The messages of the next chunk (publish time ``t_ns``)."""
        if self.done:
            return []
        out: list[tuple[str, m.Message, dict[str, np.ndarray] | None]] = []
        step = self._steps[self._pos]
        if self._left == self._chunks_per_step:
            out.append((keys.TRUTH, self._truth(step, t_ns), None))
        n = self.adc.chunk_samples
        fs = self.adc.sample_rate_hz
        f = step.omega * self.table.result.f0_hz
        samples = np.empty(n, dtype=np.int16)
        dpos = round(f / fs * PHASE_ONE)
        offset = int(self._rng.integers(0, NOISE_TABLE))
        tab = self._tab[step.index]
        _synth(tab, self._phase, dpos, self._noise, offset, self._lo, self._hi, samples)
        chunk = m.RawChunk.make(
            instrument=self.instrument,
            run_id=self.run_id,
            seq=self.chunk,
            t_ns=t_ns,
            first_sample=self.sample,
            n_samples=n,
            sample_rate_hz=fs,
            adc_bits=self.adc.adc_bits,
            volts_per_lsb=self.adc.volts_per_lsb,
            nm_per_volt=self.adc.nm_per_volt,
            drive_frequency_hz=dpos * fs / PHASE_ONE,  # exactly what was synthesised
            drive_phase_rad=self.phase,
            drive_amplitude_nm=self._y_nm,
            sweep_step=self._step_count,
        )
        out.append((keys.RAW, chunk, {"samples": samples}))
        self._phase = (self._phase + n * dpos) % PHASE_ONE
        self.sample += n
        self.chunk += 1
        self._left -= 1
        if self._left == 0:
            self._left = self._chunks_per_step
            self._step_count += 1
            self._pos += 1
            if self._pos == len(self._steps):
                self._pos = 0
                self.repeat += 1
        return out
