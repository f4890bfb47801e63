"""afm up: the pipeline as child processes; status line; a killed child comes back; its
children die with it; a port in use is refused in one line; the status line is its own
children's."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time

from afm_core import messages as m
from afm_core import pipeline
from afm_core.transport import port_holder, port_in_use
from tests.helpers import poll
from tests.integration.test_stream import free_endpoint

#: a line of a running pipeline: drive frequency, sample rate against its target, overruns
RUNNING = re.compile(r"^\d+\.\d\dkHz \d+/\d+MS/s ovr [\d.]+%")


def _port() -> str:
    return free_endpoint().rsplit(":", 1)[1]


def test_up_runs_the_pipeline_and_stops_cleanly() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", "--port", _port(), "--duration", "20"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert any(line.startswith("waiting for the services: fpga_sim") for line in lines), lines
    running = [line for line in lines if RUNNING.search(line)]
    assert running, lines
    last = running[-1]
    # one line a person reads at 100 columns: no bad input, no restart to report. Loss is
    # counted, never silent, but not always 0 (lost x.x%): with Zenoh's shared-memory
    # transport a chunk whose receiver is descheduled for over ~100 ms is invalidated by
    # the sender's watchdog and dropped (eclipse-zenoh/zenoh#2628)
    assert len(last) <= 100 and "rejected" not in last and "restarts" not in last, last
    assert re.search(r"win \d+/s lost [\d.]+%  anl \d+% p99 \d+ms  m2 (ON|off|\d+%) m3", last), last
    assert "afm up: stopped in" in out.stderr, out.stderr


def test_a_killed_service_is_restarted_and_counted() -> None:
    port = _port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--port", port, "--duration", "20"],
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
            "services.cli",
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


def _children_of(pid: int) -> dict[int, str]:
    """pid -> command line of every live process whose parent is ``pid`` (/proc)."""
    out = {}
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                out[int(d)] = _cmdline(int(d))
        except (OSError, ValueError, IndexError):
            continue
    return out


def _cmdline(pid: int) -> str:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        return f.read().replace(b"\0", b" ").decode(errors="replace").strip()


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead and not yet reaped by its new parent, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_killed_up_takes_its_children_with_it(tmp_path) -> None:
    """kill -9 of `afm up` itself: no handler of its own runs, the kernel's parent-death
    signal stops every child (before: they ran on under PPID 1, fpga_sim holding the
    port, and a second `afm up` showed their status as its own)."""
    port = int(_port())
    out = open(tmp_path / "up.out", "w+")  # noqa: SIM115 (files: a pipe could fill and block)
    err = open(tmp_path / "up.err", "w+")  # noqa: SIM115
    cmd = [sys.executable, "-m", "services.cli", "up", "--port", str(port)]
    proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True)
    kids: dict[int, str] = {}
    try:

        def running() -> bool:
            out.seek(0)
            return any(RUNNING.search(line) for line in out.read().splitlines())

        assert poll(running, 120, 0.2), (
            f"the pipeline never ran: {(tmp_path / 'up.err').read_text()}"
        )
        kids = _children_of(proc.pid)
        names = {
            n for n in ("fpga_sim", "featurizer") for c in kids.values() if f"services.{n}" in c
        }
        assert names == {"fpga_sim", "featurizer"}, kids
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        t0 = time.monotonic()
        # each stops cleanly on its SIGTERM: seconds, but over 15 s seen on a 2-core machine
        # under load 13 (afm up's own stop timed out there, before this change too)
        gone = poll(lambda: not any(map(_alive, kids)), 60, 0.1)
        left = {pid: c for pid, c in kids.items() if _alive(pid)}
        assert gone, f"children of the killed afm up still running 60 s after: {left}"
        print(f"every child gone {time.monotonic() - t0:.1f} s after the kill")
        assert poll(lambda: not port_in_use(port), 5), f"port {port}: {port_holder(port)}"
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in kids:  # a failed run must not leave them behind either
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        out.close()
        err.close()


def test_up_refuses_a_port_in_use_in_one_line() -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        t0 = time.monotonic()
        out = subprocess.run(
            [sys.executable, "-m", "services.cli", "up", "--port", str(port), "--duration", "5"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        took = time.monotonic() - t0
    assert out.returncode == 2, out.stderr
    assert out.stderr.splitlines() == [
        f"afm up: error: port {port} is in use by pid {os.getpid()} ({_cmdline(os.getpid())})"
    ], out.stderr
    assert out.stdout == "" and took < 60, (out.stdout, took)  # no child was started


def test_a_service_whose_listen_endpoint_is_taken_says_so_in_one_line() -> None:
    """fpga_sim on a port another process listens on: one line naming the endpoint and
    its holder, exit 2 (a configuration `afm up` does not restart), no traceback."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        ep = f"tcp/127.0.0.1:{port}"
        out = subprocess.run(
            [sys.executable, "-m", pipeline.FPGA_SIM.module, "-l", ep, "-q"],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert out.returncode == 2, out.stderr
    assert out.stderr.splitlines() == [
        f"fpga_sim: error: {ep} is in use by pid {os.getpid()} ({_cmdline(os.getpid())})"
    ], out.stderr


def _status(service: str, pid: int | None = None, state: str = "running", **fields) -> bytes:
    gauges = {} if pid is None else {"pid": float(pid)}
    gauges.update(fields.pop("gauges", {}))
    msg = m.Status.make(
        instrument="sim0",
        run_id="r",
        seq=0,
        t_ns=1,
        service=service,
        state=state,
        uptime_s=1.0,
        counters=fields.pop("counters", {}),
        rates=fields.pop("rates", {}),
        gauges=gauges,
    )
    return m.encode(msg)


#: a loaded machine at 250 MS/s, the worst of every field (a line must still fit)
BUSY = {
    "fpga_sim": dict(
        counters={"samples_published": 10**11, "overrun_samples": 10**8},
        rates={"samples_published": 242e6},
        gauges={"sample_rate_hz": 250e6, "drive_frequency_hz": 177_600.0},
    ),
    "featurizer": dict(
        counters={"windows_out": 10**6, "windows_lost": 12345},
        rates={"windows_out": 1660.0},
    ),
    "inference": dict(
        counters={"windows_in": 10**6, "windows_analysed": 120_000},
        rates={"windows_analysed": 200.0, "windows_mode2_active": 68.0},
        gauges={"latency_p99_ms": 1205.0, "mode2_active": 1.0, "mode3_active": 0.0},
    ),
}


def test_status_line_shows_only_its_own_children() -> None:
    from services.up import StatusLine

    line = StatusLine()
    line.keep_only({100, 101, 102})
    line.on_status("afm/sim0/status/fpga_sim", _status("fpga_sim", 100, **BUSY["fpga_sim"]))
    inf = BUSY["inference"]
    line.on_status("afm/sim0/status/inference", _status("inference", 101, **inf))
    orphan = {**inf, "counters": {"windows_in": 100, "windows_analysed": 100}}
    line.on_status("afm/sim0/status/inference", _status("inference", 999, **orphan))
    line.on_status("afm/sim0/status/inference", _status("inference", None, **orphan))  # no pid
    assert line.latest["inference"].counters["windows_analysed"] == 120_000
    assert "anl 12% p99 1205ms" in line.line([]), line.line([])
    assert line.foreign == {("inference", 999.0), ("inference", None)}
    line.keep_only({999})  # its child restarted under that pid
    line.on_status("afm/sim0/status/inference", _status("inference", 999, **orphan))
    assert line.latest["inference"].counters["windows_analysed"] == 100


def test_status_line_fits_100_columns_and_says_what_a_person_needs() -> None:
    from services.up import Child, StatusLine

    line = StatusLine()
    kids = [Child(n, []) for n in ("fpga_sim", "featurizer", "inference", "recorder")]
    assert line.line(kids) == (
        "waiting for the services: fpga_sim starting, featurizer starting, inference "
        "starting, recorder starting"
    )
    line.on_status(
        "afm/sim0/status/fpga_sim.orbits",
        _status("fpga_sim.orbits", state="computing orbits", gauges={"orbits_progress": 0.45}),
    )
    assert line.line(kids).startswith("waiting for the services: fpga_sim computing orbits 45%")
    for name, fields in BUSY.items():
        line.on_status(f"afm/sim0/status/{name}", _status(name, **fields))
    rec = {"rates": {"written_bytes": 24e6}}
    line.on_status("afm/sim0/status/recorder", _status("recorder", state="recording", **rec))
    usual = line.line(kids)
    assert len(usual) <= 100, usual
    rec["counters"] = {"dropped_buffer_full": 12}  # and now every optional field
    line.on_status("afm/sim0/status/recorder", _status("recorder", state="recording", **rec))
    bad = {**BUSY["featurizer"], "counters": {**BUSY["featurizer"]["counters"], "rejected": 80}}
    line.on_status("afm/sim0/status/featurizer", _status("featurizer", **bad))
    kids[1].restarts = 2
    text = line.line(kids)
    assert text == (
        "177.60kHz 242/250MS/s ovr 0.1%  win 1660/s lost 1.2%  anl 12% p99 1205ms  "
        "m2 34% m3 0%  rec 24MB/s dropped 12  rejected 80  restarts 2"
    ), text
    import json

    assert json.loads(line.as_json())["inference"]["counters"]["windows_analysed"] == 120_000
    # with nothing analysed in the last second: the debounced state now
    idle = {**BUSY["inference"], "rates": {}}
    line.on_status("afm/sim0/status/inference", _status("inference", **idle))
    assert "m2 ON m3 off" in line.line(kids)


def test_status_line_shows_a_recorder_that_cannot_write() -> None:
    """Row 6 of the report: on a full disk the terminal looked healthy."""
    from services.up import StatusLine

    line = StatusLine()
    line.on_status("afm/sim0/status/fpga_sim", _status("fpga_sim", **BUSY["fpga_sim"]))
    rec = {
        "counters": {"dropped_write_error": 120, "dropped_buffer_full": 3, "write_errors": 4},
        "rates": {"written_bytes": 0.0},
    }
    state = "write failing: [Errno 28] No space left on device"
    line.on_status("afm/sim0/status/recorder", _status("recorder", state=state, **rec))
    text = line.line([])
    assert "rec 0MB/s dropped 123 write errors 4 (write failing: [Errno 28]" in text, text
