"""analyze: re-run the featurizer and inference nodes over a recording, without Zenoh.

    python -m replay.analyze FILE --help     (or: afm analyze --help)

The recorded raw payloads go, bytes as recorded and in log-time order, through the very
nodes the live services run (:class:`~afm_core.features.node.FeaturizerNode`, then
:class:`~afm_core.inference.InferenceNode` on the encoded windows), as fast as they go.
No clock drives the nodes: a raw chunk's own publish time (``t_ns``) is the time of its
outputs, and the inference node's partial batches are flushed when the next windows
message comes ``batch_ms`` or more after the oldest queued window (the live service
flushes on its clock at that time; the windows are the same, only the publish time
differs). The offline queue holds every window (nothing is dropped: there is no real
time to keep up with).

What it reports: windows analysed, per mode and source the windows flagged, the debounced
alerts (the live service's debounce defaults), the speed as signal seconds per wall
second, and, when the recording holds them,

- ``truth``: flag F1 and AUC of every source against the truth's mode2_active and
  mode3_active (a window belongs to the truth step whose samples hold its start sample),
  and the forecasts' NRMSE;
- ``live``: the live ``modes`` and ``alerts`` compared window by window with the
  analysed ones (same run and period index): flags (booleans) exactly, probabilities
  within :data:`PROBABILITY_TOLERANCE`. Inference is deterministic, but only per batch
  composition: the same window in a batch of another size gets cell states that differ
  at the 1e-7 level (the matmul's blocking), which moved the QRNN sources' probabilities
  by up to 1.4e-6 on a recorded sweep (harmonic and ptp, which read the signal only, not
  at all). So by default (``--batches auto``) a recording with live modes is analysed in
  the live batches (each ends where a live Modes message ended): the probabilities then
  equal the live ones bit for bit;
- ``featurizer``: how many of the recorded windows the offline featurizer cut bit for bit.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import queue
import sys
import threading
import time
import zlib
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from afm_core import keys
from afm_core import messages as m
from afm_core.config import UserError, describe, input_file, output_file
from afm_core.features.node import FeaturizerConfig, FeaturizerNode
from afm_core.model import flags as fl
from afm_core.tidy import tidy
from replay import mcap_io

#: probabilities of the same window from batches of other sizes agree to this
PROBABILITY_TOLERANCE = 1e-5
#: what the offline queue holds (the live default, 128, is sized for latency)
OFFLINE_QUEUE = 10_000_000
BATCHES = ("auto", "live", "time", "full")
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


def raw_every_of(path: str | Path) -> int:
    """N of the recorder's ``--raw every:N`` (1: it kept every raw chunk, or does not
    say), from the ``modewatch`` metadata record a recorder's file opens with (before
    its first message: only the file's start is read)."""
    s = mcap_io.Scan()
    with contextlib.closing(mcap_io.scan(path, s)) as messages:
        next(messages, None)
    return mcap_io.raw_every(s.metadata)


def thinned_note(every: int) -> str:
    """Why the live flags of a recording of thinned raw are not compared, one line."""
    return (
        f"not compared: the recorder kept one raw chunk in {every} (raw every:{every}), "
        f"so the offline windows, flags and alerts come from 1/{every} of the signal, with "
        "gaps, not what the live service saw; record with --record-raw all (afm up) or "
        "--raw all (afm record) to compare"
    )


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
        """One recorded message (any topic of :data:`TOPICS`)."""
        name = keys.name_of(rec.topic)[1]
        self.counts[name] += 1
        if name == keys.RAW:
            self._now = now = rec.publish_time
            if not self.sample_rate_hz:
                with contextlib.suppress(m.MessageError):  # the featurizer counts it
                    self.sample_rate_hz = m.decode(rec.data, expect=m.RawChunk).msg.sample_rate_hz
            for out_name, msg, arrays in self.featurizer.process(name, rec.data, now):
                if out_name == keys.WINDOWS:
                    self._windows(msg, arrays, now)
        elif name == keys.RUN_START:  # as the live services hear it: its run is followed
            self.featurizer.process(name, rec.data, self._now)
            self.inference.process(name, rec.data, self._now)
        elif name == keys.TRUTH:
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


