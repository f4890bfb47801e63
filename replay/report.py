"""report: the figures of a recorded run as PNG files and one HTML page.

    python -m replay.report FILE -o DIR --help     (or: afm report --help)

From what a recording holds (nothing is re-computed unless ``--analyze``):

- ``frequency_response.png``: amplitude and minimum deflection of every period (the
  featurizer's ``periods`` scalars) against drive frequency, the forward and backward
  sweeps in their own marker and line, each period coloured by the flags of the
  analysed window before it (``modes``: the alert sources' flags of modes 2 and 3);
- ``orbits.png``: a few windows as orbits, u against u-dot (one per flag state where
  there is one), with the model's forecast of the next period beside the window that
  followed it when ``pred`` (Forecast) messages were recorded;
- ``hidden_units.png``: the selected units' mean |c_t| of every analysed window (the
  ``activation`` of the ``modes`` messages: the paper's Fig. 6 quantity) against window;
- ``timeline.png``: drive frequency over signal time, the alert source probabilities,
  the alerts (onset solid, clear dashed) and, when recorded, the truth's mode activity;
- ``index.html``: the figures (linked by relative name) and a summary table.

A figure whose data the recording lacks is left out and the page says why. With
``--analyze`` a recording without ``modes`` is analysed offline first (replay.analyze)
and its flags, activations and alerts are drawn instead.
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
from replay import mcap_io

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


def read(path: str | Path) -> dict[str, Run]:
    """Every run of a recording (by run id), from its periods, windows, pred, modes,
    alerts and truth messages."""
    names = (keys.PERIODS, keys.WINDOWS, keys.PRED, keys.MODES, keys.ALERTS, keys.TRUTH)
    runs: dict[str, Run] = defaultdict(Run)
    for rec in mcap_io.read_messages(path, [f"{keys.PREFIX}/*/{n}" for n in names]):
        try:
            d = m.decode(rec.data)
        except m.MessageError:
            continue
        add(runs[d.msg.run_id], d)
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
    """The alert source's flags of each mode (``both``: qrnn and harmonic agree)."""
    if not modes:
        return None
    flag, prob, thr, source, act, units = {}, {}, {}, {}, {}, {}
    for mode in (2, 3):
        fs = [getattr(x, f"mode{mode}") for x in modes]
        s = fs[-1].alert_source
        names = ("qrnn", "harmonic") if s == "both" else (s,)
        flag[mode] = np.array(
            [all(f.active[n][i] for n in names) for f in fs for i in range(len(f.activation))],
            bool,
        )
        prob[mode] = np.array(
            [min(f.probability[n][i] for n in names) for f in fs for i in range(len(f.activation))]
        )
        thr[mode] = max(fs[-1].threshold[n] for n in names)
        source[mode] = s
        act[mode] = np.array([row for f in fs for row in f.activation], float)
        units[mode] = fs[-1].units
    return WindowFlags(
        np.array([p for x in modes for p in x.period_index], np.int64),
        np.array([f for x in modes for f in x.drive_frequency_hz]),
        flag,
        prob,
        thr,
        source,
        act,
        units,
    )


def state_of_periods(period_index: np.ndarray, wf: WindowFlags | None) -> np.ndarray:
    """Flag state (0, 2, 3, 5 = both) of each period: that of the last analysed window at
    or before it (-1 before the first)."""
    if wf is None or wf.period_index.size == 0:
        return np.full(period_index.shape, -1)
    order = np.argsort(wf.period_index)
    pi = wf.period_index[order]
    state = (wf.flag[2][order] * 2 + wf.flag[3][order] * 3).astype(int)
    k = np.searchsorted(pi, period_index, side="right") - 1
    return np.where(k >= 0, state[np.maximum(k, 0)], -1)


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


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# --- figures ---------------------------------------------------------------------------


