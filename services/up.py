"""``afm up``: the whole live pipeline on one machine, as child processes on one embedded
Zenoh peer network on loopback (no router to install).

It composes the graph (fpga_sim -> featurizer -> inference; the recorder joins it when
it is built), prints a one-line live status a second from the services' own status
messages, restarts a child that dies (with backoff, counted and reported), and on Ctrl-C
or SIGTERM stops every child and exits 0. A child that keeps failing ends it with exit
status 1: one that exits 2 (its configuration is wrong: restarting cannot help), or one
restarted more than ``--max-restarts`` times within ``--restart-window`` seconds.

Its children die with it, however it dies (``kill -9`` included: on Linux the kernel
sends each SIGTERM when ``afm up`` goes), so none is left holding the port. A port
already in use is refused at start (exit 2, naming what holds it), and the status line
counts only its own children's status (the ``pid`` of their beats).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from afm_core import keys, pipeline
from afm_core import messages as m
from afm_core.pipeline import Stage
from afm_core.security import CA, USERS, SecureDir, init_secure_dir
from afm_core.sim.params import PRESETS
from afm_core.transport import DEFAULT_PORT, Session, TransportConfig, port_holder, port_in_use
from services._runner import Stopper, raw_policy, setup_logging

log = logging.getLogger("afm.up")
BACKOFF_S = (1.0, 2.0, 5.0, 10.0)
#: a child's exit status that says its configuration is wrong (argparse's, and the
#: services' own for a refused configuration): it is not restarted
EXIT_CONFIG = 2
#: --duration gives up this long after it would have ended if the run never starts
STARTUP_LIMIT_S = 120.0


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the kernel send the child SIGTERM when this process dies,
    however it dies (``kill -9`` too: no handler of ours runs then): Linux's parent-death
    signal. None where there is none (not Linux, no prctl): the children outlive a
    killed ``afm up`` there. The kernel sends it when the *thread* that forked the child
    ends, so children are started from the main thread only (``main``'s loop).

    prctl is looked up here, in the parent: the child, forked from a process with Zenoh's
    threads running, only calls it and compares two numbers before its exec."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    parent, sig = os.getpid(), int(signal.SIGTERM)

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the prctl: no signal will come
            os._exit(1)

    return preexec


@dataclass
class Child:
    """One service process and how often it has been restarted."""

    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    restarts: int = 0
    exits: list[int] = field(default_factory=list)
    exit_times: list[float] = field(default_factory=list)
    next_start: float = 0.0
    failed: str | None = None  # why it is given up on

    def start(self) -> None:
        """Start the process; it dies with this one (``die_with_parent``): call it from
        the main thread."""
        self.proc = subprocess.Popen(
            self.argv, stdin=subprocess.DEVNULL, preexec_fn=die_with_parent()
        )
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    def poll(self, now: float, max_restarts: int = 5, window_s: float = 60.0) -> None:
        """Restart the process if it has exited, after a backoff that grows with restarts;
        give up (``failed``) on exit status 2 or too many exits within ``window_s``."""
        if self.failed:
            return
        if self.proc is None or self.proc.poll() is None:
            if self.proc is None and now >= self.next_start:
                self.start()
            return
        code = self.proc.returncode
        self.exits.append(code)
        self.exit_times.append(now)
        self.proc = None
        recent = [t for t in self.exit_times if now - t <= window_s]
        if code == EXIT_CONFIG:
            self.failed = f"exited with {code}: its configuration is refused"
        elif len(recent) > max_restarts:
            self.failed = f"exited {len(recent)} times within {window_s:.0f} s"
        if self.failed:
            log.error("%s %s; giving up", self.name, self.failed)
            return
        delay = BACKOFF_S[min(self.restarts, len(BACKOFF_S) - 1)]
        self.restarts += 1
        self.next_start = now + delay
        log.warning(
            "%s exited with %s; restarting in %.0f s (restart %d)",
            self.name,
            code,
            delay,
            self.restarts,
        )

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout``: a child stops in about a second, but
        over 15 s was seen on a 2-core machine at load 13 (imports, a batch, Zenoh's close)."""
        if self.proc is None:
            return None
        self.proc.terminate()
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error("%s did not stop in %.0f s: killed", self.name, timeout)
            self.proc.kill()
            return self.proc.wait()