def run(
    path: str | Path,
    inference_config=None,
    featurizer_config: FeaturizerConfig | None = None,
    batches: str = "auto",
    progress: Callable[[int], None] | None = None,
    threaded: bool = True,
) -> dict[str, Any]:
    """Analyse a finished recording; the report as a JSON-ready dict (see the module doc).
    ``featurizer_config`` defaults to the recorded windows' thin and points (else the
    featurizer's defaults). ``batches``: ``time`` (flushed by message time, as the live
    service by its clock), ``live`` (the recorded Modes messages' batches, so that every
    window meets the same batch as it did live), ``auto`` (live when there are some),
    ``full`` (full batches only). ``threaded``: the model on a thread of its own."""
    if batches not in BATCHES:
        raise ValueError(f"batches must be one of {BATCHES}, not {batches!r}")
    live = modes_of(path)
    every = raw_every_of(path)
    # the live batches are for comparing with live flags, which thinned raw cannot be
    use_live = batches == "live" or (batches == "auto" and len(live) > 0 and every == 1)
    if featurizer_config is None:
        featurizer_config = featurizer_config_of(path)
    t_load = time.perf_counter()
    a = Analysis(
        inference_config,
        featurizer_config,
        live.batch_ends if use_live else None,
        full_batches=batches == "full",
        threaded=threaded,
    )
    t0 = time.perf_counter()
    try:
        for rec in mcap_io.read_messages(path, TOPICS):
            a.feed(rec)
            if progress is not None and rec.topic.endswith("/raw"):
                progress(1)
    finally:
        a.finish()
    wall = time.perf_counter() - t0
    out = report(a, live, wall, t0 - t_load, featurizer_config, str(path), every)
    out["batches"] = "live" if use_live else ("full" if batches == "full" else "time")
    return out


def _flag_summary(f: Flags) -> dict:
    out = {}
    for mode in fl.MODES:
        out[f"mode{mode}"] = {
            "alert_source": f.alert_source.get(mode),
            "flagged": {s: int(np.sum(v)) for s, v in sorted(f.active[mode].items())},
        }
    return out


def _alert_key(x: m.Alert) -> tuple:
    return (x.run_id, x.mode, x.transition, x.cause, x.period_index, x.confirmed_period_index)


def _alert_dict(x: m.Alert) -> dict:
    return {
        "mode": x.mode,
        "transition": x.transition,
        "cause": x.cause,
        "drive_frequency_hz": x.drive_frequency_hz,
        "period_index": x.period_index,
        "confirmed_period_index": x.confirmed_period_index,
        "probability": x.probability,
        "source": x.source,
    }


def compare_live(analysed: Flags, live: Flags, alerts: list, live_alerts: list) -> dict:
    """Window by window (same run and period): flags equal, probabilities within
    :data:`PROBABILITY_TOLERANCE`; debounced alerts equal."""
    mine = analysed.index()
    both = [(i, mine[k]) for k, i in live.index().items() if k in mine]
    # another model may have other sources: the ones both have are compared
    sources = {
        mode: sorted(set(live.active[mode]) & set(analysed.active[mode])) for mode in fl.MODES
    }
    equal, worst = 0, 0.0
    for i, j in both:
        same = True
        for mode in fl.MODES:
            for s in sources[mode]:
                same &= live.active[mode][s][i] == analysed.active[mode][s][j]
                worst = max(
                    worst, abs(live.probability[mode][s][i] - analysed.probability[mode][s][j])
                )
        equal += same
    debounced = [_alert_key(x) for x in live_alerts if x.cause == "debounced"]
    mine_alerts = [_alert_key(x) for x in alerts if x.cause == "debounced"]
    return {
        "model": live.model,
        "windows": len(live),
        "windows_compared": len(both),
        "windows_only_live": len(live) - len(both),
        "sources_compared": sources,
        "flags_equal": equal,
        "probability_max_abs_diff": worst,
        "probability_tolerance": PROBABILITY_TOLERANCE,
        "probabilities_within_tolerance": worst <= PROBABILITY_TOLERANCE,
        "alerts": len(live_alerts),
        "alerts_debounced": len(debounced),
        "alerts_equal": debounced == mine_alerts,
    }


