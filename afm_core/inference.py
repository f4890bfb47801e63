"""The inference node: period windows in; forecasts, mode flags and debounced alerts out.

Pure: no I/O, no clock (every call is given the time). Windows of every message are
checked and queued; a bounded queue drops its *oldest* windows when the model falls
behind (counted: the newest windows are what a controller needs). The queue is analysed
in micro-batches of up to ``batch`` windows: a batch is due when it is full or when its
oldest window has waited ``batch_ms`` (the service, which owns the clock, polls:
:meth:`InferenceNode.poll`). Per batch:

- one model call over the windows (B, N, 2) gives the last layer's cells, the features
  of every flag source (:func:`afm_core.model.flags.window_features`) and the calibrated
  probabilities and flags of modes 2 and 3, published as one ``Modes`` message;
- the rolled forecast of the next period (Appendix A.2) of every ``forecast_every``-th
  window, published as ``Forecast``; each window's ``forecast_nrmse`` is the error of
  the previous forecast of its run against it, a model-health signal;
- per mode a :class:`Debouncer` (k consecutive windows, hysteresis) turns the alert
  source's probabilities into ``Alert`` onsets and clears.

Bad input is a counted rejection with a reason, never a crash: an undecodable payload
(the codec's reasons), windows of another length or channels than the model reads
(``model_mismatch``; the first one is kept in :attr:`InferenceNode.mismatch`), NaN or
infinity (``nan``), periods that go backwards (``out_of_order``). A new run or a gap
resets the debouncers (a mode that was active is cleared, cause ``run_change`` or
``gap``). A gap is a missing windows message (seq), a jump of more than
``max_gap_periods`` between analysed windows (0.3 s by default: the queue dropped far
more than its own length), or samples
missing between two windows (the featurizer restarted after lost raw chunks: the start
samples no longer match the period count at the drive frequency).

A message is never configuration. One of another run than the one followed is refused
(``other_run``) unless its run/start was heard or 8 come in a row
(:class:`afm_core.streams.RunGate`): a forged run id clears no alert. One whose seq or
periods step back within a run, or jump further ahead than the drive frequency allows
since the last accepted one (``implausible``), or that another featurizer made
(``producer_change``), is rejected and moves no high-water mark: one forged message
cannot freeze the stream. A stream of them that keeps arriving, each after the one
before, is a restarted featurizer (a new producer, its seq and periods counting from 0
again): after :data:`afm_core.streams.RESYNC_AFTER` messages it is taken up (``resyncs``,
``upstream_restarts``, with the outage in raw samples), then the same reset as a gap.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from afm_core import keys
from afm_core import messages as m
from afm_core.model.flags import MODES, FlagSet, window_features
from afm_core.model.predictor import ModelMismatch, Predictor
from afm_core.node import Clock, Node, Output
from afm_core.pipeline import INFERENCE
from afm_core.streams import Position, Resync, jump_limit

#: the sources that ``both`` combines
BOTH = ("qrnn", "harmonic")
#: two windows' start samples disagree with their period count by more than this fraction
#: of the sample rate they imply: samples are missing between them
GAP_TOLERANCE = 0.02


class DebounceConfig(BaseModel):
    """When a mode's state may change (per mode, per alert source)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    windows: Annotated[int, Field(description="Consecutive windows that must agree", ge=1)] = 3
    threshold_on: Annotated[
        float | None,
        Field(description="Onset at p >= this (None: each source's calibrated threshold)"),
    ] = None
    threshold_off: Annotated[
        float | None, Field(description="Clear at p < this (None: threshold_on - hysteresis)")
    ] = None
    hysteresis: Annotated[
        float, Field(description="threshold_off below threshold_on when not given", ge=0)
    ] = 0.05


class InferenceConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    model_path: Annotated[
        str | None, Field(description="TorchScript model (None: the shipped default)")
    ] = None
    batch: Annotated[int, Field(description="Most windows a model call takes", ge=1)] = 32
    batch_ms: Annotated[
        float, Field(description="A batch is due when its oldest window waited this, ms", ge=0)
    ] = 2.0
    # A window waits behind at most queue / batch model calls: 128 at about 1 ms a window
    # (3 x 64 units, one thread) bounds the wait near 130 ms when the model falls behind.
    queue: Annotated[
        int, Field(description="Windows waiting at most; beyond, the oldest are dropped", ge=1)
    ] = 128
    # The rolled forecast costs three model calls (horizon N / 3), the flags one: every
    # window's forecast would quarter the windows analysed a second. One in ten is a
    # model-health signal at a tenth of that cost.
    forecast_every: Annotated[
        int,
        Field(description="Forecast the next period of every k-th analysed window (0: none)", ge=0),
    ] = 10
    debounce: DebounceConfig = DebounceConfig()
    source_mode2: Annotated[
        str | None, Field(description="Alert source of mode 2: a flag source or 'both'")
    ] = None
    source_mode3: Annotated[str | None, Field(description="Alert source of mode 3")] = None
    # Large enough that the queue's own drops under overload (a few hundred windows of
    # 100 periods) do not reset the debouncers and make the alerts flap (seen at 1000:
    # mode 2 cleared and re-raised every few seconds by afm up on this machine).
    max_gap_periods: Annotated[
        int, Field(description="More periods than this between analysed windows is a gap", ge=1)
    ] = 50_000
    latency_samples: Annotated[
        int, Field(description="Latencies kept for the percentiles", ge=1)
    ] = 10000


@dataclass
class Window:
    """One queued window and where it came from."""

    x: np.ndarray  # float32 (2, N): a copy, the payload is not kept
    period_index: int
    drive_frequency_hz: float
    start_sample: float
    instrument: str
    run_id: str
    seq: int  # of its windows message
    t_ns: int  # publish time of its windows message
    raw_seq: int
    received_ns: int
    raw_t_ns: int = 0  # publish time of that raw chunk (0: unknown)
    reset: str | None = None  # "gap": the debouncers restart at this window


@dataclass
class Transition:
    """What a debouncer decided: an onset or a clear, and the windows behind it."""

    mode: int
    transition: Literal["onset", "clear"]
    cause: str
    first: Window
    confirmed: Window
    probability: float
    probabilities: dict[str, float]


class Debouncer:
    """One mode's state: it changes only after ``k`` consecutive windows agree, onset at
    p >= ``on`` and clear at p < ``off`` (per source; with several sources, all of them
    must agree)."""

    def __init__(
        self,
        mode: int,
        sources: tuple[str, ...],
        on: dict[str, float],
        off: dict[str, float],
        k: int,
    ) -> None:
        for s in sources:
            if off[s] > on[s]:
                raise ValueError(f"mode {mode} {s}: threshold_off {off[s]} > threshold_on {on[s]}")
        self.mode, self.sources, self.on, self.off, self.k = mode, sources, on, off, k
        self.active = False
        self._run: list[Window] = []

    def update(self, probs: dict[str, float], window: Window) -> Transition | None:
        p = [probs[s] for s in self.sources]
        if self.active:
            agree = all(v < self.off[s] for v, s in zip(p, self.sources, strict=True))
        else:
            agree = all(v >= self.on[s] for v, s in zip(p, self.sources, strict=True))
        if not agree:
            self._run = []
            return None
        self._run.append(window)
        if len(self._run) < self.k:
            return None
        first = self._run[0]
        self._run = []
        self.active = not self.active
        return Transition(
            self.mode,
            "onset" if self.active else "clear",
            "debounced",
            first,
            window,
            min(p) if self.active else max(p),
            dict(probs),
        )

    def reset(self, cause: str, window: Window) -> Transition | None:
        """Forget the state (a new run, a gap, a stop): a clear if the mode was active."""
        was = self.active
        self.active = False
        self._run = []
        if not was:
            return None
        return Transition(self.mode, "clear", cause, window, window, float("nan"), {})


