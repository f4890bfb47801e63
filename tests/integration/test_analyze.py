"""afm analyze on a live recording: the offline nodes reproduce the live flags."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from afm_core import keys
from afm_core.model.predictor import DEFAULT_MODEL
from services.bench import stream_commands
from tests.helpers import Tap
from tests.integration.test_inference_chain import SWEEP, inference_cmd
from tests.integration.test_record import RECORDER
from tests.integration.test_stream import free_endpoint, start, stop


def record_live_run(directory, thin: int = 10) -> str:
    """fpga_sim (pace max) -> featurizer -> inference (the shipped model, a queue that
    never drops) with a recorder on every key; the finished file's path."""
    ep = free_endpoint()
    cmds = stream_commands(ep, SWEEP, 131072)
    procs = {
        "fpga_sim": start(cmds["fpga_sim"]),
        "featurizer": start([*cmds["featurizer"], "--thin", str(thin)]),
        "inference": start(inference_cmd(ep, "--queue", "100000")),
        "recorder": start([*RECORDER, "-e", ep, "--out", str(directory), "--chunk-mb", "1"]),
    }
    tap = Tap(ep)
    try:
        tap.wait(lambda t: all(t.status(s) for s in procs), 90, "services up")
        assert tap.control(command="start").ok
        tap.wait(lambda t: t.count(keys.RUN_STOP), 60, "the run's stop")
        n_raw = tap.count(keys.RAW)
        tap.wait(lambda t: t.counter("featurizer", "chunks_ok") == n_raw, 30, f"{n_raw} chunks_ok")

        def drained(t: Tap) -> bool:
            z, i = t.status("featurizer").counters, t.status("inference").counters
            done = i.get("windows_analysed", 0) + i.get("dropped", 0)
            return done == z.get("windows_out", -1) > 0

        tap.wait(drained, 60, "inference drained")
        n_data = sum(tap.count(n) for n in tap.names() if not n.startswith("status/"))
        tap.wait(lambda t: t.counter("recorder", "received") >= n_data, 30, f"{n_data} received")
        assert stop(procs["recorder"]) == 0
        out, _ = procs["recorder"].communicate()
        (path,) = json.loads(out.strip().splitlines()[-1])["paths"]
        for name in ("inference", "featurizer", "fpga_sim"):
            assert stop(procs[name]) == 0, name
        return path
    finally:
        tap.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()


def analyze(path: str, out, *flags: str) -> dict:
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", "analyze", path, "--json", str(out), *flags],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "x real time" in run.stdout and "live:" in run.stdout, run.stdout
    return json.loads(out.read_text())


# four processes, then torch twice: 13 s on two shared cores
@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="the shipped model is not in the tree")
def test_analyze_reproduces_the_live_flags_of_a_recording(tmp_path) -> None:
    path = os.environ.get("AFM_ANALYZE_RECORDING") or record_live_run(tmp_path / "rec")
    a = analyze(path, tmp_path / "analysis.json")
    assert a["batches"] == "live"
    live = a["live"]
    # every window the live service analysed (or dropped) is analysed again; those it
    # analysed, in the same batches, with the very same flags and probabilities
    assert a["windows_analysed"] == live["windows"] + live["dropped"] > 100
    assert live["windows_compared"] == live["windows"]
    assert live["flags_equal"] == live["windows_compared"]
    assert live["probability_max_abs_diff"] == 0.0
    assert live["alerts_equal"] and live["alerts_debounced"] >= 2, (a["alerts"], live)
    # batches flushed by message time instead: other batch sizes, the same flags, the
    # probabilities of the QRNN sources within 1e-5 (measured: up to 1.4e-6)
    t = analyze(path, tmp_path / "time.json", "--batches", "time")["live"]
    assert t["flags_equal"] == t["windows_compared"] == live["windows"] and t["alerts_equal"]
    assert t["probability_max_abs_diff"] <= 1e-5
    # the featurizer offline cut the very windows the live one published
    assert a["featurizer"]["windows_equal_recorded"] == a["featurizer"]["windows_recorded"]
    # truth was recorded: flags scored against it; the sweep crosses mode 2's onset
    m2 = a["truth"]["mode2"]["harmonic"]
    assert m2["positives"] > 0 and m2["f1"] > 0.5 and m2["auc"] > 0.8, a["truth"]
    assert a["speed"]["x_real_time"] > 0
