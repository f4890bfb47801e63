"""The featurizer node: raw chunks in, per-period scalars and thinned windows out.

Pure: no I/O, no clock (the publish time of its outputs comes with each call). Every
period of the stream is measured; only the window stream is thinned, one window every
``thin`` periods (period_index % thin == 0), and the messages say so.

Periods are cut at drive phase 0, from the drive phase and frequency each chunk carries;
a chunk that carries no phase falls back to upward crossings of the deflection's mean
with hysteresis. A gap in sequence numbers or sample indices restarts the buffer (no
period spans a gap); a malformed chunk is rejected with a reason and counted.

A chunk is never configuration: one of another run than the one followed is refused
(``other_run``) unless that run's run/start was heard or 8 of its chunks come in a row
(:class:`afm_core.streams.RunGate`); one that goes back (``out_of_order``, ``overlap``) or
jumps further ahead than the sample clock allows since the last accepted one
(``implausible``: :func:`afm_core.streams.jump_limit`) is rejected and leaves the
high-water mark as it was; a stream that keeps arriving, each chunk after the one before,
while it is rejected (the same run replayed, a forged mark that got in) is taken up again
after :data:`afm_core.streams.RESYNC_AFTER` chunks (``resyncs``).
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from afm_core import keys
from afm_core import messages as m
from afm_core.features.kernels import (
    Derivative,
    copy_counts,
    harmonic_basis,
    period_scalars,
    upward_crossings,
)
from afm_core.features.ring import RingBuffer, RingOverflowError
from afm_core.node import Node, Output
from afm_core.pipeline import FEATURIZER
from afm_core.streams import Position, Resync, jump_limit


class FeaturizerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    points_per_period: Annotated[
        int, Field(description="Points per resampled window (the model's input length)", ge=16)
    ] = 300
    thin: Annotated[
        int,
        Field(description="One window every `thin` periods (166 kHz / 100 = 1660 windows/s)", ge=1),
    ] = 100
    n_bins: Annotated[int, Field(description="Phase bins per period for scalars", ge=16)] = 128
    harmonic_orders: Annotated[list[int], Field(description="Harmonics to measure")] = [1, 2, 6, 17]
    savgol_window: Annotated[int, Field(description="Savitzky-Golay window, samples")] = 31
    savgol_order: Annotated[int, Field(description="Savitzky-Golay polynomial order")] = 5
    capacity: Annotated[int, Field(description="Ring buffer capacity, samples", ge=4096)] = (
        1 << 22  # 4 Mi samples (8 MiB): room for chunks up to about 4 M samples
    )
    hysteresis: Annotated[
        float,
        Field(
            description="Zero-crossing fallback: hysteresis as a fraction of the amplitude", gt=0
        ),
    ] = 0.1


class FeaturizerNode(Node):
    """The featurizer stage (:data:`afm_core.pipeline.FEATURIZER`): raw chunks in
    (``process``, or ``process_payload`` for one raw payload), periods and windows out."""

    STAGE = FEATURIZER
    CONFIG = FeaturizerConfig

    def __init__(
        self,
        config: FeaturizerConfig | None = None,
        on_reject: Callable[[str, str], None] | None = None,
        producer: str | None = None,
    ) -> None:
        super().__init__(on_reject)
        self.config = c = config or FeaturizerConfig()
        #: this node's name in its messages: a consumer tells a restarted featurizer
        #: (whose seq and periods count from 0 again) from loss by it
        self.producer = producer if producer is not None else uuid.uuid4().hex[:12]
        self.ring = RingBuffer(c.capacity, dtype=np.int16)  # ADC counts
        self._scale = 1.0  # nm per count of this run
        self.deriv = Derivative(c.savgol_window, c.savgol_order)
        self._basis = harmonic_basis(c.n_bins, c.harmonic_orders)
        self._describe = self.deriv.describe()
        self._margin = self.deriv.half + 3
        self._restart_state()

    # --- state -------------------------------------------------------------------
    def _restart_state(self) -> None:
        self._last_seq: int | None = None  # last accepted seq of this run
        self._expect_sample: int | None = None
        self._last_t: int = 0  # when the last accepted chunk came (the caller's t_ns)
        self._last_n: int = 1  # its samples
        self._last_late: int = 0  # ns between its publication and t_ns
        self._resync = Resync()
        self._rate: float | None = None
        self._calib: tuple[float, float] | None = None
        self._bounds: list[float] = []  # absolute positions of drive phase 0 not yet closed
        self._armed = False
        self._cut: str | None = None

    def _new_run(self, run_id: str) -> None:
        self._run = run_id
        self._restart_state()
        self._period = 0  # index of the period that the first pending boundary starts
        self.restart_seqs()

    def _restart_buffer(self, at: int) -> None:
        self.ring.reset(at)
        self._bounds = []
        self._armed = False

    # --- entry points ------------------------------------------------------------
    def take(self, name: str, payload: bytes, now_ns: int) -> list[Output]:
        if name != keys.RAW:
            raise ValueError(f"the featurizer reads raw, not {name}")
        return self.process_payload(payload, now_ns)

    def process_payload(self, payload: bytes, t_ns: int) -> list[Output]:
        """Decode and process one raw payload; malformed ones are counted, never raised."""
        self.counters["chunks_in"] += 1
        try:
            d = m.decode(payload, expect=m.RawChunk)
        except m.MessageError as exc:
            return self.reject(exc.reason, str(exc))
        return self.process_chunk(d.msg, d.arrays["samples"], t_ns)

    def process_chunk(self, chunk: m.RawChunk, samples: np.ndarray, t_ns: int) -> list[Output]:
        c = self.config
        if not self.runs.admit(chunk.run_id, chunk.seq):
            return self.reject(
                "other_run",
                f"a chunk of run {chunk.run_id!r} while {self._run!r} runs, and no run/start of it",
            )
        if chunk.run_id != self._run:
            self._new_run(chunk.run_id)
            since = self.joined(chunk.run_id, chunk.seq, "chunks")
            if chunk.seq > 0:  # a run under way: this node started (or restarted) mid-run
                self.counters["samples_before_join"] += max(chunk.first_sample - since, 0)
        calib = (chunk.volts_per_lsb, chunk.nm_per_volt)
        refused = self._refuse(chunk, calib, t_ns)
        if refused is not None:
            if not self._resync.offer(chunk.seq, (chunk.sample_rate_hz, calib)):
                return self.reject(*refused)
            self.counters["resyncs"] += 1  # a stream that kept coming: it is this run's now
            self._last_seq = self._expect_sample = self._rate = self._calib = None
        self._resync.clear()
        if chunk.n_samples > c.capacity - 4 * self._margin - 4096:
            return self.reject("too_large", f"{chunk.n_samples} samples, capacity {c.capacity}")
        length = chunk.sample_rate_hz / chunk.drive_frequency_hz  # samples a period
        if chunk.drive_phase_rad is not None and not 2 <= length < math.inf:
            return self.reject(
                "bad_frequency", f"{chunk.drive_frequency_hz} Hz: {length} samples a period"
            )
        cut = "zero_crossing" if chunk.drive_phase_rad is None else "drive_phase"
        gap = self._last_seq is not None and (
            chunk.seq != self._last_seq + 1 or chunk.first_sample != self._expect_sample
        )
        if gap:  # what the missing samples held, at this chunk's drive and sample rate
            lost = chunk.first_sample - (self._expect_sample or 0)
            periods = round(lost * chunk.drive_frequency_hz / chunk.sample_rate_hz)
            self.counters["gaps"] += 1
            self.counters["samples_lost"] += lost
            if chunk.seq == self._last_seq + 1 and lost == chunk.overrun_samples:
                # the source dropped them (its FIFO overran) and says so; a seq gap is
                # loss on the way (counted in gaps and samples_lost alone)
                self.counters["source_overruns"] += 1
                self.counters["source_overrun_samples"] += lost
            self.counters["periods_lost"] += periods
            self.counters["windows_lost"] += periods // self.config.thin
        if gap or self._last_seq is None or cut != self._cut:
            self._restart_buffer(chunk.first_sample)
        try:
            room = self.ring.reserve(chunk.n_samples)
        except RingOverflowError as exc:  # unreachable given the size check; kept honest
            return self.reject("too_large", str(exc))
        limit = 2 ** (chunk.adc_bits - 1)
        lo, hi = copy_counts(samples, room)
        if lo < -limit or hi >= limit:  # nothing committed: the next chunk finds a gap
            return self.reject(
                "out_of_range", f"counts {lo}..{hi} beyond +-{limit} ({chunk.adc_bits} bits)"
            )
        self.ring.commit(chunk.n_samples)
        self._rate, self._calib, self._cut = chunk.sample_rate_hz, calib, cut
        self._scale = chunk.volts_per_lsb * chunk.nm_per_volt
        self._last_seq = chunk.seq
        self._expect_sample = chunk.first_sample + chunk.n_samples
        self._last_t, self._last_n = t_ns, chunk.n_samples
        self._last_late = t_ns - chunk.t_ns  # how stale it was (the source's clock)
        self.counters["chunks_ok"] += 1
        self.counters["samples_in"] += chunk.n_samples
        if cut == "drive_phase":
            self._bounds.extend(self._phase_bounds(chunk))
        else:
            self._bounds.extend(self._crossing_bounds(chunk))
        return self._emit(chunk, t_ns)

    def _refuse(
        self, chunk: m.RawChunk, calib: tuple[float, float], t_ns: int
    ) -> tuple[str, str] | None:
        """Why this chunk cannot follow the last accepted one: another sample rate or
        calibration within the run, a step back, or a jump further than the sample clock
        runs in the time between them. (reason, detail), or None."""
        if self._rate is not None and chunk.sample_rate_hz != self._rate:
            return "sample_rate_change", f"{chunk.sample_rate_hz} Hz in a {self._rate} Hz run"
        if self._calib is not None and calib != self._calib:
            return "calibration_change", f"{calib} after {self._calib}"
        last, expect = self._last_seq, self._expect_sample
        if last is None or expect is None:
            return None
        if chunk.seq <= last:
            return "out_of_order", f"seq {chunk.seq} after {last}"
        if chunk.first_sample < expect:
            return "overlap", f"first sample {chunk.first_sample} before {expect}"
        limit = jump_limit(chunk.sample_rate_hz, t_ns - self._last_t, self._last_late)
        ahead = max(chunk.first_sample - expect, (chunk.seq - last - 1) * self._last_n)
        if ahead > limit:
            return "implausible", (
                f"seq {chunk.seq}, first sample {chunk.first_sample}: {ahead} samples ahead "
                f"of seq {last} after {(t_ns - self._last_t) / 1e9:.3g} s (at most {limit:.3g})"
            )
        return None

    # --- period boundaries -----------------------------------------------------------
    def _phase_bounds(self, chunk: m.RawChunk) -> np.ndarray:
        length = chunk.sample_rate_hz / chunk.drive_frequency_hz  # samples a period
        first = (-chunk.drive_phase_rad) % (2 * math.pi) / (2 * math.pi) * length
        n = math.floor((chunk.n_samples - first) / length - 1e-12) + 1
        return chunk.first_sample + first + length * np.arange(max(n, 0))

    def _crossing_bounds(self, chunk: m.RawChunk) -> np.ndarray:
        # the new samples and the one before them, so a crossing between chunks is found
        prev = 1 if len(self.ring) > chunk.n_samples else 0
        x = self.ring.view()[-chunk.n_samples - prev :].astype(np.float32)
        coarse = x[::16]
        level = float(coarse.mean())
        amp = float(np.percentile(coarse, 99) - np.percentile(coarse, 1)) / 2
        out = np.empty(chunk.n_samples // 8 + 1)
        n, self._armed = upward_crossings(x, level, self.config.hysteresis * amp, self._armed, out)
        return chunk.first_sample - prev + out[:n]

    # --- outputs ---------------------------------------------------------------------
    def _emit(self, chunk: m.RawChunk, t_ns: int) -> list[Output]:
        c = self.config
        ring = self.ring
        start, end = ring.start, ring.end
        margin = self._margin
        # a list of floats (np.float64s): fromiter reads it without numpy's type discovery
        b = np.fromiter(self._bounds, np.float64, len(self._bounds))
        # a period needs the derivative's margin on both sides inside the buffer
        usable = b[b - margin >= start]
        if usable.size < b.size:  # right after a (re)start: no room before the first period
            self.counters["periods_skipped"] += b.size - usable.size
            self._period += b.size - usable.size
        closed = usable[usable + margin <= end]
        outputs: list[Output] = []
        if closed.size >= 2:
            x = ring.view()
            rel = closed - start
            n_per = closed.size - 1
            amp, low, mean, harm = period_scalars(x, rel, c.n_bins, self._basis, self._scale)
            first = self._period
            index = np.arange(first, first + n_per, dtype=np.int64)
            freq = chunk.sample_rate_hz / np.diff(closed)
            scalars = m.PeriodScalars.make(
                **self._envelope(chunk, keys.PERIODS, t_ns),
                n_periods=n_per,
                sample_rate_hz=chunk.sample_rate_hz,
                harmonic_orders=list(c.harmonic_orders),
                cut=self._cut,
            )
            outputs.append(
                (
                    keys.PERIODS,
                    scalars,
                    {
                        "period_index": index,
                        "start_sample": closed[:-1],
                        "drive_frequency_hz": freq,
                        "amplitude_nm": amp,
                        "min_deflection_nm": low,
                        "mean_deflection_nm": mean,
                        "harmonics_nm": harm,
                    },
                )
            )
            self.counters["periods_out"] += n_per
            pick = np.arange(-first % c.thin, n_per, c.thin)  # where index % thin == 0
            if pick.size:
                wins = self.deriv.windows(
                    x,
                    rel[pick],
                    rel[pick + 1],
                    c.points_per_period,
                    chunk.sample_rate_hz,
                    self._scale,
                )
                windows = m.PeriodWindows.make(
                    **self._envelope(chunk, keys.WINDOWS, t_ns),
                    n_windows=int(pick.size),
                    points_per_period=c.points_per_period,
                    thin=c.thin,
                    derivative=self._describe,
                )
                outputs.append(
                    (
                        keys.WINDOWS,
                        windows,
                        {
                            "period_index": index[pick],
                            "start_sample": closed[pick],
                            "drive_frequency_hz": freq[pick],
                            "windows": wins,
                        },
                    )
                )
                self.counters["windows_out"] += int(pick.size)
            self._period += n_per
            usable = usable[n_per:]
        self._bounds = usable.tolist()
        keep = (usable[0] if usable.size else end) - margin - 1
        ring.consume(math.floor(keep))
        return outputs

    def _envelope(self, chunk: m.RawChunk, name: str, t_ns: int) -> dict:
        """The fields an output shares with the chunk it came from, and its own seq."""
        return dict(
            instrument=chunk.instrument,
            run_id=chunk.run_id,
            seq=self.next_seq(name),
            t_ns=t_ns,
            source_seq=chunk.seq,
            source_t_ns=chunk.t_ns,
            producer=self.producer,
        )

    def position(self) -> Position | None:
        """The last chunk accepted, for a successor (None before any)."""
        if self._run is None or self._last_seq is None or self._expect_sample is None:
            return None
        return Position(run_id=self._run, seq=self._last_seq, next_sample=self._expect_sample)