def plot_frequency_response(run: Run, wf: WindowFlags | None, path: Path) -> dict:
    plt = _plt()
    p = periods_of(run)
    freq = p["drive_frequency_hz"]
    state = state_of_periods(p["period_index"], wf)
    direction = directions(freq)
    step = max(1, freq.size // MAX_POINTS)
    sel = np.arange(0, freq.size, step)
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True, constrained_layout=True)
    for ax, name, label in (
        (axes[0], "amplitude_nm", "amplitude (nm)"),
        (axes[1], "min_deflection_nm", "minimum deflection (nm)"),
    ):
        y = p[name]
        for d, marker, dname, ls in ((1, ">", "forward", "-"), (-1, "<", "backward", "--")):
            ds = sel[direction[sel] == d]
            if not ds.size:
                continue
            ax.plot(freq[ds] / 1e3, y[ds], ls=ls, lw=0.5, color="0.8", zorder=1)
            for s, (slabel, colour) in ((-1, ("not analysed", "0.85")), *STATES.items()):
                pick = ds[state[ds] == s]
                if pick.size:
                    ax.scatter(
                        freq[pick] / 1e3,
                        y[pick],
                        s=8,
                        marker=marker,
                        color=colour,
                        label=f"{dname}: {slabel}",
                        zorder=2,
                    )
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("drive frequency (kHz)")
    axes[0].legend(fontsize=7, ncol=2, loc="best", markerscale=1.5)
    src = f" (flags: mode 2 {wf.source[2]}, mode 3 {wf.source[3]})" if wf else " (no flags)"
    axes[0].set_title("frequency response" + src)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {
        "periods": int(freq.size),
        "drawn": int(sel.size),
        "forward": int((direction == 1).sum()),
        "backward": int((direction == -1).sum()),
        "by_state": {
            STATES.get(s, ("not analysed",))[0]: int((state == s).sum()) for s in (-1, *STATES)
        },
    }


def pick_orbits(run: Run, wf: WindowFlags | None, n: int = 4) -> list[int]:
    """Period indices of up to ``n`` recorded windows: one of each flag state there is,
    then spread over the run; windows followed by a forecast first."""
    have = np.array(sorted(run.windows))
    if not have.size:
        return []
    chosen: list[int] = []
    if wf is not None:
        state = state_of_periods(have, wf)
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


def plot_orbits(run: Run, wf: WindowFlags | None, path: Path) -> dict:
    plt = _plt()
    picks = pick_orbits(run, wf)
    have = np.array(sorted(run.windows))
    fig, axes = plt.subplots(
        1, len(picks), figsize=(3.6 * len(picks), 3.6), squeeze=False, constrained_layout=True
    )
    state = state_of_periods(np.array(picks), wf) if picks else []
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
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"windows": picks, "forecasts_drawn": drawn_forecasts}


def plot_hidden_units(wf: WindowFlags, path: Path) -> dict:
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True, constrained_layout=True)
    x = np.arange(wf.period_index.size)
    for ax, mode in zip(axes, (2, 3), strict=True):
        a = wf.activation[mode]
        im = ax.imshow(
            a.T,
            aspect="auto",
            interpolation="nearest",
            origin="lower",
            cmap="magma",
            extent=(-0.5, x.size - 0.5, -0.5, a.shape[1] - 0.5),
        )
        ax.set_yticks(range(a.shape[1]), [str(u) for u in wf.units[mode]])
        ax.set_ylabel(f"mode {mode} units")
        fig.colorbar(im, ax=ax, label="mean |c_t|")
        twin = ax.twinx()
        twin.plot(x, wf.drive_frequency_hz / 1e3, color="c", lw=0.8)
        twin.set_ylabel("drive (kHz)", color="c")
    axes[1].set_xlabel("analysed window")
    axes[0].set_title("hidden units selected for each mode: mean |c_t| per window")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"windows": int(x.size), "units": {k: list(v) for k, v in wf.units.items()}}