def secure_client(args: argparse.Namespace) -> tuple[str, str]:
    """(endpoint, config file) a session of ``--secure`` joins the router with, as the
    ``instrument`` user."""
    cfg = SecureDir(Path(args.secure)).client_config("instrument")
    return f"tls/localhost:{args.port}", str(cfg)


def service(args: argparse.Namespace, stage: Stage, *flags: str) -> list[str]:
    """A stage's command line: its process (``stage.module``), how it joins the network
    (plain: peers on loopback, the ``hub`` stage listening on ``--port``; ``--secure``:
    clients of the router over TLS), then ``flags``, the instrument and the log level."""
    # afm hold's --mode is the cantilever's: its Zenoh mode is -z; secured, it is operator
    zmode = "-z" if stage is pipeline.HOLD else "-m"
    if args.secure:
        endpoint, cfg = secure_client(args)
        if stage is pipeline.HOLD:
            cfg = str(SecureDir(Path(args.secure)).client_config("operator"))
        join = [zmode, "client", "-e", endpoint, "-c", cfg]
    else:
        join = ["-l" if stage.hub else "-e", f"tcp/127.0.0.1:{args.port}"]
    common = ["--shm-mib", str(args.shm_mib), "-i", args.instrument, "--log-level", args.log_level]
    return [sys.executable, "-m", stage.module, *join, *flags, *common]


def own_transport(args: argparse.Namespace) -> TransportConfig:
    """The session ``afm up`` reads the services' status with."""
    if args.secure:
        endpoint, cfg = secure_client(args)
        return TransportConfig(mode="client", connect=[endpoint], config_file=cfg)
    return TransportConfig(connect=[f"tcp/127.0.0.1:{args.port}"], listen=["tcp/127.0.0.1:0"])


def stage_flags(args: argparse.Namespace) -> dict[str, list[str]]:
    """What ``afm up``'s own flags say to each stage it may start."""
    fpga = ["--pace", args.pace, "-q", "--preset", args.preset]
    if args.y is not None:
        fpga += ["--y", str(args.y)]
    if args.scan or args.hold:
        fpga += ["--scan"]
    return {
        pipeline.FPGA_SIM.name: fpga,
        pipeline.INFERENCE.name: ["--model", args.model] if args.model else [],
        pipeline.RECORDER.name: ["--out", args.record or "", "--raw", args.record_raw],
        pipeline.FOXGLOVE.name: ["--port", str(args.foxglove_port)],
        pipeline.HOLD.name: ["--mode", str(args.hold)] if args.hold else [],
    }


def wanted(args: argparse.Namespace) -> list[Stage]:
    """The stages this ``afm up`` runs: the chain (inference when a model is there or
    given, unless --no-inference), and the observers asked for (--record, --foxglove)."""
    stages = [pipeline.FPGA_SIM, pipeline.FEATURIZER]
    if not args.no_inference and (args.model or default_model_exists()):
        stages.append(pipeline.INFERENCE)
    elif not args.no_inference:
        log.warning("no shipped model in this installation: inference not started (--model)")
    if args.record:
        stages.append(pipeline.RECORDER)
    if args.hold:
        stages.append(pipeline.HOLD)
    if args.foxglove:
        stages.append(pipeline.FOXGLOVE)
    return stages


