"""afm analyze on a recording of thinned raw (the recorder's --raw every:N): the offline
flags are not compared with the live ones as if the recording held every chunk."""

from __future__ import annotations

import json
import re

import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.features.node import FeaturizerConfig, FeaturizerNode
from afm_core.inference import InferenceConfig, InferenceNode
from afm_core.sim.fpga import AdcConfig, FpgaEmulator
from replay import analyze, mcap_io
from tests.unit.test_inference import build_tiny_model


def record(path, plan, table, model_path, raw: str) -> None:
    """A live run as the recorder writes it with ``--raw RAW``: every message of the
    emulator, featurizer and inference (which saw every raw chunk), the raw chunks whose
    seq the policy keeps, and the ``modewatch`` record with the recorder's settings."""
    every = int(raw.removeprefix("every:")) if raw.startswith("every:") else 1
    emu = FpgaEmulator(table, AdcConfig(chunk_samples=65536), plan, "sim0", "run1")
    feat = FeaturizerNode(FeaturizerConfig(thin=10))
    node = InferenceNode(InferenceConfig(model_path=str(model_path)))
    f = mcap_io.McapFile(path, fsync_on_close=False)
    f.add_metadata("modewatch", {"recorder": json.dumps({"raw": raw})})
    t_ns = 10**18

    def put(outputs) -> None:
        for name, msg, arrays in outputs:
            f.write(keys.key("sim0", name), bytes(m.encode(msg, arrays or None)), t_ns)

    while not emu.done:
        t_ns += 1_000_000
        for name, msg, arrays in emu.step(t_ns):
            if name != keys.RAW:
                put([(name, msg, arrays)])
                continue
            if msg.seq % every == 0:
                put([(name, msg, arrays)])
            for out in feat.process_chunk(msg, arrays["samples"], t_ns):
                put([out])
                if out[0] == keys.WINDOWS:
                    put(node.process_payload(bytes(m.encode(out[1], out[2])), t_ns))
    while node.queue:
        put(node.step(t_ns))
    f.close()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.ts"
    build_tiny_model(path)
    return path


def _long_floats(r: dict) -> list[str]:
    """Numbers of the JSON with more than 7 significant digits."""
    numbers = re.findall(r"\d+\.\d+", json.dumps(r))
    return [n for n in numbers if len(n.replace(".", "").lstrip("0")) > 7]


def test_analysis_of_thinned_raw_says_it_is_not_compared(small_table, tiny, tmp_path):
    plan, table = small_table
    rec = tmp_path / "every4.mcap"
    record(rec, plan, table, tiny, "every:4")
    assert analyze.raw_every_of(rec) == 4
    r = analyze.run(rec, InferenceConfig(model_path=str(tiny)))
    assert r["raw_every"] == 4
    assert r["windows_analysed"] > 0 and r["batches"] == "time"
    live = r["live"]
    assert live["compared"] is False and live["windows"] > r["windows_analysed"]
    assert "one raw chunk in 4" in live["why"] and "--record-raw all" in live["why"]
    assert "flags_equal" not in live and "alerts_equal" not in live
    assert r["featurizer"]["windows_equal_recorded"] is None
    lines = [x for x in analyze.summary_lines(r) if x.startswith("live:")]
    assert lines == [f"live: {live['why']}"]
    assert not _long_floats(r)


def test_analysis_of_full_raw_compares_with_the_live_flags(small_table, tiny, tmp_path):
    plan, table = small_table
    rec = tmp_path / "all.mcap"
    record(rec, plan, table, tiny, "all")
    assert analyze.raw_every_of(rec) == 1
    r = analyze.run(rec, InferenceConfig(model_path=str(tiny)))
    live = r["live"]
    assert r["raw_every"] == 1 and live["compared"] is True and r["batches"] == "live"
    assert live["flags_equal"] == live["windows_compared"] == live["windows"] > 0
    assert live["alerts_equal"]
    assert not _long_floats(r)
