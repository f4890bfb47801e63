"""What every service shares: the connection flags, signals, logging and the status beat."""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable

from afm_core import keys
from afm_core import messages as m
from afm_core.pipeline import Stage
from afm_core.transport import (
    DEFAULT_ENDPOINT,
    EPHEMERAL_ENDPOINT,
    OpenError,
    Session,
    TransportConfig,
)

log = logging.getLogger("afm")


def raw_policy(value: str) -> str:
    """Which raw chunks a recording keeps: all, off, or every:N (those with seq % N == 0).
    The recorder and ``afm up`` (before it starts anything) check it the same way."""
    if value in ("all", "off") or re.fullmatch(r"every:[1-9][0-9]*", value):
        return value
    raise ValueError(f"raw recording must be all, off or every:N (N >= 1), not {value!r}")


class RejectLog:
    """Logs the first few rejections of each reason, then every 1000th (all are counted
    by the node; this only keeps the log readable)."""

    def __init__(self, logger: logging.Logger, what: str, first: int = 5, every: int = 1000):
        self.log, self.what = logger, what
        self.first, self.every = first, every
        self.seen: dict[str, int] = {}

    def __call__(self, reason: str, detail: str) -> None:
        n = self.seen.get(reason, 0) + 1
        self.seen[reason] = n
        if n <= self.first or n % self.every == 0:
            self.log.warning("rejected %s (%s, #%d): %s", self.what, reason, n, detail)


def add_transport_args(
    p: argparse.ArgumentParser, hub: bool = False, mode_flags: tuple[str, ...] = ("-m", "--mode")
) -> None:
    """The shared flags. ``hub``: this service listens on the default endpoint (the
    instrument side); the others connect to it. ``mode_flags``: how Zenoh's mode is
    spelt (``afm hold``'s --mode is the cantilever mode it holds)."""
    g = p.add_argument_group("zenoh")
    g.add_argument(
        *mode_flags,
        dest="mode",
        choices=["peer", "client"],
        default="peer",
        help="peer (default: an embedded peer network, no router) or client "
        "(connect to a Zenoh router given with -e)",
    )
    g.add_argument(
        "-e",
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default: {'none' if hub else DEFAULT_ENDPOINT})",
    )
    g.add_argument(
        "-l",
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable "
        f"(default: {DEFAULT_ENDPOINT if hub else EPHEMERAL_ENDPOINT} in peer mode)",
    )
    g.add_argument(
        "--shm-mib",
        type=int,
        default=TransportConfig().shm_pool_mib,
        metavar="MIB",
        help="Zenoh shared-memory pool for payloads to processes on this host, MiB; 0: "
        "off, everything over the link (default: %(default)s)",
    )
    add_common_args(g)


def add_common_args(
    g: argparse._ArgumentGroup,
    instrument_help: str = "instrument name: keys are afm/<instrument>/... (default: %(default)s)",
) -> None:
    """The flags every service has, ``afm router`` included: a Zenoh config file,
    multicast scouting, the instrument, the log level."""
    g.add_argument(
        "-c",
        "--config",
        dest="zenoh_config",
        metavar="FILE.json5",
        help="Zenoh configuration file, applied before these flags",
    )
    g.add_argument(
        "--no-multicast-scouting",
        dest="multicast",
        action="store_false",
        default=False,
        help="multicast scouting off (the default)",
    )
    g.add_argument(
        "--multicast-scouting",
        dest="multicast",
        action="store_true",
        help="multicast scouting on (LANs that allow it)",
    )
    g.add_argument("-i", "--instrument", default=keys.DEFAULT_INSTRUMENT, help=instrument_help)
    g.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def transport_config(args: argparse.Namespace, hub: bool = False) -> TransportConfig:
    keys.check_instrument(args.instrument)
    connect = args.connect
    listen = args.listen
    if args.mode == "peer":
        if connect is None:
            connect = [] if hub else [DEFAULT_ENDPOINT]
        if listen is None:
            listen = [DEFAULT_ENDPOINT] if hub else [EPHEMERAL_ENDPOINT]
    else:
        if not connect:
            raise ValueError("client mode needs the router's endpoint: -e tcp/HOST:PORT")
        listen = listen or []
    return TransportConfig(
        mode=args.mode,
        connect=connect,
        listen=listen,
        config_file=args.zenoh_config,
        multicast_scouting=args.multicast,
        shm_pool_mib=args.shm_mib,
    )


