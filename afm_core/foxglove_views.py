"""What the Foxglove bridge shows: the instrument's messages reduced to a few thousand
points a second a person can watch. Pure: no I/O, no clock (times come with the calls).

Four views, each a pydantic model (its JSON Schema is the Foxglove channel's schema);
the live bridge shows the first three, a recording holds all four (:class:`Previews`):

- :class:`DeflectionEnvelope`: the raw deflection as a min/max envelope, one point per
  ``1 / buckets_per_s`` of *sample* time (default 1 ms: 2000 numbers a second, min and
  max, where every chunk is given to it). Min/max, not plain decimation: at 250 MS/s a
  166 kHz oscillation decimated to 1 kHz is aliased into points that fall anywhere
  between its extremes, while min and max of each bucket are the oscillation's envelope:
  the amplitude, and the deepest deflection (how hard the tip taps) exactly, whatever
  the decimation.
- :class:`FrequencyResponse`: per-period amplitude, minimum and harmonics averaged over
  the periods of one drive frequency, at most ``points_per_s`` points a second of sample
  time (and one point per sweep step at least: a point never mixes two drive
  frequencies). Plotted against ``drive_frequency_hz`` it is the live frequency response
  of the sweep.
- :class:`ModeFlagsView`: the last window of each Modes batch, flattened (mode 2 and 3
  probability and flag of the alert source, every source's probability).
- :class:`Orbit`: one window the model read, or the period it forecast: u and u-dot
  against drive phase (recordings only: ``windows`` and ``pred`` are not the bridge's).

And, live only, :class:`ScanMaps`: per-pixel maps of a scanned sample (amplitude, 6th
and 17th harmonic, drive frequency, the truth's mode 2) from the truth and the periods,
drawn as rgb8 images (:func:`draw`) with a :class:`MapLegend` of their ranges.

Input that cannot be shown (NaN, a sample rate that would make a bucket per sample, a
time that does not fit a log time) raises :class:`afm_core.messages.MessageError` with a
short reason the bridge counts; the view's state is left as it was.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from afm_core import keys
from afm_core import messages as m

#: the sources ``both`` combines (as ``afm_core.inference.BOTH``; not imported from
#: there: that module loads torch, which the bridge does without)
BOTH = ("qrnn", "harmonic")
#: most points one message may make: more is a forged or misconfigured stream, refused
MAX_POINTS_PER_MESSAGE = 1024
_MAX_NS = (1 << 63) - 1
_MAX_SAMPLE = m.MAX_SAMPLE  # a sample index past this is forged (messages.py)


def _f(description: str, **kw: Any) -> Any:
    return Field(description=description, **kw)


class View(BaseModel):
    """A point of a view (frozen; NaN and infinity are refused, never sent as JSON)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    SCHEMA: ClassVar[str] = ""

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """The model's JSON Schema, titled with the view's schema name (Foxglove shows
        the title as the channel's schema)."""
        return {**cls.model_json_schema(), "title": cls.SCHEMA}


class DeflectionEnvelope(View):
    """Min, max and mean of the deflection over one bucket of sample time."""

    SCHEMA: ClassVar[str] = "afm.view.DeflectionEnvelope"

    run_id: Annotated[str, _f("Run the samples belong to")]
    t_s: Annotated[float, _f("Start of the bucket, s of sample time since run start")]
    duration_s: Annotated[float, _f("Length of the bucket, s", gt=0)]
    min_nm: Annotated[float, _f("Smallest deflection in the bucket, nm")]
    max_nm: Annotated[float, _f("Largest deflection in the bucket, nm")]
    mean_nm: Annotated[float, _f("Mean deflection over the samples seen, nm")]
    samples: Annotated[int, _f("Samples seen in the bucket", gt=0)]
    coverage: Annotated[
        float,
        _f(
            "Share of the bucket's samples seen (below 1: chunks lost, thinned by the "
            "bridge, or the bucket cut short by a run change)",
            gt=0,
            le=1,
        ),
    ]
    drive_frequency_hz: Annotated[float, _f("Drive frequency of the bucket's last chunk, Hz")]


class FrequencyResponse(View):
    """Per-period scalars averaged over consecutive periods of one drive frequency."""

    SCHEMA: ClassVar[str] = "afm.view.FrequencyResponse"

    run_id: Annotated[str, _f("Run the periods belong to")]
    drive_frequency_hz: Annotated[float, _f("Mean drive frequency of the periods averaged, Hz")]
    t_s: Annotated[float, _f("Start of the first period averaged, s of sample time")]
    periods: Annotated[int, _f("Periods averaged", gt=0)]
    first_period_index: Annotated[int, _f("period_index of the first of them")]
    amplitude_nm: Annotated[float, _f("Mean amplitude (max u - min u) / 2, nm")]
    min_deflection_nm: Annotated[float, _f("Mean of each period's minimum deflection, nm")]
    mean_deflection_nm: Annotated[float, _f("Mean deflection, nm")]
    harmonics_nm: Annotated[
        dict[str, float],
        _f("Mean amplitude of u at each harmonic of the drive, nm: h<order> (h1, h6, h17...)"),
    ]


