"""``afm up``: the whole live pipeline on one machine, as child processes on one embedded
Zenoh peer network on loopback (no router to install).

It composes the graph (fpga_sim -> featurizer; inference and recorder join it as they
are built), prints a one-line live status a second from the services' own status
messages, restarts a child that dies (with backoff, counted and reported), and on Ctrl-C
or SIGTERM stops every child and exits 0.
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from afm_core import keys
from afm_core import messages as m
from afm_core.transport import DEFAULT_PORT, Session, TransportConfig
from services._runner import Stopper, setup_logging

log = logging.getLogger("afm.up")
BACKOFF_S = (1.0, 2.0, 5.0, 10.0)


@dataclass
class Child:
    """One service process and how often it has been restarted."""

    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    restarts: int = 0
    exits: list[int] = field(default_factory=list)
    next_start: float = 0.0

    def start(self) -> None:
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL)
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    def poll(self, now: float) -> None:
        """Restart the process if it has exited, after a backoff that grows with restarts."""
        if self.proc is None or self.proc.poll() is None:
            if self.proc is None and now >= self.next_start:
                self.start()
            return
        code = self.proc.returncode
        self.exits.append(code)
        self.proc = None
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

    def stop(self, timeout: float = 15.0) -> int | None:
        if self.proc is None:
            return None
        self.proc.terminate()
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error("%s did not stop in %.0f s: killed", self.name, timeout)
            self.proc.kill()
            return self.proc.wait()


def children(args: argparse.Namespace) -> list[Child]:
    ep = f"tcp/127.0.0.1:{args.port}"
    common = ["-i", args.instrument, "--log-level", args.log_level]
    fpga = [
        sys.executable,
        "-m",
        "services.fpga_sim",
        "-l",
        ep,
        "--pace",
        args.pace,
        "-q",
        "--preset",
        args.preset,
        *common,
    ]
    if args.y is not None:
        fpga += ["--y", str(args.y)]
    feat = [sys.executable, "-m", "services.featurizer", "-e", ep, *common]
    return [Child("fpga_sim", fpga), Child("featurizer", feat)]


class StatusLine:
    """The latest Status of every service, summarised on one line."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latest: dict[str, m.Status] = {}

    def on_status(self, key: str, payload: bytes) -> None:
        try:
            st = m.decode(payload, expect=m.Status).msg
        except m.MessageError:
            return
        with self.lock:
            self.latest[st.service] = st

    def line(self, kids: list[Child]) -> str:
        with self.lock:
            f = self.latest.get("fpga_sim")
            z = self.latest.get("featurizer")
        parts = []
        if f:
            msps = f.rates.get("samples_published", 0) / 1e6
            parts.append(f"fpga_sim {f.state} {msps:6.1f} MS/s")
        if z:
            c = z.counters
            parts.append(
                f"featurizer {z.rates.get('periods_out', 0) / 1e3:6.1f} k periods/s "
                f"{z.rates.get('windows_out', 0):6.0f} windows/s gaps {c.get('gaps', 0)} "
                f"rejected {c.get('rejected', 0)}"
            )
        restarts = sum(k.restarts for k in kids)
        parts.append(f"restarts {restarts}")
        return " | ".join(parts) if len(parts) > 1 else "waiting for the services..."


def main(args: argparse.Namespace) -> int:
    stopper = Stopper()
    kids = children(args)
    for k in kids:
        k.start()
    status = StatusLine()
    t0 = time.monotonic()
    ep = f"tcp/127.0.0.1:{args.port}"
    with Session(TransportConfig(connect=[ep], listen=["tcp/127.0.0.1:0"])) as session:
        session.subscribe(keys.key(args.instrument, "status/*"), status.on_status)
        while not stopper.stopped:
            now = time.monotonic()
            if args.duration and now - t0 >= args.duration:
                break
            for k in kids:
                k.poll(now)
            print(status.line(kids), file=sys.stderr if args.quiet else sys.stdout, flush=True)
            stopper.wait(1.0)
    codes = {k.name: k.stop() for k in reversed(kids)}
    log.info("stopped: %s", codes)
    bad = {n: c for n, c in codes.items() if c not in (0, None)}
    if bad:
        log.error("children exited badly on stop: %s", bad)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm up",
        description="Run the live pipeline (fpga_sim -> featurizer) on an embedded Zenoh peer "
        "network on loopback; one status line a second; Ctrl-C stops everything.",
    )
    p.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help="loopback port fpga_sim listens on (default: %(default)s)",
    )
    p.add_argument("-i", "--instrument", default=keys.DEFAULT_INSTRUMENT)
    p.add_argument("--preset", default="dataset1", help="simulator preset (default: %(default)s)")
    p.add_argument("--y", type=float, help="drive amplitude (default: the preset's)")
    p.add_argument("--pace", choices=["realtime", "max"], default="realtime")
    p.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help="stop after this many seconds (default: run until Ctrl-C)",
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
    return main(args)


if __name__ == "__main__":
    sys.exit(cli())
