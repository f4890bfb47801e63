"""report: the figures of a recorded run as PNG files and one HTML page.

    afm report FILE [-o DIR] --help

From what a recording holds (nothing is re-computed unless ``--analyze``):

- ``frequency_response.png``: amplitude and minimum deflection of every period (the
  featurizer's ``periods`` scalars) against drive frequency as a light line (forward
  solid, backward dashed, broken at gaps), and a marker at each analysed window's own
  period coloured by its flags (``modes``: the alert sources' flags of modes 2 and 3);
  a period without an analysed window carries no flag;
- ``orbits.png``: a few windows as orbits, u against u-dot (one per flag state where
  there is one), with the model's forecast of the next period beside the window that
  followed it when ``pred`` (Forecast) messages were recorded;
- ``hidden_units.png``: the selected units' mean |c_t| of every analysed window (the
  ``activation`` of the ``modes`` messages: the paper's Fig. 6 quantity) against signal
  time, s since run start (grey where no window was analysed);
- ``timeline.png``: over signal time, the drive frequency, the truth's mode activity (a
  lane per mode), the alert source probabilities, and the alerts (onset solid, clear
  dashed);
- ``maps.png``, only for a scanned sample (a truth with ``pixel_x`` >= 0): a panel a map,
  one value a pixel (replay.maps): the material under the tip, the mean amplitude and
  6th and 17th harmonics of the periods in the pixel, the share of its analysed windows
  flagged for mode 2 and for mode 3, the share of its time the truth had mode 2 active,
  and the drive frequency held (time-weighted); the caption gives the harmonic maps'
  rank AUC against the material map;
- ``index.html``: the figures (linked by relative name), each with a caption in words,
  and a summary table (with a scan: pixels mapped, the harmonic maps' AUCs).

The output folder is ``-o DIR``, or beside the recording, named after it
(``runs/a.mcap`` -> ``runs/a-report/``). A figure whose data the recording lacks is left
out and the page says why (``missing``; ``skipped`` for maps.png of a recording that
is not a scan). With ``--analyze`` a recording without ``modes`` is analysed
offline first (replay.analyze) and its flags, activations and alerts are drawn instead.
"""

from __future__ import annotations

import argparse
import html
import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from afm_core import keys
from afm_core import messages as m
from afm_core.config import UserError, output_folder
from replay import maps, mcap_io
from replay.offline import Flags, analysis_of

#: at most this many periods are drawn in the frequency response (every k-th beyond)
MAX_POINTS = 40_000
#: windows kept for the orbits (every k-th beyond)
MAX_WINDOWS = 5_000
#: flag state -> (label, colour)
STATES = {
    0: ("no mode flagged", "0.55"),
    2: ("mode 2", "tab:orange"),
    3: ("mode 3", "tab:blue"),
    5: ("modes 2 and 3", "tab:purple"),
}


@dataclass
class Run:
    """What one run of a recording holds, gathered in one pass."""

    periods: dict[str, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))
    windows: dict[int, np.ndarray] = field(default_factory=dict)  # period -> (2, N)
    window_freq: dict[int, float] = field(default_factory=dict)
    forecasts: dict[int, np.ndarray] = field(default_factory=dict)  # period -> (2, N)
    truth: list[m.Truth] = field(default_factory=list)
    alerts: list[m.Alert] = field(default_factory=list)
    modes: list[m.Modes] = field(default_factory=list)
    sample_rate_hz: float = 0.0
    windows_seen: int = 0
    #: RunStart's config (the simulator's settings; a scan has "scan" and "sample")
    config: dict[str, Any] = field(default_factory=dict)
    #: the harmonic orders the periods messages recorded (periods["harmonics_nm"] holds
    #: a column per order of maps.HARMONICS, NaN where a message lacks it)
    harmonic_orders: list[int] = field(default_factory=list)


def read(path: str | Path) -> dict[str, Run]:
    """Every run of a recording (by run id), from its periods, windows, pred, modes,
    alerts and truth messages, with its RunStart's config."""
    names = (keys.PERIODS, keys.WINDOWS, keys.PRED, keys.MODES, keys.ALERTS, keys.TRUTH)
    topics = [f"{keys.PREFIX}/*/{n}" for n in (*names, keys.RUN_START)]
    runs: dict[str, Run] = defaultdict(Run)
    configs: dict[str, dict[str, Any]] = {}
    for rec in mcap_io.read_messages(path, topics):
        try:
            d = m.decode(rec.data)
        except m.MessageError:
            continue
        if isinstance(d.msg, m.RunStart):  # a run of its own only with data beside it
            configs[d.msg.run_id] = dict(d.msg.config)
        else:
            add(runs[d.msg.run_id], d)
    for run_id, config in configs.items():
        if run_id in runs:
            runs[run_id].config = config
    return dict(runs)


