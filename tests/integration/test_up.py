"""afm up: the pipeline as child processes; status line; a killed child comes back."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

from tests.integration.test_stream import free_endpoint


def _port() -> str:
    return free_endpoint().rsplit(":", 1)[1]


def test_up_runs_the_pipeline_and_stops_cleanly() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "afm_core.cli", "up", "--port", _port(), "--duration", "20"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert any("fpga_sim running" in line and "featurizer" in line for line in lines), lines
    last = [line for line in lines if "featurizer" in line][-1]
    assert "rejected 0" in last and "restarts 0" in last, last
    # Gaps are counted, never silent, but not always 0: with Zenoh's shared-memory
    # transport a chunk whose receiver is descheduled for over ~100 ms is invalidated by
    # the sender's watchdog and dropped (eclipse-zenoh/zenoh#2628); on a loaded 2-core
    # machine that happens about once in a 12 s run.
    assert re.search(r"gaps \d+ ", last), last


def test_a_killed_service_is_restarted_and_counted() -> None:
    port = _port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "afm_core.cli", "up", "--port", port, "--duration", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        pid = None
        while time.monotonic() < deadline and pid is None:
            found = subprocess.run(
                ["pgrep", "-f", f"services.featurizer -e tcp/127.0.0.1:{port}"],
                capture_output=True,
                text=True,
            ).stdout.split()
            pid = int(found[0]) if found else None
            time.sleep(0.2)
        assert pid, "featurizer did not start"
        time.sleep(3)
        os.kill(pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "restarting" in err
    assert "restarts 1" in out.strip().splitlines()[-1]


def test_a_child_that_keeps_crashing_is_given_up_on() -> None:
    from services.up import Child

    kid = Child("crash", [sys.executable, "-c", "raise SystemExit(1)"])
    now = 0.0
    while not kid.failed and now < 300:
        kid.poll(now, max_restarts=2, window_s=60)
        if kid.proc is not None:
            kid.proc.wait()
        now += 11  # past every backoff
    assert kid.exits == [1, 1, 1] and kid.restarts == 2
    assert "3 times within 60 s" in kid.failed


def test_up_exits_1_when_a_child_refuses_its_configuration() -> None:
    """inference exits 2 on a model it cannot load: not restarted, afm up stops, exit 1."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "afm_core.cli",
            "up",
            "--port",
            _port(),
            "--duration",
            "100",
            "--model",
            "/nonexistent/model.ts",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1, out.stderr
    assert "inference exited with 2" in out.stderr and "cannot use the model" in out.stderr
