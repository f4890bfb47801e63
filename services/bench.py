"""Benchmarks behind ``afm bench``: each returns what it measured, beside its baseline
measured in the same run, as a plain dict for JSON."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from afm_core.about import machine
from afm_core.sim.params import SimParams, preset
from afm_core.sim.sweep import run_sweep

#: Time marching stops when the orbit repeats within this (gap units): what a plain
#: time-stepping simulator can reach (the damping switch leaves about 1e-6 of
#: period-to-period noise without event location).
BASELINE_TOL = 1e-6


def bench_sim(
    steps: int = 200,
    points_per_period: int = 1500,
    params: SimParams | None = None,
    baseline: bool = True,
    progress: Callable[[str, int], Callable[[int], None]] | None = None,
) -> dict:
    """Time a forward-and-backward sweep of ``steps`` frequencies from 0.97 to 1.07.

    progress(label, total) returns a per-step callback (or None for silence).
    Baseline: the same sweep by time marching alone, to ``BASELINE_TOL``.
    """
    params = params or preset("dataset1")
    omegas = np.linspace(0.97, 1.07, steps)
    t0 = time.perf_counter()
    run_sweep(params, omegas[:2], "forward", points_per_period)  # compile or load cache
    warm = time.perf_counter() - t0

    def timed(label: str, **kw):
        cb = progress(label, 2 * steps) if progress else None
        t = time.perf_counter()
        r = run_sweep(params, omegas, "both", points_per_period, progress=cb, **kw)
        return r, time.perf_counter() - t

    fast, fast_s = timed("newton")
    out: dict = {
        "benchmark": "sim",
        "sweep": f"{params.preset} y={params.y:g}, Omega 0.97..1.07, {steps} steps "
        f"forward then backward ({2 * steps} steady states), {points_per_period} points "
        f"a period, {fast.steps_per_period} RK4 steps a period",
        "seconds": round(fast_s, 3),
        "ms_per_steady_state": round(1e3 * fast_s / (2 * steps), 3),
        "drive_periods_integrated": int(fast.periods_integrated.sum()),
        "unresolved_steps": int(np.sum(fast.period == 0)),
        "warmup_seconds": round(warm, 3),
        "target_seconds": 30.0,
        "meets_target": fast_s <= 30.0,
        "machine": machine(),
    }
    if baseline:
        slow, slow_s = timed("time marching", method="march", march_tol=BASELINE_TOL)
        out["baseline"] = {
            "method": f"time marching until the orbit repeats within {BASELINE_TOL:g}",
            "seconds": round(slow_s, 3),
            "drive_periods_integrated": int(slow.periods_integrated.sum()),
            "unresolved_steps": int(np.sum(slow.period == 0)),
            "speedup": round(slow_s / fast_s, 2),
            "max_abs_u_difference": float(np.max(np.abs(slow.u - fast.u))),
        }
    return out


REALTIME_SPS = 250e6


def _stream_plan(seconds: float, chunk: int, fs: float):
    """A sweep of 20 steps lasting about ``seconds`` of signal."""
    from afm_core.messages import SweepPlan

    steps = 10  # forward and backward: 20 steps
    dwell = max(seconds / (2 * steps), chunk / fs)
    return SweepPlan(start_hz=164.5e3, stop_hz=169e3, step_hz=500, dwell_s=dwell, repeats=1)


def stream_commands(
    endpoint: str, sweep: list[str], chunk: int, pace: str = "max"
) -> dict[str, list[str]]:
    """Command lines of an idle fpga_sim listening on ``endpoint`` and a featurizer
    connected to it: the two-process stream of the benchmark and the tests."""
    from afm_core.pipeline import FEATURIZER, FPGA_SIM
    from services._runner import stage_command

    flags = ["--idle", "--pace", pace, "--repeats", "1", "-q", "--chunk", str(chunk), *sweep]
    return {
        FPGA_SIM.name: stage_command(FPGA_SIM, endpoint, *flags),
        FEATURIZER.name: stage_command(FEATURIZER, endpoint),
    }


def bench_stream(seconds: float = 2.0, chunk: int = 262144, node_seconds: float = 1.0) -> dict:
    """(1) emulator alone, (2) emulator -> featurizer over Zenoh (two processes, pace
    max), (3) featurizer node alone, each as a ratio to 250 MS/s real time."""

    from afm_core import keys
    from afm_core.features.node import FeaturizerNode
    from afm_core.sim.fpga import AdcConfig, FpgaEmulator, build_table

    fs = REALTIME_SPS
    adc = AdcConfig(chunk_samples=chunk)
    plan = _stream_plan(seconds, chunk, fs)
    table = build_table(preset("dataset1"), plan, adc.orbit_points, adc=adc)
    out: dict = {"benchmark": "stream", "chunk_samples": chunk, "machine": machine()}

    # (1) the emulator alone: generate each chunk into its sealed frame (what it
    # publishes), playing the transients after each step, beside the same table with
    # steady orbits only (the emulator before transients), alternated in one run
    from dataclasses import replace

    steady = replace(table)
    steady.transients = None
    n = max(8, int(node_seconds * fs / chunk))
    timings: dict[str, list[float]] = {"transients": [], "steady": []}
    ringing = 0
    for _ in range(2):
        for name, tab in (("transients", table), ("steady", steady)):
            emu = FpgaEmulator(tab, adc, plan.model_copy(update={"repeats": 0}), "bench", "b", 0)
            emu.frames(0)
            t = time.perf_counter()
            for _ in range(n):
                ringing += name == "transients" and emu.ringing() is not None
                emu.frames(0)  # each frame freed at once, as a publisher's is after its put
            timings[name].append(time.perf_counter() - t)
    gen_s = min(timings["transients"])
    emu = FpgaEmulator(table, adc, plan.model_copy(update={"repeats": 0}), "bench", "b", 0)
    payloads = [p for _ in range(n) for name, _, p in emu.frames(0) if name == keys.RAW]
    samples = n * chunk
    out["emulator"] = {
        "msps": round(samples / gen_s / 1e6, 1),
        # the frame is the encoding now: generation writes the samples into it
        "ratio_to_realtime": round(samples / gen_s / fs, 2),
        "with_encoding_ratio": round(samples / gen_s / fs, 2),
        "ms_per_chunk": round(1e3 * gen_s / n, 3),
        "ms_per_chunk_steady_only": round(1e3 * min(timings["steady"]) / n, 3),
        "chunks_ringing_fraction": round(ringing / (2 * n), 3),
        "transients": table.transients.summary(),
        "target_ratio": 3.0,
    }

    # (3) the featurizer node alone
    node = FeaturizerNode()
    node.process_payload(payloads[0], 0)
    node_s = 0.0
    for p in payloads[1:]:
        fresh = bytes(p)  # what Zenoh's to_bytes hands the service: a copy, warm in cache
        t = time.perf_counter()
        node.process_payload(fresh, 0)
        node_s += time.perf_counter() - t
    samples = (len(payloads) - 1) * chunk
    out["featurizer_node"] = {
        "msps": round(samples / node_s / 1e6, 1),
        "ratio_to_realtime": round(samples / node_s / fs, 2),
        "periods_per_s": round(node.counters["periods_out"] / node_s),
        "target_ratio": 3.0,
    }

    # (2) two processes over Zenoh: as fast as the featurizer takes it (the target), and
    # paced in real time (what an instrument does)
    out["over_zenoh"] = _two_processes(plan, chunk, "max")
    out["over_zenoh"]["target_ratio"] = 1.5
    # generate + encode + put (into shared memory), per chunk, on fpga_sim's one thread,
    # from its own counters in that run
    z = out["over_zenoh"]
    per_chunk = z["fpga_sim_generate_ms_per_chunk"] + z["fpga_sim_publish_ms_per_chunk"]
    out["emulator"]["with_publish_ms_per_chunk"] = round(per_chunk, 3)
    out["emulator"]["with_publish_ratio"] = (
        round(z["realtime_budget_ms_per_chunk"] / per_chunk, 2) if per_chunk else None
    )
    out["over_zenoh_realtime_pace"] = _two_processes(plan, chunk, "realtime")
    return out


def plan_period_samples(plan, fs: float) -> float:
    """Mean samples a period over a plan's frequencies (both directions dwell alike)."""
    f = np.arange(plan.start_hz, plan.stop_hz + plan.step_hz / 2, plan.step_hz)
    return float(np.mean(fs / f))


