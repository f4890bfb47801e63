"""``afm bench pipeline``: the live loop end to end, fpga_sim -> featurizer -> inference,
three processes over Zenoh on loopback at real-time pace, measured from a fourth peer.

Latency of an analysed window: from its raw chunk's publish time (the chunk's ``t_ns``)
to the arrival, at the measuring peer, of the Modes message that holds its flags; split
at the windows message's publish time (``source_t_ns``) into the featurizer's part
(raw -> windows published) and the inference's (windows published -> flags arrived: the
queue, the micro-batch wait, the model, the publish). All four processes share one
clock (one host). Each window carries its raw chunk's publish time through the
featurizer and inference (``Modes.raw_t_ns``), so the measuring peer does not subscribe to
raw (it used to, at the cost of a copy of every chunk: 258 MB/s, a share of a core the
services needed).
"""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np

from afm_core import keys
from afm_core import messages as m
from afm_core.about import machine
from afm_core.pipeline import FEATURIZER, FPGA_SIM, INFERENCE
from afm_core.transport import Session, TransportConfig, free_endpoint
from services._runner import stage_command

REALTIME_SPS = 250e6
F0_HZ = 166e3


def commands(
    ep: str,
    seconds: float,
    thin: int,
    sample_rate_hz: float,
    chunk: int,
    inference: list[str],
) -> dict[str, list[str]]:
    """fpga_sim (idle, real-time pace, a forward-and-backward sweep across the tapping
    branch lasting ``seconds``), featurizer and inference, all on ``ep``."""
    steps = 20  # 164.3 .. 176.3 kHz in 600 Hz steps, each way: the onset and the jump
    dwell = seconds / (2 * steps)
    sweep = [
        "--idle",
        "--pace",
        "realtime",
        "--repeats",
        "1",
        "-q",
        "--chunk",
        str(chunk),
        "--sample-rate",
        str(sample_rate_hz),
        "--start-hz",
        "164300",
        "--stop-hz",
        "176300",
        "--step-hz",
        "600",
        "--dwell",
        str(dwell),
    ]
    return {
        FPGA_SIM.name: stage_command(FPGA_SIM, ep, *sweep),
        FEATURIZER.name: stage_command(FEATURIZER, ep, "--thin", str(thin)),
        INFERENCE.name: stage_command(INFERENCE, ep, *inference),
    }


def memory_mb(pid: int) -> dict[str, float] | None:
    """Memory of a process, MB: ``rss`` (resident), ``pss`` (proportional: shared pages
    divided among the processes that map them, so that the services' sum does not count
    Zenoh's shared-memory pool once per process) and ``anon`` (private heap). None once
    the process has gone."""
    out: dict[str, float] = {}
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                key = line.split(":")[0]
                if key in ("Rss", "Pss", "Anonymous"):
                    out[{"Rss": "rss", "Pss": "pss", "Anonymous": "anon"}[key]] = (
                        int(line.split()[1]) / 1024
                    )
    except OSError:
        return None
    return out or None


class RssWatch:
    """Memory of every service, sampled every ``every`` s from the start of the run: at
    the start, after a warm-up (the first 10 % of the run, when pools and buffers fill),
    at the end, the peak, and the slope after the warm-up (a leak shows there)."""

    def __init__(self, procs: dict[str, subprocess.Popen], every: float = 5.0) -> None:
        self.procs, self.every = procs, every
        self.samples: dict[str, list[tuple[float, dict[str, float]]]] = {n: [] for n in procs}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self.t0 = time.monotonic()
        self._thread.start()

    def _run(self) -> None:
        while True:
            now = time.monotonic() - self.t0
            for name, p in self.procs.items():
                r = memory_mb(p.pid)
                if r is not None:
                    self.samples[name].append((now, r))
            if self._stop.wait(self.every):
                return

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join()
        out: dict = {}
        for name, s in self.samples.items():
            if not s:
                continue
            t = np.array([x[0] for x in s])
            warm = int(np.searchsorted(t, 0.1 * t[-1]))
            row: dict = {}
            for kind in ("rss", "pss", "anon"):
                r = np.array([x[1].get(kind, np.nan) for x in s])
                late = slice(warm, None)
                slope = float(np.polyfit(t[late], r[late], 1)[0]) * 60 if len(t[late]) > 2 else 0.0
                row[kind] = {
                    "start_mb": round(r[0], 1),
                    "after_warmup_mb": round(r[warm], 1),
                    "end_mb": round(r[-1], 1),
                    "max_mb": round(np.nanmax(r), 1),
                    "mb_per_min_after_warmup": round(slope, 2),
                }
            out[name] = row
        names = list(out)
        out["total_pss_end_mb"] = round(sum(out[n]["pss"]["end_mb"] for n in names), 1)
        out["total_rss_end_mb"] = round(sum(out[n]["rss"]["end_mb"] for n in names), 1)
        out["seconds_sampled"] = round(
            max((s[-1][0] for s in self.samples.values() if s), default=0.0), 1
        )
        return out