def children(args: argparse.Namespace) -> list[Child]:
    """Every child, in the order they start (and stop in reverse): the router of
    ``--secure`` (the others are its clients), the recorder (it records the others' whole
    lives), then the chain from its source (afm_core.pipeline), the viewer last."""
    kids = []
    if args.secure:
        cfg = str(SecureDir(Path(args.secure)).router_config)
        router = ["-m", "services.router", "-l", f"tls/127.0.0.1:{args.port}", "-c", cfg]
        common = ["-i", args.instrument, "--log-level", args.log_level]
        kids.append(Child("router", [sys.executable, *router, *common]))
    stages = wanted(args)
    order = [s for s in stages if s is pipeline.RECORDER]
    order += [s for s in stages if s is not pipeline.RECORDER and s is not pipeline.FOXGLOVE]
    order += [s for s in stages if s is pipeline.FOXGLOVE]
    flags = stage_flags(args)
    # the first run starts once every consumer of the chain listens: none misses its
    # start (a viewer never holds the run back)
    source = next(s for s in order if s.hub)
    waits = [
        f
        for s in order
        if s is not source and s is not pipeline.FOXGLOVE
        for f in ("--wait-for", s.name)
    ]
    for stage in order:
        extra = [*flags.get(stage.name, []), *(waits if stage is source else [])]
        kids.append(Child(stage.name, service(args, stage, *extra)))
    return kids


def wait_listening(host: str, port: int, timeout: float, child: Child) -> bool:
    """Whether something accepts TCP on host:port within ``timeout`` while ``child`` lives."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and child.proc and child.proc.poll() is None:
        try:
            socket.create_connection((host, port), 0.2).close()
            return True
        except OSError:
            time.sleep(0.1)
    return False


def default_model_exists() -> bool:
    """Whether the shipped model is installed (without importing torch to find out)."""
    from afm_core.model.shipped import DEFAULT_MODEL

    return DEFAULT_MODEL.is_file()


class StatusLine:
    """The latest Status of every service, summarised on one line. Once ``keep_only`` is
    given the children's process ids, a Status whose ``pid`` gauge is not one of them is
    left out (logged once a sender): another pipeline on the same network, or an orphan
    of an ``afm up`` killed where its children could not die with it."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latest: dict[str, m.Status] = {}
        self.pids: set[int] | None = None  # None: every sender's
        self.foreign: set[tuple[str, float | None]] = set()  # the senders left out
        self._hinted = False

    def keep_only(self, pids: set[int]) -> None:
        with self.lock:
            self.pids = set(pids)

    def on_status(self, key: str, payload: bytes) -> None:
        try:
            st = m.decode(payload, expect=m.Status).msg
        except m.MessageError:
            return
        with self.lock:
            pid = st.gauges.get("pid")
            if self.pids is not None and pid not in self.pids:
                if (st.service, pid) not in self.foreign:
                    self.foreign.add((st.service, pid))
                    log.warning("left out the status of a %s not ours (pid %s)", st.service, pid)
                return
            self.latest[st.service] = st

    def running(self) -> bool:
        """Whether fpga_sim has said its run is under way."""
        with self.lock:
            f = self.latest.get("fpga_sim")
        return f is not None and f.state == "running"

    def line(self, kids: list[Child]) -> str:
        """One line of at most about 100 columns: the drive frequency and the sample rate
        against its target with the share overrun at the source; the featurizer's windows
        a second and the share lost on the way; the share of windows inference analysed
        and its latency; the mode states; afm hold's state; the recorder; bad input and
        restarts when any.
        Shares are of the run so far (a rate of one second flickers)."""
        with self.lock:
            f, z, i, r, h = (
                self.latest.get(n)
                for n in ("fpga_sim", "featurizer", "inference", "recorder", "hold")
            )
        parts: list[str] = []
        if f is None:
            return "waiting for the services: " + self.waiting(kids)
        if f.state == "running":
            c, g = f.counters, f.gauges
            target = g.get("sample_rate_hz", 0) / 1e6
            sent = c.get("samples_published", 0)
            ovr = _share(c.get("overrun_samples", 0), sent + c.get("overrun_samples", 0))
            parts.append(
                f"{g.get('drive_frequency_hz', 0) / 1e3:.2f}kHz "
                f"{f.rates.get('samples_published', 0) / 1e6:.0f}/{target:.0f}MS/s ovr {ovr}"
            )
        else:
            parts.append(f"fpga_sim {_state(f)}")
        if z is not None:
            c = z.counters
            lost = _share(
                c.get("windows_lost", 0), c.get("windows_out", 0) + c.get("windows_lost", 0)
            )
            parts.append(f"win {z.rates.get('windows_out', 0):.0f}/s lost {lost}")
        if i is not None:
            c, g = i.counters, i.gauges
            analysed = c.get("windows_analysed", 0) / max(c.get("windows_in", 0), 1)
            parts.append(f"anl {100 * analysed:.0f}% p99 {g.get('latency_p99_ms', 0):.0f}ms")
            parts.append(" ".join(_mode_state(i, mode) for mode in (2, 3)))
        if h is not None:  # afm hold: what it does (holding, climbing) and how often it held
            parts.append(f"hold {h.state.split(' ')[0]} x{h.counters.get('holds', 0)}")
        if r is not None:  # a recorder that cannot write must not look healthy
            c = r.counters
            dropped = c.get("dropped_buffer_full", 0) + c.get("dropped_write_error", 0)
            rec = f"rec {r.rates.get('written_bytes', 0) / 1e6:.0f}MB/s"
            if dropped:
                rec += f" dropped {dropped}"
            if c.get("write_errors", 0):
                rec += f" write errors {c['write_errors']}"
            if r.state != "recording":
                rec += f" ({r.state})"
            parts.append(rec)
        rejected = sum(st.counters.get("rejected", 0) for st in (z, i) if st is not None)
        if rejected:
            parts.append(f"rejected {rejected}")
        restarts = sum(k.restarts for k in kids)
        if restarts:
            parts.append(f"restarts {restarts}")
        return "  ".join(parts)

    def hint(self) -> str | None:
        """Once a run: why a loaded machine's line looks like a fault (inference analyses
        a small share of the windows), said once, not every second."""
        if self._hinted:
            return None
        with self.lock:
            i = self.latest.get("inference")
        if i is None or i.counters.get("windows_in", 0) < 5000:
            return None
        share = i.counters.get("windows_analysed", 0) / i.counters["windows_in"]
        if share >= 0.5:
            return None
        self._hinted = True
        return (
            f"inference analyses {100 * share:.0f}% of the windows: this machine is slower "
            "than the stream (the oldest windows are dropped, counted; alerts follow the "
            "newest); docs/realtime.md has what this machine sustains"
        )

    def waiting(self, kids: list[Child]) -> str:
        """Start-up: each child's state as its status says (or that none came yet; for
        fpga_sim, its orbits' progress while it computes them)."""
        with self.lock:
            latest = dict(self.latest)

        def state(name: str) -> str:
            st = latest.get(name) or latest.get(f"{name}.orbits")
            return _state(st) if st is not None else "starting"

        return ", ".join(f"{k.name} {state(k.name)}" for k in kids if k.name != "router")

    def as_json(self) -> str:
        """For machines (``--status json``): every child's latest status, one line."""
        with self.lock:
            latest = dict(self.latest)
        return json.dumps({name: json.loads(st.model_dump_json()) for name, st in latest.items()})


