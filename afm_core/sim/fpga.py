"""The simulated FPGA of the paper's Appendix A.1, as a pure node.

The cantilever is held at a fixed distance from the sample while the dither drive
frequency steps through a sweep at constant amplitude; the photodetector deflection is
sampled at 250 MS/s by a 14-bit ADC and delivered in chunks. Here the deflection at each
step is the simulator's steady orbit (computed once, :func:`build_table`).

What makes it cheap (a chunk in well under a third of its 1.05 ms, on one thread): each
step plays at a frequency chosen so that a whole number of periods P fills a whole
number of samples L <= ``MAX_CYCLE`` exactly (the best such P/L near the planned
frequency: over 150-190 kHz at 250 MS/s the median error is 0.05 Hz, the worst 1.4 Hz
or 9 ppm, a quarter of a percent of the resonance's width at Q = 300). So the clean
signal of a step is one precomputed periodic buffer of L samples, and a chunk is a
circular read of it plus a noise add and a rounding, written straight into the frame
that is published. The chunk says the frequency it really plays, so every consumer
cuts periods exactly. A step starts at the sample of its buffer whose phase is nearest
the drive phase reached (phase-continuous within 1/L of a period).

The noise is a table of 2^22 Gaussian samples (17 ms at 250 MS/s) drawn for each run
from its seed, read by each chunk from an offset drawn from the same seed: a Gaussian
generator per sample runs at about 100 MS/s here, below the real-time rate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, ClassVar

import numba as nb
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.signal import resample

from afm_core import keys
from afm_core import messages as m
from afm_core.pipeline import FPGA_SIM, Stage
from afm_core.sim import transients as tr
from afm_core.sim.params import SimParams
from afm_core.sim.sweep import SweepResult, run_sweep, sweep_count, sweep_omegas
from afm_core.sim.truth import TruthRule, default_rule

NOISE_TABLE = 1 << 22
#: Orbit table length: each steady orbit resampled (band-limited) onto this many phases
TABLE = 1 << 11
#: Longest periodic buffer of a step, samples (256 KiB of float32; 52 MB for the default
#: sweep's 200 steps)
MAX_CYCLE = 1 << 16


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
            "amplitude over the noise RMS (46 dB = 0.5 %); inf (null in a file) for no noise"
        ),
    ] = 46.0
    orbit_points: Annotated[
        int, Field(description="Samples per period of the orbit table read at each phase", ge=64)
    ] = 1500
    seed: Annotated[
        int | None,
        Field(
            description="Noise seed of the first run (run k uses seed + k); null: fresh each run"
        ),
    ] = None

    @field_validator("snr_db")
    @classmethod
    def _no_noise(cls, v: float | None) -> float | None:
        if v is None or v == math.inf:
            return None  # an infinite SNR: no noise at all
        if not -40.0 <= v <= 300.0:  # also NaN; beyond, the noise's size over- or underflows
            raise ValueError(f"{v} dB: give -40 to 300 dB, or inf for no noise")
        return v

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
    rule: TruthRule
    #: the motion after each frequency step, for one acquisition's dwell (None: every
    #: step plays its steady orbit from its first sample)
    transients: tr.SweepTransients | None = None
    #: float32[S, TABLE + 1]: each orbit resampled (band-limited, by FFT) onto TABLE
    #: phases, with its phase-0 point repeated at the end: what the emulator reads
    table_nm: np.ndarray = field(init=False, repr=False)
    #: bool[S, 2]: modes 2 and 3 active at each step, by ``rule`` over the whole sweep
    active: np.ndarray = field(init=False, repr=False)

    #: float[S, 2]: the rule's score of modes 2 and 3 at each step (what it cuts)
    score: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.active = self.rule.active_steps(self.result)
        self.score = self.rule.score(self.result)
        self.table_nm = phase_table(self.orbit_nm)

    def steps(self) -> list[Step]:
        r = self.result
        return [Step(i, int(r.direction[i]), float(r.omega[i])) for i in range(r.n_steps)]


def phase_table(orbit_nm: np.ndarray) -> np.ndarray:
    """float32[S, TABLE + 1]: orbits (float[S, N] at phases j / N) resampled band-limited
    (by FFT) onto TABLE phases, each phase-0 point repeated at the end: what a player
    reads its step buffers from (:func:`step_signal`)."""
    tab = resample(np.asarray(orbit_nm, dtype=np.float64), TABLE, axis=1).astype(np.float32)
    return np.concatenate([tab, tab[:, :1]], axis=1)


def plan_omegas(params: SimParams, plan: m.SweepPlan) -> np.ndarray:
    """The drive frequencies (Omega) of ``plan``, ascending, for these parameters' f0."""
    f0 = params.f0_hz
    return sweep_omegas(plan.start_hz / f0, plan.stop_hz / f0, plan.step_hz / f0)