def bench_pipeline(
    seconds: float = 8.0,
    thin: int = 100,
    sample_rate_hz: float = REALTIME_SPS,
    chunk: int = 262144,
    inference: list[str] | None = None,
) -> dict:
    """One run; returns what was measured (see the module doc)."""
    inference = inference or []
    ep = free_endpoint()
    cmds = commands(ep, seconds, thin, sample_rate_hz, chunk, inference)
    procs = {name: subprocess.Popen(cmd, stdout=subprocess.DEVNULL) for name, cmd in cmds.items()}
    lock = threading.Lock()
    lat_total: list[np.ndarray] = []
    lat_inf: list[np.ndarray] = []
    seen: dict = {"status": {}, "stop": None, "windows": 0, "first": None}

    def on(key: str, payload: bytes) -> None:
        arrived = time.time_ns()
        _, name = keys.name_of(key)
        msg = m.decode(payload).msg
        with lock:
            if name == keys.MODES:
                # each window's raw chunk publish time travels with it (raw_t_ns): this
                # peer need not take a copy of the raw stream
                t_raw = np.asarray(msg.raw_t_ns, np.int64)
                lat_total.append(arrived - t_raw[t_raw > 0])
                lat_inf.append(arrived - np.asarray(msg.source_t_ns, np.int64))
                seen["windows"] += msg.n_windows
                seen["last"] = time.perf_counter()
                if seen["first"] is None:
                    seen["first"] = (seen["last"], seen["windows"])
            elif name.startswith("status/"):
                seen["status"][msg.service] = msg
            elif name == keys.RUN_STOP:
                seen["stop"] = msg

    try:
        with Session(TransportConfig(connect=[ep], listen=["tcp/127.0.0.1:0"])) as session:
            for name in (keys.MODES, keys.RUN_STOP, "status/*"):
                session.subscribe(keys.key(keys.DEFAULT_INSTRUMENT, name), on)
            deadline = time.monotonic() + 120
            # every stage beating (fpga_sim.orbits, its beat while it computes the
            # sweep, is not fpga_sim: that answers control only once the sweep is built)
            while not set(procs) <= set(seen["status"]) and time.monotonic() < deadline:
                for name, p in procs.items():
                    if p.poll() is not None:
                        raise RuntimeError(f"{name} exited with {p.returncode} before the run")
                time.sleep(0.05)
            t0 = time.perf_counter()
            rss = RssWatch(procs, every=min(5.0, max(seconds / 20, 0.5)))
            rss.start()
            session.query(
                keys.key(keys.DEFAULT_INSTRUMENT, keys.CONTROL),
                json.dumps({"command": "start"}).encode(),
            )
            deadline = time.monotonic() + 10 * seconds + 60
            while time.monotonic() < deadline and seen["stop"] is None:
                time.sleep(0.05)
            run_s = time.perf_counter() - t0
            # drain: every chunk featurized, every window analysed or dropped (statuses
            # are once a second: the featurizer's count must be one from after the run)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                with lock:
                    st = seen["status"]
                    z, i = st["featurizer"].counters, st["inference"].counters
                    stop = seen["stop"]
                done = i.get("windows_analysed", 0) + i.get("dropped", 0)
                if stop and z.get("chunks_ok", 0) == stop.chunks and done == z["windows_out"]:
                    break
                time.sleep(0.1)
            memory = rss.stop()
            time.sleep(1.2)  # one more status beat carries the final counters
            with lock:
                st = dict(seen["status"])
                stop = seen["stop"]
    finally:
        for p in procs.values():
            p.terminate()
            p.wait(timeout=20)
    total = np.concatenate(lat_total) / 1e6 if lat_total else np.zeros(0)
    inf = np.concatenate(lat_inf) / 1e6 if lat_inf else np.zeros(0)
    z, i, f = (st[s].counters for s in ("featurizer", "inference", "fpga_sim"))
    samples = stop.samples if stop else 0
    analysed = i.get("windows_analysed", 0)
    batches = max(i.get("batches", 1), 1)

    def pct(a: np.ndarray) -> dict:
        if not a.size:
            return {}
        p50, p99, top = np.percentile(a, [50, 99, 100])
        return {"p50_ms": round(p50, 3), "p99_ms": round(p99, 3), "max_ms": round(top, 3)}

    sustained = (
        (seen["windows"] - seen["first"][1]) / (seen["last"] - seen["first"][0])
        if seen["first"] and seen["last"] > seen["first"][0]
        else 0.0
    )
    return {
        "benchmark": "pipeline",
        "config": {
            "sample_rate_hz": sample_rate_hz,
            "chunk_samples": chunk,
            "thin": thin,
            "inference_args": inference,
            "signal_seconds": seconds,
        },
        "realtime_fraction": round(sample_rate_hz / REALTIME_SPS, 3),
        # samples handed over a second, over the rate (overruns are what it dropped)
        "fpga_ratio_to_its_rate": round(
            (samples - (stop.overrun_samples if stop else 0)) / run_s / sample_rate_hz, 3
        )
        if run_s
        else 0,
        "raw_overruns": f.get("overruns", 0),
        "raw_overrun_samples": f.get("overrun_samples", 0),
        "raw_corrupt": z.get("rejected_corrupt", 0),
        # chunks lost between the source and the featurizer (a seq gap, not an overrun)
        "raw_lost_on_the_way": max(z.get("gaps", 0) - z.get("source_overruns", 0), 0),
        "periods_featurized_per_s": round(z.get("periods_out", 0) / run_s, 1) if run_s else 0,
        "windows_published": z.get("windows_out", 0),
        "windows_analysed": analysed,
        "windows_dropped": i.get("dropped", 0),
        "windows_rejected": i.get("rejected", 0),
        "analysed_windows_per_s": round(sustained, 1),
        "latency_raw_to_modes": pct(total),
        "latency_windows_to_modes": pct(inf),
        "latency_raw_to_windows_p50_ms": round(float(np.median(total)) - float(np.median(inf)), 3)
        if total.size
        else None,
        "windows_with_latency": int(total.size),
        "featurizer_gaps": z.get("gaps", 0),
        # where the inference's time went, per batch
        "inference_batches": batches,
        "inference_windows_per_batch": round(analysed / batches, 2),
        # poll: the model call and the messages made of it (services/_node.py)
        "inference_model_ms_per_batch": round(i.get("poll_us", 0) / 1e3 / batches, 3),
        "inference_publish_ms_per_batch": round(i.get("publish_us", 0) / 1e3 / batches, 3),
        "featurizer_process_ms_per_chunk": round(
            z.get("process_us", 0) / 1e3 / max(z.get("chunks_in", 1), 1), 3
        ),
        "fpga_generate_ms_per_chunk": round(
            f.get("generate_us", 0) / 1e3 / max(f.get("raw_published", 1), 1), 3
        ),
        "chunk_ms_of_signal": round(chunk / sample_rate_hz * 1e3, 3),
        "resident_memory": memory,
        "targets": {
            "fpga_ratio_to_its_rate": 1.0,
            "p99_ms": 20.0,
            "analysed_windows_per_s": 1000.0,
            "windows_dropped": 0,
            "total_pss_mb": 2000.0,
        },
        "meets_targets": bool(total.size)
        and float(np.percentile(total, 99)) <= 20.0
        and sustained >= 1000.0
        and i.get("dropped", 0) == 0
        and f.get("overruns", 0) == 0,
        "machine": machine(),
    }
