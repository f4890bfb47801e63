"""Faults under `afm up`: kill -9 each service in turn during one recorded run.

Each comes back by itself; its loss is counted where it shows (the featurizer's outage
at inference, in raw samples; the recorder's finished torn file; `afm up`'s restart
count); the recording stays valid; modes and alerts resume.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from afm_core import keys
from afm_core.transport import free_endpoint
from tests.helpers import Tap


def restarts(w: Tap, service: str) -> int:
    """How often ``service`` restarted: the processes its Status came from (each beat
    carries its pid), less one. Not "its uptime went back from one beat to the next": a
    peer mesh that reroutes after a peer dies can deliver a beat late, and one beat out
    of order counted as a second restart."""
    pids = {d.msg.gauges.get("pid") for d in w.messages(f"status/{service}")}
    return max(len(pids) - 1, 0)


def beats(w: Tap, service: str) -> str:
    """(pid, uptime) of every Status of ``service`` heard, in arrival order: what a
    failed wait on a restart shows."""
    return str([(d.msg.gauges.get("pid"), d.msg.uptime_s) for d in w.messages(f"status/{service}")])


def pid_of(service: str, port: int) -> int:
    out = subprocess.run(
        ["pgrep", "-f", f"services\\.{service} .*tcp/127\\.0\\.0\\.1:{port}"],
        capture_output=True,
        text=True,
    ).stdout.split()
    assert len(out) == 1, (service, out)
    return int(out[0])


@pytest.mark.slow
def test_kill_9_each_service_in_turn_under_afm_up(tmp_path) -> None:
    from replay import mcap_io

    port = int(free_endpoint().rsplit(":", 1)[1])
    rec = tmp_path / "rec"
    out, err = open(tmp_path / "up.out", "w+"), open(tmp_path / "up.err", "w+")  # noqa: SIM115
    argv = ["up", "--port", str(port), "--record", str(rec), "--record-raw", "every:100"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", *argv, "--log-level", "INFO"],
        stdout=out,
        stderr=err,
    )
    services = ("recorder", "fpga_sim", "featurizer", "inference")
    watch = None
    try:
        # the latest Status of each service, and windows, modes and alerts as they arrive
        watch = Tap(
            f"tcp/127.0.0.1:{port}",
            "status/*",
            keys.WINDOWS,
            keys.MODES,
            keys.ALERTS,
            latest_only=(keys.WINDOWS, keys.MODES),
        )
        watch.wait(lambda w: all(w.status(s) for s in services), 180, "every service up")
        watch.wait(lambda w: w.count(keys.MODES) > 0, 120, "modes flowing")

        for name in ("inference", "fpga_sim", "featurizer", "recorder"):
            watch.wait(lambda w, n=name: w.status(n).uptime_s > 3, 60, f"{name} settled")
            watch.wait(  # inference has seen this run's windows (after fpga_sim's restart)
                lambda w: w.status("inference").run_id == w.status("fpga_sim").run_id,
                60,
                "inference on the current run",
            )
            before = {f: watch.count(f) for f in (keys.WINDOWS, keys.MODES)}
            os.kill(pid_of(name, port), signal.SIGKILL)
            watch.wait(
                lambda w, n=name: restarts(w, n) == 1,
                120,
                f"{name} back",
                lambda n=name: f"{n}'s beats: {beats(watch, n)}",
            )
            # what flows downstream of it resumes
            flow = keys.WINDOWS if name in ("fpga_sim", "featurizer") else keys.MODES
            watch.wait(lambda w, f=flow, b=before: w.count(f) > b[f] + 20, 120, flow)
            if name == "inference":  # the windows it missed while down: counted
                restarted_at = time.monotonic()
                watch.wait(
                    lambda w: w.counter("inference", "messages_before_join") > 0,
                    60,
                    "inference's outage counted",
                )
            if name == "featurizer":  # the raw it missed: an outage counted at inference
                watch.wait(
                    lambda w: (
                        w.counter("inference", "upstream_restarts") == 1
                        and w.counter("inference", "upstream_outage_samples") > 0
                    ),
                    60,
                    "the featurizer's outage counted at inference",
                )
                assert watch.counter("featurizer", "chunks_before_join") > 0
            # a real stream, however late and lossy, is never taken for a forged one
            for service in ("featurizer", "inference"):
                assert watch.counter(service, "rejected_implausible") == 0, service
            if name == "recorder":  # the new one finished the file the killed one tore
                watch.wait(
                    lambda w: w.counter("recorder", "files_recovered") == 1,
                    60,
                    "the torn file finished",
                )
        watch.wait(
            lambda w: any(t > restarted_at for t in w.times(keys.ALERTS)),
            180,
            "an alert after inference came back",
        )
        # (fpga_sim's restart also beat again on status/fpga_sim.orbits: not a service)
        assert {s: restarts(watch, s) for s in services} == dict.fromkeys(services, 1)
    finally:
        if watch:
            watch.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=90)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    out.seek(0), err.seek(0)
    lines, log = out.read().strip().splitlines(), err.read()
    assert proc.returncode == 0, log[-4000:]
    status_lines = [line for line in lines if "MS/s" in line]  # not the recorder's summary
    assert status_lines and "restarts 4" in status_lines[-1], lines[-3:]
    assert log.count("restarting in") == 4, log[-4000:]
    assert "Traceback" not in log, log[-4000:]
    # every file of the recording is valid, the torn one included
    files = sorted(rec.glob("*.mcap"))
    assert len(files) >= 2, files
    summaries = [mcap_io.summarize(f) for f in files]
    assert all(s["complete"] for s in summaries), [(s["file"], s["stopped"]) for s in summaries]
    recovered = [s for s in summaries if s["library"].startswith("modewatch-recover")]
    assert len(recovered) == 1 and recovered[0]["messages"] > 0