class ModeFlagsView(View):
    """The mode flags of the last window of a Modes batch, flat for plotting."""

    SCHEMA: ClassVar[str] = "afm.view.ModeFlags"

    run_id: Annotated[str, _f("Run the windows belong to")]
    period_index: Annotated[int, _f("Period index of the last window")]
    drive_frequency_hz: Annotated[float, _f("Drive frequency of the last window, Hz")]
    windows: Annotated[int, _f("Windows in the batch", ge=1)]
    mode2_source: Annotated[str, _f("What mode 2's alerts follow (a source, or both)")]
    mode2_probability: Annotated[
        float, _f("Mode 2 probability of the alert source, last window (both: the weaker)")
    ]
    mode2_active: Annotated[bool, _f("Mode 2 flag of the alert source, last window (both: and)")]
    mode2_active_share: Annotated[
        float, _f("Share of the batch's windows whose mode 2 alert-source flag is on")
    ]
    mode2_probabilities: Annotated[dict[str, float], _f("Every source's, last window")]
    mode3_source: Annotated[str, _f("What mode 3's alerts follow (a source, or both)")]
    mode3_probability: Annotated[
        float, _f("Mode 3 probability of the alert source, last window (both: the weaker)")
    ]
    mode3_active: Annotated[bool, _f("Mode 3 flag of the alert source, last window (both: and)")]
    mode3_active_share: Annotated[
        float, _f("Share of the batch's windows whose mode 3 alert-source flag is on")
    ]
    mode3_probabilities: Annotated[dict[str, float], _f("Every source's, last window")]
    forecast_nrmse: Annotated[
        float | None, _f("Forecast error of the last window (null: none yet)")
    ] = None


class Orbit(View):
    """One period's deflection and its derivative against drive phase: a window the model
    read (windows) or the period it forecast (pred). Plotted against its index (Foxglove's
    Plot panel, x axis "index" of ``u_nm``), it is the orbit as the model sees it."""

    SCHEMA: ClassVar[str] = "afm.view.Orbit"

    run_id: Annotated[str, _f("Run the period belongs to")]
    period_index: Annotated[
        int, _f("Period index since run start (pred: the forecast period, window + 1)")
    ]
    drive_frequency_hz: Annotated[float, _f("Drive frequency of the period, Hz")]
    what: Annotated[str, _f("window: what the model read; forecast: what it predicted")]
    phase_rad: Annotated[list[float], _f("Drive phase of each point, rad (0 to 2 pi)")]
    u_nm: Annotated[list[float], _f("Deflection at each phase, nm")]
    udot_nm_per_s: Annotated[list[float], _f("Its time derivative, nm/s")]


#: view schema name -> its class (what a recording's view channels may carry)
BY_SCHEMA: dict[str, type[View]] = {
    c.SCHEMA: c for c in (DeflectionEnvelope, FrequencyResponse, ModeFlagsView, Orbit)
}

#: key name -> (the view's name under it, its class): a view's topic is
#: "/" + key(instrument, key name) + "/" + view name, the same live and recorded
VIEWS: dict[str, tuple[str, type[View]]] = {
    keys.RAW: ("envelope", DeflectionEnvelope),
    keys.PERIODS: ("response", FrequencyResponse),
    keys.MODES: ("flags", ModeFlagsView),
    keys.WINDOWS: ("orbit", Orbit),
    keys.PRED: ("orbit", Orbit),
}


def view_topic(instrument: str, name: str) -> str:
    """The Foxglove topic of the view of key name ``name`` (``raw``: /afm/<i>/raw/envelope)."""
    return f"/{keys.key(instrument, name)}/{VIEWS[name][0]}"


def is_view_topic(topic: str) -> bool:
    """Whether a recorded topic is a view (a Foxglove topic, "/" first), not a Zenoh key."""
    return topic.startswith("/")


Point = tuple[int, View]  # (log time, ns since the Unix epoch; the view)


def _log_time(t_ns: float) -> int:
    if not (math.isfinite(t_ns) and 0 <= t_ns <= _MAX_NS):
        raise m.MessageError("implausible_time", f"log time {t_ns!r} ns")
    return int(t_ns)


class RateGate:
    """A token bucket: ``take(now_s)`` says whether one more item fits ``rate`` a second
    (bursts of up to ``burst`` items pass: Zenoh delivers a stream in bursts)."""

    def __init__(self, rate: float, burst: float | None = None) -> None:
        if not rate > 0:
            raise ValueError(f"rate must be > 0, not {rate}")
        self.rate = float(rate)
        self.burst = float(burst if burst is not None else max(1.0, rate / 10))
        self._tokens = self.burst
        self._t: float | None = None

    def take(self, now_s: float) -> bool:
        if self._t is not None:
            # a time that goes back (after one message stamped hours ahead, a clock
            # stepped) adds nothing and becomes the new reference: the bucket never goes
            # below empty, nor waits for that future
            dt = max(0.0, now_s - self._t)
            self._tokens = min(self.burst, self._tokens + dt * self.rate)
        self._t = now_s
        if self._tokens >= 1.0 - 1e-6:  # one exactly 1 / rate after the last passes
            self._tokens -= 1.0
            return True
        return False