class Latency:
    """The last ``n`` latencies (ns) and their percentiles."""

    def __init__(self, n: int) -> None:
        self._ns: deque[int] = deque(maxlen=n)

    def add(self, ns: int) -> None:
        self._ns.append(ns)

    def percentiles_ms(self) -> dict[str, float]:
        if not self._ns:
            return {}
        a = np.fromiter(self._ns, dtype=np.float64, count=len(self._ns)) / 1e6
        p50, p99, top = np.percentile(a, [50, 99, 100])
        return {
            "latency_p50_ms": float(p50),
            "latency_p99_ms": float(p99),
            "latency_max_ms": float(top),
        }


@dataclass
class Batch:
    """A model call's results, waiting for their publish time (see :meth:`InferenceNode.emit`)."""

    windows: list[Window]
    x: np.ndarray  # (B, N, 2)
    probs: dict[int, dict[str, np.ndarray]]
    flags: dict[int, dict[str, np.ndarray]]
    activation: dict[int, np.ndarray]  # (B, units)
    forecast_rows: np.ndarray  # indices into windows
    forecast: np.ndarray  # (F, N, 2)


class InferenceNode(Node):
    """The inference stage (:data:`afm_core.pipeline.INFERENCE`): windows in (``process``;
    ``process_payload`` analyses every full batch at once, the offline path), batches
    analysed when ``poll`` finds one due; ``latency`` holds window publish -> flags."""

    STAGE = INFERENCE
    CONFIG = InferenceConfig

    def __init__(
        self,
        config: InferenceConfig | None = None,
        predictor: Predictor | None = None,
        on_reject: Callable[[str, str], None] | None = None,
    ) -> None:
        super().__init__(on_reject)
        self.config = c = config or InferenceConfig()
        self.predictor = predictor or Predictor.load(c.model_path)
        manifest = self.predictor.manifest
        if "flags" not in manifest:
            raise ValueError(
                f"the model at {c.model_path or 'the shipped default'} has no calibrated flags "
                "in its manifest (a 'flags' entry): it forecasts but cannot flag modes"
            )
        self.flagset = FlagSet.from_dict(manifest["flags"])
        self.model_name = f"{manifest.get('preset', '?')}:{c.model_path or 'default'}"
        self.latency = Latency(c.latency_samples)
        self.mismatch: str | None = None
        self.units = {mode: self.flagset.selected_units(mode) for mode in MODES}
        self.sources: dict[int, str] = {}
        self.debouncers: dict[int, Debouncer] = {}
        for mode, chosen in ((2, c.source_mode2), (3, c.source_mode3)):
            source = chosen or self.flagset.default_source[mode]
            probes = self.flagset.probes[mode]
            names = BOTH if source == "both" else (source,)
            unknown = [s for s in names if s not in probes]
            if unknown:
                raise ValueError(
                    f"mode {mode}: no flag source {unknown[0]!r} in this model "
                    f"(it has {sorted(probes)}, or 'both' = qrnn and harmonic)"
                )
            d = c.debounce
            on = {
                s: probes[s].threshold if d.threshold_on is None else d.threshold_on for s in names
            }
            off = {
                s: max(on[s] - d.hysteresis, 0.0) if d.threshold_off is None else d.threshold_off
                for s in names
            }
            self.sources[mode] = source
            self.debouncers[mode] = Debouncer(mode, names, on, off, d.windows)
        self._warm_up()
        self.queue: deque[Window] = deque()
        self._new_run_state()

    def _warm_up(self) -> None:
        """One batch of zeros through the model and the flags: TorchScript optimises on
        its first calls (slow ones), and a manifest whose flags do not fit the network's
        features fails here, at start, not on the first live window."""
        x = np.zeros((self.config.batch, self.predictor.points, 2), np.float32)
        x[:, :, 0] = np.cos(2 * np.pi * np.arange(self.predictor.points) / x.shape[1])
        for rows in (x, x[:1], x):
            try:
                step = self.predictor(rows)
                self.flagset.flags(self.flagset.probabilities(window_features(rows, step.cells)))
            except (ValueError, IndexError, RuntimeError) as exc:
                raise ValueError(f"the model's flags do not fit its network: {exc}") from exc
        if self.config.forecast_every:
            self.predictor.next_period(x[:1])

    # --- state ----------------------------------------------------------------------
    def _new_run_state(self) -> None:
        self._last_in: Window | None = None  # last queued window of this run
        self._last_msg_seq: int | None = None
        self._fs_est: float | None = None  # sample rate implied by start samples
        self._last_done: Window | None = None  # last analysed window
        self._last_forecast: tuple[int, np.ndarray] | None = None  # (period it is of, u)
        self._thin = 1  # of the last accepted windows message
        self._producer = ""  # the featurizer that feeds this run ("": not known yet)
        self._resync = Resync()

    def position(self) -> Position | None:
        """The last windows message accepted, for a successor (None before any)."""
        if self._run is None or self._last_msg_seq is None:
            return None
        return Position(run_id=self._run, seq=self._last_msg_seq)

    # --- input ----------------------------------------------------------------------
    def take(self, name: str, payload: bytes, now_ns: int) -> list[Output]:
        if name != keys.WINDOWS:
            raise ValueError(f"inference reads windows, not {name}")
        return self.ingest(payload, now_ns)

    def process_payload(self, payload: bytes, now_ns: int) -> list[Output]:
        """Queue one windows payload and analyse every batch that is then full."""
        out = self.ingest(payload, now_ns)
        while len(self.queue) >= self.config.batch:
            out += self.step(now_ns)
        return out

    def ingest(self, payload: bytes, now_ns: int) -> list[Output]:
        """Decode, check and queue one windows payload (the queue drops its oldest windows
        beyond ``queue``). Returns the alerts a run change caused (usually nothing)."""
        self.counters["messages_in"] += 1
        try:
            d = m.decode(payload, expect=m.PeriodWindows)
        except m.MessageError as exc:
            return self.reject(exc.reason, str(exc))
        msg, a = d.msg, d.arrays
        try:
            self.predictor.check_stream(msg.points_per_period, msg.channels)
        except ModelMismatch as exc:
            self.mismatch = self.mismatch or str(exc)
            return self.reject("model_mismatch", str(exc))
        if msg.n_windows == 0:
            self.counters["empty_messages"] += 1
            return []
        w = a["windows"]
        if not (np.isfinite(w).all() and np.isfinite(a["drive_frequency_hz"]).all()):
            return self.reject("nan", f"windows message seq {msg.seq} holds NaN or infinity")
        if np.any(a["drive_frequency_hz"] <= 0):
            return self.reject("bad_frequency", f"drive frequency <= 0 in seq {msg.seq}")
        index = a["period_index"]
        if np.any(np.diff(index) <= 0):
            return self.reject("out_of_order", f"periods {index.tolist()} within seq {msg.seq}")
        if not self.runs.admit(msg.run_id, msg.seq):
            return self.reject(
                "other_run",
                f"windows of run {msg.run_id!r} while {self._run!r} runs, and no run/start of it",
            )
        out: list[Output] = []
        if msg.run_id != self._run:
            out += self._run_change(msg.run_id, now_ns)
            self.joined(msg.run_id, msg.seq, "messages")
        last_seq = self._last_msg_seq
        refused = self._refuse(msg, index, now_ns)
        restarted = False
        if refused is not None:
            # a message that goes back, or jumps further than the drive allows, is not
            # believed; a stream of them, each after the one before, is a restarted
            # featurizer (its seq and periods count from 0 again; its first messages can
            # go before it has learnt of this subscriber, so it may start past 0)
            if not self._resync.offer(msg.seq, (msg.run_id, msg.producer)):
                return self.reject(*refused)
            restarted = True
            self.counters["resyncs"] += 1
            self._upstream_restart(float(a["start_sample"][0]))
        self._resync.clear()
        gap = not restarted and last_seq not in (None, msg.seq - 1)
        if gap:
            self.counters["gaps_seq"] += 1
        self._thin = msg.thin
        self._producer = msg.producer or self._producer
        self._last_msg_seq = msg.seq
        for i in range(msg.n_windows):
            win = Window(
                np.array(w[i], dtype=np.float32),
                int(index[i]),
                float(a["drive_frequency_hz"][i]),
                float(a["start_sample"][i]),
                msg.instrument,
                msg.run_id,
                msg.seq,
                msg.t_ns,
                msg.source_seq,
                now_ns,
                msg.source_t_ns,
            )
            if (i == 0 and (gap or restarted)) or self._samples_missing(self._last_in, win):
                win.reset = "gap"
            self._last_in = win
            self._push(win)
        self.counters["windows_in"] += msg.n_windows
        return out

    def _refuse(
        self, msg: m.PeriodWindows, index: np.ndarray, now_ns: int
    ) -> tuple[str, str] | None:
        """Why this message cannot follow the last accepted one of its run: its seq or
        periods go back, or jump further ahead than the drive frequency allows in the time
        since (:func:`afm_core.streams.jump_limit`). (reason, detail), or None."""
        last, last_seq = self._last_in, self._last_msg_seq
        if self._producer and msg.producer and msg.producer != self._producer:
            return "producer_change", (
                f"windows of featurizer {msg.producer!r} in a run fed by {self._producer!r}"
            )
        if last_seq is not None and msg.seq <= last_seq:
            return "out_of_order", f"seq {msg.seq} after {last_seq}"
        if last is None:
            return None
        if index[0] <= last.period_index:
            return "out_of_order", f"periods {index.tolist()} after {last.period_index}"
        elapsed = now_ns - last.received_ns
        late = last.received_ns - last.raw_t_ns if last.raw_t_ns else 0
        periods = jump_limit(last.drive_frequency_hz, elapsed, late)
        messages = jump_limit(last.drive_frequency_hz / self._thin, elapsed, late)
        ahead = int(index[-1]) - last.period_index
        if ahead > periods or (last_seq is not None and msg.seq - last_seq - 1 > messages):
            return "implausible", (
                f"seq {msg.seq}, period {int(index[-1])}: {ahead} periods after "
                f"{last.period_index} (seq {last_seq}) in {elapsed / 1e9:.3g} s "
                f"(at most {periods:.3g})"
            )
        return None

    def _samples_missing(self, prev: Window | None, win: Window) -> bool:
        """Whether samples are missing between two windows: their start samples imply a
        sample rate (samples a period x drive frequency) well above the run's."""
        if prev is None:
            return False
        dp = win.period_index - prev.period_index
        fs = (win.start_sample - prev.start_sample) / dp * win.drive_frequency_hz
        if self._fs_est is None or fs < self._fs_est * (1 - GAP_TOLERANCE):
            self._fs_est = fs  # gaps only ever make it larger: the smallest is the rate
            return False
        if fs > self._fs_est * (1 + GAP_TOLERANCE):
            self.counters["gaps_samples"] += 1
            return True
        return False

    def _push(self, win: Window) -> None:
        q = self.queue
        if len(q) >= self.config.queue:
            dropped = q.popleft()
            self.counters["dropped"] += 1
            if dropped.reset and q:  # the restart it carried moves to the next window
                q[0].reset = q[0].reset or dropped.reset
            if dropped.reset and not q:
                win.reset = win.reset or dropped.reset
        q.append(win)

    def _upstream_restart(self, start_sample: float) -> None:
        """A stream of windows that steps back within a run: the featurizer restarted
        (its periods count from 0 again). Counted, with the raw samples between the
        last window before and the first after (``upstream_outage_samples``: none of
        them analysed); the next window resets the debouncers as a gap."""
        self.counters["upstream_restarts"] += 1
        if self._last_in is not None:
            outage = max(0.0, start_sample - self._last_in.start_sample)
            self.counters["upstream_outage_samples"] += int(outage)
        self._last_in = None
        self._last_forecast = None  # of a period numbered by the featurizer that died

    def _run_change(self, run_id: str, now_ns: int) -> list[Output]:
        """A new run: clear what the old one left active; windows of the old run still
        queued are analysed but neither debounced nor compared with forecasts."""
        out: list[Output] = []
        if self._run is not None and self._last_done is not None:
            reset = [d.reset("run_change", self._last_done) for d in self.debouncers.values()]
            out = self._alerts([t for t in reset if t], now_ns)
            self.counters["resets_run_change"] += 1
        self._run = run_id
        self._new_run_state()
        self.restart_seqs()
        return out

    def queued(self) -> list[tuple[str, int]]:
        """(run, period index) of every window waiting, oldest first."""
        return [(w.run_id, w.period_index) for w in self.queue]

    # --- batching -------------------------------------------------------------------
    def due(self, now_ns: int) -> bool:
        """A batch is due: ``batch`` windows wait, or the oldest waited ``batch_ms``."""
        q = self.queue
        if not q:
            return False
        return (
            len(q) >= self.config.batch or now_ns - q[0].received_ns >= self.config.batch_ms * 1e6
        )

    def wait_s(self, now_ns: int) -> float | None:
        """Seconds until a batch is due (None: the queue is empty)."""
        if not self.queue:
            return None
        if len(self.queue) >= self.config.batch:
            return 0.0
        return max(0.0, (self.queue[0].received_ns + self.config.batch_ms * 1e6 - now_ns) / 1e9)

    def poll(self, now_ns: int, clock: Clock) -> list[Output]:
        """The batch due at ``now_ns``, if one is: analysed, then stamped with ``clock()``
        (so that publish time and latency include the model's time)."""
        if not self.due(now_ns):
            return []
        batch = self.analyse()
        return self.emit(batch, clock()) if batch else []

    def step(self, now_ns: int, size: int | None = None) -> list[Output]:
        """Analyse one batch (of ``size`` windows, ``batch`` by default) and emit it at
        ``now_ns``, due or not (the offline path: message time is the clock)."""
        batch = self.analyse(size)
        return self.emit(batch, now_ns) if batch else []

    def state(self) -> str:
        """Windows the model cannot read are the network's input, never this service's
        configuration: refused and counted (``rejected_model_mismatch``), and the node
        waits for windows it can read; its state says why nothing is analysed."""
        if self.mismatch and not self.counters["windows_analysed"]:
            return f"waiting: every windows message refused ({self.mismatch})"
        return "running"

    def analyse(self, size: int | None = None) -> Batch | None:
        """Run the model over the next batch of queued windows of one run: up to ``size``
        (``batch`` by default)."""
        if not self.queue:
            return None
        run = self.queue[0].run_id
        size = size or self.config.batch
        wins: list[Window] = []
        while self.queue and len(wins) < size and self.queue[0].run_id == run:
            wins.append(self.queue.popleft())
        x = np.ascontiguousarray(np.stack([w.x for w in wins]).transpose(0, 2, 1))  # (B, N, 2)
        step = self.predictor(x)
        features = window_features(x, step.cells)
        probs = self.flagset.probabilities(features)
        flags = self.flagset.flags(probs)
        # the selected units' mean |c_t| over each window (the paper's Fig. 6 quantity)
        activation = {
            mode: np.abs(step.cells[:, :, units]).mean(axis=1) for mode, units in self.units.items()
        }
        k = self.config.forecast_every
        if k:
            start = self.counters["windows_analysed"]
            rows = np.flatnonzero((start + np.arange(len(wins))) % k == 0)
        else:
            rows = np.zeros(0, dtype=np.int64)
        forecast = (
            self.predictor.next_period(x[rows])
            if rows.size
            else np.zeros((0, x.shape[1], 2), np.float32)
        )
        self.counters["windows_analysed"] += len(wins)
        self.counters["batches"] += 1
        self.counters["forecasts"] += int(rows.size)
        return Batch(wins, x, probs, flags, activation, rows, forecast)

    # --- output ---------------------------------------------------------------------
    def _envelope(self, win: Window, name: str, now_ns: int) -> dict:
        return dict(
            instrument=win.instrument, run_id=win.run_id, seq=self.next_seq(name), t_ns=now_ns
        )

    def emit(self, batch: Batch, now_ns: int) -> list[Output]:
        """The messages of an analysed batch, published at ``now_ns``: Modes, Forecast
        (if any window was forecast) and the alerts the debouncers raised."""
        wins = batch.windows
        nrmse, lag, transitions = [], [], []
        forecast_of = dict(zip(batch.forecast_rows.tolist(), batch.forecast, strict=True))
        # per window: each source's probability as a float, u as float64 (float32 squares
        # of finite windows overflow to inf) and its peak-to-peak, converted once a batch
        probs = {
            mode: {s: v.tolist() for s, v in by_source.items()}
            for mode, by_source in batch.probs.items()
        }
        u = batch.x[:, :, 0].astype(np.float64)
        ptp = np.ptp(u, axis=1).tolist()
        for i, w in enumerate(wins):
            self.latency.add(now_ns - w.t_ns)
            if w.run_id != self._run:  # its run ended while it waited
                nrmse.append(None)
                lag.append(None)
                continue
            prev = self._last_done
            reset = w.reset
            if (
                prev is not None
                and w.period_index - prev.period_index > self.config.max_gap_periods
            ):
                reset = reset or "gap"
                self.counters["gaps_periods"] += 1
            if reset:
                self.counters["resets_gap"] += 1
                transitions += [t for d in self.debouncers.values() if (t := d.reset("gap", w))]
                self._last_forecast = None
            err, behind = self._forecast_error(w, u[i], ptp[i])
            nrmse.append(err)
            lag.append(behind)
            if i in forecast_of:
                self._last_forecast = (w.period_index + 1, forecast_of[i][:, 0])
            for mode, d in self.debouncers.items():
                t = d.update({s: v[i] for s, v in probs[mode].items()}, w)
                if t:
                    transitions.append(t)
                if d.active:  # over windows_analysed: the share of the time it was on
                    self.counters[f"windows_mode{mode}_active"] += 1
            self._last_done = w
        first = wins[0]
        modes = m.Modes.make(
            **self._envelope(first, keys.MODES, now_ns),
            n_windows=len(wins),
            period_index=[w.period_index for w in wins],
            drive_frequency_hz=[w.drive_frequency_hz for w in wins],
            source_seq=[w.seq for w in wins],
            source_t_ns=[w.t_ns for w in wins],
            raw_seq=[w.raw_seq for w in wins],
            raw_t_ns=[w.raw_t_ns for w in wins],
            mode2=self._mode_flags(2, batch),
            mode3=self._mode_flags(3, batch),
            forecast_nrmse=nrmse,
            forecast_lag_periods=lag,
            rule=self.flagset.rule,
            model=self.model_name,
        )
        out: list[Output] = [(keys.MODES, modes, {})]
        rows = batch.forecast_rows
        if rows.size:
            fc = m.Forecast.make(
                **self._envelope(first, keys.PRED, now_ns),
                n_windows=int(rows.size),
                points_per_period=batch.x.shape[1],
                method=f"rolled: {self.predictor.horizon} points a call (Appendix A.2)",
                model=self.model_name,
            )
            out.append(
                (
                    keys.PRED,
                    fc,
                    {
                        "period_index": np.array([wins[r].period_index for r in rows], np.int64),
                        "drive_frequency_hz": np.array([wins[r].drive_frequency_hz for r in rows]),
                        "source_seq": np.array([wins[r].seq for r in rows], np.int64),
                        "forecast": batch.forecast.transpose(0, 2, 1),
                    },
                )
            )
        return out + self._alerts(transitions, now_ns)

    def _forecast_error(
        self, w: Window, u: np.ndarray, ptp: float
    ) -> tuple[float | None, int | None]:
        """(NRMSE of the last forecast against window ``w``, whose u float64 (N,) and
        peak-to-peak are given, and the periods between them); None without a forecast."""
        if self._last_forecast is None:
            return None, None
        of, u_hat = self._last_forecast
        if ptp <= 0:
            return None, w.period_index - of
        return float(np.sqrt(np.mean((u - u_hat) ** 2)) / ptp), w.period_index - of

    def _mode_flags(self, mode: int, batch: Batch) -> m.ModeFlags:
        probes = self.flagset.probes[mode]
        return m.ModeFlags(
            probability={s: p.astype(float).tolist() for s, p in batch.probs[mode].items()},
            active={s: f.astype(bool).tolist() for s, f in batch.flags[mode].items()},
            threshold={s: float(p.threshold) for s, p in probes.items()},
            alert_source=self.sources[mode],
            units=list(self.units[mode]),
            activation=batch.activation[mode].astype(float).tolist(),
        )

    def _alerts(self, transitions: list[Transition], now_ns: int) -> list[Output]:
        out: list[Output] = []
        for t in transitions:
            d = self.debouncers[t.mode]
            alert = m.Alert.make(
                **self._envelope(t.confirmed, keys.ALERTS, now_ns),
                mode=t.mode,
                transition=t.transition,
                cause=t.cause,
                drive_frequency_hz=t.first.drive_frequency_hz,
                period_index=t.first.period_index,
                confirmed_period_index=t.confirmed.period_index,
                window_t_ns=t.confirmed.t_ns,
                probability=0.0 if np.isnan(t.probability) else t.probability,
                probabilities=t.probabilities,
                source=self.sources[t.mode],
                debounce_windows=d.k,
                threshold_on=d.on,
                threshold_off=d.off,
                rule=self.flagset.rule,
            )
            self.counters[f"alerts_mode{t.mode}_{t.transition}"] += 1
            out.append((keys.ALERTS, alert, {}))
        return out

    def close(self, now_ns: int) -> list[Output]:
        """Clear every active mode (the service is stopping: no state outlives it)."""
        if self._last_done is None:
            return []
        return self._alerts(
            [t for d in self.debouncers.values() if (t := d.reset("stopped", self._last_done))],
            now_ns,
        )

    def gauges(self) -> dict[str, float]:
        """Status gauges: latency percentiles (ms), the queue's depth and each mode's
        debounced state (1.0 active)."""
        out = {**self.latency.percentiles_ms(), "queue_windows": float(len(self.queue))}
        for mode, d in self.debouncers.items():
            out[f"mode{mode}_active"] = float(d.active)
        return out

    def describe(self) -> dict:
        """What the node runs: model, sources, thresholds (for logs and RunStart-like notes)."""
        return {
            "model": self.model_name,
            "points_per_period": self.predictor.points,
            "rule": self.flagset.rule,
            "sources": dict(self.sources),
            "debounce": {
                mode: {"k": d.k, "on": d.on, "off": d.off} for mode, d in self.debouncers.items()
            },
            "path": str(Path(self.config.model_path)) if self.config.model_path else "default",
        }
