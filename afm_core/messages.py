"""Every message ModeWatch sends: one pydantic model each, and the one codec.

Low-rate messages (run start/stop, truth, status, control, modes, alerts) are JSON: the
model's JSON, readable by any JSON client. Bulk messages (raw chunks, per-period scalars, period
windows, forecasts) are *binary frames*:

    offset 0   4 bytes   magic b"AFMB"
    offset 4   uint32 LE H, the length of the header
    offset 8   H bytes   header: the message model as UTF-8 JSON, with an ``arrays``
                         list of {name, dtype, shape, offset, nbytes}
    ...        zero padding to a multiple of 8
    data       the arrays, little-endian, C order, each at ``data + offset`` (8-aligned),
               each padded with zeros to a multiple of 8
    end - 8    uint64 LE checksum: XXH3-64 (seed 0) of every byte before it

decoded with ``numpy.frombuffer`` (no copies, no per-sample objects). The checksum makes
a frame intact or refused: a consumer that reads bytes other than those published (a
shared-memory buffer reused under it, a torn copy) finds a mismatch and counts the frame
``corrupt``; it never reads a good-looking header over another chunk's samples. XXH3
runs at ~23 GB/s here (22 us a 512 KiB chunk; zlib's CRC-32 took 180 us) and has
implementations for every language a reader of our recordings uses. Every model
carries ``schema_name`` and ``schema_version``, ``instrument``, ``run_id``, a per-key
sequence number ``seq`` and ``t_ns`` (publish time, integer ns since the Unix epoch).
Bad input raises :class:`MessageError` with a short ``reason`` that services count.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import xxhash
from pydantic import BaseModel, ConfigDict, Field, ValidationError

MAGIC = b"AFMB"
_HEAD = struct.Struct("<4sI")
_SUM = struct.Struct("<Q")
MAX_HEADER = 64 * 1024

#: the binary frame in words (what a recording's schema of a binary topic says)
FRAME_LAYOUT = """\
afm.binary-frame: one ModeWatch message, bytes as published (afm_core/messages.py).

offset 0   4 bytes   magic b"AFMB"
offset 4   uint32 LE H, the length of the header
offset 8   H bytes   header: the message model as UTF-8 JSON (JSON Schema below), with an
                     "arrays" list of {name, dtype, shape, offset, nbytes}
...        zero padding to a multiple of 8
data       the arrays, little-endian, C order, each at data + offset (8-aligned),
           each padded with zeros to a multiple of 8
end - 8    uint64 LE checksum: XXH3-64 (seed 0) of every byte before it