class Envelope:
    """The raw deflection as min/max per bucket of ``buckets_per_s`` of sample time.

    Buckets lie on a grid of absolute sample indices (``first_sample // bucket``), so a
    bucket gathers whatever chunks of its span arrive, whatever their size; one that
    got no chunk (thinned, lost) is no point at all, one that got some says how much
    in ``coverage``. A bucket is sent when a chunk past it arrives; a new run, another
    sample rate or a chunk that goes back sends the open one and starts again.
    """

    def __init__(self, buckets_per_s: float = 1000.0) -> None:
        if not buckets_per_s > 0:
            raise ValueError(f"buckets_per_s must be > 0, not {buckets_per_s}")
        self.buckets_per_s = buckets_per_s
        self._key: tuple[str, float] | None = None  # (run id, sample rate)
        self._bucket = 1  # samples a bucket
        self._end = 0  # sample index after the last chunk taken
        self._open: dict[str, Any] | None = None  # the bucket being filled
        self._last_t = 0

    def add(self, chunk: m.RawChunk, samples: np.ndarray) -> list[Point]:
        """The buckets ``chunk`` completes. ``samples``: its int16 ADC counts."""
        fs = chunk.sample_rate_hz
        bucket = max(1, round(fs / self.buckets_per_s))
        start, n = chunk.first_sample, chunk.n_samples
        b0, b1 = start // bucket, (start + n - 1) // bucket
        if b1 - b0 + 1 > MAX_POINTS_PER_MESSAGE:
            raise m.MessageError("too_many_points", f"{b1 - b0 + 1} buckets in one chunk")
        # a chunk is published as its last sample is taken: its first was n / fs before
        _log_time(chunk.t_ns - 1e9 * n / fs)
        out: list[Point] = []
        key = (chunk.run_id, fs)
        if key != self._key or start < self._end:
            out += self.flush()
            self._key, self._bucket = key, bucket
        scale = chunk.volts_per_lsb * chunk.nm_per_volt
        starts = np.arange(b0, b1 + 1, dtype=np.int64) * bucket - start
        starts[0] = 0
        lo = np.minimum.reduceat(samples, starts) * scale
        hi = np.maximum.reduceat(samples, starts) * scale
        total = np.add.reduceat(samples, starts, dtype=np.int64) * scale
        counts = np.diff(np.append(starts, n))
        for j in range(b1 - b0 + 1):
            b = b0 + j
            if self._open is not None and self._open["b"] != b:
                out += self.flush()
            if self._open is None:
                self._open = {
                    "b": b,
                    "run": chunk.run_id,
                    "min": float(lo[j]),
                    "max": float(hi[j]),
                    "sum": float(total[j]),
                    "n": int(counts[j]),
                    # when the first sample of it seen was taken (the log time)
                    "t_ns": chunk.t_ns - round(1e9 * (start + n - max(b * bucket, start)) / fs),
                }
            else:
                o = self._open
                o["min"] = min(o["min"], float(lo[j]))
                o["max"] = max(o["max"], float(hi[j]))
                o["sum"] += float(total[j])
                o["n"] += int(counts[j])
            self._open["f"] = chunk.drive_frequency_hz
        self._end = start + n
        # the last bucket stays open unless the chunk ended it
        if self._open is not None and (self._open["b"] + 1) * bucket <= self._end:
            out += self.flush()
        return out

    def flush(self) -> list[Point]:
        """The open bucket, if any (sent as it is: its coverage says how full)."""
        o, self._open = self._open, None
        if o is None or self._key is None:
            return []
        fs, bucket = self._key[1], self._bucket
        t = max(_log_time(o["t_ns"]), self._last_t + 1)
        self._last_t = t
        point = DeflectionEnvelope(
            run_id=o["run"],
            t_s=o["b"] * bucket / fs,
            duration_s=bucket / fs,
            min_nm=o["min"],
            max_nm=o["max"],
            mean_nm=o["sum"] / o["n"],
            samples=o["n"],
            coverage=min(1.0, o["n"] / bucket),
            drive_frequency_hz=o["f"],
        )
        return [(t, point)]


class Response:
    """Per-period scalars averaged into frequency-response points: consecutive periods of
    one drive frequency within one bucket of ``1 / points_per_s`` of sample time. A
    point is sent when a period outside it arrives (another frequency, a later bucket,
    another run or producer). One drive frequency: within ``FREQ_TOLERANCE`` of the
    point's first period (the featurizer's per-period frequency wanders in its last
    digits: 164999.99998 Hz beside 165000.0; compared exactly, every period was a point).
    """

    #: relative: 0.17 Hz at 166 kHz, three orders below any sweep step
    FREQ_TOLERANCE = 1e-6

    def __init__(self, points_per_s: float = 100.0) -> None:
        if not points_per_s > 0:
            raise ValueError(f"points_per_s must be > 0, not {points_per_s}")
        self.points_per_s = points_per_s
        self._open: dict[str, Any] | None = None
        self._last_t = 0

    def add(self, msg: m.PeriodScalars, arrays: dict[str, np.ndarray]) -> list[Point]:
        """The points the periods of ``msg`` complete."""
        p = msg.n_periods
        if p == 0:
            return []
        names = ("amplitude_nm", "min_deflection_nm", "mean_deflection_nm", "harmonics_nm")
        values = {n: arrays[n].astype(np.float64) for n in names}
        freq = arrays["drive_frequency_hz"]
        start = arrays["start_sample"]
        if not (
            all(np.isfinite(v).all() for v in values.values())
            and np.isfinite(freq).all()
            and np.isfinite(start).all()
        ):
            raise m.MessageError("not_finite", "NaN or infinity in a period's scalars")
        fs = msg.sample_rate_hz
        t_ns = _log_time(msg.source_t_ns or msg.t_ns)
        bucket = np.floor(start * (self.points_per_s / fs))
        step = np.abs(np.diff(freq)) > self.FREQ_TOLERANCE * np.abs(freq[1:])
        cut = np.flatnonzero(step | (np.diff(bucket) != 0)) + 1
        edges = np.concatenate(([0], cut))
        if edges.size > MAX_POINTS_PER_MESSAGE:
            raise m.MessageError("too_many_points", f"{edges.size} points in one message")
        values["drive_frequency_hz"] = freq.astype(np.float64)
        sums = {n: np.add.reduceat(v, edges, axis=0) for n, v in values.items()}
        counts = np.diff(np.append(edges, p))
        stream = (msg.run_id, msg.producer, fs, tuple(msg.harmonic_orders))
        out: list[Point] = []
        for j, i in enumerate(edges):
            f, key = float(freq[i]), (stream, float(bucket[i]))
            o = self._open
            if o is not None and (
                o["key"] != key or abs(f - o["f"]) > self.FREQ_TOLERANCE * abs(o["f"])
            ):
                out += self.flush()
            if self._open is None:
                self._open = {
                    "key": key,
                    "f": f,
                    "orders": list(msg.harmonic_orders),
                    "run": msg.run_id,
                    "t_s": float(start[i]) / fs,
                    "first": int(arrays["period_index"][i]),
                    "n": 0,
                    "sums": dict.fromkeys(values, 0.0),
                }
            o = self._open
            o["n"] += int(counts[j])
            for n in values:
                o["sums"][n] = o["sums"][n] + sums[n][j]
            o["t_ns"] = t_ns
        return out

    def flush(self) -> list[Point]:
        """The open point, if any."""
        o, self._open = self._open, None
        if o is None:
            return []
        n, s = o["n"], o["sums"]
        t = max(o["t_ns"], self._last_t + 1)
        self._last_t = t
        point = FrequencyResponse(
            run_id=o["run"],
            drive_frequency_hz=float(s["drive_frequency_hz"]) / n,
            t_s=o["t_s"],
            periods=n,
            first_period_index=o["first"],
            amplitude_nm=float(s["amplitude_nm"]) / n,
            min_deflection_nm=float(s["min_deflection_nm"]) / n,
            mean_deflection_nm=float(s["mean_deflection_nm"]) / n,
            harmonics_nm={
                f"h{order}": float(v) / n
                for order, v in zip(o["orders"], s["harmonics_nm"], strict=True)
            },
        )
        return [(t, point)]