def stage_command(
    stage: Stage, endpoint: str, *flags: str, log_level: str = "WARNING"
) -> list[str]:
    """The command line of a pipeline stage's process on a plain loopback network: the
    hub stage listens on ``endpoint``, the others connect to it (the benchmarks' and the
    tests' graph; ``afm up`` adds security and its own flags)."""
    join = ["-l" if stage.hub else "-e", endpoint]
    return [sys.executable, "-m", stage.module, *join, *flags, "--log-level", log_level]


def service_cli(
    name: str,
    parser: argparse.ArgumentParser,
    argv: list[str] | None,
    build: Callable[[argparse.Namespace], object],
    run: Callable[[argparse.Namespace, object, TransportConfig], int],
    hub: bool = False,
    refused: tuple[type[Exception], ...] = (ValueError,),
) -> int:
    """Every service's ``cli()``: parse ``argv``, set up logging, ``build`` the settings
    from the flags and the transport; a refused configuration (``refused``) is printed
    and exits 2, which ``afm up`` does not restart; else ``run(args, settings,
    transport)``. A session that cannot open (its listen endpoint taken, a login
    refused, nothing to join) is one line too: exit 1 where trying again may help
    (nothing listened yet), else 2."""
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    try:
        settings = build(args)
        transport = transport_config(args, hub=hub)
    except refused as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    try:
        return run(args, settings, transport)
    except OpenError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 1 if exc.retry else 2


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )


class Stopper:
    """SIGINT and SIGTERM set ``stopped``; the service loop ends and exits 0."""

    def __init__(self) -> None:
        self.event = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        self.event.set()

    @property
    def stopped(self) -> bool:
        return self.event.is_set()

    def wait(self, seconds: float) -> bool:
        return self.event.wait(seconds)


class StatusBeat:
    """Publishes the service's Status once a second from its own thread. Its gauges
    carry the process id (``pid``): ``afm up`` shows only its own children's."""

    def __init__(
        self,
        session: Session,
        instrument: str,
        service: str,
        counters: Callable[[], Counter[str] | dict[str, int]],
        state: Callable[[], str],
        run_id: Callable[[], str] = lambda: "",
        interval: float = 1.0,
        gauges: Callable[[], dict[str, float]] = dict,
    ) -> None:
        self._pub = session.publisher(keys.status(instrument, service))
        self._instrument, self._service = instrument, service
        self._counters, self._state, self._run_id = counters, state, run_id
        self._gauges = gauges
        self._interval = interval
        self._t0 = time.monotonic()
        self._seq = 0
        self._last: dict[str, int] = {}
        self._last_t = self._t0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"{service}-status", daemon=True)

    def start(self) -> StatusBeat:
        self._thread.start()
        return self

    def __enter__(self) -> StatusBeat:
        """``with StatusBeat(...):`` beats while the block runs."""
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def beat(self) -> m.Status:
        now = time.monotonic()
        counts = dict(self._counters())
        dt = max(now - self._last_t, 1e-9)
        rates = {k: (v - self._last.get(k, 0)) / dt for k, v in counts.items()}
        self._last, self._last_t = counts, now
        msg = m.Status.make(
            instrument=self._instrument,
            run_id=self._run_id(),
            seq=self._seq,
            t_ns=time.time_ns(),
            service=self._service,
            state=self._state(),
            uptime_s=now - self._t0,
            counters=counts,
            rates=rates,
            gauges={**self._gauges(), "pid": float(os.getpid())},
        )
        self._seq += 1
        self._pub.put(m.encode(msg))
        return msg

    def _loop(self) -> None:
        while not self._stop.wait(self._interval):
            try:
                self.beat()
            except Exception:  # a failed heartbeat must not end the service
                log.exception("status publish failed")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