def _mode_state(inference: m.Status, mode: int) -> str:
    """A mode as the line shows it: the share of the last second's analysed windows it
    was on (a sweep turns it on and off many times a second: its state at the instant of
    a beat flickered), or, with nothing analysed, its state now."""
    analysed = inference.rates.get("windows_analysed", 0.0)
    if analysed > 0:
        share = inference.rates.get(f"windows_mode{mode}_active", 0.0) / analysed
        return f"m{mode} {min(100.0, 100 * share):.0f}%"
    return f"m{mode} {'ON' if inference.gauges.get(f'mode{mode}_active') else 'off'}"


def _share(part: float, whole: float) -> str:
    return f"{100 * part / whole:.1f}%" if whole else "-"


def _state(st: m.Status) -> str:
    if st.state == "computing orbits":
        return f"computing orbits {100 * st.gauges.get('orbits_progress', 0):.0f}%"
    return st.state


def main(args: argparse.Namespace) -> int:
    taken = [(args.port, "")]
    if args.foxglove:  # the viewer's exit 2 would stop everything: checked here too
        taken.append((args.foxglove_port, " (--foxglove)"))
    for port, what in taken:
        if port_in_use(port):
            holder = port_holder(port)
            by = f" by {holder}" if holder else ""
            print(f"afm up: error: port {port}{what} is in use{by}", file=sys.stderr)
            return 2
    stopper = Stopper()
    kids = children(args)
    for k in kids:
        k.start()
        if k.name == "router" and not wait_listening("127.0.0.1", args.port, 60.0, k):
            print(f"afm up: error: the router did not listen on {args.port}", file=sys.stderr)
            k.stop()
            return 1
    status = StatusLine()
    failed: list[Child] = []
    t0 = time.monotonic()
    running_since: float | None = None  # --duration counts from the run's start
    status.keep_only({k.proc.pid for k in kids if k.proc is not None})
    with Session(own_transport(args)) as session:
        session.subscribe(keys.key(args.instrument, "status/*"), status.on_status)
        while not stopper.stopped:
            now = time.monotonic()
            if running_since is None and status.running():
                running_since = now
            since = running_since if running_since is not None else now
            if args.duration and (
                now - since >= args.duration or now - t0 >= args.duration + STARTUP_LIMIT_S
            ):
                break
            for k in kids:
                k.poll(now, args.max_restarts, args.restart_window)
            status.keep_only({k.proc.pid for k in kids if k.proc is not None})
            failed = [k for k in kids if k.failed]
            if failed:
                break
            out = sys.stderr if args.quiet else sys.stdout
            print(
                status.as_json() if args.status == "json" else status.line(kids),
                file=out,
                flush=True,
            )
            hint = status.hint()
            if hint:
                print(f"afm up: {hint}", file=sys.stderr, flush=True)
            stopper.wait(1.0)
    t_stop = time.monotonic()
    alive = [k.name for k in kids if k.proc is not None and k.proc.poll() is None]
    if alive:
        print(f"afm up: stopping {', '.join(reversed(alive))}...", file=sys.stderr, flush=True)
    codes = {k.name: k.stop() for k in reversed(kids)}
    log.info("stopped: %s", codes)
    print(f"afm up: stopped in {time.monotonic() - t_stop:.1f} s", file=sys.stderr, flush=True)
    if failed:
        for k in failed:
            print(f"afm up: error: {k.name} {k.failed}; stopped everything", file=sys.stderr)
        return 1
    # -SIGTERM: our own terminate reached a child still starting up, before its handler
    # was installed (imports take seconds on a loaded machine): the stop we asked for
    early = [n for n, c in codes.items() if c == -signal.SIGTERM]
    if early:
        log.info("stopped during start-up: %s", ", ".join(early))
    bad = {n: c for n, c in codes.items() if c not in (0, None, -signal.SIGTERM)}
    if bad:
        log.error("children exited badly on stop: %s", bad)
        return 1
    return 0