def add(run: Run, d: m.Decoded) -> None:
    """One decoded message into its run."""
    msg, a = d.msg, d.arrays
    if isinstance(msg, m.PeriodScalars):
        run.sample_rate_hz = msg.sample_rate_hz
        for name in (
            "period_index",
            "start_sample",
            "drive_frequency_hz",
            "amplitude_nm",
            "min_deflection_nm",
        ):
            run.periods[name].append(np.array(a[name]))
        orders = list(msg.harmonic_orders)
        run.harmonic_orders += [o for o in orders if o not in run.harmonic_orders]
        h = np.full((msg.n_periods, len(maps.HARMONICS)), np.nan, np.float32)
        for j, order in enumerate(maps.HARMONICS):
            if order in orders:
                h[:, j] = a["harmonics_nm"][:, orders.index(order)]
        run.periods["harmonics_nm"].append(h)
    elif isinstance(msg, m.PeriodWindows):
        for p, f, w in zip(a["period_index"], a["drive_frequency_hz"], a["windows"], strict=True):
            run.windows_seen += 1
            if run.windows_seen <= MAX_WINDOWS or run.windows_seen % 10 == 0:
                run.windows[int(p)] = np.array(w)
                run.window_freq[int(p)] = float(f)
    elif isinstance(msg, m.Forecast):
        for p, fc in zip(a["period_index"], a["forecast"], strict=True):
            run.forecasts[int(p)] = np.array(fc)
    elif isinstance(msg, m.Modes):
        run.modes.append(msg)
    elif isinstance(msg, m.Alert):
        run.alerts.append(msg)
    elif isinstance(msg, m.Truth):
        run.truth.append(msg)


# --- what the figures read -------------------------------------------------------------


def periods_of(run: Run) -> dict[str, np.ndarray]:
    return {k: np.concatenate(v) for k, v in run.periods.items()} if run.periods else {}


@dataclass
class WindowFlags:
    """The alert sources' flags, probabilities and activations of every analysed window."""

    period_index: np.ndarray
    drive_frequency_hz: np.ndarray
    flag: dict[int, np.ndarray]
    probability: dict[int, np.ndarray]
    threshold: dict[int, float]
    source: dict[int, str]
    activation: dict[int, np.ndarray]  # (windows, units)
    units: dict[int, list[int]]


def window_flags(modes: list[m.Modes]) -> WindowFlags | None:
    """The alert source's flags of each mode (``both``: qrnn and harmonic agree), from
    the Modes flattened as ``afm analyze`` flattens them (``offline.Flags``)."""
    if not modes:
        return None
    f = Flags()
    for msg in modes:
        f.add(msg)
    flag, prob, thr, act = {}, {}, {}, {}
    for mode in (2, 3):
        s = f.alert_source[mode]
        names = ("qrnn", "harmonic") if s == "both" else (s,)
        flag[mode] = np.logical_and.reduce([np.array(f.active[mode][n], bool) for n in names])
        prob[mode] = np.minimum.reduce([np.array(f.probability[mode][n], float) for n in names])
        thr[mode] = max(f.threshold[mode][n] for n in names)
        act[mode] = np.array(f.activation[mode], float)
    return WindowFlags(
        np.array(f.period_index, np.int64),
        np.array(f.drive_frequency_hz),
        flag,
        prob,
        thr,
        dict(f.alert_source),
        act,
        dict(f.units),
    )


def state_of_windows(period_index: np.ndarray, wf: WindowFlags | None) -> np.ndarray:
    """Flag state (0, 2, 3, 5 = both) of the analysed window of each period, -1 where no
    window of that period was analysed: a flag belongs to its window only, never to the
    periods after it (windows are thinned, and dropped under load)."""
    period_index = np.asarray(period_index)
    if wf is None or wf.period_index.size == 0:
        return np.full(period_index.shape, -1)
    order = np.argsort(wf.period_index, kind="stable")
    pi = wf.period_index[order]
    state = (wf.flag[2][order] * 2 + wf.flag[3][order] * 3).astype(int)
    k = np.clip(np.searchsorted(pi, period_index), 0, pi.size - 1)
    return np.where(pi[k] == period_index, state[k], -1)


def analysed_rows(period_index: np.ndarray, wf: WindowFlags | None) -> tuple[np.ndarray, ...]:
    """(rows, state, drive frequency in Hz) of each analysed window whose period is among
    ``period_index`` (sorted): ``rows`` index ``period_index``; a window whose period was
    not recorded is left out (there is no amplitude to draw it at)."""
    if wf is None or wf.period_index.size == 0 or period_index.size == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    k = np.clip(np.searchsorted(period_index, wf.period_index), 0, period_index.size - 1)
    ok = period_index[k] == wf.period_index
    state = (wf.flag[2] * 2 + wf.flag[3] * 3).astype(int)
    return k[ok], state[ok], wf.drive_frequency_hz[ok]


def directions(freq: np.ndarray) -> np.ndarray:
    """+1 (forward) or -1 (backward) of each period from the drive frequency's trend
    (the sign of its last change; a sweep starts forward). Changes within 1e-9 of the
    frequency are the rounding of period bounds, not a step."""
    change = np.diff(freq, prepend=freq[:1])
    step = np.sign(np.where(np.abs(change) > 1e-9 * np.abs(freq), change, 0.0))
    step[0] = step[0] or 1
    idx = np.where(step != 0, np.arange(step.size), 0)
    np.maximum.accumulate(idx, out=idx)
    return step[idx].astype(int)


