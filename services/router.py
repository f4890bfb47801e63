"""router: a Zenoh router from Python, for machines without zenohd.

    python -m services.router --help     (or: afm router --help)

Several machines join one ModeWatch network through a router: each service runs with
``-m client -e tcp/ROUTER_HOST:7447`` (or as a peer connected to it). This service is that
router, in the project's own environment; the official ``zenohd`` (docker/compose.yaml)
does the same job. It listens on ``-l`` (repeatable), may connect to other routers with
``-e``, logs every session that comes and goes, and publishes its Status once a second
on ``afm/<instrument>/status/router`` with the connected sessions as gauges.
SIGINT/SIGTERM: close the session, exit 0.

Zenoh's own log goes to stderr with the router's, at a filter set by ``--log-level``
(``ZENOH_LOG``; the RUST_LOG environment variable overrides it): at the default, INFO,
it shows every refused session and why (Zenoh tells the refused client nothing but a
close; its ``OpenError`` guesses the cause from its own side). A listen endpoint
already in use is one line naming who holds it, and exit 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections import Counter

from afm_core import keys
from afm_core.transport import (
    DEFAULT_ENDPOINT,
    OpenError,
    Session,
    TransportConfig,
    TransportError,
    init_zenoh_log,
)
from services._runner import StatusBeat, Stopper, add_common_args, setup_logging

log = logging.getLogger("afm.router")
SERVICE = "router"
KINDS = ("client", "peer", "router")
#: Zenoh's log filter by --log-level. Refusals are Zenoh's WARN for TLS ("received fatal
#: alert: UnknownCA": the client does not trust the certificate; "corrupt message": not
#: TLS) and DEBUG of the accepting side for the login ("UsrPwd extension - Recv OpenSyn.
#: Invalid password", "... Expected extension": no user given), which also says
#: "New transport link accepted" once a session; WARNING leaves those out.
ZENOH_LOG = {
    "DEBUG": "info,zenoh_transport::unicast::establishment=debug",
    "INFO": "warn,zenoh_transport::unicast::establishment::accept=debug",
    "WARNING": "warn",
    "ERROR": "error",
}


class SessionWatch:
    """Who is connected, from the router's transports; counts arrivals and departures."""

    def __init__(self) -> None:
        self.current: dict[str, str] = {}
        self.counters: Counter[str] = Counter()

    def update(self, now: dict[str, str]) -> tuple[dict[str, str], dict[str, str]]:
        """Replace the current set with ``now``; returns (joined, left), zid -> kind."""
        joined = {z: k for z, k in now.items() if z not in self.current}
        left = {z: k for z, k in self.current.items() if z not in now}
        self.current = dict(now)
        self.counters["sessions_joined"] += len(joined)
        self.counters["sessions_left"] += len(left)
        return joined, left

    def gauges(self) -> dict[str, float]:
        kinds = Counter(self.current.values())
        out = {f"{k}s": float(kinds.get(k, 0)) for k in KINDS}
        out["sessions"] = float(len(self.current))
        return out


def main(
    transport: TransportConfig,
    instrument: str,
    interval: float = 1.0,
    zenoh_log: str | None = None,
) -> int:
    """Route until SIGINT/SIGTERM; ``zenoh_log``: Zenoh's own log filter (``ZENOH_LOG``),
    set once the session is open (a listener refused is our one line, not Zenoh's WARN
    as well)."""
    stopper = Stopper()
    watch = SessionWatch()
    with Session(transport) as session:
        if zenoh_log:
            init_zenoh_log(zenoh_log)
        log.info("router %s listening on %s", session.zid, ", ".join(transport.listen))
        with StatusBeat(
            session,
            instrument,
            SERVICE,
            lambda: watch.counters,
            lambda: "running",
            gauges=watch.gauges,
        ):
            while not stopper.stopped:
                joined, left = watch.update(session.connected())
                for z, k in joined.items():
                    log.info("%s %s connected", k, z)
                for z, k in left.items():
                    log.info("%s %s left", k, z)
                if joined or left:
                    g = watch.gauges()
                    log.info(
                        "sessions: %d (%s)",
                        g["sessions"],
                        ", ".join(f"{int(g[k + 's'])} {k}s" for k in KINDS),
                    )
                stopper.wait(interval)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm router",
        description="A Zenoh router (a Python session in router mode) for machines without "
        "zenohd: services on other hosts connect to it with -m client -e tcp/HOST:PORT.",
    )
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "-l",
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default: {DEFAULT_ENDPOINT}; "
        "tcp/0.0.0.0:7447 for other machines)",
    )
    g.add_argument(
        "-e",
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to connect to, repeatable (default: none)",
    )
    add_common_args(g, "instrument whose status key the router beats on (default: %(default)s)")
    return p


def cli(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        keys.check_instrument(args.instrument)
        transport = TransportConfig(
            mode="router",
            connect=args.connect,
            listen=args.listen or [DEFAULT_ENDPOINT],
            config_file=args.zenoh_config,
            multicast_scouting=args.multicast,
            shm_pool_mib=None,  # a router forwards; it allocates no pool of its own
        )
    except ValueError as exc:
        print(f"router: error: {exc}", file=sys.stderr)
        return 2
    # Zenoh's logger writes to stdout: there it would land among `afm up`'s status lines,
    # and the router prints nothing else; one stream, stderr, holds both logs
    sys.stdout.flush()
    os.dup2(2, 1)
    try:
        return main(transport, args.instrument, zenoh_log=ZENOH_LOG[args.log_level])
    except OpenError as exc:  # the endpoint in use (and who holds it), a bad address
        print(f"router: error: {exc}", file=sys.stderr)
        return 1 if exc.retry else 2
    except TransportError as exc:  # its -c file refused
        print(f"router: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(cli())