def truth_scores(a: Analysis) -> dict | None:
    """F1/AUC of every source against the truth step each window's start sample lies in."""
    if not a.truth:
        return None
    by_run: dict[str, list[m.Truth]] = defaultdict(list)
    for t in a.truth:
        by_run[t.run_id].append(t)
    starts = {r: np.array([t.first_sample for t in ts]) for r, ts in by_run.items()}
    label = {2: [], 3: []}
    rows = []
    f = a.flags
    for i, (r, p) in enumerate(zip(f.run_id, f.period_index, strict=True)):
        s = a.start_sample.get((r, p))
        if s is None or r not in by_run:
            continue
        k = int(np.searchsorted(starts[r], s, side="right")) - 1
        if k < 0:
            continue
        t = by_run[r][k]
        if s >= t.first_sample + t.n_samples:
            continue
        rows.append(i)
        label[2].append(t.mode2_active)
        label[3].append(t.mode3_active)
    out: dict[str, Any] = {"windows_labelled": len(rows), "rule": a.truth[0].rule}
    for mode in fl.MODES:
        y = np.array(label[mode], bool)
        out[f"mode{mode}"] = {
            s: fl.scores(
                np.asarray(f.probability[mode][s])[rows], np.asarray(f.active[mode][s])[rows], y
            )
            for s in sorted(f.probability[mode])
        }
    return out


def _nan_to_none(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x


def report(
    a: Analysis,
    live: Flags,
    wall: float,
    load_s: float,
    fc: FeaturizerConfig,
    path: str,
    raw_every: int = 1,
) -> dict:
    """The JSON report. With ``raw_every`` > 1 (a recording of one raw chunk in N) the
    offline results are not compared with the recorded live ones: ``live`` says why."""
    samples = a.featurizer.counters["samples_in"]
    signal_s = samples / a.sample_rate_hz if a.sample_rate_hz else 0.0
    nrmse = np.asarray(a.flags.forecast_nrmse, float)
    nrmse = nrmse[np.isfinite(nrmse)]
    recorded = a.recorded_crc
    node = a.inference
    out: dict[str, Any] = {
        "file": path,
        "raw_every": raw_every,
        "model": node.describe(),
        "windows_analysed": len(a.flags),
        "flags": _flag_summary(a.flags),
        "alerts": [_alert_dict(x) for x in a.alerts],
        "speed": {
            "signal_s": round(signal_s, 6),
            "wall_s": round(wall, 3),
            "model_load_s": round(load_s, 3),
            "x_real_time": round(signal_s / wall, 4) if wall > 0 else None,
            "windows_per_s": round(len(a.flags) / wall, 1) if wall > 0 else None,
        },
        "featurizer": {
            "thin": fc.thin,
            "points_per_period": fc.points_per_period,
            "chunks": a.counts[keys.RAW],
            "windows": len(a.window_crc),
            "windows_recorded": len(recorded),
            "windows_equal_recorded": (
                sum(a.window_crc.get(k) == v for k, v in recorded.items())
                if raw_every == 1
                else None
            ),
            "counters": dict(a.featurizer.counters),
        },
        "inference": {"counters": dict(node.counters)},
        "forecast": {
            "windows_forecast": a.forecasts,
            "nrmse_windows": int(nrmse.size),
            "nrmse_median": float(np.median(nrmse)) if nrmse.size else None,
            "nrmse_mean": float(nrmse.mean()) if nrmse.size else None,
        },
        "truth": truth_scores(a),
        "live": None,
    }
    if len(live) and raw_every > 1:
        out["live"] = {
            "compared": False,
            "why": thinned_note(raw_every),
            "model": live.model,
            "windows": len(live),
            "alerts": len(a.live_alerts),
        }
    elif len(live):
        cmp = {"compared": True, **compare_live(a.flags, live, a.alerts, a.live_alerts)}
        counters = (a.live_status or {}).get("counters", {})
        cmp["dropped"] = int(counters.get("dropped", 0))
        cmp["windows_recorded"] = a.live_windows
        out["live"] = cmp
    return tidy(_nan_to_none(out))


def summary_lines(r: dict) -> list[str]:
    """The few lines ``afm analyze`` prints."""
    sp = r["speed"]
    lines = [
        f"{r['windows_analysed']} windows analysed in {sp['wall_s']:.2f} s of "
        f"{sp['signal_s']:.4f} s of signal: {sp['x_real_time']} x real time "
        f"(thin {r['featurizer']['thin']}, model load {sp['model_load_s']:.1f} s)"
    ]
    for mode in fl.MODES:
        f = r["flags"][f"mode{mode}"]
        flagged = ", ".join(f"{s} {n}" for s, n in f["flagged"].items())
        lines.append(f"mode {mode} (alerts from {f['alert_source']}): flagged {flagged}")
    lines.append(
        f"alerts: {len(r['alerts'])} "
        + " ".join(
            f"m{x['mode']}:{x['transition']}@{x['drive_frequency_hz']:.0f}Hz" for x in r["alerts"]
        )
    )
    if r["truth"]:
        for mode in fl.MODES:
            sc = r["truth"][f"mode{mode}"]
            parts = [
                f"{s} F1 {v['f1'] if v['f1'] is not None else float('nan'):.3f} "
                f"AUC {v['auc'] if v['auc'] is not None else float('nan'):.3f}"
                for s, v in sc.items()
            ]
            lines.append(f"truth mode {mode}: " + "; ".join(parts))
    if r["forecast"]["nrmse_median"] is not None:
        lines.append(f"forecast NRMSE median {r['forecast']['nrmse_median']:.4f}")
    if r["live"] and not r["live"]["compared"]:
        lines.append(f"live: {r['live']['why']}")
    elif r["live"]:
        lv = r["live"]
        lines.append(
            f"live: {lv['flags_equal']}/{lv['windows_compared']} windows with equal flags "
            f"({lv['windows']} live, {lv['dropped']} dropped live), probabilities within "
            f"{lv['probability_max_abs_diff']:.1e}, alerts equal: {lv['alerts_equal']}"
        )
    return lines


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm analyze",
        description="Re-run the featurizer and inference nodes over a recording's raw "
        "messages offline (no Zenoh), as fast as possible; report windows analysed, flags "
        "per mode and source, alerts, speed (x real time), F1/AUC against recorded truth, "
        "forecast NRMSE, and agreement with the recorded live flags.",
    )
    p.add_argument("file", help="a finished .mcap with raw messages")
    p.add_argument("--model", metavar="PATH", help="model.ts (default: the shipped model)")
    p.add_argument("--json", metavar="OUT", help="write the full report as JSON here")
    p.add_argument(
        "--thin", type=int, help="one window every THIN periods (default: the recording's)"
    )
    p.add_argument("--batch", type=int, help="most windows a model call (default: the service's)")
    p.add_argument(
        "--batch-ms", type=float, help="partial batch flush, ms of message time (default: 2)"
    )
    p.add_argument(
        "--batches",
        choices=BATCHES,
        default="auto",
        help="time: flush partial batches by message time like the live service by its "
        "clock; live: the recorded modes messages' batches (the same windows together, so "
        "probabilities equal bit for bit); full: full batches only (fastest); auto: live "
        "when the recording holds modes, else time (default)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    p.add_argument(
        "--forecast-every", type=int, metavar="K", help="forecast every K-th window (default: 10)"
    )
    for mode in (2, 3):
        p.add_argument(f"--source-mode{mode}", metavar="SOURCE", help=f"mode {mode} alert source")
    return p