def plan_steps(params: SimParams, plan: m.SweepPlan) -> int:
    """The steps of ``plan``, both directions counted: the one count of them (the check
    before anything is computed, the orbits' progress, the table), made as
    :func:`plan_omegas` makes its frequencies."""
    f0 = params.f0_hz
    n = sweep_count(plan.start_hz / f0, plan.stop_hz / f0, plan.step_hz / f0)
    return n * (2 if plan.direction == "both" else 1)


def build_table(
    params: SimParams,
    plan: m.SweepPlan,
    points: int = 1500,
    progress: Callable[[int], None] | None = None,
    rule: TruthRule | None = None,
    adc: AdcConfig | None = None,
    workers: int = 1,
) -> SweepTable:
    """Compute the steady orbits of ``plan`` (the slow part of start-up) and, given the
    acquisition ``adc``, the transient after every step for its dwell
    (:func:`table_transients`). progress is called with 1 after every step's orbit and
    again after every step's transient: :func:`build_work` steps in all."""
    omegas = plan_omegas(params, plan)
    result = run_sweep(params, omegas, plan.direction, points, progress=progress)
    orbit = (result.u * result.nm_per_unit).astype(np.float32)
    table = SweepTable(result, orbit, rule or default_rule())
    if adc is not None:
        table.transients = table_transients(table, adc, plan, progress, workers)
    return table


def build_work(params: SimParams, plan: m.SweepPlan, transients: bool) -> int:
    """The progress units :func:`build_table` counts: one an orbit, one a transient."""
    return plan_steps(params, plan) * (2 if transients else 1)


def transient_tolerance_nm(adc: AdcConfig) -> float:
    """How close the motion must stay to its steady orbit to count as settled: half an
    ADC step, so what the player leaves out is below what the ADC resolves."""
    return 0.5 * adc.volts_per_lsb * adc.nm_per_volt


def played_hz(table: SweepTable, adc: AdcConfig) -> np.ndarray:
    """float64[S]: the drive frequency each step of ``table`` really plays under ``adc``
    (P fs / L of its cycle, as :meth:`FpgaEmulator.frequency_hz` says)."""
    fs, f0 = adc.sample_rate_hz, table.result.f0_hz
    cycles = [cycle(fs / (w * f0)) for w in table.result.omega]
    return np.array([P * fs / L for P, L in cycles])


def dwell_periods(table: SweepTable, adc: AdcConfig, plan: m.SweepPlan) -> np.ndarray:
    """float64[S]: the drive periods each step of ``table`` dwells under ``adc``."""
    n = chunks_per_step(adc, plan) * adc.chunk_samples
    return n * played_hz(table, adc) / adc.sample_rate_hz


def table_transients(
    table: SweepTable,
    adc: AdcConfig,
    plan: m.SweepPlan,
    progress: Callable[[int], None] | None = None,
    workers: int = 1,
) -> tr.SweepTransients:
    """Every step's transient as ``adc`` plays ``plan`` (its dwell, its ADC step), on
    ``workers`` threads."""
    return tr.compute_transients(
        table.result,
        dwell_periods(table, adc, plan),
        adc.sample_rate_hz / played_hz(table, adc),
        1.0 / (adc.volts_per_lsb * adc.nm_per_volt),
        transient_tolerance_nm(adc),
        plan.repeats,
        progress,
        workers,
    )