def broken(x: np.ndarray, y: np.ndarray, breaks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x``, ``y`` with NaN before each point where ``breaks`` is True, so that a line is
    not drawn across a stretch with no data (a gap, a turn of the sweep)."""
    idx = np.flatnonzero(breaks)
    return np.insert(np.asarray(x, float), idx, np.nan), np.insert(
        np.asarray(y, float), idx, np.nan
    )


def gaps(x: np.ndarray, factor: float = 3.0) -> np.ndarray:
    """True where ``x`` (increasing) jumps by more than ``factor`` times its usual step."""
    d = np.diff(x, prepend=x[:1]) if x.size else np.zeros(0)
    usual = np.median(d[1:]) if x.size > 1 else 0.0
    return d > factor * usual


def signal_clock(run: Run):
    """Seconds since run start of period indices (their recorded periods' start sample
    over the sample rate, interpolated between recorded periods); None without periods."""
    p = periods_of(run)
    if not p:
        return None
    order = np.argsort(p["period_index"], kind="stable")
    pi = p["period_index"][order]
    t = p["start_sample"][order] / (run.sample_rate_hz or 250e6)
    return lambda period: np.interp(period, pi, t)


def wide_gaps(x: np.ndarray, pixels: int = 800) -> tuple[np.ndarray, float]:
    """(True before each point of ``x`` (increasing) that follows a gap of more than
    three usual steps and more than two of ``pixels`` across the axis, the half-width
    of a column beside such a gap: a usual half-step, at least half a pixel)."""
    d = np.diff(x, prepend=x[:1])
    usual = float(np.median(d[1:])) if x.size > 1 else 0.0
    pixel = float(x[-1] - x[0]) / pixels if x.size else 0.0
    return d > max(3 * usual, 2 * pixel), (max(usual, pixel) / 2) or 0.5


def cells(x: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column edges (n + 1 + gaps) and values (n + gaps, units) for a map of ``a``
    (n windows, units) over ``x`` (increasing): a column reaches halfway to its
    neighbours, and each of ``wide_gaps`` is a NaN column, left undrawn, so that a burst
    of windows stays visible and no unanalysed stretch is painted."""
    brk, half = wide_gaps(x)
    edges, cols = [x[0] - half], [a[0]]
    blank = np.full(a.shape[1], np.nan)
    for i in range(1, x.size):
        if brk[i]:
            edges += [x[i - 1] + half, x[i] - half]
            cols += [blank, a[i]]
        else:
            edges.append((x[i - 1] + x[i]) / 2)
            cols.append(a[i])
    edges.append(x[-1] + half)
    return np.array(edges), np.array(cols)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110)
    _plt().close(fig)


#: where there is no signal time, the x axis of the timeline and the hidden units
NO_TIME = "period index (no periods messages, so no signal time)"
TIME = "signal time (s since run start)"


# --- figures: each figure_* returns (figure, what it drew); plot_* saves it ------------