def cli(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # the paths first: before torch loads (seconds) and the file is read (minutes)
    mcap_io.check_finished(args.file)
    if not mcap_io.topics_of(args.file, [f"{keys.PREFIX}/*/{keys.RAW}"]):
        raise UserError(
            f"{args.file}: no raw chunks to analyse (recorded with raw off?); afm report "
            "draws what it holds"
        )
    if args.model:
        input_file(args.model, "a model (model.ts with its model.json)", ".ts")
    if args.json:
        output_file(args.json, "--json")
    from afm_core.inference import InferenceConfig

    over = {
        k: v
        for k, v in (
            ("model_path", args.model),
            ("batch", args.batch),
            ("batch_ms", args.batch_ms),
            ("forecast_every", args.forecast_every),
            ("source_mode2", args.source_mode2),
            ("source_mode3", args.source_mode3),
        )
        if v is not None
    }
    try:
        config = InferenceConfig(**over)
    except ValidationError as exc:
        raise UserError(describe(exc)) from None
    try:
        fc = featurizer_config_of(args.file, args.thin)
        import torch

        torch.set_num_threads(args.threads)
        result = run(args.file, config, fc, args.batches)
    except UserError:
        raise
    except (mcap_io.McapError, OSError, ValueError) as exc:
        print(f"afm analyze: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    print("\n".join(summary_lines(result)))
    return 0