def _two_processes(plan, chunk: int, pace: str) -> dict:
    """fpga_sim -> featurizer over Zenoh for one run of ``plan``, measured from a third
    peer: throughput, loss, and where each service spent its time per chunk."""
    import json
    import subprocess
    import threading

    from afm_core import keys
    from afm_core import messages as m
    from afm_core.transport import Session, TransportConfig, free_endpoint

    fs = REALTIME_SPS
    ep = free_endpoint()
    sweep = [
        "--start-hz",
        str(plan.start_hz),
        "--stop-hz",
        str(plan.stop_hz),
        "--step-hz",
        str(plan.step_hz),
        "--dwell",
        str(plan.dwell_s),
    ]
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        for cmd in stream_commands(ep, sweep, chunk, pace).values()
    ]
    lock = threading.Lock()
    seen: dict = {
        "periods": 0,
        "last": 0.0,
        "status": {},
        "stop": None,
        "stop_t": 0.0,
        "first": None,
        "periods_since_first": 0,
    }

    def on(key: str, payload: bytes) -> None:
        _, name = keys.name_of(key)
        d = m.decode(payload)
        with lock:
            if name == keys.PERIODS:
                seen["periods"] += d.msg.n_periods
                seen["last"] = time.perf_counter()
                seen["last_seq"] = d.msg.source_seq
                if seen["first"] is None:
                    seen["first"] = (seen["last"], d.msg.source_seq)
                else:
                    seen["periods_since_first"] += d.msg.n_periods
            elif name.startswith("status/"):
                seen["status"][d.msg.service] = d.msg
            elif name == keys.RUN_STOP:
                seen["stop"] = d.msg
                seen["stop_t"] = time.perf_counter()

    try:
        with Session(TransportConfig(connect=[ep], listen=["tcp/127.0.0.1:0"])) as session:
            for name in (keys.PERIODS, keys.RUN_STOP, "status/*"):
                session.subscribe(keys.key(keys.DEFAULT_INSTRUMENT, name), on)
            deadline = time.monotonic() + 120
            # both beating: fpga_sim.orbits, its beat while it computes the sweep, is not
            # fpga_sim, which answers control only once the sweep is built
            while not {"fpga_sim", "featurizer"} <= set(seen["status"]) and (
                time.monotonic() < deadline
            ):
                time.sleep(0.05)
            t0 = time.perf_counter()
            session.query(
                keys.key(keys.DEFAULT_INSTRUMENT, keys.CONTROL),
                json.dumps({"command": "start"}).encode(),
            )
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                with lock:
                    stop = seen["stop"]
                    st = seen["status"].get("featurizer")
                if stop and st and st.counters.get("chunks_in", 0) >= stop.chunks:
                    break
                # on the clock, chunks a link could not take are gone: once nothing has
                # come for a second after the stop, the featurizer has all it will get
                quiet = time.perf_counter() - max(seen["last"], seen["stop_t"])
                if stop and pace == "realtime" and quiet > 1.0:
                    break
                time.sleep(0.05)
            elapsed = seen["last"] - t0
            time.sleep(1.2)  # one more status beat carries the final counters
            feat = seen["status"]["featurizer"].counters
            fpga = seen["status"]["fpga_sim"].counters
            stop = seen["stop"]
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=20)
    samples = stop.samples if stop else 0
    chunks = max(stop.chunks if stop else 0, 1)
    fed = max(feat.get("chunks_in", 1), 1)
    return {
        "pace": pace,
        "samples": samples,
        "seconds": round(elapsed, 3),
        "msps": round(samples / elapsed / 1e6, 1),
        "ratio_to_realtime": round(samples / elapsed / fs, 2),
        # samples the featurizer analysed, from its first periods message to its last
        # (without the start-up: loading the compiled kernels, the first chunk); raw
        # never blocks, so a featurizer slower than the source loses chunks (counted
        # in gaps) rather than slowing it
        "sustained_ratio": round(
            seen["periods_since_first"]
            * plan_period_samples(plan, fs)
            / (seen["last"] - seen["first"][0])
            / fs,
            2,
        )
        if seen["first"] and seen["last"] > seen["first"][0]
        else 0.0,
        # the rate the source handed chunks over at, over the same span
        "source_ratio": round(
            (seen["last_seq"] - seen["first"][1]) * chunk / (seen["last"] - seen["first"][0]) / fs,
            2,
        )
        if seen["first"] and seen["last"] > seen["first"][0]
        else 0.0,
        "raw_overruns": fpga.get("overruns", 0),
        "raw_corrupt": feat.get("rejected_corrupt", 0),
        "raw_lost_on_the_way": max((stop.chunks if stop else 0) - feat.get("chunks_in", 0), 0),
        # how long after the run's last chunk was published its last periods arrived
        "drain_after_stop_s": round(seen["last"] - seen["stop_t"], 3),
        "chunks_published": stop.chunks if stop else 0,
        "chunks_featurized": feat.get("chunks_ok", 0),
        "gaps": feat.get("gaps", 0),
        "rejected": feat.get("rejected", 0),
        "periods_received": seen["periods"],
        "raw_via_shared_memory": feat.get("raw_via_shm", 0),
        # where the time went, per chunk, inside each service (wall clock of its loop)
        "fpga_sim_generate_ms_per_chunk": round(fpga.get("generate_us", 0) / 1e3 / chunks, 3),
        "fpga_sim_publish_ms_per_chunk": round(fpga.get("publish_us", 0) / 1e3 / chunks, 3),
        "featurizer_process_ms_per_chunk": round(feat.get("process_us", 0) / 1e3 / fed, 3),
        "featurizer_publish_ms_per_chunk": round(feat.get("publish_us", 0) / 1e3 / fed, 3),
        "realtime_budget_ms_per_chunk": round(chunk / fs * 1e3, 3),
        "lossless": bool(stop)
        and feat.get("chunks_ok", 0) == stop.chunks
        and feat.get("gaps", 0) == 0,
    }
