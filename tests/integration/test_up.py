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
from afm_core.transport import port_holder, port_in_use
from tests.helpers import poll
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
    cmd = [sys.executable, "-m", "afm_core.cli", "up", "--port", str(port)]
    proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True)
    kids: dict[int, str] = {}
    try:

        def running() -> bool:
            out.seek(0)
            return "fpga_sim running" in out.read()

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
            [sys.executable, "-m", "afm_core.cli", "up", "--port", str(port), "--duration", "5"],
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
            [sys.executable, "-m", "services.fpga_sim", "-l", ep, "-q"],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert out.returncode == 2, out.stderr
    assert out.stderr.splitlines() == [
        f"fpga_sim: error: {ep} is in use by pid {os.getpid()} ({_cmdline(os.getpid())})"
    ], out.stderr


def test_status_line_shows_only_its_own_children() -> None:
    from services.up import StatusLine

    def status(service: str, pid: int | None, dropped: int) -> bytes:
        gauges = {} if pid is None else {"pid": float(pid)}
        msg = m.Status.make(
            instrument="sim0",
            run_id="r",
            seq=0,
            t_ns=1,
            service=service,
            state="running",
            uptime_s=1.0,
            counters={"dropped": dropped},
            rates={},
            gauges=gauges,
        )
        return m.encode(msg)

    line = StatusLine()
    line.keep_only({101, 102})
    line.on_status("afm/sim0/status/inference", status("inference", 101, 1))
    line.on_status("afm/sim0/status/inference", status("inference", 999, 882))  # an orphan's
    line.on_status("afm/sim0/status/inference", status("inference", None, 7))  # no pid
    assert line.latest["inference"].counters["dropped"] == 1
    assert "dropped 1 " in line.line([])
    assert line.foreign == {("inference", 999.0), ("inference", None)}
    line.keep_only({999})  # its child restarted under that pid
    line.on_status("afm/sim0/status/inference", status("inference", 999, 882))
    assert line.latest["inference"].counters["dropped"] == 882


def test_status_line_shows_a_recorder_that_cannot_write() -> None:
    """Row 6 of the report: on a full disk the terminal looked healthy."""
    from services.up import StatusLine

    msg = m.Status.make(
        instrument="sim0",
        run_id="r",
        seq=0,
        t_ns=1,
        service="recorder",
        state="write failing: [Errno 28] No space left on device",
        uptime_s=1.0,
        counters={"dropped_write_error": 120, "dropped_buffer_full": 3, "write_errors": 4},
        rates={"written_bytes": 0.0},
        gauges={},
    )
    line = StatusLine()
    line.on_status("afm/sim0/status/recorder", m.encode(msg))
    text = line.line([])
    assert "recorder    0.0 MB/s dropped 123 write errors 4" in text, text
    assert "No space left on device" in text
