"""analyze: re-run the featurizer and inference nodes over a recording, and report.

    afm analyze FILE --help

The nodes run as :mod:`replay.offline` runs them, as fast as they go with message time as
the clock; their flags are compared with the live ones and scored against the truth as
:mod:`replay.compare` does.

What it reports: windows analysed, per mode and source the windows flagged, the debounced
alerts (the live service's debounce defaults), the speed as signal seconds per wall
second, and, when the recording holds them,

- ``truth``: flag F1 and AUC of every source against the truth's mode2_active and
  mode3_active, and the forecasts' NRMSE;
- ``live``: the live ``modes`` and ``alerts`` compared window by window with the
  analysed ones: flags exactly, probabilities within
  :data:`~replay.compare.PROBABILITY_TOLERANCE`. By default (``--batches auto``) a
  recording with live modes is analysed in the live batches, so that the probabilities
  equal the live ones bit for bit (why: :mod:`replay.compare`);
- ``featurizer``: how many of the recorded windows the offline featurizer cut bit for bit.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from afm_core import keys
from afm_core import messages as m
from afm_core.config import UserError, describe, input_file, output_file
from afm_core.features.node import FeaturizerConfig
from afm_core.model import flags as fl
from afm_core.tidy import tidy
from replay import mcap_io
from replay.compare import compare_live, truth_scores
from replay.offline import TOPICS, Analysis, Flags, featurizer_config_of, modes_of

BATCHES = ("auto", "live", "time", "full")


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