def _alert_flag(flags: m.ModeFlags, row: int) -> tuple[float, bool]:
    """(probability, flag) of the alert source at window ``row`` (both: the weaker, and)."""
    src = flags.alert_source
    sources = [s for s in BOTH if s in flags.probability] if src == "both" else [src]
    sources = [s for s in sources if s in flags.probability and s in flags.active]
    if not sources:
        raise m.MessageError("unknown_source", f"alert source {src!r} not among the flags")
    try:
        p = min(flags.probability[s][row] for s in sources)
        on = all(flags.active[s][row] for s in sources)
    except IndexError:
        raise m.MessageError("wrong_length", "a flag list shorter than n_windows") from None
    return p, on


def _share(flags: m.ModeFlags, n: int) -> float:
    return sum(_alert_flag(flags, r)[1] for r in range(n)) / n


def mode_flags(msg: m.Modes) -> Point:
    """The last window of a Modes batch as one flat point (log time: its publish time)."""
    last = msg.n_windows - 1
    if min(len(msg.period_index), len(msg.drive_frequency_hz)) < msg.n_windows:
        raise m.MessageError("wrong_length", "a window list shorter than n_windows")
    values: dict[str, Any] = {}
    for mode, flags in ((2, msg.mode2), (3, msg.mode3)):
        p, on = _alert_flag(flags, last)
        try:
            every = {s: v[last] for s, v in flags.probability.items()}
        except IndexError:
            raise m.MessageError("wrong_length", "a probability list too short") from None
        values |= {
            f"mode{mode}_source": flags.alert_source,
            f"mode{mode}_probability": p,
            f"mode{mode}_active": on,
            f"mode{mode}_active_share": _share(flags, msg.n_windows),
            f"mode{mode}_probabilities": every,
        }
    nrmse = msg.forecast_nrmse[last] if len(msg.forecast_nrmse) > last else None
    point = ModeFlagsView(
        run_id=msg.run_id,
        period_index=msg.period_index[last],
        drive_frequency_hz=msg.drive_frequency_hz[last],
        windows=msg.n_windows,
        forecast_nrmse=nrmse,
        **values,
    )
    return _log_time(msg.t_ns), point


def orbit(msg: m.PeriodWindows | m.Forecast, arrays: dict[str, np.ndarray], row: int = -1) -> Point:
    """Window ``row`` of a windows or forecast message as an :class:`Orbit` (log time:
    the message's publish time)."""
    forecast = isinstance(msg, m.Forecast)
    data = arrays["forecast" if forecast else "windows"]
    n = msg.n_windows
    if n == 0:
        raise m.MessageError("empty", "no window in the message")
    if msg.points_per_period > MAX_POINTS_PER_MESSAGE:
        raise m.MessageError("too_many_points", f"{msg.points_per_period} points a period")
    if data.shape[1] < 2:
        raise m.MessageError("wrong_shape", f"{data.shape[1]} channels, u and u-dot needed")
    row = row % n
    u, du = data[row, 0].astype(np.float64), data[row, 1].astype(np.float64)
    if not (np.isfinite(u).all() and np.isfinite(du).all()):
        raise m.MessageError("not_finite", "NaN or infinity in a window")
    k = msg.points_per_period
    point = Orbit(
        run_id=msg.run_id,
        period_index=int(arrays["period_index"][row]) + (1 if forecast else 0),
        drive_frequency_hz=float(arrays["drive_frequency_hz"][row]),
        what="forecast" if forecast else "window",
        phase_rad=(2 * np.pi / k * np.arange(k)).tolist(),
        u_nm=u.tolist(),
        udot_nm_per_s=du.tolist(),
    )
    return _log_time(msg.t_ns), point


