"""The featurizer node: every period accounted for, correct windows, gaps and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.features.kernels import Derivative
from afm_core.features.node import FeaturizerConfig, FeaturizerNode
from afm_core.features.ring import RingBuffer, RingOverflowError
from tests.conftest import raw_payloads
from tests.unit.test_messages import _corrupt_header

FS, F = 250e6, 166e3


def run(node, payloads):
    outs = []
    for _, _, p in payloads:
        outs += node.process_payload(p, 0)
    periods = [(msg, a) for name, msg, a in outs if name == keys.PERIODS]
    windows = [(msg, a) for name, msg, a in outs if name == keys.WINDOWS]
    return periods, windows


def cat(parts, name):
    return np.concatenate([a[name] for _, a in parts])


def expected_bounds(payloads) -> np.ndarray:
    """Absolute positions of drive phase 0 in the samples sent, from the chunk headers."""
    out = []
    for msg, _, _ in payloads:
        length = msg.sample_rate_hz / msg.drive_frequency_hz
        first = (-msg.drive_phase_rad) % (2 * math.pi) / (2 * math.pi) * length
        out += list(
            msg.first_sample
            + first
            + length * np.arange(int((msg.n_samples - first) // length) + 1)
        )
    b = np.array(out)
    end = payloads[-1][0].first_sample + payloads[-1][0].n_samples
    return b[b < end]


def test_every_period_is_measured_once(small_table) -> None:
    plan, table = small_table
    payloads = raw_payloads(table, plan)
    node = FeaturizerNode(FeaturizerConfig(thin=10))
    periods, windows = run(node, payloads)
    index = cat(periods, "period_index")
    np.testing.assert_array_equal(index, np.arange(index[0], index[0] + index.size))
    bounds = expected_bounds(payloads)
    # every period sent with the derivative's margin on both sides: nothing else is lost
    end = payloads[-1][0].first_sample + payloads[-1][0].n_samples
    ok = (bounds[:-1] - node._margin >= 0) & (bounds[1:] + node._margin <= end)
    assert index.size == ok.sum() >= bounds.size - 3
    np.testing.assert_allclose(cat(periods, "start_sample"), bounds[:-1][ok], atol=1e-6)
    widx = cat(windows, "period_index")
    np.testing.assert_array_equal(widx, index[index % 10 == 0])
    assert all(msg.thin == 10 for msg, _ in windows)
    assert node.counters["rejected"] == 0 and node.counters["gaps"] == 0


def test_scalars_match_the_simulators_truth(small_table) -> None:
    plan, table = small_table
    payloads = raw_payloads(table, plan, snr_db=None)
    periods, _ = run(FeaturizerNode(), payloads)
    f = cat(periods, "drive_frequency_hz")
    amp = cat(periods, "amplitude_nm")
    r = table.result
    for s in range(r.n_steps):
        # the emulator plays each step at the nearest whole-periods-in-whole-samples
        # frequency: within 10 ppm of the plan
        sel = np.abs(f - r.drive_frequency_hz[s]) < 1e-5 * r.drive_frequency_hz[s]
        assert sel.sum() > 10
        # bin means of 128 bins smooth the orbit's sharpest turn a little: 0.5 %
        assert np.median(amp[sel]) == pytest.approx(r.amplitude[s] * r.nm_per_unit, rel=5e-3)


def test_harmonic_amplitudes_of_a_known_signal() -> None:
    amps = {1: 8.0, 2: 0.3, 6: 0.05, 17: 0.01}
    n = 65536
    t = np.arange(n) / FS
    u = sum(a * np.cos(2 * np.pi * k * F * t + 0.3 * k) for k, a in amps.items())
    lsb = 1 / 8192 * 20.0
    chunk = m.RawChunk.make(
        instrument="sim0",
        run_id="h",
        seq=0,
        t_ns=0,
        first_sample=0,
        n_samples=n,
        sample_rate_hz=FS,
        adc_bits=16,
        volts_per_lsb=1 / 8192,
        nm_per_volt=20.0,
        drive_frequency_hz=F,
        drive_phase_rad=0.0,
        drive_amplitude_nm=0.0,
        sweep_step=0,
    )
    counts = np.round(u / lsb).astype(np.int16)
    outs = FeaturizerNode().process_chunk(chunk, counts, 0)
    harm = outs[0][2]["harmonics_nm"]
    for j, k in enumerate([1, 2, 6, 17]):
        # quantisation (0.0024 nm) bounds what the smallest harmonic can be measured to
        assert np.median(harm[:, j]) == pytest.approx(amps[k], rel=0.03, abs=2e-3)


def test_derivative_error_on_a_sine_with_harmonics() -> None:
    n = 8000
    i = np.arange(n)
    w = 2 * np.pi * F / FS
    comps = [(1, 10.0), (6, 0.5), (17, 0.05), (30, 0.01)]
    u = sum(a * np.sin(k * w * i) for k, a in comps).astype(np.float32)
    du = sum(a * k * w * FS * np.cos(k * w * i) for k, a in comps)
    d = Derivative()
    length = FS / F
    b0 = 2000.25
    win = d.window_at(u, b0, b0 + length, 300, FS)
    pos = b0 + length * np.arange(300) / 300
    exact_u = sum(a * np.sin(k * w * pos) for k, a in comps)
    exact_du = sum(a * k * w * FS * np.cos(k * w * pos) for k, a in comps)
    scale = np.max(np.abs(du))
    # float32 samples and linear interpolation between samples bound the error
    assert np.max(np.abs(win[1] - exact_du)) / scale < 2e-3
    assert np.max(np.abs(win[0] - exact_u)) < 1e-3 * 10.0
    # and the 17th harmonic's share of u-dot is right: project on it
    c17 = 2 * np.mean(win[1] * np.cos(17 * w * pos))
    assert c17 == pytest.approx(0.05 * 17 * w * FS, rel=0.02)


def test_ring_buffer_wraps_round_without_changing_results(small_table) -> None:
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=40)
    big = FeaturizerNode(FeaturizerConfig(capacity=1 << 22))
    big.ring.compact = False  # the control: its tail never moves
    small = FeaturizerNode(FeaturizerConfig(capacity=65536 + 20000))
    pb, wb = run(big, payloads)
    ps, ws = run(small, payloads)
    assert small.ring.wraps > 30 and big.ring.wraps == 0
    for name in ("period_index", "amplitude_nm", "harmonics_nm"):
        np.testing.assert_array_equal(cat(pb, name), cat(ps, name))
    np.testing.assert_array_equal(cat(wb, "windows"), cat(ws, "windows"))
    moved = FeaturizerNode()  # the default: the short tail moves to the front every chunk
    pm, wm = run(moved, payloads)
    assert moved.ring.wraps >= 38
    np.testing.assert_array_equal(cat(pb, "harmonics_nm"), cat(pm, "harmonics_nm"))
    np.testing.assert_array_equal(cat(wb, "windows"), cat(wm, "windows"))


def test_ring_buffer_unit() -> None:
    r = RingBuffer(10)
    r.reset(100)
    r.write(np.arange(6))
    r.consume(104)
    r.write(np.arange(6, 12))  # wraps: the two kept samples move to the front
    assert r.wraps == 1 and r.start == 104 and r.end == 112
    np.testing.assert_array_equal(r.view(), np.arange(4, 12))
    with pytest.raises(RingOverflowError):
        r.write(np.arange(3))


def test_a_dropped_chunk_is_a_gap_no_period_spans(small_table) -> None:
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=12)
    lost = payloads[5][0]
    node = FeaturizerNode(FeaturizerConfig(thin=1))
    periods, windows = run(node, payloads[:5] + payloads[6:])
    assert node.counters["gaps"] == 1
    assert node.counters["samples_lost"] == lost.n_samples
    expect = round(lost.n_samples * payloads[6][0].drive_frequency_hz / FS)
    assert node.counters["periods_lost"] == expect > 0
    assert node.counters["windows_lost"] == expect  # thin=1: a window every period
    late = FeaturizerNode(FeaturizerConfig(thin=1))  # one started with chunk 3 of the run
    run(late, payloads[3:6])
    assert late.counters["chunks_before_join"] == 3
    assert late.counters["samples_before_join"] == payloads[3][0].first_sample > 0
    assert node.counters.get("chunks_before_join", 0) == 0
    starts = cat(periods, "start_sample")
    ends = starts + FS / cat(periods, "drive_frequency_hz")
    hole = (lost.first_sample, lost.first_sample + lost.n_samples)
    assert not np.any((ends > hole[0]) & (starts < hole[1]))
    w_starts = cat(windows, "start_sample")
    assert not np.any((w_starts + 1600 > hole[0]) & (w_starts < hole[1]))
    assert np.any(starts > hole[1])  # and it carried on after the gap


def _bad_chunks(last: m.RawChunk, samples: np.ndarray) -> dict[str, bytes]:
    """Malformed versions of the chunk that would follow ``last``."""
    enc = m.encode
    good = last.model_copy(
        update={"seq": last.seq + 1, "first_sample": last.first_sample + last.n_samples}
    )
    beyond = samples.copy()
    beyond[10] = 9000  # beyond 14 bits
    return {
        "bad_magic": b"\x00" * 64,
        "truncated": bytes(enc(good, {"samples": samples}))[:200],
        "out_of_range": enc(good, {"samples": beyond}),
        "sample_rate_change": enc(
            good.model_copy(update={"sample_rate_hz": 125e6}), {"samples": samples}
        ),
        "calibration_change": enc(
            good.model_copy(update={"nm_per_volt": 40.0}), {"samples": samples}
        ),
        "out_of_order": enc(last.model_copy(update={"seq": last.seq - 1}), {"samples": samples}),
        "overlap": enc(
            good.model_copy(update={"first_sample": last.first_sample}), {"samples": samples}
        ),
        "unexpected_type": enc(
            m.RunStop.make(
                instrument="sim0",
                run_id="run1",
                seq=0,
                t_ns=0,
                status="completed",
                chunks=0,
                samples=0,
            )
        ),
        "wrong_length": _corrupt_header(
            enc(good, {"samples": samples}), lambda h: h.update(n_samples=good.n_samples + 7)
        ),
    }


def test_malformed_chunks_are_rejected_counted_and_survived(small_table) -> None:
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=8)
    node = FeaturizerNode()
    seen = []
    node.on_reject = lambda reason, detail: seen.append(reason)
    run(node, payloads[:4])
    good, arrays, _ = payloads[3]
    bad = _bad_chunks(good, arrays["samples"])
    for payload in bad.values():
        assert node.process_payload(payload, 0) == []
    kinds = {k for k in node.counters if k.startswith("rejected_")}
    assert len(kinds) >= 6, node.counters
    assert node.counters["rejected"] == len(bad) == len(seen)
    periods, _ = run(node, payloads[4:])  # and the stream goes on
    assert sum(msg.n_periods for msg, _ in periods) > 100


def test_zero_crossing_fallback_when_chunks_carry_no_phase(small_table) -> None:
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=20)
    stripped = []
    for msg, arrays, _ in payloads:
        msg = msg.model_copy(update={"drive_phase_rad": None})
        stripped.append((msg, arrays, m.encode(msg, arrays)))
    periods, _ = run(FeaturizerNode(), stripped)
    assert all(msg.cut == "zero_crossing" for msg, _ in periods)
    n = sum(msg.n_periods for msg, _ in periods)
    truth = expected_bounds(payloads).size
    assert abs(n - truth) <= 3  # not the 5x too many of plain zero crossings on noise
    f = cat(periods, "drive_frequency_hz")
    assert np.median(np.abs(f / payloads[0][0].drive_frequency_hz - 1)) < 0.01


def test_compiled_windows_equal_filtering_the_whole_period() -> None:
    rng = np.random.default_rng(1)
    x = rng.integers(-8000, 8000, 10000).astype(np.int16)
    d = Derivative()
    b0 = np.array([100.3, 3000.0, 6000.77])
    b1 = b0 + 1506.02
    fast = d.windows(x, b0, b1, 300, FS, 0.0024)
    for w in range(3):
        slow = d.window_at(x, b0[w], b1[w], 300, FS, 0.0024)
        np.testing.assert_allclose(fast[w], slow, rtol=1e-4, atol=1e-3 * np.abs(slow).max())


def test_a_source_overrun_is_counted_as_a_gap_of_exactly_what_it_lost(small_table) -> None:
    """fpga_sim's FIFO overruns: the next chunk starts after the lost samples and says how
    many; the featurizer counts exactly those, apart from loss on the way (a seq gap)."""
    from afm_core.sim.fpga import AdcConfig, FpgaEmulator

    plan, table = small_table
    emu = FpgaEmulator(table, AdcConfig(chunk_samples=65536), plan, "sim0", "r", seed=3)
    node = FeaturizerNode()
    for i in range(12):
        if i == 5:
            emu.skip(2)  # the source fell behind: two chunks never handed over
        for name, _, payload in emu.frames(0):
            if name == keys.RAW and i != 9:  # chunk 9 lost on the way
                node.process_payload(payload, 0)
    c = node.counters
    assert c["source_overruns"] == 1 and c["source_overrun_samples"] == 2 * 65536
    assert c["gaps"] == 2 and c["samples_lost"] == 3 * 65536
    assert c["rejected"] == 0 and c["chunks_ok"] == 11


def test_a_corrupt_chunk_is_refused_and_counted_and_the_stream_goes_on(small_table) -> None:
    """A byte changed after sealing: refused as corrupt; the next good chunk is a gap."""
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=6)
    node = FeaturizerNode()
    for i, (_, _, p) in enumerate(payloads):
        if i == 3:
            p = bytearray(p)
            p[-200] ^= 0x01
        node.process_payload(bytes(p), 0)
    c = node.counters
    assert c["rejected_corrupt"] == 1 and c["rejected"] == 1
    assert c["chunks_ok"] == 5 and c["gaps"] == 1 and c["samples_lost"] == 65536


def _moved(payload: tuple, seq: int, first_sample: int) -> bytes:
    msg, arrays, _ = payload
    return bytes(
        m.encode(msg.model_copy(update={"seq": seq, "first_sample": first_sample}), arrays)
    )


def test_a_forged_jump_ahead_is_implausible_and_not_the_new_mark(small_table) -> None:
    """One chunk of the live run with seq 2**62: refused, and the real stream goes on
    without a gap (it would otherwise be 'out of order' for good)."""
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=10)
    node = FeaturizerNode()
    seen = []
    node.on_reject = lambda reason, detail: seen.append(detail)
    for _, _, p in payloads[:4]:
        node.process_payload(p, 0)
    node.process_payload(_moved(payloads[4], 2**62, 2**62), 1_000_000)
    node.process_payload(_moved(payloads[4], payloads[4][0].seq, 2**40), 1_000_000)
    periods = []
    for _, _, p in payloads[4:]:
        periods += node.process_payload(p, 2_000_000)
    c = node.counters
    assert c["rejected_implausible"] == 2 and c["rejected"] == 2, c
    assert "samples ahead" in seen[0]
    assert c["chunks_ok"] == 10 and c["gaps"] == 0 and c.get("resyncs", 0) == 0
    assert sum(msg.n_periods for name, msg, _ in periods if name == keys.PERIODS) > 100


def test_a_jump_the_clock_allows_is_a_gap_not_implausible(small_table) -> None:
    """1000 chunks (0.26 s of samples) missing after 10 s of silence: loss, counted."""
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=6)
    node = FeaturizerNode()
    for _, _, p in payloads[:3]:
        node.process_payload(p, 0)
    n = payloads[0][0].n_samples
    for i, pl in enumerate(payloads[3:]):
        node.process_payload(_moved(pl, 1003 + i, (1003 + i) * n), 10_000_000_000)
    c = node.counters
    assert c.get("rejected", 0) == 0 and c["gaps"] == 1 and c["samples_lost"] == 1000 * n


def test_a_stream_that_keeps_coming_is_taken_up_again(small_table) -> None:
    """A forged mark that got in first (a node's first chunk), then the same run played
    again from seq 0: each time the real stream is adopted after RESYNC_AFTER chunks."""
    from afm_core.streams import RESYNC_AFTER

    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=12)
    node = FeaturizerNode()
    node.process_payload(_moved(payloads[0], 2**62, 2**62), 0)  # accepted: nothing before
    run(node, payloads)
    c = node.counters
    assert c["resyncs"] == 1 and c["rejected_out_of_order"] == RESYNC_AFTER - 1, c
    assert c["chunks_ok"] == 1 + 12 - (RESYNC_AFTER - 1)
    periods, _ = run(node, payloads)  # a replay of the same run
    assert node.counters["resyncs"] == 2
    assert sum(msg.n_periods for msg, _ in periods) > 50


def test_a_restart_handed_its_predecessors_position_counts_only_the_outage(small_table) -> None:
    """The node that died had taken chunks 0-3; its successor's first chunk is 7: three
    chunks (and their samples) missed, not seven. A position of another run counts the
    whole run, as a fresh node does."""
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=9)
    first = FeaturizerNode()
    run(first, payloads[:4])
    was = first.position()
    assert was is not None and was.seq == 3
    after = FeaturizerNode()
    after.resumed = was
    run(after, payloads[7:])
    n = payloads[0][0].n_samples
    assert after.counters["chunks_before_join"] == 3
    assert after.counters["samples_before_join"] == 3 * n
    other = FeaturizerNode()
    other.resumed = was.model_copy(update={"run_id": "another"})
    run(other, payloads[7:])
    assert other.counters["chunks_before_join"] == 7


def test_a_node_that_was_descheduled_takes_the_fresh_chunk_after_its_stale_ones(
    small_table,
) -> None:
    """Stalled 5 s, the node takes the chunks it had queued (published 5 s ago), then a
    fresh one 5 s of samples ahead, a moment later: loss, counted, not implausible."""
    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=6)
    node = FeaturizerNode()
    s5 = 5_000_000_000
    for _, _, p in payloads[:3]:
        node.process_payload(p, s5)  # published at 0, taken at 5 s
    n = payloads[0][0].n_samples
    jump = round(5 * FS / n)  # chunks the source published meanwhile
    msg, arrays, _ = payloads[3]
    fresh = msg.model_copy(update={"seq": jump, "first_sample": jump * n, "t_ns": s5})
    node.process_payload(bytes(m.encode(fresh, arrays)), s5 + 1_000_000)
    c = node.counters
    assert c.get("rejected", 0) == 0 and c["gaps"] == 1, c


def test_a_chunk_of_another_run_is_refused_unless_its_start_was_heard(small_table) -> None:
    """One forged chunk with another run id used to restart the buffer twice and reset
    every consumer's run; a run whose run/start was heard is taken at once, one whose
    run/start was missed after RESYNC_AFTER chunks in a row."""
    from afm_core.streams import RESYNC_AFTER

    plan, table = small_table
    payloads = raw_payloads(table, plan, n_chunks=20)
    node = FeaturizerNode()
    run(node, payloads[:4])

    def of_run(i: int, run_id: str) -> bytes:
        msg, arrays, _ = payloads[i]
        return bytes(m.encode(msg.model_copy(update={"run_id": run_id}), arrays))

    node.process_payload(of_run(4, "forged"), 0)
    run(node, payloads[4:6])
    c = node.counters
    assert c["rejected_other_run"] == 1 and c["gaps"] == 0 and node.run_id == "run1"
    node.runs.announce("next")
    node.process_payload(of_run(6, "next"), 0)
    assert node.run_id == "next" and c["rejected_other_run"] == 1
    for i in range(7, 7 + RESYNC_AFTER):  # a run whose start this node missed
        node.process_payload(of_run(i, "missed"), 0)
    assert node.run_id == "missed" and c["rejected_other_run"] == RESYNC_AFTER