#: raw chunks afm up records by default: one in ten, 50 MB/s of 250 MS/s. Measured with
#: `afm bench record` on the 2-core machine this was built on (three rounds): the disk took
#: 83-254 MB/s written and fsynced while the recorder ran, the recorder a median 186 MB/s,
#: and all of raw (500 MB/s) lost 1 823-2 344 of 3 814 chunks in two rounds of three.
RECORD_RAW = "every:10"


def _raw_policy(value: str) -> str:
    """--record-raw, checked before anything starts, as the recorder checks it."""
    try:
        return raw_policy(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm up",
        description="Run the live pipeline (fpga_sim -> featurizer -> inference) on an "
        "embedded Zenoh peer "
        "network on loopback; one status line a second; Ctrl-C stops everything.",
    )
    p.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help="loopback port fpga_sim listens on (default: %(default)s)",
    )
    p.add_argument("-i", "--instrument", default=keys.DEFAULT_INSTRUMENT)
    p.add_argument(
        "--preset",
        default="dataset1",
        choices=sorted(PRESETS),
        help="simulator preset (default: %(default)s)",
    )
    p.add_argument("--y", type=float, help="drive amplitude (default: the preset's)")
    p.add_argument("--pace", choices=["realtime", "max"], default="realtime")
    p.add_argument("--record", metavar="DIR", help="also record every key to MCAP files in DIR")
    p.add_argument(
        "--record-raw",
        type=_raw_policy,
        default=RECORD_RAW,
        metavar="all|off|every:N",
        help="which raw chunks --record keeps (default: %(default)s, 50 MB/s: all of 250 MS/s "
        "is 500 MB/s, more than a disk here sustains; see docs/recording.md)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help="stop after this many seconds of the run (counted from fpga_sim's start, "
        "which waits for its consumers; default: run until Ctrl-C)",
    )
    p.add_argument(
        "--secure",
        metavar="DIR",
        help="run it secured: a TLS router on --port with user/password authentication and "
        "access rules, every service its client as user 'instrument'; DIR holds the "
        "certificates and passwords (made by `afm secure init DIR` if missing). A "
        "controller joins with -m client -e tls/localhost:PORT -c DIR/controller.json5 "
        "(afm hold: DIR/operator.json5)",
    )
    p.add_argument(
        "--shm-mib",
        type=int,
        default=TransportConfig().shm_pool_mib,
        metavar="MIB",
        help="each service's Zenoh shared-memory pool, MiB; 0: off (default: %(default)s)",
    )
    p.add_argument(
        "--scan",
        action="store_true",
        help="fpga_sim scans its default sample (a stiff and a soft material, halves; "
        "fpga-sim --help: --sample-*) instead of sweeping; the drive is set on "
        "afm/<instrument>/drive",
    )
    p.add_argument(
        "--hold",
        type=int,
        choices=(2, 3),
        metavar="MODE",
        help="also run afm hold --mode MODE, keeping that mode active while the sample is "
        "scanned (implies --scan; secured, it joins as operator)",
    )
    p.add_argument("--model", metavar="PATH", help="inference model (default: the shipped one)")
    p.add_argument("--no-inference", action="store_true", help="do not start inference")
    p.add_argument(
        "--foxglove",
        action="store_true",
        help="also serve the live view to the Foxglove app (afm foxglove; docs/foxglove.md)",
    )
    p.add_argument(
        "--foxglove-port",
        type=int,
        default=8765,
        metavar="PORT",
        help="its WebSocket port on localhost (default: %(default)s)",
    )
    p.add_argument(
        "--max-restarts",
        type=int,
        default=5,
        help="give up (exit 1) when a child exits more often than this within the restart "
        "window (default: %(default)s)",
    )
    p.add_argument(
        "--restart-window",
        type=float,
        default=60.0,
        metavar="S",
        help="seconds (default: %(default)s)",
    )
    p.add_argument(
        "--status",
        choices=["text", "json"],
        default="text",
        help="a line for people (default) or every service's latest status as one JSON "
        "line a second, for machines",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="status lines to stderr")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def cli(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        keys.check_instrument(args.instrument)
    except ValueError as exc:
        print(f"afm up: error: {exc}", file=sys.stderr)
        return 2
    sd = SecureDir(Path(args.secure)) if args.secure else None
    if sd is not None and not sd.exists():
        need = {CA, USERS, sd.router_config.name, sd.client_config("instrument").name}
        if need & set(sd.missing()):  # made here; refused where part of one is there
            try:
                init_secure_dir(args.secure)
            except (OSError, ValueError) as exc:
                print(f"afm up: error: cannot make {args.secure}: {exc}", file=sys.stderr)
                return 2
            log.warning("made a new secured network in %s (certificates, passwords)", sd.path)
        else:  # an older network: what afm up joins with is there, a later client's file not
            log.warning(
                "%s has no %s: those clients cannot join (afm secure init --force %s remakes "
                "it, with new passwords)",
                sd.path,
                ", ".join(sd.missing()),
                sd.path,
            )
    return main(args)


if __name__ == "__main__":
    sys.exit(cli())