def figure_frequency_response(run: Run, wf: WindowFlags | None):
    """Every period as a light line (forward solid, backward dashed), and a marker at each
    analysed window's own period coloured by its flags: nothing between windows."""
    plt = _plt()
    p = periods_of(run)
    order = np.argsort(p["period_index"], kind="stable")
    pi, freq = p["period_index"][order], p["drive_frequency_hz"][order]
    start = p["start_sample"][order]
    direction = directions(freq)
    step = max(1, freq.size // MAX_POINTS)
    sel = np.arange(0, freq.size, step)
    rows, wstate, wfreq = analysed_rows(pi, wf)
    wstep = max(1, rows.size // MAX_POINTS)
    rows, wstate, wfreq = rows[::wstep], wstate[::wstep], wfreq[::wstep]
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True, layout="constrained")
    for ax, name, label in (
        (axes[0], "amplitude_nm", "amplitude (nm)"),
        (axes[1], "min_deflection_nm", "minimum deflection (nm)"),
    ):
        y = p[name][order]
        first = ax is axes[0]
        for d, marker, dname, ls in ((1, ">", "forward", "-"), (-1, "<", "backward", "--")):
            ds = sel[direction[sel] == d]
            if ds.size:  # broken where the sweep turns (rows skipped) or periods are missing
                brk = (
                    (np.diff(ds, prepend=ds[0]) > step)
                    | (np.diff(pi[ds], prepend=pi[ds[0]]) > 2 * step)
                    | gaps(start[ds])  # samples the featurizer skipped (overruns)
                )
                ax.plot(
                    *broken(freq[ds] / 1e3, y[ds], brk),
                    ls=ls,
                    lw=0.7,
                    color="0.8",
                    zorder=1,
                    label=f"{dname} sweep: every period" if first else None,
                )
            mine = direction[rows] == d
            for s, (slabel, colour) in STATES.items():
                pick = mine & (wstate == s)
                if pick.any():
                    ax.scatter(
                        wfreq[pick] / 1e3,
                        y[rows[pick]],
                        s=16 if s else 10,
                        marker=marker,
                        color=colour,
                        linewidths=0,
                        label=f"{dname} window: {slabel}" if first else None,
                        zorder=3 if s else 2,
                    )
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("drive frequency (kHz)")
    fig.legend(loc="outside right upper", fontsize=8, markerscale=1.5)
    axes[0].set_title(
        f"frequency response: {freq.size:,} periods (line), {rows.size:,} analysed windows "
        "(markers, by flags)"
        if wf
        else f"frequency response: {freq.size:,} periods (no flags: no modes messages)",
        fontsize=10,
    )
    by_state = {label: int((wstate == s).sum()) for s, (label, _) in STATES.items()}
    return fig, {
        "periods": int(freq.size),
        "drawn": int(sel.size),
        "forward": int((direction == 1).sum()),
        "backward": int((direction == -1).sum()),
        "windows_analysed": int(wf.period_index.size) if wf else 0,
        "windows_drawn": int(rows.size),
        "by_state": by_state,
        "sources": dict(wf.source) if wf else {},
    }


def plot_frequency_response(run: Run, wf: WindowFlags | None, path: Path) -> dict:
    fig, info = figure_frequency_response(run, wf)
    _save(fig, path)
    return info


def pick_orbits(run: Run, wf: WindowFlags | None, n: int = 4) -> list[int]:
    """Period indices of up to ``n`` recorded windows: one of each flag state there is,
    then spread over the run; windows followed by a forecast first."""
    have = np.array(sorted(run.windows))
    if not have.size:
        return []
    chosen: list[int] = []
    if wf is not None:
        state = state_of_windows(have, wf)
        for s in STATES:
            cand = have[state == s]
            if cand.size:
                fc = [p for p in cand if p in run.forecasts]
                chosen.append(int(fc[len(fc) // 2] if fc else cand[cand.size // 2]))
    for p in have[np.linspace(0, have.size - 1, n).astype(int)]:
        if len(chosen) >= n:
            break
        if int(p) not in chosen:
            chosen.append(int(p))
    return sorted(chosen[:n])


def figure_orbits(run: Run, wf: WindowFlags | None):
    plt = _plt()
    picks = pick_orbits(run, wf)
    have = np.array(sorted(run.windows))
    fig, axes = plt.subplots(
        1, len(picks), figsize=(3.6 * len(picks), 3.6), squeeze=False, layout="constrained"
    )
    state = state_of_windows(np.array(picks), wf) if picks else []
    drawn_forecasts = 0
    for ax, p, s in zip(axes[0], picks, state, strict=True):
        w = run.windows[p]
        ax.plot(w[0], w[1] / 1e6, color="k", lw=1.2, label=f"window {p}")
        fc = run.forecasts.get(p)
        nxt = have[have > p]
        if fc is not None:
            ax.plot(fc[0], fc[1] / 1e6, color="tab:red", ls="--", lw=1.0, label="forecast of next")
            drawn_forecasts += 1
            if nxt.size:
                w2 = run.windows[int(nxt[0])]
                ax.plot(w2[0], w2[1] / 1e6, color="tab:green", lw=0.8, label=f"actual {nxt[0]}")
        label = STATES.get(int(s), ("not analysed",))[0]
        ax.set_title(f"{run.window_freq[p] / 1e3:.2f} kHz: {label}", fontsize=9)
        ax.set_xlabel("u (nm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[0][0].set_ylabel("u-dot (nm/us)")
    return fig, {"windows": picks, "forecasts_drawn": drawn_forecasts}


def plot_orbits(run: Run, wf: WindowFlags | None, path: Path) -> dict:
    fig, info = figure_orbits(run, wf)
    _save(fig, path)
    return info


def figure_hidden_units(run: Run, wf: WindowFlags):
    """The selected units' mean |c_t| of each analysed window over signal time (blank
    where no window was analysed), the drive frequency beside it."""
    plt = _plt()
    order = np.argsort(wf.period_index, kind="stable")
    clock = signal_clock(run)
    x = clock(wf.period_index[order]) if clock else wf.period_index[order].astype(float)
    fig, axes = plt.subplots(2, 1, figsize=(11, 6), sharex=True, layout="constrained")
    for ax, mode in zip(axes, (2, 3), strict=True):
        a = wf.activation[mode][order]
        edges, cols = cells(x, a)
        im = ax.pcolormesh(
            edges, np.arange(a.shape[1] + 1) - 0.5, cols.T, cmap="magma", shading="flat"
        )
        ax.set_facecolor("0.75")  # no window analysed: unlike any colour of the map
        ax.set_yticks(range(a.shape[1]), [str(u) for u in wf.units[mode]])
        ax.set_ylabel(f"mode {mode}: unit")
        fig.colorbar(im, ax=ax, label="mean |c_t|")
        twin = ax.twinx()
        twin.plot(
            *broken(x, wf.drive_frequency_hz[order] / 1e3, wide_gaps(x)[0]),
            color="c",
            lw=0.8,
        )
        twin.set_ylabel("drive frequency (kHz)", color="c")
    axes[1].set_xlabel(TIME if clock else NO_TIME)
    axes[0].set_title(
        f"hidden units selected for each mode: mean |c_t| in each of {x.size:,} analysed "
        "windows (grey: none analysed)",
        fontsize=10,
    )
    return fig, {
        "windows": int(x.size),
        "units": {k: list(v) for k, v in wf.units.items()},
        "x": "time" if clock else "period index",
    }


def plot_hidden_units(run: Run, wf: WindowFlags, path: Path) -> dict:
    fig, info = figure_hidden_units(run, wf)
    _save(fig, path)
    return info


def truth_spans(truth: list[m.Truth], mode: int) -> list[tuple[int, int]]:
    """(first sample, samples) of each stretch where the truth has ``mode`` active,
    contiguous steps merged; a state ends where the next truth begins (a scan's truth
    says the samples to its pixel's end, which a later drive change cuts short)."""
    ts = sorted(truth, key=lambda t: t.first_sample)
    spans: list[list[int]] = []
    for i, t in enumerate(ts):
        n = t.n_samples
        if i + 1 < len(ts):
            n = min(n, ts[i + 1].first_sample - t.first_sample)
        if n <= 0 or not getattr(t, f"mode{mode}_active"):
            continue
        if spans and spans[-1][0] + spans[-1][1] == t.first_sample:
            spans[-1][1] += n
        else:
            spans.append([t.first_sample, n])
    return [(a, n) for a, n in spans]


COLOURS = {2: "tab:orange", 3: "tab:blue"}


def figure_timeline(run: Run, wf: WindowFlags | None):
    """Drive frequency, the truth's mode activity (a lane per mode) and the flag
    probabilities over signal time; the alerts as vertical lines through all three."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    plt = _plt()
    p = periods_of(run)
    fs = run.sample_rate_hz or 250e6
    clock = signal_clock(run)

    def time_of(period):
        return clock(period) if clock else np.asarray(period, float)

    fig, axes = plt.subplots(
        3, 1, figsize=(11, 7), sharex=True, height_ratios=(3, 1, 3), layout="constrained"
    )
    handles: list = []
    ax = axes[0]
    if p:
        order = np.argsort(p["period_index"], kind="stable")[
            :: max(1, p["period_index"].size // MAX_POINTS)
        ]
        t = time_of(p["period_index"][order])
        ax.plot(*broken(t, p["drive_frequency_hz"][order] / 1e3, gaps(t)), color="k", lw=0.8)
    ax.set_ylabel("drive frequency\n(kHz)")
    ax = axes[1]
    for lane, mode in enumerate((2, 3)):
        spans = truth_spans(run.truth, mode)
        if clock:
            spans = [(a / fs, n / fs) for a, n in spans]
        ax.broken_barh(spans, (lane - 0.4, 0.8), color=COLOURS[mode], lw=0)
        if run.truth:
            handles.append(
                Patch(color=COLOURS[mode], label=f"truth: mode {mode} active ({len(spans)} spans)")
            )
    ax.set_yticks((0, 1), ("mode 2", "mode 3"))
    ax.set_ylim(-0.6, 1.6)
    ax.set_ylabel("truth")
    if not run.truth:
        ax.text(0.5, 0.5, "no truth in this recording", transform=ax.transAxes, ha="center")
    ax = axes[2]
    if wf is not None:
        order = np.argsort(wf.period_index, kind="stable")
        t = time_of(wf.period_index[order])
        for mode in (2, 3):
            (line,) = ax.plot(
                *broken(t, wf.probability[mode][order], gaps(t)),
                color=COLOURS[mode],
                lw=0.8,
                label=f"mode {mode} probability ({wf.source[mode]})",
            )
            handles.append(line)
            handles.append(
                ax.axhline(
                    wf.threshold[mode],
                    color=COLOURS[mode],
                    lw=0.8,
                    ls=":",
                    label=f"mode {mode} threshold",
                )
            )
    else:
        ax.text(0.5, 0.5, "no flags (no modes messages)", transform=ax.transAxes, ha="center")
    seen = set()
    for a in run.alerts:
        t = float(time_of(a.confirmed_period_index))
        ls = "-" if a.transition == "onset" else "--"
        for axis in axes:
            axis.axvline(t, color=COLOURS[a.mode], ls=ls, lw=1.0, alpha=0.8)
        if (a.mode, a.transition) not in seen:
            seen.add((a.mode, a.transition))
            handles.append(
                Line2D(
                    [],
                    [],
                    color=COLOURS[a.mode],
                    ls=ls,
                    label=f"alert: mode {a.mode} {a.transition}",
                )
            )
    ax.set_ylim(-0.02, 1.05)
    ax.set_ylabel("probability")
    ax.set_xlabel(TIME if clock else NO_TIME)
    axes[0].set_title(
        f"the run over time: drive frequency, truth, flag probabilities and {len(run.alerts)} "
        "alerts",
        fontsize=10,
    )
    if handles:
        fig.legend(handles=handles, loc="outside right upper", fontsize=8)
    onsets = sum(a.transition == "onset" for a in run.alerts)
    return fig, {
        "alerts": len(run.alerts),
        "onsets": onsets,
        "truth_steps": len(run.truth),
        "x": "time" if clock else "period index",
    }


def plot_timeline(run: Run, wf: WindowFlags | None, path: Path) -> dict:
    fig, info = figure_timeline(run, wf)
    _save(fig, path)
    return info


def ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def map_panels(pm: maps.PixelMaps, wf: WindowFlags | None, run: Run):
    """(title, map, colour bar label, colour map, why it is empty) of each panel of
    ``maps.png`` but the material's."""
    orders = ", ".join(map(str, pm.harmonic_orders)) or "none"
    no_periods = "no periods messages" if not run.periods else None
    no_flags = "no modes messages" if wf is None else None
    out = [("amplitude (nm)", pm.amplitude_nm, "nm", "viridis", no_periods)]
    for h in maps.HARMONICS:
        why = no_periods or (
            f"the periods record no {ordinal(h)} harmonic\n(orders: {orders})"
            if h in pm.missing_harmonics
            else None
        )
        out.append((f"{ordinal(h)} harmonic (nm)", pm.harmonic_nm[h], "nm", "magma", why))
    for mode, cmap in ((2, "Oranges"), (3, "Blues")):
        out.append(
            (
                f"mode {mode}: windows flagged\n(fraction of analysed windows)",
                pm.flagged[mode],
                "fraction",
                cmap,
                no_flags,
            )
        )
    out.append(
        (
            "truth: mode 2 active\n(fraction of the pixel's time)",
            pm.truth_active[2],
            "fraction",
            "Oranges",
            None,
        )
    )
    out.append(("drive frequency held (kHz)", pm.drive_khz, "kHz", "cividis", None))
    return out


def figure_maps(run: Run, wf: WindowFlags | None):
    """A panel a map of the scanned sample, [line, column] with line 0 at the top: the
    material under the tip, the periods' mean amplitude and harmonics, the share of
    analysed windows flagged for each mode, the truth's mode 2 share of the pixel's time
    and the drive frequency held; grey where a pixel has no data."""
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.ticker import MaxNLocator

    plt = _plt()
    pm = maps.pixel_maps(run, wf)
    fig, axes = plt.subplots(2, 4, figsize=(15, 7), layout="constrained")
    axes = axes.ravel()
    extent = (-0.5, pm.nx - 0.5, pm.ny - 0.5, -0.5)

    def frame(ax, title: str) -> None:
        ax.set_title(title, fontsize=9)
        ax.set_facecolor("0.75")  # no data: unlike any colour of the maps
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("column", fontsize=8)
        ax.set_ylabel("line", fontsize=8)
        ax.tick_params(labelsize=7)

    names = pm.material_names
    ax = axes[0]
    frame(ax, "material under the tip")
    if names:
        k = len(names)
        colours = [plt.get_cmap("tab10")(i % 10) for i in range(k)]
        im = ax.imshow(
            np.ma.masked_less(pm.material, 0),
            cmap=ListedColormap(colours),
            norm=BoundaryNorm(np.arange(k + 1) - 0.5, k),
            interpolation="nearest",
            extent=extent,
        )
        bar = fig.colorbar(im, ax=ax, ticks=range(k), shrink=0.8)
        bar.ax.set_yticklabels(names, fontsize=7)
    else:
        ax.text(0.5, 0.5, "no material in the truth", transform=ax.transAxes, ha="center")
    for ax, (title, a, unit, cmap, why) in zip(axes[1:], map_panels(pm, wf, run), strict=True):
        frame(ax, title)
        if why is None and not np.isfinite(a).any():
            why = "no data in any pixel"
        if why:
            ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", va="center", fontsize=8)
            continue
        lo, hi = (0.0, 1.0) if unit == "fraction" else (None, None)
        im = ax.imshow(
            np.ma.masked_invalid(a),
            cmap=cmap,
            vmin=lo,
            vmax=hi,
            interpolation="nearest",
            extent=extent,
        )
        bar = fig.colorbar(im, ax=ax, shrink=0.8)
        bar.set_label(unit, fontsize=8)
        bar.ax.tick_params(labelsize=7)
    contrast = {h: maps.map_contrast(pm.harmonic_nm[h], pm.material, names) for h in maps.HARMONICS}
    fig.suptitle(
        f"maps of the scanned sample: {pm.nx} columns x {pm.ny} lines, "
        f"{pm.pixels_mapped:,} of {pm.nx * pm.ny:,} pixels with periods (grey: no data)",
        fontsize=10,
    )
    return fig, {
        "nx": pm.nx,
        "ny": pm.ny,
        "pixels": pm.nx * pm.ny,
        "pixels_mapped": pm.pixels_mapped,
        "pixels_visited": pm.pixels_visited,
        "periods_mapped": int(pm.periods.sum()),
        "windows_mapped": int(pm.windows.sum()),
        "materials": list(names),
        "harmonic_orders": list(pm.harmonic_orders),
        "missing_harmonics": list(pm.missing_harmonics),
        "sources": dict(wf.source) if wf else {},
        "auc_h6": contrast[6]["auc"],
        "auc_h17": contrast[17]["auc"],
        "contrast": contrast,
    }


def plot_maps(run: Run, wf: WindowFlags | None, path: Path) -> dict:
    fig, info = figure_maps(run, wf)
    _save(fig, path)
    return info


# --- the page --------------------------------------------------------------------------


def default_out(path: str | Path) -> Path:
    """The report folder of a recording when none is given: beside it, named after it
    (``runs/a.mcap`` -> ``runs/a-report``)."""
    p = Path(path)
    return p.with_name(f"{p.stem}-report")


def make_report(
    path: str | Path, out_dir: str | Path | None = None, analyze: bool = False
) -> dict[str, Any]:
    """Write the figures of the recording's longest run and ``index.html`` to
    ``out_dir`` (default: ``default_out(path)``); returns what was drawn (figures by
    name, and why any was left out) and where."""
    out = output_folder(default_out(path) if out_dir is None else out_dir)
    runs = read(path)
    if not runs:
        raise UserError(
            f"{path}: nothing to draw (no periods, windows, modes, alerts or truth messages); "
            "a recording of afm up --record holds them"
        )
    out.mkdir(parents=True, exist_ok=True)  # once the recording is known to be one
    run_id, run = max(
        runs.items(), key=lambda kv: sum(a.size for a in kv[1].periods.get("period_index", []))
    )
    analysis = None
    if analyze and not run.modes:
        a = analysis_of(path)
        run.modes = [x for x in a.modes if x.run_id == run_id]
        run.alerts = [x for x in a.alerts if x.run_id == run_id]
        analysis = "offline (replay.analyze)"
    wf = window_flags(run.modes)
    figures: dict[str, dict] = {}
    missing: dict[str, str] = {}
    if run.periods:
        figures["frequency_response.png"] = plot_frequency_response(
            run, wf, out / "frequency_response.png"
        )
    else:
        missing["frequency_response.png"] = "no periods messages"
    if run.windows:
        figures["orbits.png"] = plot_orbits(run, wf, out / "orbits.png")
    else:
        missing["orbits.png"] = "no windows messages"
    if wf is not None and all(a.size for a in wf.activation.values()):
        figures["hidden_units.png"] = plot_hidden_units(run, wf, out / "hidden_units.png")
    else:
        missing["hidden_units.png"] = "no modes messages with activations"
    figures["timeline.png"] = plot_timeline(run, wf, out / "timeline.png")
    # a figure that does not apply (not a scan), apart from one whose data is missing
    skipped: dict[str, str] = {}
    summary: dict[str, Any] = {}
    if maps.is_scan(run.truth):
        info = figures["maps.png"] = plot_maps(run, wf, out / "maps.png")
        summary["maps"] = {k: info[k] for k in ("pixels", "pixels_mapped", "auc_h6", "auc_h17")}
    else:
        skipped["maps.png"] = (
            "not a scan: no truth names a pixel (pixel_x and pixel_y are -1)"
            if run.truth
            else "not a scan: no truth messages"
        )
    result = {
        "file": str(path),
        "run_id": run_id,
        "runs": len(runs),
        "flags": analysis or ("recorded" if wf is not None else None),
        "figures": figures,
        "missing": missing,
        "skipped": skipped,
        **summary,
        "out": str(out),
        "html": str(out / "index.html"),
    }
    (out / "index.html").write_text(page(result))
    return result


def caption(name: str, info: dict) -> str:
    """What a figure shows, in words: its data, its colours, and where they come from."""
    if name == "frequency_response.png":
        n = info["by_state"]
        src = info["sources"]
        every = (
            "every period"
            if info["drawn"] == info["periods"]
            else f"one period in {info['periods'] // info['drawn']}"
        )
        flags = (
            f"The markers are the {info['windows_drawn']:,} windows inference analysed "
            f"(of {info['windows_analysed']:,} in the modes messages), each drawn at its own "
            "period (right-pointing forward, left-pointing backward) and coloured by the "
            f"alert source's flags (mode 2: {src[2]}, mode 3: {src[3]}): grey no mode "
            f"flagged ({n['no mode flagged']:,}), orange mode 2 ({n['mode 2']:,}), blue "
            f"mode 3 ({n['mode 3']:,}), purple both ({n['modes 2 and 3']:,}). A period "
            "without a marker had no analysed window: the figure says nothing about its modes."
            if src
            else "No flags are drawn: the recording has no modes messages (afm report "
            "--analyze analyses its raw chunks offline)."
        )
        return (
            f"Amplitude (top) and minimum deflection (bottom) of the run's "
            f"{info['periods']:,} periods against drive frequency, from the featurizer's "
            f"periods messages: a light grey line through {every}, solid for the forward "
            f"sweep ({info['forward']:,} periods) and dashed for the backward "
            f"({info['backward']:,}), broken where the sweep turns or periods are missing. " + flags
        )
    if name == "orbits.png":
        return (
            f"{len(info['windows'])} recorded windows (periods "
            f"{', '.join(str(w) for w in info['windows'])}) as orbits, deflection u (nm) "
            "against its rate u-dot (nm/us), from the windows messages; each titled by its "
            "drive frequency and the flags of its analysed window ('not analysed' where "
            "inference did not analyse it). Black: the window; red dashed: the model's "
            "forecast of the next window (pred messages); green: the window that came next "
            f"({info['forecasts_drawn']} forecasts drawn)."
        )
    if name == "hidden_units.png":
        units = info["units"]
        x = TIME if info["x"] == "time" else NO_TIME
        return (
            f"Mean |c_t| of the hidden units selected for mode 2 (top: units "
            f"{', '.join(map(str, units[2]))}) and mode 3 (bottom: units "
            f"{', '.join(map(str, units[3]))}) in each of the {info['windows']:,} analysed "
            f"windows (the activation in the modes messages), against {x}: dark low, "
            "bright high, grey where no window was analysed. Cyan (right axis): the drive "
            "frequency of each window, kHz."
        )
    if name == "timeline.png":
        x = TIME if info["x"] == "time" else NO_TIME
        truth = (
            f"the simulator's truth ({info['truth_steps']:,} sweep steps), a bar where mode 2 "
            "(orange) or mode 3 (blue) is active under the recorded rule"
            if info["truth_steps"]
            else "no truth (the recording has none)"
        )
        return (
            f"Against {x}: top the drive frequency (periods messages); middle {truth}; "
            "bottom the alert source's probability of each mode in each analysed window "
            "(modes messages), its threshold dotted, the line broken where no window was "
            f"analysed. Vertical lines: the {info['alerts']} alerts ({info['onsets']} onsets "
            "solid, the clears dashed; orange mode 2, blue mode 3) at the period whose "
            "window confirmed them."
        )
    if name == "maps.png":
        return maps_caption(info)
    return name


def auc_words(c: dict, h: int) -> str:
    """One harmonic map's AUC against the material map, in words."""
    if c["auc"] is None:
        return f"the {ordinal(h)}-harmonic map none (a material has no mapped pixel)"
    side = "neither higher" if c["higher"] is None else f"{c['higher']} higher"
    return (
        f"the {ordinal(h)}-harmonic map {c['auc']:.3f} ({c['n1']} {c['material1']} "
        f"against {c['n0']} {c['material0']} pixels; {side})"
    )


def maps_caption(info: dict) -> str:
    names = info["materials"]
    src = info["sources"]
    flags = (
        f"the share of the pixel's analysed windows ({info['windows_mapped']:,} in all) "
        f"that the alert source flagged (mode 2: {src[2]}, mode 3: {src[3]})"
        if src
        else "empty: the recording has no modes messages"
    )
    missing = "".join(
        f" The periods record no {ordinal(h)} harmonic (orders: "
        f"{', '.join(map(str, info['harmonic_orders'])) or 'none'}), so its panel is empty."
        for h in info["missing_harmonics"]
    )
    if len(names) >= 2:
        c = info["contrast"]
        auc = (
            f" AUC against the material map (the chance that a {names[1]} pixel reads "
            f"higher than a {names[0]} one, ties counted half): {auc_words(c[6], 6)}; "
            f"{auc_words(c[17], 17)}."
        )
    else:
        auc = " With fewer than two materials there is no AUC."
    return (
        f"Maps of the scanned sample, {info['nx']} columns by {info['ny']} lines (the "
        "truth's pixel_x and pixel_y; line 0 at the top), one value a pixel, from the "
        "periods whose start lies in the pixel's span, grey where a pixel has no data "
        f"({info['pixels_mapped']:,} of {info['pixels']:,} pixels hold periods). Material: "
        f"the material under the tip, from the truth ({', '.join(names) or 'none named'}). "
        "Amplitude, 6th and 17th harmonic: the mean amplitude of u and of its 6th and 17th "
        "harmonics over the pixel's periods, nm (periods messages). Mode 2 and mode 3 "
        f"windows flagged: {flags}. Truth mode 2: the share of the pixel's time the truth "
        "had mode 2 active. Drive frequency held: the truth's drive frequency, weighted by "
        f"the time each was held in the pixel, kHz.{missing}{auc}"
    )


def summary_rows(r: dict) -> list[tuple[str, str]]:
    """The summary table's rows of the maps: pixels mapped, the harmonic maps' AUCs."""
    if "maps" not in r:
        return []
    s = r["maps"]

    def auc(v) -> str:
        return "none (fewer than two materials mapped)" if v is None else f"{v:.3f}"

    return [
        ("pixels mapped", f"{s['pixels_mapped']:,} of {s['pixels']:,}"),
        ("AUC of the 6th-harmonic map", auc(s["auc_h6"])),
        ("AUC of the 17th-harmonic map", auc(s["auc_h17"])),
    ]


def page(r: dict) -> str:
    e = html.escape
    rows = "".join(
        f"<tr><th>{e(k)}</th><td>{e(str(v))}</td></tr>"
        for k, v in (
            ("file", r["file"]),
            ("run", r["run_id"]),
            ("runs in the file", r["runs"]),
            ("flags", r["flags"] or "none (no modes messages; try --analyze)"),
            *summary_rows(r),
        )
    )
    parts = []
    for name, info in r["figures"].items():
        parts.append(
            f'<figure><img src="{e(name)}" alt="{e(name)}" style="max-width:100%">'
            f"<figcaption><b>{e(name)}</b>: {e(caption(name, info))}</figcaption></figure>"
        )
    for name, why in {**r["missing"], **r.get("skipped", {})}.items():
        parts.append(f"<p>{e(name)} left out: {e(why)}</p>")
    return (
        "<!DOCTYPE html>\n<html><head><meta charset='utf-8'>"
        f"<title>ModeWatch report: {e(r['run_id'])}</title>"
        "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}"
        "th{text-align:left;padding-right:1em}</style></head><body>"
        f"<h1>ModeWatch run {e(r['run_id'])}</h1><table>{rows}</table>"
        + "".join(parts)
        + "</body></html>\n"
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm report",
        description="Figures of a recorded run as PNG plus one HTML page (index.html, "
        "figures linked by relative name, captions in words): the frequency response with "
        "each analysed window's flags (forward and backward sweeps apart), orbits u vs "
        "u-dot with forecasts, the hidden-unit map over signal time, a timeline of "
        "alerts beside the truth's mode activity, and for a scanned sample per-pixel maps "
        "(material, amplitude, 6th and 17th harmonics, mode flags, truth, drive frequency). "
        "Prints where it wrote them as one JSON line (out, html, figures).",
    )
    p.add_argument("file", help="a finished .mcap")
    p.add_argument(
        "-o",
        "--out",
        metavar="DIR",
        help="output folder, made if missing (default: beside FILE, named after it: "
        "runs/a.mcap -> runs/a-report/)",
    )
    p.add_argument(
        "--analyze",
        action="store_true",
        help="no modes in the recording: analyse its raw messages offline for the flags",
    )
    return p


def cli(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    mcap_io.check_finished(args.file)  # before anything is read or made
    try:
        result = make_report(args.file, args.out, args.analyze)
    except UserError:
        raise
    except (mcap_io.McapError, OSError, ValueError) as exc:
        print(f"afm report: error: {exc}", file=sys.stderr)
        return 1
    # where it went, for people and for scripts: the folder is not always the one given
    print(
        json.dumps(
            {"out": result["out"], "html": result["html"], "figures": sorted(result["figures"])}
        )
    )
    return 0