class Previews:
    """The views of one instrument's recorded messages, on the live bridge's topics (and
    orbits, which the bridge does not show, beside them): what a recording shows in
    Foxglove beside its binary topics (raw, periods, windows, pred), whose frames no
    viewer decodes; and the mode flags, flat for plotting.

    ``add(key, payload)`` takes a message as recorded (its key and bytes) and returns
    ``(topic, log time, view)`` of the points it completes; a key of another kind or
    instrument gives none. Orbits are at most ``orbit_hz`` a second of log time and flags
    ``flags_hz`` (the other messages are recorded, only not previewed). A message that
    cannot be shown raises :class:`afm_core.messages.MessageError`.
    """

    def __init__(
        self,
        instrument: str,
        envelope_hz: float = 1000.0,
        response_hz: float = 100.0,
        orbit_hz: float = 10.0,
        flags_hz: float = 20.0,
    ) -> None:
        self.instrument = instrument
        self.topics = {name: view_topic(instrument, name) for name in VIEWS}
        self.envelope = Envelope(envelope_hz)
        self.response = Response(response_hz)
        self._gates = {
            name: RateGate(rate, burst=1.0)
            for name, rate in (
                (keys.WINDOWS, orbit_hz),
                (keys.PRED, orbit_hz),
                (keys.MODES, flags_hz),
            )
        }

    def add(
        self, key: str, payload: bytes | memoryview, t_ns: int | None = None
    ) -> list[tuple[str, int, View]]:
        """``t_ns``: the message's publish time where the caller has read it already
        (the recorder's peek): a message the rate gates leave out is then not decoded."""
        try:
            instrument, name = keys.name_of(key)
        except ValueError:
            return []
        if instrument != self.instrument or name not in VIEWS:
            return []
        gate = self._gates.get(name)
        if gate is not None and t_ns is not None and not gate.take(t_ns / 1e9):
            return []
        d = m.decode(payload)
        msg, topic = d.msg, self.topics[name]
        if isinstance(msg, m.RawChunk) and name == keys.RAW:
            points = self.envelope.add(msg, d.arrays["samples"])
        elif isinstance(msg, m.PeriodScalars) and name == keys.PERIODS:
            points = self.response.add(msg, d.arrays)
        elif isinstance(msg, m.Modes) and name == keys.MODES:
            points = [mode_flags(msg)] if t_ns is not None or gate.take(msg.t_ns / 1e9) else []
        elif isinstance(msg, m.PeriodWindows | m.Forecast) and name in (keys.WINDOWS, keys.PRED):
            take = msg.n_windows and (t_ns is not None or gate.take(msg.t_ns / 1e9))
            points = [orbit(msg, d.arrays)] if take else []
        else:
            raise m.MessageError("unexpected_type", f"{msg.SCHEMA} on {key}")
        return [(topic, t, v) for t, v in points]

    def flush(self) -> list[tuple[str, int, View]]:
        """The reducers' open points (at the end of a recording)."""
        return [(self.topics[keys.RAW], t, v) for t, v in self.envelope.flush()] + [
            (self.topics[keys.PERIODS], t, v) for t, v in self.response.flush()
        ]


# --- maps of a scanned sample ---------------------------------------------------------

#: columns and lines a map has at most (the bound of afm_core.sim.scan.SampleSpec)
MAX_PIXELS = m.MAX_PIXELS
#: the maps' topics: /afm/<i>/maps/<map> (a Foxglove topic; no Zenoh key is called so)
MAPS = "maps"
#: a map as drawn is at least this many screen pixels on its longer side (each pixel a
#: square block: the app's smoothing would blur a 16 x 8 map into a gradient)
MAP_SIDE = 256

#: map -> (what it shows, unit); the mode 2 map's range is 0 to 1, the others the frame's
MAP_NAMES: dict[str, tuple[str, str]] = {
    "amplitude": ("mean amplitude of the periods in the pixel", "nm"),
    "h6": ("mean amplitude of u at the 6th harmonic of the drive", "nm"),
    "h17": ("mean amplitude of u at the 17th harmonic of the drive", "nm"),
    "drive": ("drive frequency held, time-weighted over the pixel", "kHz"),
    "mode2": ("share of the pixel's time the truth had mode 2 active", "share"),
}
_FIXED = {"mode2": (0.0, 1.0)}
#: the colour of a pixel without data (no colour of the colormap)
NO_DATA = (128, 128, 128)
# viridis at 9 points, interpolated to 256 colours: dark (low) to yellow (high)
_ANCHORS = np.array(
    [
        (68, 1, 84),
        (71, 44, 122),
        (59, 81, 139),
        (44, 113, 142),
        (33, 144, 141),
        (39, 173, 129),
        (92, 200, 99),
        (170, 220, 50),
        (253, 231, 37),
    ],
    float,
)
COLORMAP = (
    np.stack(
        [np.interp(np.linspace(0, 1, 256), np.linspace(0, 1, 9), _ANCHORS[:, c]) for c in range(3)],
        axis=1,
    )
    .round()
    .astype(np.uint8)
)


def map_topic(instrument: str, name: str) -> str:
    """The Foxglove topic of map ``name`` (or ``legend``): /afm/<i>/maps/<name>."""
    return f"/{keys.key(instrument, MAPS)}/{name}"


class MapLegend(View):
    """What the map images do not say: their scale, how much of the sample they hold."""

    SCHEMA: ClassVar[str] = "afm.view.MapLegend"

    run_id: Annotated[str, _f("Run the maps belong to")]
    columns: Annotated[int, _f("Columns of the maps", ge=1)]
    lines: Annotated[int, _f("Lines of the maps", ge=1)]
    pixel_x: Annotated[int, _f("Column under the tip now (-1: none)")]
    pixel_y: Annotated[int, _f("Line under the tip now (-1: none)")]
    pixels_mapped: Annotated[int, _f("Pixels with at least one period", ge=0)]
    periods: Annotated[int, _f("Periods placed in the maps this run", ge=0)]
    scale: Annotated[int, _f("Image pixels a map pixel is wide and high", ge=1)]
    min: Annotated[dict[str, float | None], _f("Each map's value at the colormap's low end")]
    max: Annotated[dict[str, float | None], _f("Each map's value at its high end")]
    units: Annotated[dict[str, str], _f("Each map's unit")]


@dataclass(frozen=True)
class MapImage:
    """One map drawn: rgb8 rows, top line first (``data``: height x width x 3 bytes)."""

    name: str
    width: int
    height: int
    data: bytes
    low: float | None  # the value drawn at the colormap's low end (None: no data)
    high: float | None
    unit: str

    @property
    def caption(self) -> str:
        """The map and its range in words (the image's frame id)."""
        if self.low is None or self.high is None:
            return f"{self.name}: no data"
        return f"{self.name} {self.low:.4g} to {self.high:.4g} {self.unit}"


