"""offline: the featurizer and inference nodes run over a recording, without Zenoh.

The recorded raw payloads go, bytes as recorded and in log-time order, through the very
nodes the live services run (:class:`~afm_core.features.node.FeaturizerNode`, then
:class:`~afm_core.inference.InferenceNode` on the encoded windows), as fast as they go.
No clock drives the nodes: a raw chunk's own publish time (``t_ns``) is the time of its
outputs, and the inference node's partial batches are flushed when the next windows
message comes ``batch_ms`` or more after the oldest queued window (the live service
flushes on its clock at that time; the windows are the same, only the publish time
differs). The offline queue holds every window (nothing is dropped: there is no real
time to keep up with). The wiring is the pipeline's (afm_core/pipeline.py): what the
file gives the nodes is the source's keys (raw, run/start), each to every stage run
here that reads it, and a stage's outputs go on to the stages that read them.

:class:`Flags` is the one flattening of Modes messages (``afm analyze`` compares them,
``afm report`` draws them); :class:`Analysis` holds the nodes and what they produced.
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import threading
import zlib
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from afm_core import keys, pipeline
from afm_core import messages as m
from afm_core.features.node import FeaturizerConfig, FeaturizerNode
from replay import mcap_io

#: what the offline queue holds (the live default, 128, is sized for latency)
OFFLINE_QUEUE = 10_000_000
#: what the file gives the nodes run here: the source's keys (the nodes make the rest)
SOURCE = frozenset(p.name for p in pipeline.FPGA_SIM.outputs)
TOPICS = [
    f"{keys.PREFIX}/*/{n}"
    for n in (
        keys.RUN_START,
        keys.RAW,
        keys.TRUTH,
        keys.WINDOWS,
        keys.MODES,
        keys.ALERTS,
        "status/inference",
    )
]


@dataclass
class Flags:
    """Per-window results of one stream of Modes messages, in arrival order: the one
    flattening of Modes (``afm analyze`` compares them, ``afm report`` draws them)."""

    run_id: list[str] = field(default_factory=list)
    period_index: list[int] = field(default_factory=list)
    drive_frequency_hz: list[float] = field(default_factory=list)
    forecast_nrmse: list[float] = field(default_factory=list)  # nan where none
    probability: dict[int, dict[str, list[float]]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(list))
    )
    active: dict[int, dict[str, list[bool]]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(list))
    )
    activation: dict[int, list[list[float]]] = field(default_factory=lambda: defaultdict(list))
    alert_source: dict[int, str] = field(default_factory=dict)
    threshold: dict[int, dict[str, float]] = field(default_factory=dict)
    units: dict[int, list[int]] = field(default_factory=dict)
    batch_ends: list[tuple[str, int]] = field(default_factory=list)  # (run, last period)
    model: str = ""
    rule: str = ""

    def add(self, msg: m.Modes) -> None:
        self.batch_ends.append((msg.run_id, msg.period_index[-1]))
        self.run_id += [msg.run_id] * msg.n_windows
        self.period_index += msg.period_index
        self.drive_frequency_hz += msg.drive_frequency_hz
        self.forecast_nrmse += [math.nan if e is None else e for e in msg.forecast_nrmse]
        for mode, f in ((2, msg.mode2), (3, msg.mode3)):
            for s, p in f.probability.items():
                self.probability[mode][s] += p
            for s, a in f.active.items():
                self.active[mode][s] += a
            self.activation[mode] += f.activation
            self.alert_source[mode] = f.alert_source
            self.threshold[mode] = f.threshold
            self.units[mode] = f.units
        self.model, self.rule = msg.model, msg.rule

    def __len__(self) -> int:
        return len(self.period_index)

    def index(self) -> dict[tuple[str, int], int]:
        return {
            (r, p): i for i, (r, p) in enumerate(zip(self.run_id, self.period_index, strict=True))
        }


def modes_of(path: str | Path) -> Flags:
    """The live flags a recording holds (its ``modes`` messages)."""
    out = Flags()
    for rec in mcap_io.read_messages(path, [f"{keys.PREFIX}/*/{keys.MODES}"]):
        out.add(m.decode(rec.data, expect=m.Modes).msg)
    return out


def first_windows(path: str | Path) -> m.PeriodWindows | None:
    """The first recorded windows message (its thin and points say how the live
    featurizer ran), or None."""
    for rec in mcap_io.read_messages(path, [f"{keys.PREFIX}/*/{keys.WINDOWS}"]):
        return m.decode(rec.data, expect=m.PeriodWindows).msg
    return None


def _crc(a: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(a).view(np.uint8))


class Analysis:
    """The nodes and what they produced; feed it recorded messages with :meth:`feed`."""

    def __init__(
        self,
        inference_config=None,
        featurizer_config: FeaturizerConfig | None = None,
        batch_ends: list[tuple[str, int]] | None = None,
        full_batches: bool = False,
        keep_modes: bool = False,
        threaded: bool = False,
    ) -> None:
        from afm_core.inference import InferenceConfig, InferenceNode

        c = inference_config or InferenceConfig()
        if c.queue < OFFLINE_QUEUE:
            c = c.model_copy(update={"queue": OFFLINE_QUEUE})
        self.featurizer = FeaturizerNode(featurizer_config)
        self.config = c
        self.inference = InferenceNode(c)
        self.flags = Flags()
        self.modes: list[m.Modes] | None = [] if keep_modes else None
        self.alerts: list[m.Alert] = []
        self.forecasts = 0
        self.start_sample: dict[tuple[str, int], float] = {}  # (run, period) -> sample
        self.window_crc: dict[tuple[str, int], int] = {}
        self.recorded_crc: dict[tuple[str, int], int] = {}
        self.truth: list[m.Truth] = []
        self.live_alerts: list[m.Alert] = []
        self.live_status: dict | None = None
        self.live_windows = 0
        self.sample_rate_hz = 0.0
        self.counts: Counter[str] = Counter()
        self._now = 0
        self._ends = list(batch_ends or [])
        self._next_end = 0
        self._full = full_batches
        # the model on a thread of its own (torch and the featurizer's kernels release
        # the GIL): the file's reading and featurizing overlap the model calls. The
        # inference node sees the same payloads with the same times in the same order.
        self._work: queue.Queue | None = queue.Queue(256) if threaded else None
        self._error: BaseException | None = None
        self._thread = None
        if threaded:
            self._thread = threading.Thread(target=self._worker, name="analyze-inference")
            self._thread.start()

    def _take(self, outputs) -> None:
        for _, msg, _ in outputs:
            if isinstance(msg, m.Modes):
                self.flags.add(msg)
                if self.modes is not None:
                    self.modes.append(msg)
            elif isinstance(msg, m.Alert):
                self.alerts.append(msg)
            elif isinstance(msg, m.Forecast):
                self.forecasts += msg.n_windows

    def _windows(self, msg: m.PeriodWindows, arrays: dict[str, np.ndarray], now: int) -> None:
        for p, s, w in zip(
            arrays["period_index"], arrays["start_sample"], arrays["windows"], strict=True
        ):
            self.start_sample[(msg.run_id, int(p))] = float(s)
            self.window_crc[(msg.run_id, int(p))] = _crc(w)
        payload = bytes(m.encode(msg, arrays))
        if self._work is not None:
            self._work.put((payload, now))
        else:
            self._infer(payload, now)

    def _worker(self) -> None:
        try:
            while (item := self._work.get()) is not None:
                self._infer(*item)
        except BaseException as exc:  # re-raised by finish(), in the caller's thread
            self._error = exc
            while self._work.get() is not None:  # let the reader finish
                pass

    def _infer(self, payload: bytes, now: int) -> None:
        node = self.inference
        if self._ends:
            self._take(node.process(keys.WINDOWS, payload, now))
            self._live_batches(now)
            return
        # the partial batch that the live clock would have flushed by now
        while not self._full and node.due(now):
            self._take(node.step(now))
        self._take(node.process_payload(payload, now))

    def _live_batches(self, now: int) -> None:
        """Analyse the queue in the live service's batches: each batch ends where a live
        Modes message ended (windows the live queue dropped join the next batch)."""
        node = self.inference
        while (q := node.queued()) and self._next_end < len(self._ends):
            run, last = self._ends[self._next_end]
            if q[0][0] != run or q[0][1] > last:
                self._next_end += 1  # a batch of windows this featurizer never cut
                continue
            if q[-1][0] == run and q[-1][1] < last:
                return  # the rest of that batch is still to come
            n = sum(1 for r, p in q if r == run and p <= last)
            self._take(node.step(now, size=n))
            self._next_end += 1

    def feed(self, rec: mcap_io.Record) -> None:
        """One recorded message (any topic of :data:`TOPICS`): the source's keys go to
        the stages run here that read them, as the pipeline wires them (the featurizer's
        windows on to inference); the live outputs recorded are kept for comparison."""
        name = keys.name_of(rec.topic)[1]
        self.counts[name] += 1
        if name == keys.RAW:
            self._now = rec.publish_time
            if not self.sample_rate_hz:
                with contextlib.suppress(m.MessageError):  # the featurizer counts it
                    self.sample_rate_hz = m.decode(rec.data, expect=m.RawChunk).msg.sample_rate_hz
        if name in SOURCE:
            self._deliver(name, rec.data, self._now)
        if name == keys.TRUTH:
            self.truth.append(m.decode(rec.data, expect=m.Truth).msg)
        elif name == keys.ALERTS:
            self.live_alerts.append(m.decode(rec.data, expect=m.Alert).msg)
        elif name == keys.WINDOWS:
            d = m.decode(rec.data, expect=m.PeriodWindows)
            self.live_windows += d.msg.n_windows
            for p, w in zip(d.arrays["period_index"], d.arrays["windows"], strict=True):
                self.recorded_crc[(d.msg.run_id, int(p))] = _crc(w)
        elif name == "status/inference":
            self.live_status = json.loads(rec.data)

    def _deliver(self, name: str, payload: bytes, now: int) -> None:
        """A payload of the source to every stage run here that reads it, and what they
        make to the stages that read that (the featurizer's windows to inference, through
        its thread when it has one)."""
        if self.featurizer.STAGE.reads(name):
            for out_name, msg, arrays in self.featurizer.process(name, payload, now):
                if self.inference.STAGE.reads(out_name):
                    self._windows(msg, arrays, now)
        if self.inference.STAGE.reads(name):  # run/start: as the live services hear it
            self.inference.process(name, payload, now)

    def finish(self) -> None:
        """Analyse what is still queued, then clear what is active (as a stopping service)."""
        if self._thread is not None:
            self._work.put(None)
            self._thread.join()
            self._thread = None
            if self._error is not None:
                raise self._error
        node = self.inference
        now = self._now
        self._live_batches(now)
        while node.queued():
            self._take(node.step(now))
        self._take(node.close(now))


def featurizer_config_of(path: str | Path, thin: int | None = None) -> FeaturizerConfig:
    """The featurizer the recording's windows came from (its thin and points), else the
    defaults; ``thin`` overrides."""
    first = first_windows(path)
    c = FeaturizerConfig()
    over = {"points_per_period": first.points_per_period, "thin": first.thin} if first else {}
    if thin is not None:
        over["thin"] = thin
    return c.model_copy(update=over) if over else c


def analysis_of(path: str | Path, inference_config=None) -> Analysis:
    """The nodes run over a recording in full batches, their Modes messages kept (what
    ``afm report --analyze`` draws)."""
    a = Analysis(inference_config, featurizer_config_of(path), full_batches=True, keep_modes=True)
    for rec in mcap_io.read_messages(path, TOPICS):
        a.feed(rec)
    a.finish()
    return a
