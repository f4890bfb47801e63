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
from replay import analyze, mcap_io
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
            for out in feat.process(msg, arrays["samples"], t_ns):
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
    assert r["speed"]["signal_s"] == pytest.approx(counts["raw"] * 65536 / 250e6, abs=1e-6)
    # flushed by message time (2 ms of publish time: every other chunk), other batches
    t = analyze.run(rec, config, batches="time")["live"]
    assert t["flags_equal"] == t["windows_compared"] == live["windows"]
    assert t["probability_max_abs_diff"] <= analyze.PROBABILITY_TOLERANCE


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
    assert r["figures"]["timeline.png"] == {"alerts": counts.get("alerts", 0), "truth_steps": 10}


def test_report_of_a_raw_only_recording_says_what_it_left_out(tmp_path, small_table):
    plan, table = small_table
    rec = tmp_path / "raw.mcap"
    write_run(rec, plan, table)  # raw, truth, periods, windows: no inference
    out = subprocess.run(
        [sys.executable, "-m", "afm_core.cli", "report", str(rec), "-o", str(tmp_path / "r")],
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