def cycle(samples_per_period: float, max_len: int = MAX_CYCLE) -> tuple[int, int]:
    """(P, L): P whole periods in L whole samples, P / L nearest 1 / samples_per_period
    with L <= max_len (and P, L coprime, so the buffer holds every phase k / L once)."""
    if not 2 <= samples_per_period <= max_len:
        raise ValueError(f"{samples_per_period} samples a period: outside 2..{max_len}")
    p = np.arange(1, int(max_len // samples_per_period) + 1)
    length = np.maximum(np.rint(p * samples_per_period), 1)
    err = np.abs(p / length - 1 / samples_per_period)
    best = int(np.argmin(err))  # the smallest P of the best error: argmin takes the first
    P, L = int(p[best]), int(length[best])
    g = math.gcd(P, L)
    return P // g, L // g


@dataclass(frozen=True)
class StepSignal:
    """One step's clean signal: ``P`` drive periods in ``counts`` (float32[L], ADC counts
    before noise and rounding; sample k at drive phase 2 pi (k P mod L) / L)."""

    P: int
    counts: np.ndarray

    @property
    def L(self) -> int:  # noqa: N802 (the period count's partner, as in P / L)
        return self.counts.shape[0]

    def position_at(self, phase_fraction: float) -> int:
        """The sample whose drive phase is nearest ``phase_fraction`` (of a period)."""
        k = round(phase_fraction * self.L) % self.L
        return k * pow(self.P, -1, self.L) % self.L if self.L > 1 else 0

    def phase_at(self, pos: int) -> float:
        """Drive phase of sample ``pos``, as a fraction of a period in [0, 1)."""
        return (pos * self.P % self.L) / self.L

    def hz(self, sample_rate_hz: float) -> float:
        """The drive frequency it plays: P periods in L samples."""
        return self.P * sample_rate_hz / self.L

    def samples_into_period(self, phase_fraction: float) -> int:
        """The sample nearest ``phase_fraction`` of a period after the period's start:
        where a transient that begins at phase 0 is read from, begun at that phase."""
        return round(phase_fraction * self.L / self.P)


def step_signal(table_counts: np.ndarray, samples_per_period: float) -> StepSignal:
    """The periodic buffer of one orbit (``table_counts``: float32[TABLE + 1], its phase-0
    point repeated), read with linear interpolation at every sample's phase."""
    P, L = cycle(samples_per_period)
    frac = (np.arange(L, dtype=np.int64) * P % L) / L * TABLE
    j = np.minimum(frac.astype(np.int64), TABLE - 1)
    a = table_counts[j].astype(np.float64)
    counts = a + (frac - j) * (table_counts[j + 1] - a)
    return StepSignal(P, counts.astype(np.float32))


@nb.njit(cache=True, nogil=True)
def _synth(clean, pos, noise, noise_offset, ring, scale, lo, hi, out):
    """out[i] = round(clip(clean[(pos + i) % L] + ring[i] * scale + noise[noise_offset +
    i], lo, hi)), in ADC counts (lo, hi: float32); ``ring`` (int16, a transient's
    deviation, ``scale`` counts a unit) covers out's first len(ring) samples, none when
    empty. Returns the position after the last sample.

    No modulo and no branch inside the loops, a contiguous run of the buffer at a time,
    and the rounding as a truncation of a positive float32: each run vectorises
    (measured here: 0.04 ms a 262 144-sample chunk, 12x a float floor and an int clip;
    0.06 ms with a transient added).
    """
    n = out.shape[0]
    L = clean.shape[0]
    m = min(n, ring.shape[0])
    shift = np.float32(0.5) - lo  # clip(v) - lo + 0.5 >= 0.5: truncation is rounding
    base = np.int32(lo)
    k = np.float32(scale)
    i = 0
    while i < n:
        run = min((m if i < m else n) - i, L - pos)  # ends where the buffer or ring does
        c = clean[pos : pos + run]
        z = noise[noise_offset + i : noise_offset + i + run]
        o = out[i : i + run]
        if i < m:
            e = ring[i : i + run]
            for j in range(run):
                v = min(max(c[j] + z[j] + k * np.float32(e[j]), lo), hi)
                o[j] = np.int32(v + shift) + base
        else:
            for j in range(run):
                v = min(max(c[j] + z[j], lo), hi)
                o[j] = np.int32(v + shift) + base
        i += run
        pos += run
        if pos == L:
            pos = 0
    return pos


#: what :func:`_synth` adds when nothing rings
_NO_RING = np.zeros(0, np.int16)


def whole_chunks(adc: AdcConfig, seconds: float) -> int:
    """Whole chunks that ``seconds`` of dwell take, at least one (OverflowError for a
    dwell no clock reaches)."""
    return max(1, math.ceil(seconds * adc.sample_rate_hz / adc.chunk_samples))


def chunks_per_step(adc: AdcConfig, plan: m.SweepPlan) -> int:
    """Whole chunks a step dwells."""
    return whole_chunks(adc, plan.dwell_s)


#: drive frequencies a sweep may use, as multiples of the first free resonance f0: the
#: model is this cantilever's three modes around f0 (the paper sweeps 0.97-1.07 f0);
#: far from it the orbits say nothing about a real one
DRIVE_RANGE_F0 = (0.5, 2.0)
#: samples a drive period at least: well above Nyquist, so that the featurizer's
#: 31-sample derivative sees a period as many of its windows
MIN_SAMPLES_PER_PERIOD = 100


def step_bytes(points: int, cycle_samples: int) -> int:
    """Memory one step of a sweep holds: its orbit (q, qdot of three modes, u, udot at
    float64, ``points`` a period), the emulator's tables of it, and its cycle buffer."""
    return points * 8 * 8 + (TABLE + 1) * 4 * 2 + points * 4 + cycle_samples * 4


def check_sweep(
    params: SimParams,
    adc: AdcConfig,
    plan: m.SweepPlan,
    budget_bytes: int,
    transients: bool = False,
) -> int:
    """Refuse, before any orbit is computed, a sweep this instrument cannot play: the
    ValueError names the field. Frequencies within :data:`DRIVE_RANGE_F0` of f0 and at
    least :data:`MIN_SAMPLES_PER_PERIOD` samples a period, a dwell a clock reaches, and
    no more steps than ``budget_bytes`` of memory hold (:func:`step_bytes`, and with
    ``transients`` each step's as if it never settled). Returns the number of steps
    (both directions)."""
    for name in ("start_hz", "stop_hz", "step_hz", "dwell_s"):
        v = getattr(plan, name)
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"{name} = {v}: must be a finite number above 0")
    f0, fs = params.f0_hz, adc.sample_rate_hz
    lo, hi = DRIVE_RANGE_F0[0] * f0, min(DRIVE_RANGE_F0[1] * f0, fs / MIN_SAMPLES_PER_PERIOD)
    for name in ("start_hz", "stop_hz"):
        v = getattr(plan, name)
        if not lo <= v <= hi:
            raise ValueError(
                f"{name} = {v:.6g} Hz: outside {lo:.6g}..{hi:.6g} Hz (this cantilever's "
                f"f0 = {f0:.6g} Hz, {DRIVE_RANGE_F0[0]}-{DRIVE_RANGE_F0[1]} f0, and "
                f"{MIN_SAMPLES_PER_PERIOD} samples a period at {fs:.6g} S/s)"
            )
    if plan.stop_hz <= plan.start_hz:
        raise ValueError(f"stop_hz = {plan.stop_hz:.6g}: must be above start_hz")
    n = plan_steps(params, plan)
    repeat = 2 if plan.direction == "both" else 1
    need = n * step_bytes(adc.orbit_points, 0)  # n may be 1e12: judge it before any loop
    if need <= budget_bytes:
        omegas = plan_omegas(params, plan)
        cycles = [cycle(fs / (float(o) * f0))[1] for o in omegas]
        need = repeat * sum(step_bytes(adc.orbit_points, c) for c in cycles)
        if transients and need <= budget_bytes:
            need += repeat * sum(_ring_bytes(adc, plan, fs / (float(o) * f0)) for o in omegas)
    if need > budget_bytes:
        raise ValueError(
            f"step_hz = {plan.step_hz:.6g}: {float(n):.6g} steps would hold "
            f"{need / 2**20:.6g} MiB, "
            f"over the {budget_bytes / 2**20:.0f} MiB allowed (a larger step, a "
            "narrower range or, with transients, a shorter dwell)"
        )
    try:
        chunks_per_step(adc, plan)
    except OverflowError:
        raise ValueError(f"dwell_s = {plan.dwell_s}: more chunks than a clock counts") from None
    if chunks_per_step(adc, plan) * n * adc.chunk_samples >= 2**62:
        raise ValueError(f"dwell_s = {plan.dwell_s}: a sweep of more than 2**62 samples")
    return n


def _ring_bytes(adc: AdcConfig, plan: m.SweepPlan, samples_per_period: float) -> int:
    """The most one step's transient holds: its whole dwell (at most the longest
    transient), two periods more, int16 a sample."""
    chunk = adc.chunk_samples / samples_per_period  # whole chunks: at most one more
    dwell = min(plan.dwell_s * adc.sample_rate_hz / samples_per_period + chunk, tr.MAX_PERIODS)
    return int((dwell + 2) * samples_per_period) * 2


def orbit_truth(r: SweepResult, s: int, active: np.ndarray, score: np.ndarray) -> dict:
    """The Truth fields of step ``s`` of sweep ``r``'s orbit (nm), with the rule's
    ``active`` and ``score`` of modes 2 and 3 there."""
    gap = r.nm_per_unit
    return {
        "omega": float(r.omega[s]),
        "rms_q_nm": [float(v * gap) for v in r.rms_q[s]],
        "ratio_q2": float(r.ratio(2)[s]),
        "ratio_q3": float(r.ratio(3)[s]),
        "amplitude_nm": float(r.amplitude[s] * gap),
        "min_gap_nm": float(r.min_gap[s] * gap),
        "indentation_nm": float(r.indentation[s] * gap),
        "period": int(r.period[s]),
        "mode2_active": bool(active[0]),
        "mode3_active": bool(active[1]),
        "score_q2": float(score[0]),
        "score_q3": float(score[1]),
    }


#: (buffer, its position, ring, scale, first sample, end): what one part of a chunk plays
Segment = tuple[StepSignal, int, np.ndarray, float, int, int]


class Digitiser:
    """The acquisition every player shares: the run's noise (a table of Gaussian samples
    drawn from its seed, read from an offset drawn a chunk), the ADC's range and
    rounding, and a chunk's frame written in place and sealed."""

    def __init__(self, adc: AdcConfig, params: SimParams, seed: int | None) -> None:
        self.adc = adc
        if adc.snr_db is None:
            sigma = 0.0
        else:
            sigma = params.gap_nm / math.sqrt(2) / 10 ** (adc.snr_db / 20)
        self.noise_rms_nm = sigma
        self.seed = seed if seed is not None else (adc.seed or 0)
        rng = np.random.default_rng(self.seed)
        self.counts_per_nm = 1.0 / (adc.volts_per_lsb * adc.nm_per_volt)
        n = adc.chunk_samples
        # in ADC counts, so a sample is a read, an add and a rounding
        if sigma > 0:
            size = max(NOISE_TABLE, 2 * n)
            self._noise = (rng.standard_normal(size) * (sigma * self.counts_per_nm)).astype(
                np.float32
            )
        else:
            self._noise = np.zeros(n, dtype=np.float32)
        self._rng = rng
        self._clip = (
            np.float32(-(2 ** (adc.adc_bits - 1))),
            np.float32(2 ** (adc.adc_bits - 1) - 1),
        )
        self._y_nm = params.y * params.gap_nm
        # load the compiled kernel now, not on the clock's first chunk (~0.1 s)
        _synth(
            np.zeros(1, np.float32), 0, self._noise, 0, _NO_RING, 1.0, *self._clip,
            np.empty(1, np.int16),
        )  # fmt: skip

    def counts(self, nm: np.ndarray) -> np.ndarray:
        """float32 ADC counts of a deflection in nm."""
        return (nm * self.counts_per_nm).astype(np.float32)

    def chunk(self, segments: list[Segment], **header) -> tuple[m.RawChunk, bytearray]:
        """(the RawChunk, its sealed frame) of the next chunk: each segment (sig, at,
        ring, scale, start, stop) writes samples start .. stop, ``sig`` read from
        position ``at`` and ``ring * scale`` counts added over its first samples, with
        the noise and the rounding; ``header`` the chunk's own fields (seq, times,
        drive)."""
        adc = self.adc
        n = adc.chunk_samples
        chunk = m.RawChunk.make(
            n_samples=n,
            sample_rate_hz=adc.sample_rate_hz,
            adc_bits=adc.adc_bits,
            volts_per_lsb=adc.volts_per_lsb,
            nm_per_volt=adc.nm_per_volt,
            drive_amplitude_nm=self._y_nm,
            **header,
        )
        buf, views = m.frame(chunk, {"samples": (n,)})
        noise_at = int(self._rng.integers(0, self._noise.shape[0] - n + 1))
        out = views["samples"]
        for sig, at, ring, scale, a, b in segments:
            _synth(sig.counts, at, self._noise, noise_at + a, ring, scale, *self._clip, out[a:b])
        return chunk, m.seal(buf)


#: (key name, message, payload): what fpga_sim publishes for one chunk
Frame = tuple[str, m.Message, bytes | bytearray]
#: a frame with a raw chunk's samples decoded (None for the others)
Decoded = tuple[str, m.Message, dict[str, np.ndarray] | None]


def with_samples(frames: list[Frame]) -> list[Decoded]:
    """``frames`` with each raw chunk's samples as an array (tests, offline use)."""
    return [
        (name, msg, m.decode(payload).arrays if name == keys.RAW else None)
        for name, msg, payload in frames
    ]


class FpgaEmulator:
    """Plays a sweep table as raw chunks. Pure: time comes in, messages go out.

    The source of the pipeline (:data:`afm_core.pipeline.FPGA_SIM`), not a
    :class:`afm_core.node.Node`: it has no input, one emulator plays one run, and it
    writes each chunk's frame in place (no copy on the way to the wire), so its service
    owns the clock and the control queryable and asks it for :meth:`frames` when a
    chunk is due.

    :meth:`frames` returns the (key name, message, payload) triples to publish for the
    next chunk: a Truth first when a sweep step begins, then the RawChunk, its frame
    written in place and sealed; an empty list once the plan's repeats are done.
    :meth:`skip` is an overrun: the ADC's samples of whole chunks that were never handed
    over; the next chunk says how many (``overrun_samples``) and starts after them.
    """

    STAGE: ClassVar[Stage] = FPGA_SIM

    def __init__(
        self,
        table: SweepTable,
        adc: AdcConfig,
        plan: m.SweepPlan,
        instrument: str,
        run_id: str,
        seed: int | None = None,
    ) -> None:
        self.table, self.adc, self.plan = table, adc, plan
        self.instrument, self.run_id = instrument, run_id
        self._steps = table.steps()
        self._chunks_per_step = chunks_per_step(adc, plan)
        self.adc_side = Digitiser(adc, table.result.params, seed)
        self.seed, self.noise_rms_nm = self.adc_side.seed, self.adc_side.noise_rms_nm
        tab = self.adc_side.counts(table.table_nm)
        fs = adc.sample_rate_hz
        f0 = table.result.f0_hz
        self._signals = [step_signal(tab[st.index], fs / (st.omega * f0)) for st in self._steps]
        self._phase = 0.0  # drive phase at the next sample, fraction of a period
        self._at = 0  # position in the current step's buffer
        self._phase_first = 0.0  # drive phase at the step's first sample
        self._transients = table.transients
        if self._transients is not None:
            want = dwell_periods(table, adc, plan)
            if not np.allclose(np.rint(want), self._transients.dwell_periods):
                raise ValueError("the table's transients were computed for another dwell")
        self.sample = 0  # index of the next sample since run start
        self.chunk = 0  # chunks handed over (the raw seq)
        self.repeat = 0
        self.overrun_samples = 0  # samples never handed over, this run
        self._lost = 0  # overrun samples since the last chunk handed over
        self._pos = 0  # position in self._steps
        self._left = self._chunks_per_step
        self._step_first = 0
        self._truth_seq = 0
        self._step_count = 0
        self._truth_due = True

    @property
    def phase(self) -> float:
        """Drive phase at the next sample, rad in [0, 2 pi)."""
        return 2 * math.pi * self._phase

    @property
    def chunks_per_step(self) -> int:
        return self._chunks_per_step

    @property
    def done(self) -> bool:
        return self.plan.repeats > 0 and self.repeat >= self.plan.repeats

    def cycle_samples(self, step: int) -> int:
        """L, the length of a step's periodic buffer, samples."""
        return self._signals[step].L

    def frequency_hz(self, step: int | None = None) -> float:
        """The drive frequency a step really plays (P fs / L), Hz."""
        return self._signals[self._pos if step is None else step].hz(self.adc.sample_rate_hz)

    def _truth(self, step: Step, t_ns: int) -> m.Truth:
        i = step.index
        truth = m.Truth.make(
            instrument=self.instrument,
            run_id=self.run_id,
            seq=self._truth_seq,
            t_ns=t_ns,
            step=self._step_count,
            direction=step.direction,
            repeat=self.repeat,
            first_sample=self._step_first,
            n_samples=self._chunks_per_step * self.adc.chunk_samples,
            drive_frequency_hz=self.frequency_hz(),
            **orbit_truth(self.table.result, i, self.table.active[i], self.table.score[i]),
            rule=self.table.rule.describe(),
            transient_samples=self.transient_samples(),
            settles=(t := self.ringing()) is None or t.settles,
        )
        self._truth_seq += 1
        return truth

    def _advance(self) -> None:
        """One chunk's worth of samples has passed: the drive phase, the step schedule."""
        n = self.adc.chunk_samples
        sig = self._signals[self._pos]
        self._at = (self._at + n) % sig.L
        self._phase = sig.phase_at(self._at)
        self.sample += n
        self._left -= 1
        if self._left == 0:
            self._left = self._chunks_per_step
            self._step_count += 1
            self._step_first = self.sample
            self._truth_due = True
            self._pos += 1
            if self._pos == len(self._steps):
                self._pos = 0
                self.repeat += 1
            self._at = self._signals[self._pos].position_at(self._phase)
            self._phase = self._signals[self._pos].phase_at(self._at)
            self._phase_first = self._phase

    def ringing(self) -> tr.Transient | None:
        """The transient of the step being played (None: its steady orbit throughout)."""
        if self._transients is None:
            return None
        t = self._transients.of(self._pos, self.repeat)
        return t if t is not None and t.periods > 0 else None

    def _ring_offset(self) -> int:
        """The transient's sample at the step's first: the one nearest its drive phase
        (the transient counts from a step at phase 0)."""
        sig = self._signals[self._pos]
        return sig.samples_into_period(self._phase_first)

    def transient_samples(self) -> int:
        """Samples from the current step's first until its motion settles (all of them
        when it never does)."""
        t = self.ringing()
        n = self._chunks_per_step * self.adc.chunk_samples
        if t is None:
            return 0
        if not t.settles:
            return n
        return min(n, max(0, t.samples.size - self._ring_offset()))

    def skip(self, chunks: int) -> None:
        """An overrun: ``chunks`` chunks of samples taken and never handed over."""
        for _ in range(chunks):
            if self.done:
                return
            self._lost += self.adc.chunk_samples
            self.overrun_samples += self.adc.chunk_samples
            self._advance()

    def frames(self, t_ns: int) -> list[Frame]:
        """The messages of the next chunk (publish time ``t_ns``), encoded."""
        if self.done:
            return []
        out: list[Frame] = []
        step = self._steps[self._pos]
        if self._truth_due:
            truth = self._truth(step, t_ns)
            out.append((keys.TRUTH, truth, m.encode(truth)))
            self._truth_due = False
        ring, scale = _NO_RING, 1.0
        if (t := self.ringing()) is not None:
            at = self._ring_offset() + self.sample - self._step_first
            ring, scale = t.samples[at : at + self.adc.chunk_samples], t.scale
        n = self.adc.chunk_samples
        chunk, payload = self.adc_side.chunk(
            [(self._signals[self._pos], self._at, ring, scale, 0, n)],
            instrument=self.instrument,
            run_id=self.run_id,
            seq=self.chunk,
            t_ns=t_ns,
            first_sample=self.sample,
            drive_frequency_hz=self.frequency_hz(),  # exactly what is synthesised
            drive_phase_rad=self.phase,
            sweep_step=self._step_count,
            overrun_samples=self._lost,
        )
        out.append((keys.RAW, chunk, payload))
        self.chunk += 1
        self._lost = 0
        self._advance()
        return out

    def step(self, t_ns: int) -> list[Decoded]:
        """:meth:`frames` with each raw chunk's samples as an array (tests, offline use)."""
        return with_samples(self.frames(t_ns))
