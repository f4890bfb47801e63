"""``afm bench record``: the recorder's sustained write rate for a 250 MS/s raw stream
(500 MB/s of int16) beside the disk's own sequential write rate, same folder, same run.

(1) disk: as many bytes as the stream, in 1 MiB blocks of incompressible data, fsynced,
    timed from the first write to the end of fsync; before and after every recorder run.
(2) writer alone: ``McapFile`` in this process, the same payloads, closed and fsynced.
(3) recorder: the ``services.recorder`` process subscribed over Zenoh; this process
    publishes raw chunks paced at 250 MS/s (or as fast as it can, when it cannot keep
    up); timed from the first publish to the recorder's exit after SIGTERM, which
    includes finishing and fsyncing the file. Loss is the recorder's own count, checked
    against the file's message count.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from afm_core import keys
from afm_core import messages as m
from afm_core.pipeline import RECORDER

REALTIME_SPS = 250e6
INSTRUMENT = "bench"


def _payloads(chunk: int, n_distinct: int = 8) -> list[bytes]:
    """Raw-chunk templates of noisy int16 (sigma 20 LSB on a sine), seq patched per use."""
    rng = np.random.default_rng(0)
    t = np.arange(chunk)
    out = []
    for i in range(n_distinct):
        x = 4000 * np.sin(2 * np.pi * 166e3 / REALTIME_SPS * (t + i * chunk))
        x = (x + rng.normal(0, 20, chunk)).astype(np.int16)
        out.append(x)
    return out


def _encode(seq: int, samples: np.ndarray, t_ns: int) -> bytes | bytearray:
    n = samples.size
    msg = m.RawChunk.make(
        instrument=INSTRUMENT,
        run_id="bench",
        seq=seq,
        t_ns=t_ns,
        first_sample=seq * n,
        n_samples=n,
        sample_rate_hz=REALTIME_SPS,
        adc_bits=14,
        volts_per_lsb=1e-4,
        nm_per_volt=10.0,
        drive_frequency_hz=166e3,
        drive_phase_rad=0.0,
        drive_amplitude_nm=0.1,
        sweep_step=0,
    )
    return m.encode(msg, {"samples": samples})


def disk_rate(directory: Path, nbytes: int, block: int = 1 << 20) -> dict:
    """Sequential write of ``nbytes`` (1 MiB blocks, random bytes) and fsync: MB/s."""
    buf = np.random.default_rng(1).integers(0, 256, block, dtype=np.uint8).tobytes()
    path = directory / "disk-probe.bin"
    n = max(1, nbytes // block)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    t = time.perf_counter()
    try:
        for _ in range(n):
            os.write(fd, buf)
        t_written = time.perf_counter()
        os.fsync(fd)
    finally:
        os.close(fd)
    seconds = time.perf_counter() - t
    path.unlink()
    return {
        "bytes": n * block,
        "mb_per_s": round(n * block / seconds / 1e6, 1),
        "seconds": round(seconds, 3),
        "page_cache_mb_per_s": round(n * block / (t_written - t) / 1e6, 1),
    }


def writer_rate(directory: Path, chunk: int, n_messages: int) -> dict:
    """McapFile alone (no network), raw uncompressed, closed with fsync."""
    from replay.mcap_io import McapFile

    samples = _payloads(chunk)
    payloads = [_encode(i, samples[i % len(samples)], 0) for i in range(n_messages)]
    path = directory / "writer-only.mcap"
    t = time.perf_counter()
    f = McapFile(path)
    topic = keys.key(INSTRUMENT, keys.RAW)
    for i, p in enumerate(payloads):
        f.write(topic, p, 1 + i)
    f.close()
    seconds = time.perf_counter() - t
    size = path.stat().st_size
    path.unlink()
    return {"bytes": size, "mb_per_s": round(size / seconds / 1e6, 1), "seconds": round(seconds, 3)}


def recorder_rate(directory: Path, seconds: float, chunk: int) -> dict:
    """Publish ``seconds`` of 250 MS/s raw chunks to a recorder process; its rate and loss."""
    from afm_core.transport import Session, TransportConfig, free_endpoint
    from replay.mcap_io import summarize

    ep = free_endpoint()
    out = directory / "rec"
    cmd = [
        sys.executable,
        "-m",
        RECORDER.module,
        "--out",
        str(out),
        "-i",
        INSTRUMENT,
        "-e",
        ep,
        "--keys",
        keys.RAW,
        "--log-level",
        "WARNING",
    ]
    samples = _payloads(chunk)
    n = max(1, int(seconds * REALTIME_SPS / chunk))
    interval = chunk / REALTIME_SPS
    # encoded up front, so that the publisher's own work in the timed window is the put
    payloads = [_encode(i, samples[i % len(samples)], 0) for i in range(n)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with Session(TransportConfig(listen=[ep])) as session:  # the recorder connects
            pub = session.publisher(keys.key(INSTRUMENT, keys.RAW))
            deadline = time.monotonic() + 30
            while not pub.matched and time.monotonic() < deadline:
                time.sleep(0.01)
            if not pub.matched:
                raise RuntimeError("the recorder did not subscribe in 30 s")
            behind = 0
            t0 = time.perf_counter()
            for i in range(n):
                due = t0 + i * interval
                now = time.perf_counter()
                if due > now:
                    time.sleep(due - now)
                elif now - due > interval:
                    behind += 1
                pub.put(payloads[i])
            t_published = time.perf_counter()
            time.sleep(0.2)  # the last puts are on the wire before the recorder is told
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=300)
        t_done = time.perf_counter()
    finally:
        if proc.poll() is None:
            proc.kill()
    if proc.returncode != 0:
        raise RuntimeError(f"recorder exited {proc.returncode}: {stderr[-2000:]}")
    counts = json.loads(stdout.strip().splitlines()[-1])
    files = counts.pop("paths")
    in_files = sum(summarize(f)["messages"] for f in files)
    size = sum(Path(f).stat().st_size for f in files)
    publish_s = t_published - t0
    total_s = t_done - t0
    return {
        "chunks_published": n,
        "chunk_bytes": len(payloads[0]),
        "publish_seconds": round(publish_s, 3),
        "published_mb_per_s": round(n * 2 * chunk / publish_s / 1e6, 1),
        "publisher_fell_behind_chunks": behind,
        "file_bytes": size,
        "seconds_to_file_on_disk": round(total_s, 3),
        "mb_per_s": round(size / total_s / 1e6, 1),
        "received": counts.get("received", 0),
        "written": counts.get("written", 0),
        "messages_in_files": in_files,
        "lost": n - in_files,
        "dropped_buffer_full": counts.get("dropped_buffer_full", 0),
        "dropped_write_error": counts.get("dropped_write_error", 0),
        "buffer_high_water_mb": round(counts.get("buffer_high_water_bytes", 0) / 2**20, 1),
        "recorder_cpu_s": counts.get("cpu_s"),
    }


def bench_record(
    seconds: float = 4.0,
    chunk: int = 262144,
    directory: str | None = None,
    rounds: int = 3,
    keep: bool = False,
) -> dict:
    """``rounds`` of (disk probe, recorder run), a last disk probe, and the writer alone,
    all in one folder. Each recorder run is compared with the mean of the probes just
    before and after it (this disk's fsynced rate varied 139-646 MB/s from one dd to the
    next); the result is the median of those ratios."""
    import statistics

    from afm_core.about import machine

    base = Path(directory) if directory else None
    if base is not None:
        base.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="afm-bench-record-", dir=base))
    probe = int(seconds * 2 * REALTIME_SPS)
    try:
        disks = [disk_rate(work, probe)]
        recs = []
        for _ in range(rounds):
            recs.append(recorder_rate(work, seconds, chunk))
            disks.append(disk_rate(work, probe))
        n_writer = max(1, int(min(seconds, 2.0) * REALTIME_SPS / chunk))
        writer = writer_rate(work, chunk, n_writer)
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    disk_mb = [d["mb_per_s"] for d in disks]
    rec_mb = [r["mb_per_s"] for r in recs]
    beside = [(disk_mb[i] + disk_mb[i + 1]) / 2 for i in range(rounds)]
    ratios = [r / d for r, d in zip(rec_mb, beside, strict=True)]
    ratio = statistics.median(ratios)
    rec_median = statistics.median(rec_mb)
    return {
        "benchmark": "record",
        "directory": str(work),
        "stream": f"250 MS/s int16 raw chunks of {chunk} samples ({2 * REALTIME_SPS / 1e6:.0f} "
        f"MB/s), {seconds:g} s a round, {rounds} rounds",
        "disk_mb_per_s": disk_mb,
        "recorder_mb_per_s": rec_mb,
        "disk_beside_each_recorder_run_mb_per_s": [round(d, 1) for d in beside],
        "recorder_to_disk_ratios": [round(x, 3) for x in ratios],
        "recorder_to_disk_ratio_median": round(ratio, 3),
        "recorder_median_mb_per_s": round(rec_median, 1),
        "lost": [r["lost"] for r in recs],
        "writer_alone": writer,
        "recorder_runs": recs,
        "target": "recorder >= 90 % of the disk's rate, or the full 500 MB/s",
        "meets_target": ratio >= 0.9 or rec_median >= 0.99 * 2 * REALTIME_SPS / 1e6,
        # a sustained stream faster than the disk fills the buffer and then loses: counted
        "lossless": all(r["lost"] == 0 for r in recs),
        "machine": machine(),
    }
