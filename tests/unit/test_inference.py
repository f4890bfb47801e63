"""The inference node without a network: batching, drop-oldest, rejections, debouncing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from afm_core import keys
from afm_core import messages as m
from afm_core.inference import DebounceConfig, Debouncer, InferenceConfig, InferenceNode, Window
from afm_core.model import export
from afm_core.model.flags import calibrate, window_features
from afm_core.model.predictor import Predictor
from afm_core.model.qrnn import QRNN, QRNNConfig
from afm_core.streams import Position

POINTS = 300
F_HZ = 170e3
FS = 250e6
RULE = "synthetic: mode 2 when the 6th harmonic is present, mode 3 when the 17th is"


def synthetic_windows(a6: np.ndarray, a17: np.ndarray, amp_nm: float = 10.0) -> np.ndarray:
    """Windows float32 (W, 2, N): a cosine of ``amp_nm`` plus 6th and 17th harmonics of the
    given amplitudes (nm), and u-dot at F_HZ."""
    theta = 2 * np.pi * np.arange(POINTS) / POINTS
    a6, a17 = np.asarray(a6, float)[:, None], np.asarray(a17, float)[:, None]
    u = amp_nm * np.cos(theta) + a6 * np.cos(6 * theta) + a17 * np.cos(17 * theta)
    du = (
        -2
        * np.pi
        * F_HZ
        * (amp_nm * np.sin(theta) + 6 * a6 * np.sin(6 * theta) + 17 * a17 * np.sin(17 * theta))
    )
    return np.stack([u, du], axis=1).astype(np.float32)


def build_tiny_model(path) -> Predictor:
    """An untrained 2 x 16 QRNN at 300 points, with flags calibrated on synthetic windows
    (the harmonics are the signal): deterministic, about a second."""
    torch.manual_seed(0)
    model = QRNN(QRNNConfig(hidden=16, layers=2, points=POINTS))
    manifest = {
        "preset": "tiny-test",
        "points_per_period": POINTS,
        "channels": ["u_nm", "udot_nm_per_s"],
        "normalisation": {"offset": [0.0, 0.0], "scale": [10.0, 1.0e7]},
        "output_normalisation": {"offset": [0.0, 0.0], "scale": [10.0, 1.0e7]},
        "target": "raw",
    }
    export.save(model, path, manifest)
    pred = Predictor.load(path)
    rng = np.random.default_rng(0)
    on2, on3 = rng.random(200) < 0.5, rng.random(200) < 0.5
    x = synthetic_windows(on2 * 0.5 + rng.random(200) * 0.05, on3 * 0.3 + rng.random(200) * 0.03)
    xt = np.ascontiguousarray(x.transpose(0, 2, 1))
    feats = window_features(xt, pred(xt).cells)
    flags = calibrate(feats, np.stack([on2, on3], axis=1), rule=RULE)
    manifest["flags"] = flags.to_dict()
    export.save(model, path, manifest)
    return Predictor.load(path)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.ts"
    build_tiny_model(path)
    return path


@pytest.fixture
def node_of(tiny_model):
    def make(**kw) -> InferenceNode:
        return InferenceNode(InferenceConfig(model_path=str(tiny_model), **kw))

    return make


def windows_payload(
    seq: int,
    period_index,
    a6=0.0,
    a17=0.0,
    run_id: str = "run1",
    t_ns: int = 1000,
    points: int = POINTS,
    start_sample=None,
    windows=None,
    freq=F_HZ,
    producer: str = "",
) -> bytes:
    """A PeriodWindows payload of periods ``period_index`` (periods of FS / F_HZ samples)."""
    index = np.asarray(period_index, np.int64)
    w = len(index)
    if windows is None:
        windows = synthetic_windows(np.full(w, a6), np.full(w, a17))
        if points != POINTS:
            windows = windows[:, :, :points]
    start = index * FS / F_HZ if start_sample is None else np.asarray(start_sample, float)
    msg = m.PeriodWindows.make(
        instrument="sim0",
        run_id=run_id,
        seq=seq,
        t_ns=t_ns,
        source_seq=seq,
        n_windows=w,
        points_per_period=points,
        thin=10,
        derivative="test",
        producer=producer,
    )
    return bytes(
        m.encode(
            msg,
            {
                "period_index": index,
                "start_sample": start,
                "drive_frequency_hz": np.broadcast_to(np.asarray(freq, float), (w,)),
                "windows": windows,
            },
        )
    )


def by_key(outputs):
    out: dict[str, list] = {}
    for name, msg, arrays in outputs:
        out.setdefault(name, []).append((msg, arrays))
    return out


# --- batching ------------------------------------------------------------------------


def test_a_full_batch_is_analysed_at_once_and_a_partial_one_when_it_is_due(node_of) -> None:
    node = node_of(batch=4, batch_ms=5.0)
    out = []
    for s in range(3):  # 2 windows a message: the 2nd message fills the batch of 4
        out += node.process_payload(windows_payload(s, [20 * s, 20 * s + 10]), now_ns=1000)
    got = by_key(out)
    assert [msg.n_windows for msg, _ in got[keys.MODES]] == [4]
    assert got[keys.MODES][0][0].period_index == [0, 10, 20, 30]
    assert len(node.queue) == 2
    assert not node.due(1000 + 4_999_999) and node.due(1000 + 5_000_000)
    assert node.wait_s(1000) == pytest.approx(0.005)
    late = by_key(node.step(1000 + 5_000_000))
    assert late[keys.MODES][0][0].period_index == [40, 50]
    assert node.counters["windows_analysed"] == 6 and node.counters["batches"] == 2
    # latency: window publish (t_ns 1000) to emission
    assert node.gauges()["latency_max_ms"] == pytest.approx(5.0)


def test_modes_forecast_and_their_shapes(node_of) -> None:
    node = node_of(batch=3, forecast_every=2)
    out = by_key(node.process_payload(windows_payload(0, [0, 10, 20], a6=0.5), now_ns=5))
    modes = out[keys.MODES][0][0]
    assert modes.n_windows == 3 and modes.raw_seq == [0, 0, 0]
    for flags in (modes.mode2, modes.mode3):
        assert set(flags.probability) == set(node.flagset.probes[2]) >= {"qrnn", "harmonic"}
        assert all(len(v) == 3 for v in flags.probability.values())
        assert len(flags.activation) == 3 and len(flags.activation[0]) == len(flags.units) > 0
    # the synthetic probes see the 6th harmonic and no 17th
    assert all(p > 0.9 for p in modes.mode2.probability["harmonic"])
    assert all(p < 0.1 for p in modes.mode3.probability["harmonic"])
    assert modes.rule.startswith("synthetic")
    fc, arrays = out[keys.PRED][0]
    assert fc.n_windows == 2 and arrays["forecast"].shape == (2, 2, POINTS)
    np.testing.assert_array_equal(arrays["period_index"], [0, 20])
    # window 0 has nothing before it; windows 10 and 20 are compared with the forecast of
    # period 1 (window 10 was not forecast: every 2nd window is)
    assert modes.forecast_nrmse[0] is None and modes.forecast_lag_periods[1:] == [9, 19]
    assert all(0 <= e < 10 for e in modes.forecast_nrmse[1:])
    # messages round-trip through the codec
    for _name, msg, a in node.process_payload(windows_payload(1, [30, 40, 50]), 6):
        back = m.decode(m.encode(msg, a or None))
        assert back.msg.model_dump(exclude={"arrays"}) == msg.model_dump(exclude={"arrays"})
        for k, v in a.items():
            np.testing.assert_array_equal(back.arrays[k], v)


def test_the_queue_drops_its_oldest_windows_and_counts_them(node_of) -> None:
    node = node_of(batch=8, queue=5)
    for s in range(4):  # 12 windows into a queue of 5, nothing analysed in between
        node.ingest(windows_payload(s, [30 * s, 30 * s + 10, 30 * s + 20]), now_ns=0)
    assert node.counters["windows_in"] == 12 and node.counters["dropped"] == 7
    assert [w.period_index for w in node.queue] == [70, 80, 90, 100, 110]
    out = by_key(node.step(0))
    assert out[keys.MODES][0][0].period_index == [70, 80, 90, 100, 110]
    # its own drops are no gap (the state outlives an overload) ...
    assert node.counters["resets_gap"] == 0
    # ... unless they leave more than max_gap_periods between analysed windows
    node = node_of(batch=8, max_gap_periods=15)
    node.process_payload(windows_payload(0, [0, 10, 40]), 0)
    node.step(0)
    assert node.counters["gaps_periods"] == 1 and node.counters["resets_gap"] == 1


# --- rejections ----------------------------------------------------------------------


def test_bad_input_is_rejected_with_a_reason_never_raised(node_of) -> None:
    from tests.unit.test_messages import MALFORMED

    node = node_of(batch=1)
    for make in MALFORMED.values():
        assert node.process_payload(make(), 0) == []
    assert node.counters["rejected"] == len(MALFORMED)
    nan = synthetic_windows(np.zeros(2), np.zeros(2))
    nan[1, 0, 7] = np.nan
    assert node.process_payload(windows_payload(0, [0, 10], windows=nan), 0) == []
    assert node.counters["rejected_nan"] == 1
    assert node.process_payload(windows_payload(1, [0, 10], points=200), 0) == []
    assert node.counters["rejected_model_mismatch"] == 1
    assert "300 points" in node.mismatch and "200" in node.mismatch
    # a raw chunk where windows belong
    raw = m.RawChunk.make(
        instrument="sim0",
        run_id="r",
        seq=0,
        t_ns=0,
        first_sample=0,
        n_samples=4,
        sample_rate_hz=FS,
        adc_bits=16,
        volts_per_lsb=1e-4,
        nm_per_volt=10.0,
        drive_frequency_hz=F_HZ,
        drive_phase_rad=0.0,
        drive_amplitude_nm=0.1,
        sweep_step=0,
    )
    node.process_payload(bytes(m.encode(raw, {"samples": np.zeros(4, np.int16)})), 0)
    assert node.counters["rejected_unexpected_type"] == 1
    assert node.process_payload(windows_payload(2, [20]), 0)  # still working
    assert node.process_payload(windows_payload(3, [10]), 0) == []
    assert node.counters["rejected_out_of_order"] == 1


def test_a_model_without_flags_or_an_unknown_source_is_refused(tiny_model, tmp_path) -> None:
    import json
    import shutil

    bare = tmp_path / "bare.ts"
    shutil.copy(tiny_model, bare)
    meta = json.loads(export.manifest_path(tiny_model).read_text())
    del meta["flags"]
    export.manifest_path(bare).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="no calibrated flags"):
        InferenceNode(InferenceConfig(model_path=str(bare)))
    with pytest.raises(ValueError, match="no flag source 'fft'"):
        InferenceNode(InferenceConfig(model_path=str(tiny_model), source_mode2="fft"))


# --- debouncing ----------------------------------------------------------------------


def _win(i: int) -> Window:
    return Window(np.zeros((2, 4), np.float32), i, 1.0e5 + i, 0.0, "sim0", "r", i, i, i, 0)


def _feed(d: Debouncer, probs: list[dict[str, float]]):
    return [(i, t) for i, p in enumerate(probs) if (t := d.update(p, _win(i)))]


def test_debounce_needs_k_consecutive_windows_and_has_hysteresis() -> None:
    d = Debouncer(2, ("qrnn",), {"qrnn": 0.6}, {"qrnn": 0.4}, k=3)
    seq = [0.7, 0.7, 0.3, 0.7, 0.7, 0.7, 0.5, 0.5, 0.3, 0.3, 0.5, 0.3, 0.3, 0.3, 0.9]
    got = _feed(d, [{"qrnn": p} for p in seq])
    # onset at the 3rd of three windows >= 0.6 (5), reported from the first of them (3);
    # 0.5 lies in the hysteresis band: it does not clear, and it breaks a run of clear
    # windows (it does not agree), so the clear needs 11-13
    assert [(i, t.transition, t.first.period_index) for i, t in got] == [
        (5, "onset", 3),
        (13, "clear", 11),
    ]
    assert got[0][1].probability == 0.7 and got[1][1].probability == 0.3
    assert not d.active


def test_both_sources_must_agree() -> None:
    d = Debouncer(
        3, ("qrnn", "harmonic"), {"qrnn": 0.5, "harmonic": 0.5}, {"qrnn": 0.5, "harmonic": 0.5}, 2
    )
    p = [
        {"qrnn": 0.9, "harmonic": 0.2},
        {"qrnn": 0.9, "harmonic": 0.6},
        {"qrnn": 0.8, "harmonic": 0.7},
        {"qrnn": 0.1, "harmonic": 0.7},
        {"qrnn": 0.1, "harmonic": 0.1},
        {"qrnn": 0.2, "harmonic": 0.3},
    ]
    got = _feed(d, p)
    assert [(i, t.transition) for i, t in got] == [(2, "onset"), (5, "clear")]
    assert got[0][1].probability == 0.7  # the weaker evidence for the onset
    assert got[1][1].probability == 0.3  # and for the clear


def test_hysteresis_defaults_come_from_the_probes(node_of) -> None:
    node = node_of(debounce=DebounceConfig(windows=5, hysteresis=0.1), source_mode3="both")
    probes = node.flagset.probes
    d2, d3 = node.debouncers[2], node.debouncers[3]
    assert d2.sources == ("qrnn",) and d2.k == 5
    assert d2.on["qrnn"] == probes[2]["qrnn"].threshold
    assert d2.off["qrnn"] == pytest.approx(max(probes[2]["qrnn"].threshold - 0.1, 0))
    assert d3.sources == ("qrnn", "harmonic")
    with pytest.raises(ValueError, match="threshold_off"):
        node_of(debounce=DebounceConfig(threshold_on=0.3, threshold_off=0.6))


def test_a_featurizer_restart_within_a_run_is_taken_up_as_a_counted_gap(node_of) -> None:
    """Its windows restart at seq 0 and period 0 (the run goes on): refused as going back
    until RESYNC_AFTER have come one after another, then taken up; the restart and its
    outage are counted, an active mode clears with cause gap and rises again."""
    from afm_core.streams import RESYNC_AFTER

    node = node_of(batch=1, source_mode2="harmonic", debounce=DebounceConfig(windows=3))
    alerts = []

    def feed(seq, period, start):
        out = node.process_payload(windows_payload(seq, [period], a6=0.5, start_sample=[start]), 0)
        alerts.extend(msg for name, msg, _ in out if name == keys.ALERTS)

    per = FS / F_HZ
    for i in range(6):
        feed(i, 1000 + 10 * i, (1000 + 10 * i) * per)
    assert [a.transition for a in alerts if a.mode == 2] == ["onset"]
    last_start = 1050 * per
    outage = 3 * FS  # three seconds of raw nobody featurized
    for i in range(12):  # the new featurizer counts from 0
        feed(i, 10 * i, last_start + outage + 10 * i * per)
    k = RESYNC_AFTER - 1  # refused before the stream is believed
    assert node.counters["rejected"] == node.counters["rejected_out_of_order"] == k
    assert node.counters["upstream_restarts"] == node.counters["resyncs"] == 1
    assert node.counters["upstream_outage_samples"] == int(outage + 10 * k * per)
    assert node.counters.get("gaps_seq", 0) == 0
    assert node.counters["windows_in"] == 6 + 12 - k
    transitions = [(a.transition, a.cause) for a in alerts if a.mode == 2]
    assert transitions == [("onset", "debounced"), ("clear", "gap"), ("onset", "debounced")]
    assert node.counters.get("messages_before_join", 0) == 0


def test_a_new_featurizer_ahead_of_the_old_one_is_a_restart_not_a_gap(node_of) -> None:
    """A restarted featurizer whose first windows to arrive are already past the old
    one's seq and periods (its first ones went before it had a route to inference): its
    new producer name says it restarted; taken up after RESYNC_AFTER, counted."""
    from afm_core.streams import RESYNC_AFTER

    node = node_of(batch=1)
    per = FS / F_HZ
    for i in range(5):
        node.process_payload(
            windows_payload(i, [10 * i], start_sample=[10 * i * per], producer="a"), 0
        )
    outage = 2 * FS
    for i in range(10):  # seq 500.., periods 1000..: all ahead of the old one's
        p = 1000 + 10 * i
        node.process_payload(
            windows_payload(
                500 + i, [p], start_sample=[40 * per + outage + 10 * i * per], producer="b"
            ),
            0,
        )
    c = node.counters
    assert c["rejected_producer_change"] == RESYNC_AFTER - 1, c
    assert c["upstream_restarts"] == 1 and c["upstream_outage_samples"] >= outage
    assert c.get("gaps_seq", 0) == 0
    assert node.process_payload(windows_payload(6, [60], producer="a"), 0) == []  # the old one
    assert c["rejected_producer_change"] == RESYNC_AFTER


def test_one_forged_message_neither_freezes_the_modes_nor_resets_them(node_of) -> None:
    """A windows message of the live run with period + 2**61, or seq 2**62, or seq 0: each
    refused (implausible, out of order); the real stream goes on without a gap, and an
    active mode is neither frozen nor cleared by it."""
    node = node_of(batch=1, source_mode2="harmonic", debounce=DebounceConfig(windows=3))
    alerts = []

    def feed(payload, now_ns=0):
        out = node.process_payload(payload, now_ns)
        alerts.extend((msg.transition, msg.cause) for name, msg, _ in out if name == keys.ALERTS)

    for i in range(6):
        feed(windows_payload(i, [1000 + 10 * i], a6=0.5))
    feed(windows_payload(6, [1060 + 2**61], a6=0.5))
    feed(windows_payload(2**62, [1070], a6=0.5))
    feed(windows_payload(0, [0], a6=0.5))
    c = node.counters
    assert c["rejected_implausible"] == 2 and c["rejected_out_of_order"] == 1, c
    for i in range(6, 12):  # the real stream, then the mode clears on its own
        feed(windows_payload(i, [1000 + 10 * i], a6=0.5 if i < 9 else 0.0))
    assert c["rejected"] == 3 and c.get("gaps_seq", 0) == 0 and c.get("resyncs", 0) == 0
    assert alerts == [("onset", "debounced"), ("clear", "debounced")]


def test_a_node_started_mid_run_counts_what_it_never_saw(node_of) -> None:
    """Its first windows message of a run has seq 7: seven it never saw (inference
    restarted while the featurizer went on), counted; a new run from seq 0 adds nothing."""
    node = node_of(batch=1)
    node.process_payload(windows_payload(7, [700]), 0)
    node.process_payload(windows_payload(8, [800]), 0)
    node.runs.announce("run2")  # its run/start was heard
    node.process_payload(windows_payload(0, [0], run_id="run2"), 0)
    assert node.counters["messages_before_join"] == 7
    assert node.counters["windows_in"] == 3 and node.counters.get("gaps_seq", 0) == 0
    successor = node_of(batch=1)  # handed the position of one that took seq 0-4
    successor.resumed = Position(run_id="run1", seq=4)
    successor.process_payload(windows_payload(7, [700]), 0)
    assert successor.counters["messages_before_join"] == 2
    assert node.position() == Position(run_id="run2", seq=0)


def test_alerts_from_windows_reset_by_a_gap_and_a_new_run(node_of) -> None:
    node = node_of(batch=1, source_mode2="harmonic", debounce=DebounceConfig(windows=3))
    alerts = []

    shift = 0  # samples lost so far

    def feed(seq, period, a6, run="run1"):
        start = [period * FS / F_HZ + shift]
        out = node.process_payload(
            windows_payload(seq, [period], a6=a6, run_id=run, start_sample=start), 0
        )
        alerts.extend(msg for name, msg, _ in out if name == keys.ALERTS)

    for i in range(3):
        feed(i, 10 * i, 0.0)
    for i in range(3, 8):
        feed(i, 10 * i, 0.5)  # onset confirmed at period 50, began at 30
    onset = [a for a in alerts if a.mode == 2]
    assert [(a.transition, a.period_index, a.confirmed_period_index) for a in onset] == [
        ("onset", 30, 50)
    ]
    assert onset[0].source == "harmonic" and onset[0].debounce_windows == 3
    assert onset[0].cause == "debounced" and onset[0].drive_frequency_hz == F_HZ
    # samples missing before period 80 (its start is a chunk late): a gap clears mode 2
    shift = 262144
    feed(8, 80, 0.5)
    assert [(a.transition, a.cause) for a in alerts if a.mode == 2][-1] == ("clear", "gap")
    assert node.counters["gaps_samples"] == 1
    for i in range(9, 12):
        feed(i, 10 * i, 0.5)  # the next three windows re-establish it
    assert [a.transition for a in alerts if a.mode == 2][-1] == "onset"
    feed(0, 0, 0.5, run="forged")  # another run without its run/start: refused, no clear
    assert [a.transition for a in alerts if a.mode == 2][-1] == "onset"
    assert node.counters["rejected_other_run"] == 1
    node.runs.announce("run2")
    feed(0, 0, 0.5, run="run2")  # a new run: cleared, under the old run's id
    last = [a for a in alerts if a.mode == 2][-1]
    assert (last.transition, last.cause, last.run_id) == ("clear", "run_change", "run1")
    assert node.counters["resets_run_change"] == 1
    # a seq gap in the windows messages of the new run resets too (nothing to clear yet)
    feed(1, 10, 0.5, run="run2")
    feed(5, 50, 0.5, run="run2")
    assert node.counters["gaps_seq"] == 1
    assert not node.debouncers[2].active
    assert all(math.isfinite(a.probability) for a in alerts)
    assert [a.seq for a in alerts if a.run_id == "run1"] == list(range(4))