def draw(values: np.ndarray, fixed: tuple[float, float] | None = None, scale: int = 1):
    """``values`` [lines, columns] in the colormap, NaN grey, each pixel a ``scale`` x
    ``scale`` block: (rgb8 bytes, low, high). The range: ``fixed``, or the finite values'."""
    ok = np.isfinite(values)
    if fixed is not None:
        lo, hi = fixed
    elif ok.any():
        lo, hi = float(values[ok].min()), float(values[ok].max())
    else:
        lo = hi = None
    rgb = np.empty((*values.shape, 3), np.uint8)
    rgb[...] = NO_DATA
    if lo is not None and hi is not None:
        span = hi - lo
        # one value everywhere: the colormap's middle
        x = (values[ok] - lo) / span if span > 0 else np.full(int(ok.sum()), 0.5)
        rgb[ok] = COLORMAP[np.clip(np.round(x * 255), 0, 255).astype(np.intp)]
    if scale > 1:
        rgb = rgb.repeat(scale, axis=0).repeat(scale, axis=1)
    return rgb.tobytes(), lo, hi


class ScanMaps:
    """Per-pixel maps of a scanned sample, live: the compositional-contrast images of
    tapping-mode AFM (amplitude, 6th and 17th harmonic), the drive frequency held and
    the truth's mode 2, from the truth stream and the featurizer's periods.

    A truth's state lasts from its ``first_sample`` to the next truth's, and at most its
    ``n_samples`` (a pixel's samples left). A period goes to the pixel whose state its
    ``start_sample`` lies in; the last ``max_truths`` truths' spans are kept for the
    periods that come after their truth. One that comes before it (past the newest
    span) waits, at most ``max_pending`` periods in all (the oldest dropped past that).
    A pixel scanned again starts afresh: the maps show the latest frame. A new run (a
    RunStart, or a truth of another run) starts them over; the arrays are the run's
    declared pixels (or, without a RunStart, grow to the truths' pixels), never more than
    MAX_PIXELS a side: about 64 bytes a pixel, 64 MiB at 1024 x 1024.

    A truth that cannot be placed (a pixel past the run's declared ones or past
    MAX_PIXELS, a truth earlier than the last) raises :class:`MessageError` and changes
    nothing. What became of periods is in ``counts`` (``take_counts``): placed,
    unplaced (in no pixel's span, or too old), overflow (dropped waiting), other_run.
    """

    _SUMS = ("amp", "h6", "h17", "t", "drive", "m2")  # float64
    _COUNTS = ("n_amp", "n_h6", "n_h17", "visit")  # int32

    def __init__(self, max_truths: int = 1024, max_pending: int = 1 << 16) -> None:
        self.max_truths = max_truths
        self.max_pending = max_pending
        self.counts: Counter[str] = Counter()
        self._pending: deque[tuple[str, dict[str, np.ndarray]]] = deque()
        self._n_pending = 0
        self._ended: deque[str] = deque(maxlen=8)  # runs the maps went on from
        self.run_id = ""
        self.reset("")

    # --- runs -------------------------------------------------------------------------

    def reset(self, run_id: str) -> None:
        """Forget the maps; periods waiting for this run's truths stay, the others go."""
        if self.run_id and self.run_id != run_id:
            self._ended.append(self.run_id)
        self.run_id = run_id
        self.declared: tuple[int, int] | None = None  # (columns, lines) of the RunStart
        self.scan: bool | None = None  # the RunStart's config["scan"] (None: not heard)
        self.stopped = False
        self.nx = self.ny = 0  # the maps' extent
        self._a: dict[str, np.ndarray] = {}  # [cap lines, cap columns]: allocated at a pixel
        # the last max_truths truths' spans, rows first, end, x, y, visit, in [lo, hi)
        self._sp = np.zeros((5, 2 * self.max_truths), np.int64)
        self._lo = self._hi = 0
        self._open: tuple[int, int, int, int, float, bool] | None = None
        self._last_first = -1
        self._visits = 0
        self.pixel: tuple[int, int] | None = None  # under the tip
        self.periods = 0
        self.dirty = False
        keep: deque[tuple[str, dict[str, np.ndarray]]] = deque()
        for run, batch in self._pending:
            if run == run_id:
                keep.append((run, batch))
            else:
                self.counts["periods_other_run"] += batch["s"].size
                self._n_pending -= batch["s"].size
        self._pending = keep

    def start(self, msg: m.RunStart) -> None:
        """A run starts: new maps, of its declared pixels where it is a scan. Raises
        :class:`MessageError` (``bad_pixels``) on pixels no scan has; the maps then grow
        to the truths' pixels, MAX_PIXELS a side at most."""
        if msg.run_id != self.run_id:
            self.reset(msg.run_id)
        config = msg.config if isinstance(msg.config, dict) else {}
        self.scan = bool(config.get("scan", False))
        if not self.scan:
            self._a, self.nx, self.ny, self.dirty = {}, 0, 0, False
            return
        sample = config.get("sample")
        pixels = sample.get("pixels") if isinstance(sample, dict) else None
        ok = (
            isinstance(pixels, list | tuple)
            and len(pixels) == 2
            and all(type(v) is int and 1 <= v <= MAX_PIXELS for v in pixels)
        )
        if not ok:
            raise m.MessageError("bad_pixels", f"sample pixels {str(pixels)[:80]}")
        nx, ny = pixels
        self.declared = (nx, ny)
        if self._a:  # truths of this run came first: keep what fits
            self._resize(nx, ny, nx, ny)
        self._retry()

    def stop(self, msg: m.RunStop) -> None:
        """The run ends: the last truth's state ends with its samples."""
        if msg.run_id != self.run_id:
            return
        self._close(msg.samples)
        self.stopped = True
        self.dirty = self.dirty or bool(self._a)

    @property
    def is_scan(self) -> bool:
        """Whether this run scans a sample (some truth named a pixel)."""
        return bool(self._a) and self.scan is not False

    # --- truth ------------------------------------------------------------------------

    def add_truth(self, t: m.Truth) -> None:
        same = t.run_id == self.run_id
        x, y = t.pixel_x, t.pixel_y
        pix = x >= 0 and y >= 0
        if pix:
            limit = self.declared if same and self.declared else (MAX_PIXELS, MAX_PIXELS)
            if x >= limit[0] or y >= limit[1]:
                raise m.MessageError(
                    "pixel_out_of_range", f"pixel ({x}, {y}) of {limit[0]} x {limit[1]}"
                )
            if same and self.scan is False:
                raise m.MessageError("not_a_scan", f"pixel ({x}, {y}) in a run that scans none")
        if same and t.first_sample < self._last_first:
            raise m.MessageError(
                "out_of_order", f"first_sample {t.first_sample} < {self._last_first}"
            )
        if t.first_sample + t.n_samples > _MAX_SAMPLE:
            raise m.MessageError("implausible_samples", f"first_sample {t.first_sample}")
        if not same:
            self.reset(t.run_id)
        first, end = t.first_sample, t.first_sample + t.n_samples
        prev = self._open
        self._close(first)
        if self._hi > self._lo:
            last = self._hi - 1
            self._sp[1, last] = min(self._sp[1, last], first)
        visit = 0
        if pix:
            self._fit(x + 1, y + 1)
            a = self._a
            if t.cause == "pixel" or prev is None or (prev[2], prev[3]) != (x, y):
                self._visits += 1
                for name in (*self._SUMS, *self._COUNTS):
                    a[name][y, x] = 0
                a["visit"][y, x] = self._visits
            visit = int(a["visit"][y, x])
            self._open = (first, end, x, y, t.drive_frequency_hz, t.mode2_active)
            self.pixel = (x, y)
            self.dirty = True
        else:
            self.pixel = None
        self._push((first, end, x if pix else -1, y if pix else -1, visit))
        self._last_first = first
        self._retry()

    def _push(self, row: tuple[int, int, int, int, int]) -> None:
        if self._hi == self._sp.shape[1]:  # the end of the buffer: the newest to the front
            keep = self.max_truths - 1
            self._sp[:, :keep] = self._sp[:, self._hi - keep : self._hi]
            self._lo, self._hi = 0, keep
        self._sp[:, self._hi] = row
        self._hi += 1
        self._lo = max(self._lo, self._hi - self.max_truths)

    def _close(self, at: int) -> None:
        """Credit the open truth's state up to sample ``at`` to its pixel."""
        o, self._open = self._open, None
        if o is None:
            return
        first, end, x, y, f, mode2 = o
        d = float(max(0, min(end, at) - first))
        a = self._a
        a["t"][y, x] += d
        a["drive"][y, x] += d * f
        a["m2"][y, x] += d * mode2

    def _fit(self, nx: int, ny: int) -> None:
        """Make the maps cover ``nx`` columns and ``ny`` lines (checked against the limit)."""
        if self.declared is not None:
            cx, cy = self.declared
            if not self._a:
                self._resize(cx, cy, cx, cy)
            return
        nx, ny = max(nx, self.nx), max(ny, self.ny)
        cy, cx = self._a["t"].shape if self._a else (0, 0)
        if nx > cx or ny > cy:

            def grown(n: int, cap: int) -> int:
                return cap if n <= cap else min(MAX_PIXELS, max(16, 1 << (n - 1).bit_length()))

            self._resize(nx, ny, grown(nx, cx), grown(ny, cy))
        else:
            self.nx, self.ny = nx, ny

    def _resize(self, nx: int, ny: int, cap_x: int, cap_y: int) -> None:
        old = self._a
        new = {n: np.zeros((cap_y, cap_x), np.float64) for n in self._SUMS}
        new |= {n: np.zeros((cap_y, cap_x), np.int32) for n in self._COUNTS}
        if old:
            h, w = min(cap_y, old["t"].shape[0]), min(cap_x, old["t"].shape[1])
            for n, arr in new.items():
                arr[:h, :w] = old[n][:h, :w]
        self._a = new
        self.nx, self.ny = nx, ny
        if self._open is not None and not (self._open[2] < nx and self._open[3] < ny):
            self._open = None

    # --- periods ----------------------------------------------------------------------

    def add_periods(self, msg: m.PeriodScalars, arrays: dict[str, np.ndarray]) -> None:
        """Place the periods of ``msg`` (NaN values are left out of their map)."""
        p = msg.n_periods
        if p == 0 or (msg.run_id == self.run_id and self.scan is False):
            return
        orders = list(msg.harmonic_orders)
        h = np.asarray(arrays["harmonics_nm"])
        if h.shape != (p, len(orders)):
            raise m.MessageError("wrong_shape", f"harmonics_nm {h.shape}, not {(p, len(orders))}")
        s = np.asarray(arrays["start_sample"], np.float64)
        if not np.isfinite(s).all():
            raise m.MessageError("not_finite", "NaN or infinity in a start_sample")
        nan = np.full(p, np.nan)

        def order(k: int) -> np.ndarray:
            return h[:, orders.index(k)].astype(np.float64) if k in orders else nan

        batch = {
            "s": s,
            "amp": np.asarray(arrays["amplitude_nm"], np.float64),
            "h6": order(6),
            "h17": order(17),
        }
        if msg.run_id == self.run_id:
            self._place(batch)
        elif msg.run_id in self._ended:  # late: its run's maps are gone
            self.counts["periods_other_run"] += p
        else:
            self._wait(msg.run_id, batch)  # its run's first truth has not come

    def _wait(self, run: str, batch: dict[str, np.ndarray]) -> None:
        self._pending.append((run, batch))
        self._n_pending += batch["s"].size
        while self._n_pending > self.max_pending:
            over = self._n_pending - self.max_pending
            r, b = self._pending[0]
            n = b["s"].size
            if n <= over:
                self._pending.popleft()
                cut = n
            else:
                self._pending[0] = (r, {k: v[over:] for k, v in b.items()})
                cut = over
            self._n_pending -= cut
            self.counts["periods_overflow"] += cut

    def _retry(self) -> None:
        """Place the waiting periods of this run that a new truth (or start) may place."""
        mine = [b for r, b in self._pending if r == self.run_id]
        if not mine:
            return
        self._pending = deque((r, b) for r, b in self._pending if r != self.run_id)
        self._n_pending = sum(b["s"].size for _, b in self._pending)
        self._place({k: np.concatenate([b[k] for b in mine]) for k in mine[0]})

    def _place(self, b: dict[str, np.ndarray]) -> None:
        s = b["s"]
        if self._hi == self._lo:
            if self.stopped:
                self.counts["periods_unplaced"] += s.size
            else:
                self._wait(self.run_id, b)
            return
        first, end, xs, ys, visits = self._sp[:, self._lo : self._hi]
        g = np.searchsorted(first, s, side="right") - 1
        gi = np.clip(g, 0, None)
        inside = (g >= 0) & (s < end[gi])
        later = ~inside & (g == first.size - 1)
        if self.stopped:
            later[:] = False
        if later.any():
            self._wait(self.run_id, {k: v[later] for k, v in b.items()})
        ok = inside & (xs[gi] >= 0)
        if ok.any():
            x, y = xs[gi[ok]], ys[gi[ok]]
            a = self._a
            fits = (x < self.nx) & (y < self.ny)  # a span of before a resize
            ok[ok] = fits
            x, y = x[fits], y[fits]
            # a later visit of the pixel began: this period is of the one before
            now = a["visit"][y, x] == visits[gi[ok]]
            ok[ok] = now
            x, y = x[now], y[now]
        n_ok = int(ok.sum())
        self.counts["periods_unplaced"] += int(s.size - n_ok - later.sum())
        if not n_ok:
            return
        cap_x = self._a["t"].shape[1]
        u, inv = np.unique(y * cap_x + x, return_inverse=True)
        inv = inv.ravel()
        for name in ("amp", "h6", "h17"):
            v = b[name][ok]
            fin = np.isfinite(v)
            self._a[name].reshape(-1)[u] += np.bincount(
                inv, weights=np.where(fin, v, 0.0), minlength=u.size
            )
            self._a[f"n_{name}"].reshape(-1)[u] += np.bincount(inv[fin], minlength=u.size).astype(
                np.int32
            )
        self.periods += n_ok
        self.counts["periods_placed"] += n_ok
        self.dirty = True

    # --- the maps ---------------------------------------------------------------------

    def take_counts(self) -> Counter[str]:
        """What became of periods since the last call."""
        out, self.counts = self.counts, Counter()
        return out

    @property
    def waiting(self) -> int:
        """Periods waiting for their pixel's truth."""
        return self._n_pending

    def maps(self) -> dict[str, np.ndarray]:
        """Each map of MAP_NAMES, float [lines, columns], NaN where there is no data
        (empty where no pixel is known). The pixel under the tip counts its state so far
        as lasting its whole ``n_samples``."""
        if not self._a:
            return {}
        a = {k: v[: self.ny, : self.nx] for k, v in self._a.items()}
        t, drive, m2 = a["t"].copy(), a["drive"].copy(), a["m2"].copy()
        if self._open is not None:
            first, end, x, y, f, mode2 = self._open
            d = float(end - first)
            t[y, x] += d
            drive[y, x] += d * f
            m2[y, x] += d * mode2
        with np.errstate(invalid="ignore", divide="ignore"):

            def mean(total: np.ndarray, n: np.ndarray) -> np.ndarray:
                return np.where(n > 0, total / np.where(n > 0, n, 1), np.nan)

            return {
                "amplitude": mean(a["amp"], a["n_amp"]),
                "h6": mean(a["h6"], a["n_h6"]),
                "h17": mean(a["h17"], a["n_h17"]),
                "drive": mean(drive / 1e3, t),
                "mode2": mean(m2, t),
            }

    def scale(self) -> int:
        """Image pixels a map pixel is wide and high (at least MAP_SIDE on the longer side)."""
        return max(1, MAP_SIDE // max(self.nx, self.ny, 1))

    def frames(self) -> tuple[list[MapImage], MapLegend | None]:
        """Every map drawn, and their legend (none before the first pixel)."""
        maps = self.maps()
        if not maps:
            return [], None
        k = self.scale()
        images = []
        for name, values in maps.items():
            data, lo, hi = draw(values, _FIXED.get(name), k)
            unit = MAP_NAMES[name][1]
            images.append(MapImage(name, self.nx * k, self.ny * k, data, lo, hi, unit))
        x, y = self.pixel or (-1, -1)
        legend = MapLegend(
            run_id=self.run_id,
            columns=self.nx,
            lines=self.ny,
            pixel_x=x,
            pixel_y=y,
            pixels_mapped=int((self._a["n_amp"][: self.ny, : self.nx] > 0).sum()),
            periods=self.periods,
            scale=k,
            min={i.name: i.low for i in images},
            max={i.name: i.high for i in images},
            units={i.name: i.unit for i in images},
        )
        return images, legend