def plot_timeline(run: Run, wf: WindowFlags | None, path: Path) -> dict:
    plt = _plt()
    p = periods_of(run)
    fs = run.sample_rate_hz or 250e6
    if p:
        order = np.argsort(p["period_index"])
        pi, t_of = p["period_index"][order], p["start_sample"][order] / fs

        def time_of(period):
            return np.interp(period, pi, t_of)
    else:

        def time_of(period):
            return np.asarray(period, float)

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True, constrained_layout=True)
    ax = axes[0]
    if p:
        ax.plot(t_of * 1e3, p["drive_frequency_hz"][order] / 1e3, color="k", lw=0.8)
    ax.set_ylabel("drive frequency (kHz)")
    colours = {2: "tab:orange", 3: "tab:blue"}
    for t in sorted(run.truth, key=lambda t: t.first_sample):
        for mode, active in ((2, t.mode2_active), (3, t.mode3_active)):
            if active:
                ax.axvspan(
                    t.first_sample / fs * 1e3,
                    (t.first_sample + t.n_samples) / fs * 1e3,
                    ymin=0 if mode == 2 else 0.5,
                    ymax=0.5 if mode == 2 else 1,
                    color=colours[mode],
                    alpha=0.15,
                    lw=0,
                )
    ax.set_title(
        "truth: shaded where mode 2 (lower half) / mode 3 (upper half) is active"
        if run.truth
        else "no truth in this recording"
    )
    ax = axes[1]
    if wf is not None:
        for mode in (2, 3):
            ax.plot(
                time_of(wf.period_index) * 1e3,
                wf.probability[mode],
                color=colours[mode],
                lw=0.8,
                label=f"mode {mode} p ({wf.source[mode]})",
            )
            ax.axhline(wf.threshold[mode], color=colours[mode], lw=0.5, ls=":")
    for a in run.alerts:
        t = float(time_of(a.confirmed_period_index)) * 1e3
        for axis in axes:
            axis.axvline(
                t, color=colours[a.mode], ls="-" if a.transition == "onset" else "--", lw=1.2
            )
        axes[1].annotate(
            f"m{a.mode} {a.transition}", (t, 1.02), fontsize=7, rotation=90, va="bottom"
        )
    ax.set_ylim(-0.02, 1.15)
    ax.set_ylabel("probability")
    ax.set_xlabel("signal time (ms)")
    if wf is not None:
        ax.legend(fontsize=7, loc="center right")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"alerts": len(run.alerts), "truth_steps": len(run.truth)}


# --- the page --------------------------------------------------------------------------


def make_report(path: str | Path, out_dir: str | Path, analyze: bool = False) -> dict[str, Any]:
    """Write the figures of the recording's longest run and ``index.html`` to
    ``out_dir``; returns what was drawn (figures by name, and why any was left out)."""
    out = output_folder(out_dir)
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
        from replay import analyze as an

        a = an.analysis_of(path)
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
        figures["hidden_units.png"] = plot_hidden_units(wf, out / "hidden_units.png")
    else:
        missing["hidden_units.png"] = "no modes messages with activations"
    figures["timeline.png"] = plot_timeline(run, wf, out / "timeline.png")
    result = {
        "file": str(path),
        "run_id": run_id,
        "runs": len(runs),
        "flags": analysis or ("recorded" if wf is not None else None),
        "figures": figures,
        "missing": missing,
        "html": str(out / "index.html"),
    }
    (out / "index.html").write_text(page(result))
    return result


def page(r: dict) -> str:
    e = html.escape
    rows = "".join(
        f"<tr><th>{e(k)}</th><td>{e(str(v))}</td></tr>"
        for k, v in (
            ("file", r["file"]),
            ("run", r["run_id"]),
            ("runs in the file", r["runs"]),
            ("flags", r["flags"] or "none (no modes messages; try --analyze)"),
        )
    )
    parts = []
    for name, info in r["figures"].items():
        parts.append(
            f'<figure><img src="{e(name)}" alt="{e(name)}" style="max-width:100%">'
            f"<figcaption>{e(name)}: {e(json.dumps(info))}</figcaption></figure>"
        )
    for name, why in r["missing"].items():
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
        "figures linked by relative name): frequency response coloured by flags (forward "
        "and backward sweeps apart), orbits u vs u-dot with forecasts, the hidden-unit "
        "map, and a timeline of alerts beside the truth's mode activity.",
    )
    p.add_argument("file", help="a finished .mcap")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="output folder")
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
    print(json.dumps({"html": result["html"], "figures": sorted(result["figures"])}))
    return 0


if __name__ == "__main__":
    from afm_core.cli import main

    sys.exit(main(["report", *sys.argv[1:]]))
