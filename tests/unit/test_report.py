"""afm report and the offline analysis on a synthetic recording (no network)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.features.node import FeaturizerConfig, FeaturizerNode
from afm_core.inference import InferenceConfig, InferenceNode
from afm_core.sim.fpga import AdcConfig, FpgaEmulator
from replay import analyze, compare, mcap_io, report
from replay.report import directions, make_report
from tests.unit.test_inference import build_tiny_model

PNG = b"\x89PNG\r\n\x1a\n"


def write_run(path, plan, table, model_path=None, thin: int = 10) -> dict[str, int]:
    """What a live run records, made offline: the emulator's raw chunks and truth, the
    featurizer's periods and windows, and (with a model) inference's modes, pred and
    alerts, on their keys, at 1 ms of log time a chunk. Returns the counts by key name."""
    emu = FpgaEmulator(table, AdcConfig(chunk_samples=65536), plan, "sim0", "run1")
    feat = FeaturizerNode(FeaturizerConfig(thin=thin))
    node = InferenceNode(InferenceConfig(model_path=str(model_path))) if model_path else None
    f = mcap_io.McapFile(path, fsync_on_close=False)
    counts: dict[str, int] = {}
    t_ns = 10**18

    def put(outputs) -> None:
        for name, msg, arrays in outputs:
            f.write(keys.key("sim0", name), bytes(m.encode(msg, arrays or None)), t_ns)
            counts[name] = counts.get(name, 0) + 1

    while not emu.done:
        t_ns += 1_000_000
        for name, msg, arrays in emu.step(t_ns):
            put([(name, msg, arrays)])
            if name != keys.RAW:
                continue
            for out in feat.process_chunk(msg, arrays["samples"], t_ns):
                put([out])
                if node is not None and out[0] == keys.WINDOWS:
                    put(node.process_payload(bytes(m.encode(out[1], out[2])), t_ns))
    while node is not None and node.queue:
        put(node.step(t_ns))
    f.close()
    return counts


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.ts"
    build_tiny_model(path)
    return path


@pytest.fixture(scope="module")
def recorded(small_table, tiny, tmp_path_factory):
    """A forward-and-backward run of the small table with the tiny model's inference:
    (path, counts by key name)."""
    plan, table = small_table
    plan = plan.model_copy(update={"direction": "both"})
    rec = tmp_path_factory.mktemp("rec") / "run.mcap"
    counts = write_run(rec, plan, table, tiny)
    assert counts["modes"] and counts["pred"] and counts["truth"] == 10
    return rec, counts


def test_offline_analysis_reproduces_the_recorded_flags(recorded, tiny):
    """The nodes run again over the recorded raw chunks: the same windows, and in the
    recorded batches the same flags and probabilities bit for bit."""
    rec, counts = recorded
    config = InferenceConfig(model_path=str(tiny))
    r = analyze.run(rec, config)
    assert r["batches"] == "live" and r["featurizer"]["thin"] == 10
    feat = r["featurizer"]
    assert feat["windows_equal_recorded"] == feat["windows_recorded"] == r["windows_analysed"]
    live = r["live"]
    assert live["windows_compared"] == live["windows"] == r["windows_analysed"] > 50
    assert live["flags_equal"] == live["windows"] and live["probability_max_abs_diff"] == 0.0
    assert live["alerts_equal"]
    # the truth's ten steps label every window; the signal's flags score (not the
    # untrained units'): mode 2 is inactive throughout this short sweep
    assert r["truth"]["windows_labelled"] == r["windows_analysed"]
    assert r["truth"]["mode2"]["harmonic"]["positives"] == 0
    # a table without transients: every window is a settled one
    assert r["truth"]["windows_ringing"] == 0
    assert r["truth"]["settled_mode3"] == r["truth"]["mode3"]
    assert r["speed"]["signal_s"] == pytest.approx(counts["raw"] * 65536 / 250e6, abs=1e-6)
    # flushed by message time (2 ms of publish time: every other chunk), other batches
    t = analyze.run(rec, config, batches="time")["live"]
    assert t["flags_equal"] == t["windows_compared"] == live["windows"]
    assert t["probability_max_abs_diff"] <= compare.PROBABILITY_TOLERANCE


def test_report_writes_every_figure_and_a_page_that_links_them(tmp_path, recorded):
    rec, counts = recorded
    r = make_report(rec, tmp_path / "report")
    names = {"frequency_response.png", "orbits.png", "hidden_units.png", "timeline.png"}
    assert set(r["figures"]) == names and not r["missing"]
    for name in names:
        assert (tmp_path / "report" / name).read_bytes()[:8] == PNG, name
    page = (tmp_path / "report" / "index.html").read_text()
    assert set(re.findall(r'<img src="([^"]+)"', page)) == names  # relative, each once
    fr = r["figures"]["frequency_response.png"]
    # every period of the run drawn; forward 6 of the 10 steps, backward 4: the top
    # frequency, played twice at the turn, reads as forward from the frequencies alone
    n_periods = sum(
        m.decode(x.data).msg.n_periods for x in mcap_io.read_messages(rec, ["*/periods"])
    )
    assert fr["periods"] == fr["drawn"] == n_periods
    assert fr["forward"] == pytest.approx(0.6 * n_periods, rel=0.05)
    assert fr["backward"] == pytest.approx(0.4 * n_periods, rel=0.05)
    assert r["figures"]["orbits.png"]["forecasts_drawn"] >= 1
    tl = r["figures"]["timeline.png"]
    assert (tl["alerts"], tl["truth_steps"], tl["x"]) == (counts.get("alerts", 0), 10, "time")
    # captions in words, naming the numbers the figures drew; no JSON
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", page)
    assert len(captions) == 4
    for c in captions:
        assert not set("{}[]") & set(c) and "&quot;" not in c, c
    assert f"{n_periods:,} periods" in page
    assert f"{fr['windows_drawn']:,} windows inference analysed" in page


def test_report_of_a_raw_only_recording_says_what_it_left_out(tmp_path, small_table):
    plan, table = small_table
    rec = tmp_path / "raw.mcap"
    write_run(rec, plan, table)  # raw, truth, periods, windows: no inference
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "report", str(rec), "-o", str(tmp_path / "r")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "hidden_units.png" not in json.loads(out.stdout)["figures"]
    page = (tmp_path / "r" / "index.html").read_text()
    assert "hidden_units.png left out: no modes messages" in page


def test_directions_follow_the_drive_frequency():
    import numpy as np

    f = np.array([1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 2.0, 2.0, 1.0])
    assert directions(f).tolist() == [1, 1, 1, 1, 1, 1, -1, -1, -1]


def overlapping_texts(fig) -> list[tuple[str, str]]:
    """Pairs of the texts a drawn figure shows (tick labels of ticks in view, titles,
    axis labels, legend entries, notes) whose boxes overlap."""
    from matplotlib.text import Text

    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    tick_labels, shown = set(), []
    for ax in fig.axes:
        for axis, limits in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            lo, hi = sorted(limits)
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                for label in (tick.label1, tick.label2):
                    tick_labels.add(id(label))
                    if lo <= tick.get_loc() <= hi:
                        shown.append(label)
    texts = shown + [t for t in fig.findobj(Text) if id(t) not in tick_labels]
    boxes = [
        (t.get_text(), t.get_window_extent(r))
        for t in texts
        if t.get_visible() and t.get_text().strip()
    ]
    return [
        (a, b) for i, (a, ba) in enumerate(boxes) for b, bb in boxes[i + 1 :] if ba.overlaps(bb)
    ]


def alert(run_id: str, period: int, transition: str) -> m.Alert:
    return m.Alert(
        schema_name="afm.Alert",
        schema_version=1,
        instrument="sim0",
        run_id=run_id,
        seq=0,
        t_ns=0,
        mode=2,
        transition=transition,
        cause="debounced",
        drive_frequency_hz=170e3,
        period_index=period,
        confirmed_period_index=period,
        window_t_ns=0,
        probability=0.9,
        probabilities={"harmonic": 0.9},
        source="harmonic",
        debounce_windows=3,
        threshold_on={"harmonic": 0.8},
        threshold_off={"harmonic": 0.75},
        rule="test",
    )


def test_flags_are_drawn_only_at_analysed_windows():
    """A window flagged mode 2, then periods at other frequencies with no window: the
    flag is the window's alone (it was carried to the following periods)."""
    import numpy as np

    wf = report.WindowFlags(
        period_index=np.array([0, 10]),
        drive_frequency_hz=np.array([170e3, 171e3]),
        flag={2: np.array([False, True]), 3: np.array([False, False])},
        probability={2: np.array([0.1, 0.9]), 3: np.array([0.0, 0.0])},
        threshold={2: 0.8, 3: 0.8},
        source={2: "harmonic", 3: "harmonic"},
        activation={2: np.zeros((2, 1)), 3: np.zeros((2, 1))},
        units={2: [1], 3: [2]},
    )
    periods = np.arange(30)
    assert report.state_of_windows(periods, wf).tolist() == [0] + [-1] * 9 + [2] + [-1] * 19
    rows, state, freq = report.analysed_rows(periods, wf)
    assert rows.tolist() == [0, 10] and state.tolist() == [0, 2]
    assert freq.tolist() == [170e3, 171e3]
    # a window whose period was not recorded is not drawn
    assert report.analysed_rows(np.arange(5), wf)[0].tolist() == [0]