Decode: numpy.frombuffer(payload, dtype, count=nbytes // itemsize, offset=data + offset).
"""


class MessageError(ValueError):
    """A payload that is not a valid message; ``reason`` is a short counter name."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _f(description: str, **kw: Any) -> Any:
    return Field(description=description, **kw)


class Message(BaseModel):
    """Fields every message has."""

    # NaN or infinity in a header is malformed input, never a value.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    schema_name: Annotated[str, _f("Message type, e.g. afm.RawChunk")]
    schema_version: Annotated[int, _f("Version of that type's schema", ge=1)]
    instrument: Annotated[str, _f("Instrument name: the <instrument> of afm/<instrument>/...")]
    run_id: Annotated[str, _f("Run this message belongs to ('' outside a run)")]
    # int64: the arrays, clocks and MCAP times they go into hold no more
    seq: Annotated[int, _f("Sequence number on this key, from 0 within a run", ge=0, lt=1 << 63)]
    t_ns: Annotated[int, _f("Publish time, ns since the Unix epoch", ge=0, lt=1 << 63)]

    @classmethod
    def make(cls, **values: Any):
        """Build with this type's schema name and version filled in."""
        return cls(schema_name=cls.SCHEMA, schema_version=cls.VERSION, **values)


class ArraySpec(BaseModel):
    """Where one array lies in a binary frame."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Annotated[str, _f("Array name")]
    dtype: Annotated[str, _f("numpy dtype string, little-endian: <i2 <i8 <f4 <f8")]
    shape: Annotated[list[int], _f("Shape, C order")]
    offset: Annotated[int, _f("Byte offset from the start of the data block", ge=0)]
    nbytes: Annotated[int, _f("Length in bytes", ge=0)]


class BinaryMessage(Message):
    """A header that travels with named little-endian arrays (see the module doc)."""

    #: array name -> dtype every frame of this type must carry
    ARRAYS: ClassVar[dict[str, str]] = {}

    arrays: Annotated[list[ArraySpec], _f("The arrays that follow the header")] = []

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """The shape each array must have, from the header's own fields."""
        raise NotImplementedError


# --- the simulated FPGA ---------------------------------------------------------------


class RawChunk(BinaryMessage):
    """A block of consecutive ADC samples of the photodetector deflection.

    Array ``samples``: int16 ADC counts, n_samples of them. Deflection in nm =
    counts * volts_per_lsb * nm_per_volt. The drive phase of sample i is
    drive_phase_rad + 2 pi drive_frequency_hz i / sample_rate_hz (frequency constant
    within a chunk; phase continuous across chunks of a run).
    """

    SCHEMA: ClassVar[str] = "afm.RawChunk"
    ARRAYS: ClassVar[dict[str, str]] = {"samples": "<i2"}

    first_sample: Annotated[int, _f("Index of the first sample since run start", ge=0)]
    n_samples: Annotated[int, _f("Number of samples", gt=0)]
    sample_rate_hz: Annotated[float, _f("ADC sample rate, Hz", gt=0)]
    adc_bits: Annotated[int, _f("ADC resolution in bits (counts within +-2^(bits-1))", ge=2, le=16)]
    volts_per_lsb: Annotated[float, _f("Calibration: volts per ADC count", gt=0)]
    nm_per_volt: Annotated[float, _f("Calibration: deflection nm per volt (InvOLS)", gt=0)]
    drive_frequency_hz: Annotated[float, _f("Dither drive frequency, Hz", gt=0)]
    drive_phase_rad: Annotated[
        float | None, _f("Drive phase at the first sample, rad in [0, 2 pi); null if unknown")
    ]
    drive_amplitude_nm: Annotated[float, _f("Dither (base) amplitude, nm", ge=0)]
    sweep_step: Annotated[int, _f("Index of the sweep step this chunk belongs to (-1: none)")]
    overrun_samples: Annotated[
        int,
        _f(
            "Samples the ADC took since the previous chunk of this run that the source "
            "dropped (a FIFO overrun: it could not hand them over in time); first_sample "
            "is that much past the previous chunk's end, while seq still steps by one",
            ge=0,
        ),
    ] = 0

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {"samples": (self.n_samples,)}


class SweepPlan(BaseModel):
    """A drive-frequency sweep at constant drive amplitude."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    start_hz: Annotated[float, _f("First drive frequency, Hz", gt=0)] = 161.0e3
    stop_hz: Annotated[float, _f("Last drive frequency, Hz", gt=0)] = 177.6e3
    step_hz: Annotated[float, _f("Frequency step, Hz", gt=0)] = 166.0
    dwell_s: Annotated[float, _f("Time at each step, s (rounded up to whole chunks)", gt=0)] = 5e-3
    direction: Annotated[
        Literal["forward", "backward", "both"], _f("both: forward, then backward")
    ] = "both"
    repeats: Annotated[int, _f("Sweeps to run; 0 = until stopped", ge=0)] = 0


class RunStart(Message):
    """The envelope's opening: what the run is and how it was configured."""

    SCHEMA: ClassVar[str] = "afm.RunStart"

    software_version: Annotated[str, _f("Version of the publishing software")]
    sample_rate_hz: Annotated[float, _f("ADC sample rate, Hz", gt=0)]
    chunk_samples: Annotated[int, _f("Samples per raw chunk", gt=0)]
    config: Annotated[dict[str, Any], _f("The effective configuration, JSON")]


class RunStop(Message):
    """The envelope's close, with how the run ended and its counts."""

    SCHEMA: ClassVar[str] = "afm.RunStop"

    status: Annotated[Literal["completed", "stopped", "error"], _f("How the run ended")]
    reason: Annotated[str, _f("Why, in words")] = ""
    chunks: Annotated[int, _f("Raw chunks published in the run", ge=0)]
    samples: Annotated[int, _f("Samples the run spanned (first_sample after its last chunk)", ge=0)]
    overrun_samples: Annotated[
        int, _f("Of those, samples the source dropped (FIFO overruns)", ge=0)
    ] = 0


#: the most pixels a scanned sample has a side (and what a Truth's pixel may name)
MAX_PIXELS = 1024
#: a sample index past this is forged (centuries at 250 MS/s)
MAX_SAMPLE = 1 << 62


class Truth(Message):
    """What the simulator knows of one sweep step (simulation only; evaluation reads it)."""

    SCHEMA: ClassVar[str] = "afm.Truth"

    step: Annotated[int, _f("Sweep step index within the run", ge=0)]
    direction: Annotated[int, _f("+1 forward, -1 backward")]
    repeat: Annotated[int, _f("Which repetition of the sweep", ge=0)]
    first_sample: Annotated[
        int, _f("First sample of this step since run start", ge=0, le=MAX_SAMPLE)
    ]
    n_samples: Annotated[
        int,
        _f(
            "Samples at this step (scanning: to the pixel's end, unless a later truth "
            "begins first: a state lasts until the next truth's first_sample)",
            gt=0,
            le=MAX_SAMPLE,
        ),
    ]
    drive_frequency_hz: Annotated[float, _f("Drive frequency, Hz", gt=0)]
    omega: Annotated[float, _f("Drive frequency / f0", gt=0)]
    rms_q_nm: Annotated[list[float], _f("RMS of q1, q2, q3 about their means, nm")]
    ratio_q2: Annotated[float, _f("RMS(q2) / RMS(q1)")]
    ratio_q3: Annotated[float, _f("RMS(q3) / RMS(q1)")]
    amplitude_nm: Annotated[float, _f("(max u - min u) / 2, nm")]
    min_gap_nm: Annotated[float, _f("Smallest tip-sample gap over the orbit, nm")]
    indentation_nm: Annotated[float, _f("Indentation beyond contact onset, nm", ge=0)]
    period: Annotated[int, _f("1 period-1, k period-k, 0 not settled")]
    mode2_active: Annotated[bool, _f("Mode 2 active under the rule")]
    mode3_active: Annotated[bool, _f("Mode 3 active under the rule")]
    rule: Annotated[str, _f("The mode-activity rule used")]
    score_q2: Annotated[
        float, _f("The rule's score of mode 2 at this step, what its threshold cuts")
    ] = 0.0
    score_q3: Annotated[
        float, _f("The rule's score of mode 3 at this step, what its threshold cuts")
    ] = 0.0
    transient_samples: Annotated[
        int,
        _f(
            "Samples from first_sample on that ring after the frequency step, before the "
            "motion settles within half an ADC step of the steady orbit (0: none played)",
            ge=0,
        ),
    ] = 0
    settles: Annotated[
        bool,
        _f("False: the motion had not settled when the step ended (a long jump, period-k)"),
    ] = True
    cause: Annotated[
        Literal["sweep", "pixel", "drive", "drive_jump"],
        _f(
            "What began this state: a sweep step; while a sample is scanned, a new pixel "
            "(the material under the tip may change), a drive command one grid step away "
            "(its transient played), or further (no transient: the nearest orbit plays)"
        ),
    ] = "sweep"
    pixel_x: Annotated[
        int, _f("Scanned sample: the pixel's column (-1: no sample)", ge=-1, lt=MAX_PIXELS)
    ] = -1
    pixel_y: Annotated[
        int, _f("Scanned sample: the pixel's line (-1: no sample)", ge=-1, lt=MAX_PIXELS)
    ] = -1
    material: Annotated[
        str, _f("Scanned sample: the material under the tip (empty: no sample)")
    ] = ""


class Status(Message):
    """A service's heartbeat, every second."""

    SCHEMA: ClassVar[str] = "afm.Status"

    service: Annotated[str, _f("Service name")]
    state: Annotated[str, _f("running, idle, computing, stopping, ...")]
    uptime_s: Annotated[float, _f("Seconds since the service started", ge=0)]
    counters: Annotated[dict[str, int], _f("Monotonic counts since start (rejections by reason)")]
    rates: Annotated[dict[str, float], _f("Rates over the last interval, per second")] = {}
    gauges: Annotated[
        dict[str, float], _f("Current values, not counts: latency percentiles, queue depth")
    ] = {}


class ControlRequest(BaseModel):
    """A sweep command sent to fpga_sim's control queryable (JSON query payload)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    command: Annotated[
        Literal["start", "stop", "set_sweep", "cancel", "state"],
        _f(
            "What to do. set_sweep is answered at once: the sweep is checked, then its "
            "orbits are computed in the background (pending_sweep, pending_progress) and "
            "it is in force when they are done; cancel stops that computation"
        ),
    ]
    sweep: Annotated[SweepPlan | None, _f("The new sweep, for set_sweep")] = None


class ControlReply(BaseModel):
    """fpga_sim's answer: the state after the command, or why it was refused."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ok: Annotated[bool, _f("Whether the command was carried out")]
    state: Annotated[str, _f("running or idle")]
    run_id: Annotated[str, _f("Current or last run")]
    sweep: Annotated[SweepPlan, _f("The sweep in force")]
    error: Annotated[str | None, _f("Why the command was refused")] = None
    run_start: Annotated[
        RunStart | None,
        _f("The running run's RunStart, as published (a late joiner learns the run here)"),
    ] = None
    pending_sweep: Annotated[
        SweepPlan | None,
        _f("A sweep accepted whose orbits are being computed; in force (sweep) when done"),
    ] = None
    pending_progress: Annotated[
        float | None, _f("Fraction of the pending sweep's orbits computed", ge=0, le=1)
    ] = None
    sweep_error: Annotated[
        str | None,
        _f("Why the last accepted sweep did not come into force (cancelled, or no orbit)"),
    ] = None


class DriveRequest(BaseModel):
    """Set the drive frequency while a sample is scanned (JSON payload of a query of
    fpga_sim's drive queryable; a query without payload reads the drive and changes
    nothing)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    drive_hz: Annotated[
        float,
        _f(
            "The drive frequency, Hz: any value in the scan's range; the nearest frequency "
            "of its grid plays from the next chunk",
            gt=0,
        ),
    ]


class DriveReply(BaseModel):
    """fpga_sim's answer to a drive query: what plays, from when, and the grid."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    ok: Annotated[bool, _f("Whether the request was accepted (a read is always ok)")]
    run_id: Annotated[str, _f("The run it applies to (empty: none running)")]
    requested_hz: Annotated[float | None, _f("What was asked (null: a read)")] = None
    drive_hz: Annotated[
        float, _f("The drive frequency that plays (or will from applies_at_sample), Hz", ge=0)
    ] = 0.0
    applies_at_sample: Annotated[
        int, _f("First sample at that frequency: the next chunk's first", ge=0)
    ] = 0
    grid_hz: Annotated[float, _f("Spacing of the frequencies a scan plays, Hz", ge=0)] = 0.0
    range_hz: Annotated[list[float], _f("Lowest and highest frequency it plays, Hz")] = []
    error: Annotated[str | None, _f("Why the request was refused")] = None


# --- the featurizer -------------------------------------------------------------------


class PeriodScalars(BinaryMessage):
    """Scalars of every oscillation period completed in one raw chunk.

    Arrays (P = n_periods): period_index int64, start_sample float64 (fractional
    sample index of the period's drive phase 0), drive_frequency_hz float64,
    amplitude_nm, min_deflection_nm, mean_deflection_nm float32, and harmonics_nm
    float32 [P, len(harmonic_orders)]: the amplitude of u at those multiples of the
    drive frequency (of u-dot: multiply by 2 pi f n).
    """

    SCHEMA: ClassVar[str] = "afm.PeriodScalars"
    ARRAYS: ClassVar[dict[str, str]] = {
        "period_index": "<i8",
        "start_sample": "<f8",
        "drive_frequency_hz": "<f8",
        "amplitude_nm": "<f4",
        "min_deflection_nm": "<f4",
        "mean_deflection_nm": "<f4",
        "harmonics_nm": "<f4",
    }

    source_seq: Annotated[int, _f("seq of the raw chunk these periods completed in", ge=0)]
    source_t_ns: Annotated[
        int, _f("Publish time of that raw chunk, ns since the Unix epoch (0: unknown)", ge=0)
    ] = 0
    producer: Annotated[
        str,
        _f(
            "Which featurizer process made it (new at each start; seq and period_index "
            "count per producer); empty: unknown",
            max_length=64,
        ),
    ] = ""
    n_periods: Annotated[int, _f("Periods in this message", ge=0)]
    sample_rate_hz: Annotated[float, _f("Sample rate of the source, Hz", gt=0)]
    harmonic_orders: Annotated[list[int], _f("Orders of harmonics_nm's columns")]
    cut: Annotated[Literal["drive_phase", "zero_crossing"], _f("How periods were cut")]

    def shapes(self) -> dict[str, tuple[int, ...]]:
        p = self.n_periods
        out: dict[str, tuple[int, ...]] = {n: (p,) for n in self.ARRAYS}
        out["harmonics_nm"] = (p, len(self.harmonic_orders))
        return out


class PeriodWindows(BinaryMessage):
    """Resampled windows of every ``thin``-th period: what the model reads.

    Arrays (W = n_windows): period_index int64, start_sample float64,
    drive_frequency_hz float64, windows float32 [W, 2, points_per_period]: channel 0
    deflection u in nm, channel 1 its time derivative in nm/s, at drive phases
    2 pi j / points_per_period.
    """

    SCHEMA: ClassVar[str] = "afm.PeriodWindows"
    ARRAYS: ClassVar[dict[str, str]] = {
        "period_index": "<i8",
        "start_sample": "<f8",
        "drive_frequency_hz": "<f8",
        "windows": "<f4",
    }

    source_seq: Annotated[int, _f("seq of the raw chunk these periods completed in", ge=0)]
    source_t_ns: Annotated[
        int, _f("Publish time of that raw chunk, ns since the Unix epoch (0: unknown)", ge=0)
    ] = 0
    producer: Annotated[
        str,
        _f(
            "Which featurizer process made it (new at each start; seq and period_index "
            "count per producer); empty: unknown",
            max_length=64,
        ),
    ] = ""
    n_windows: Annotated[int, _f("Windows in this message", ge=0)]
    points_per_period: Annotated[int, _f("Points per window", gt=0)]
    thin: Annotated[int, _f("One window every `thin` periods (period_index % thin == 0)", ge=1)]
    channels: Annotated[list[str], _f("Channel names and units")] = ["u_nm", "udot_nm_per_s"]
    derivative: Annotated[str, _f("How u-dot was computed")]

    def shapes(self) -> dict[str, tuple[int, ...]]:
        w = self.n_windows
        return {
            "period_index": (w,),
            "start_sample": (w,),
            "drive_frequency_hz": (w,),
            "windows": (w, len(self.channels), self.points_per_period),
        }


# --- inference ------------------------------------------------------------------------


class Forecast(BinaryMessage):
    """The model's forecast of the period after each analysed window.

    Arrays (W = n_windows): period_index int64 of the analysed window (the forecast is of
    period period_index + 1), drive_frequency_hz float64, source_seq int64 (seq of the
    windows message each came in), forecast float32 [W, 2, points_per_period]: u in nm
    and u-dot in nm/s at drive phases 2 pi j / points_per_period, the layout of
    PeriodWindows.windows.
    """

    SCHEMA: ClassVar[str] = "afm.Forecast"
    ARRAYS: ClassVar[dict[str, str]] = {
        "period_index": "<i8",
        "drive_frequency_hz": "<f8",
        "source_seq": "<i8",
        "forecast": "<f4",
    }

    n_windows: Annotated[int, _f("Windows forecast in this message", ge=0)]
    points_per_period: Annotated[int, _f("Points per forecast period", gt=0)]
    channels: Annotated[list[str], _f("Channel names and units")] = ["u_nm", "udot_nm_per_s"]
    method: Annotated[str, _f("How the whole next period was forecast")]
    model: Annotated[str, _f("Which model forecast it (its manifest's preset and path)")]

    def shapes(self) -> dict[str, tuple[int, ...]]:
        w = self.n_windows
        return {
            "period_index": (w,),
            "drive_frequency_hz": (w,),
            "source_seq": (w,),
            "forecast": (w, len(self.channels), self.points_per_period),
        }


class ModeFlags(BaseModel):
    """One mode's flags for every window of a Modes message (lists: one entry a window)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    probability: Annotated[
        dict[str, list[float]], _f("Calibrated probability that the mode is active, per source")
    ]
    active: Annotated[dict[str, list[bool]], _f("probability >= the source's threshold")]
    threshold: Annotated[dict[str, float], _f("Each source's calibrated threshold")]
    alert_source: Annotated[str, _f("The source alerts follow: a source, or 'both'")]
    units: Annotated[list[int], _f("The last-layer units selected for this mode")]
    activation: Annotated[
        list[list[float]], _f("Mean |c_t| of those units over each window, [window][unit]")
    ]


class Modes(Message):
    """Mode flags of a batch of analysed windows, with the model's health beside them.

    Every list has one entry per window, in period order.
    """

    SCHEMA: ClassVar[str] = "afm.Modes"

    n_windows: Annotated[int, _f("Windows in this message", ge=1)]
    period_index: Annotated[list[int], _f("Period index of each window since run start")]
    drive_frequency_hz: Annotated[list[float], _f("Drive frequency of each window's period, Hz")]
    source_seq: Annotated[list[int], _f("seq of the windows message each window came in")]
    source_t_ns: Annotated[list[int], _f("Publish time of that windows message, ns")]
    raw_seq: Annotated[list[int], _f("seq of the raw chunk each window's period completed in")]
    raw_t_ns: Annotated[
        list[int],
        _f(
            "Publish time of that raw chunk, ns (0: unknown): raw -> modes latency without "
            "subscribing to raw"
        ),
    ] = []
    mode2: Annotated[ModeFlags, _f("Mode 2 (the 6:1 internal resonance)")]
    mode3: Annotated[ModeFlags, _f("Mode 3 (the 17:1 internal resonance)")]
    forecast_nrmse: Annotated[
        list[float | None],
        _f(
            "RMSE of u between the previous forecast and this period, over this period's "
            "peak-to-peak u (null: no earlier forecast in this run)"
        ),
    ]
    forecast_lag_periods: Annotated[
        list[int | None],
        _f(
            "Periods between the period that forecast was of and this one (0: the very "
            "period; with thinned windows the orbit is assumed to repeat in between)"
        ),
    ]
    rule: Annotated[str, _f("The mode-activity rule the flags were calibrated against")]
    model: Annotated[str, _f("Which model analysed the windows")]


class Alert(Message):
    """A debounced change of a mode's state: onset or clear."""

    SCHEMA: ClassVar[str] = "afm.Alert"

    mode: Annotated[Literal[2, 3], _f("Which mode")]
    transition: Annotated[Literal["onset", "clear"], _f("The mode became active, or inactive")]
    cause: Annotated[
        Literal["debounced", "run_change", "gap", "stopped"],
        _f(
            "debounced: windows agreed; run_change, gap, stopped: the state was reset (a "
            "clear without evidence)"
        ),
    ]
    drive_frequency_hz: Annotated[float, _f("Drive frequency where the change began, Hz")]
    period_index: Annotated[int, _f("First period of the agreeing windows")]
    confirmed_period_index: Annotated[int, _f("The period whose window confirmed the change")]
    window_t_ns: Annotated[int, _f("Publish time of the confirming window's message, ns")]
    probability: Annotated[
        float, _f("The alert source's probability at confirmation (both: the weaker)")
    ]
    probabilities: Annotated[dict[str, float], _f("Every source's probability at confirmation")]
    source: Annotated[str, _f("qrnn, qrnn_unit, harmonic, ptp, or both (qrnn and harmonic)")]
    debounce_windows: Annotated[int, _f("Consecutive windows that must agree", ge=1)]
    threshold_on: Annotated[dict[str, float], _f("Onset at probability >= this, per source")]
    threshold_off: Annotated[dict[str, float], _f("Clear at probability < this, per source")]
    rule: Annotated[str, _f("The mode-activity rule the flags were calibrated against")]


JSON_TYPES: tuple[type[Message], ...] = (RunStart, RunStop, Truth, Status, Modes, Alert)
BINARY_TYPES: tuple[type[BinaryMessage], ...] = (
    RawChunk,
    PeriodScalars,
    PeriodWindows,
    Forecast,
)
BY_SCHEMA: dict[str, type[Message]] = {t.SCHEMA: t for t in (*JSON_TYPES, *BINARY_TYPES)}


# --- the codec ------------------------------------------------------------------------


@dataclass(frozen=True)
class Decoded:
    """A decoded message: the model and, for binary frames, its arrays (read-only views)."""

    msg: Message
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def encode(msg: Message, arrays: dict[str, np.ndarray] | None = None) -> bytes | bytearray:
    """The wire form of ``msg``: JSON, or a binary frame when it is a BinaryMessage."""
    if not isinstance(msg, BinaryMessage):
        if arrays:
            raise TypeError(f"{type(msg).__name__} is a JSON message and takes no arrays")
        return msg.model_dump_json().encode()
    arrays = arrays or {}
    if set(arrays) != set(msg.ARRAYS):
        raise ValueError(f"{msg.SCHEMA} needs arrays {sorted(msg.ARRAYS)}, got {sorted(arrays)}")
    blobs = {n: np.ascontiguousarray(arrays[n], dtype=np.dtype(d)) for n, d in msg.ARRAYS.items()}
    out, views = frame(msg, {n: a.shape for n, a in blobs.items()})
    for name, a in blobs.items():
        views[name][...] = a
    return seal(out)


def frame(
    msg: BinaryMessage, shapes: dict[str, tuple[int, ...]]
) -> tuple[bytearray, dict[str, np.ndarray]]:
    """An unsealed binary frame of ``msg`` with arrays of ``shapes``, and a writable view
    of each array inside it: fill the views (a producer can write its samples straight
    into the frame, with no copy), then :func:`seal` it."""
    specs, offset = [], 0
    for name, dtype in msg.ARRAYS.items():
        shape = tuple(int(n) for n in shapes[name])
        nbytes = math.prod(shape) * np.dtype(dtype).itemsize
        specs.append(
            ArraySpec(name=name, dtype=dtype, shape=list(shape), offset=offset, nbytes=nbytes)
        )
        offset += -(-nbytes // 8) * 8
    header = msg.model_copy(update={"arrays": specs}).model_dump_json().encode()
    data_start = -(-(_HEAD.size + len(header)) // 8) * 8
    out = bytearray(data_start + offset + _SUM.size)
    _HEAD.pack_into(out, 0, MAGIC, len(header))
    out[_HEAD.size : _HEAD.size + len(header)] = header
    views = {
        s.name: np.frombuffer(
            out, dtype=s.dtype, count=math.prod(s.shape), offset=data_start + s.offset
        ).reshape(s.shape)
        for s in specs
    }
    return out, views


def checksum(body: bytes | bytearray | memoryview) -> int:
    """XXH3-64 of a frame's bytes before its trailer."""
    return xxhash.xxh3_64_intdigest(body)


def seal(out: bytearray) -> bytearray:
    """Write the checksum trailer of a frame from :func:`frame` (its last 8 bytes)."""
    body = memoryview(out)[: -_SUM.size]
    _SUM.pack_into(out, len(out) - _SUM.size, checksum(body))
    body.release()
    return out


def intact(payload: bytes | bytearray | memoryview) -> bool:
    """Whether a binary frame's trailer matches its bytes (False if too short to have one)."""
    if len(payload) < _HEAD.size + _SUM.size:
        return False
    view = memoryview(payload)
    try:
        return _SUM.unpack_from(view, len(view) - _SUM.size)[0] == checksum(view[: -_SUM.size])
    finally:
        view.release()


def _parse(cls: type[Message], raw: bytes | str) -> Message:
    try:
        return cls.model_validate_json(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise MessageError("bad_header", f"{where}: {first['msg']}") from None


def _schema_of(raw: bytes) -> tuple[type[Message], dict]:
    try:
        obj = json.loads(raw)
    except (ValueError, RecursionError) as exc:  # also: >4300-digit ints, deep nesting
        raise MessageError("bad_json", str(exc)) from None
    if not isinstance(obj, dict):
        raise MessageError("bad_json", "not a JSON object")
    name = obj.get("schema_name")
    cls = BY_SCHEMA.get(name) if isinstance(name, str) else None
    if cls is None:
        raise MessageError("unknown_schema", repr(name))
    if obj.get("schema_version") != cls.VERSION:
        raise MessageError(
            "unknown_version", f"{name} v{obj.get('schema_version')} (this reads v{cls.VERSION})"
        )
    return cls, obj


def decode(payload: bytes | bytearray, expect: type[Message] | None = None) -> Decoded:
    """Parse a payload (either form). With ``expect``, any other type is a MessageError."""
    if payload[:4] != MAGIC:
        if payload[:1] != b"{":
            raise MessageError("bad_magic", "neither a binary frame nor JSON")
        cls, _ = _schema_of(payload)
        if issubclass(cls, BinaryMessage):
            raise MessageError("bad_magic", f"{cls.SCHEMA} must be a binary frame")
        msg = _parse(cls, payload)
        return _checked(Decoded(msg), expect)
    try:
        d = _decode_frame(payload)
    except MessageError as exc:
        # a frame whose bytes are not those sent is corrupt, whatever broke first (one
        # cut short says so by its lengths)
        if exc.reason not in ("corrupt", "truncated") and not intact(payload):
            raise MessageError("corrupt", f"checksum mismatch ({exc})") from None
        raise
    if not intact(payload):
        raise MessageError("corrupt", f"checksum mismatch in a {d.msg.SCHEMA} frame")
    return _checked(d, expect)


def raw_header(payload: bytes | bytearray | memoryview) -> bytes | bytearray | memoryview:
    """A payload's header as JSON text, unparsed: a JSON message whole, a binary frame's
    header block (its lengths checked, nothing else). The one place a frame's header is
    found: ``decode`` and the recorder's cheap look (``replay.mcap_io.peek``) both ask
    it. MessageError ``bad_magic`` or ``truncated`` where there is none."""
    if payload[:4] == MAGIC:
        if len(payload) < _HEAD.size + _SUM.size:
            raise MessageError("truncated", f"{len(payload)} bytes")
        _, hlen = _HEAD.unpack_from(payload, 0)
        if hlen > MAX_HEADER or _HEAD.size + hlen > len(payload):
            raise MessageError(
                "truncated", f"header of {hlen} bytes in a {len(payload)}-byte frame"
            )
        return payload[_HEAD.size : _HEAD.size + hlen]
    if payload[:1] == b"{":
        return payload
    raise MessageError("bad_magic", "neither a binary frame nor JSON")


def _decode_frame(payload: bytes | bytearray) -> Decoded:
    raw = raw_header(payload)
    hlen = len(raw)
    cls, _ = _schema_of(raw)
    if not issubclass(cls, BinaryMessage):
        raise MessageError("bad_header", f"{cls.SCHEMA} is not a binary message")
    msg = _parse(cls, raw)
    data_start = -(-(_HEAD.size + hlen) // 8) * 8
    want = msg.shapes()
    specs = {s.name: s for s in msg.arrays}
    if len(specs) != len(msg.arrays) or set(specs) != set(msg.ARRAYS):
        raise MessageError("bad_arrays", f"arrays {sorted(specs)}, expected {sorted(msg.ARRAYS)}")
    arrays: dict[str, np.ndarray] = {}
    for name, dtype in msg.ARRAYS.items():
        s = specs[name]
        if s.dtype != dtype:
            raise MessageError("bad_arrays", f"{name} is {s.dtype}, expected {dtype}")
        if tuple(s.shape) != want[name]:
            raise MessageError(
                "wrong_length", f"{name} has shape {s.shape}, header says {want[name]}"
            )
        itemsize = np.dtype(dtype).itemsize
        if s.nbytes != math.prod(s.shape) * itemsize:  # Python ints: no int64 overflow
            raise MessageError("bad_arrays", f"{name}: {s.nbytes} bytes for shape {s.shape}")
        start = data_start + s.offset
        if start + s.nbytes > len(payload) - _SUM.size:
            raise MessageError("truncated", f"{name} runs past the end of the frame")
        try:
            arrays[name] = np.frombuffer(
                payload, dtype=dtype, count=s.nbytes // itemsize, offset=start
            ).reshape(s.shape)
        except (ValueError, OverflowError) as exc:  # a shape numpy cannot hold, e.g. (0, 2, 2**62)
            raise MessageError("bad_arrays", f"{name} of shape {s.shape}: {exc}") from None
    return Decoded(msg, arrays)


def _checked(d: Decoded, expect: type[Message] | None) -> Decoded:
    if expect is not None and not isinstance(d.msg, expect):
        raise MessageError("unexpected_type", f"{d.msg.SCHEMA} where {expect.SCHEMA} belongs")
    return d


#: the JSON Schema dialect pydantic writes
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def json_schemas() -> dict[str, dict]:
    """The JSON Schema of every message (and the control request/reply), by name: each
    says its dialect (``$schema``), names itself (``$id`` ``urn:modewatch:schema:<name>``,
    ``title`` the schema name that messages and Zenoh encodings carry). For a binary
    frame it is the schema of its JSON header (the frame: docs/live.md)."""
    models = {cls.SCHEMA: cls for cls in BY_SCHEMA.values()}
    models["afm.ControlRequest"] = ControlRequest
    models["afm.ControlReply"] = ControlReply
    models["afm.DriveRequest"] = DriveRequest
    models["afm.DriveReply"] = DriveReply
    return {
        name: {
            "$schema": JSON_SCHEMA_DIALECT,
            "$id": f"urn:modewatch:schema:{name}",
            **model.model_json_schema(),
            "title": name,
        }
        for name, model in models.items()
    }


SCHEMA_DIR = Path(__file__).with_name("schemas")


def write_schemas(directory: str | Path = SCHEMA_DIR) -> list[Path]:
    """Write every JSON Schema to ``directory``/<name>.json (what ``afm schemas`` does)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, schema in sorted(json_schemas().items()):
        path = directory / f"{name}.json"
        path.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
        out.append(path)
    return out