def test_frequency_response_marks_no_frequency_without_an_analysed_window(recorded):
    """Half the modes messages dropped (as under load): every marker lies at the drive
    frequency of a window still analysed, and there are only as many as those windows."""
    import numpy as np
    from matplotlib.collections import PathCollection

    rec, _ = recorded
    (run,) = report.read(rec).values()
    run.modes = run.modes[::2]
    wf = report.window_flags(run.modes)
    fig, info = report.figure_frequency_response(run, wf)
    xs = np.concatenate(
        [c.get_offsets()[:, 0] for c in fig.axes[0].collections if isinstance(c, PathCollection)]
    )
    assert xs.size == info["windows_drawn"] == wf.period_index.size
    assert sum(info["by_state"].values()) == xs.size
    assert np.all(np.isin(np.round(xs, 9), np.round(wf.drive_frequency_hz / 1e3, 9)))
    assert not overlapping_texts(fig)


def test_figures_have_readable_labels_visible_truth_and_time_axes(recorded):
    rec, _ = recorded
    (run,) = report.read(rec).values()
    wf = report.window_flags(run.modes)
    # alerts close together, as a run's onset and clear often are
    p0 = int(wf.period_index[wf.period_index.size // 2])
    run.alerts = [
        alert(run.truth[0].run_id, p0 + k, tr) for k, tr in ((0, "onset"), (100, "clear"))
    ]
    fig, _ = report.figure_timeline(run, wf)
    assert not overlapping_texts(fig)
    labels = [h.get_label() for h in fig.legends[0].legend_handles]
    assert any(lab.startswith("truth: mode 2 active") for lab in labels), labels
    truth = fig.axes[1].collections
    assert truth and all(c.get_alpha() in (None, 1.0) for c in truth)  # opaque, not faint
    assert fig.axes[2].get_xlabel() == "signal time (s since run start)"
    fig, info = report.figure_hidden_units(run, wf)
    assert not overlapping_texts(fig)
    xlabels = [ax.get_xlabel() for ax in fig.axes if ax.get_xlabel()]
    assert "signal time (s since run start)" in xlabels
    # the x axis spans the analysed windows' signal time, not their count
    t = report.signal_clock(run)(wf.period_index)
    lo, hi = fig.axes[0].get_xlim()
    assert lo <= t.min() and hi >= t.max() and hi < t.max() + 0.1 * (t.max() - t.min())
    assert info["windows"] == wf.period_index.size


def test_report_goes_beside_the_recording_by_default(tmp_path, recorded):
    import shutil

    rec, _ = recorded
    copy = tmp_path / "a.mcap"
    shutil.copy(rec, copy)
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "report", str(copy)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    said = json.loads(out.stdout)
    assert said["out"] == str(tmp_path / "a-report")
    assert (tmp_path / "a-report" / "index.html").is_file()
    help = subprocess.run(
        [sys.executable, "-m", "services.cli", "report", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    assert "a-report" in help and "[-o DIR]" in help
