"""afm replay: the process that republishes a recording (replay/play.py: what it does,
and why it drains before it closes).

    python -m services.replay FILE --help     (or: afm replay --help)
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

from afm_core import keys
from afm_core.transport import Session, TransportConfig
from replay import mcap_io
from replay.play import nobody_listens, play, replay_target
from services._runner import Stopper, add_transport_args, service_cli

log = logging.getLogger("afm.replay")


def _rate(text: str) -> float:
    if text == "max":
        return 0.0
    value = float(text)
    if value < 0:
        raise argparse.ArgumentTypeError("rate must be >= 0 (0 or 'max': as fast as possible)")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm replay",
        description="Republish an MCAP recording onto Zenoh with its original timing, on "
        "keys of a replay instrument ('<original>-replay' unless --as-instrument); payload "
        "bytes unchanged.",
    )
    p.add_argument("file", help="a finished .mcap (run 'afm mcap recover' on a crashed one)")
    p.add_argument(
        "--rate",
        type=_rate,
        default=1.0,
        help="speed factor on the original timing; 0 or 'max': as fast as possible",
    )
    p.add_argument("--loop", action="store_true", help="play again and again until stopped")
    p.add_argument(
        "--wait-s",
        type=float,
        default=3.0,
        help="wait up to this long for subscribers before the first message (default: 3)",
    )
    p.add_argument(
        "--drain-s",
        type=float,
        default=30.0,
        help="after the last message, wait up to this long for the subscribers to take "
        "everything in before closing (default: 30)",
    )
    p.add_argument(
        "--topics",
        nargs="+",
        metavar="NAME",
        help="key names to play (fnmatch), e.g. raw 'status/*' (default: all)",
    )
    p.add_argument(
        "--as-instrument",
        metavar="NAME",
        help="instrument of the republished keys (default: '<original>-replay')",
    )
    add_transport_args(p)
    # shared memory would die with the replay while a subscriber may still hold references
    # to it (see the module's doc): off unless asked for
    p.set_defaults(shm_mib=0)
    return p


def _check(args: argparse.Namespace) -> None:
    """What the replay is given, before a session opens: a mistake exits 2."""
    mcap_io.check_finished(args.file)
    if args.as_instrument:
        keys.check_instrument(args.as_instrument)


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "afm replay",
        build_parser(),
        argv,
        _check,
        lambda a, _, transport: main(
            a.file, transport, a.rate, a.loop, a.topics, a.as_instrument, a.wait_s, a.drain_s
        ),
    )


def main(
    path: str,
    transport: TransportConfig,
    rate: float = 1.0,
    loop: bool = False,
    topics: list[str] | None = None,
    instrument: str | None = None,
    wait_s: float = 3.0,
    drain_s: float = 30.0,
) -> int:
    stopper = Stopper()
    t = time.perf_counter()
    try:
        with Session(transport) as session:
            links: dict[str, str] = {}
            try:
                counts = play(path, session, rate, loop, topics, instrument, stopper, wait_s, links)
            finally:  # what went out before an error is delivered all the same
                log.info("draining before closing (up to %.1f s)", drain_s)
                drain = session.drain(drain_s, since=links)
    except (mcap_io.McapError, OSError) as exc:
        print(f"afm replay: error: {exc}", file=sys.stderr)
        return 1
    summary = {
        "unmatched_keys_at_start": counts["unmatched_keys_at_start"],
        "published": counts["published"],
        "published_bytes": counts["published_bytes"],
        "unmatched": counts["unmatched"],
        **counts,
        # true: the subscribers' sessions read everything published, on links that
        # stayed up; None: this host cannot tell (no /proc/net/tcp)
        "drained": drain.drained if drain else None,
        "undrained_bytes": drain.unread_bytes if drain else None,
        "unseen_links": drain.unseen_links if drain else None,
        # peers whose link closed while the replay ran: what it held is lost, uncounted
        "peers_lost": drain.peers_lost if drain else None,
        "seconds": round(time.perf_counter() - t, 3),
    }
    if counts["unmatched"] and not counts["published"]:
        # a replay nobody received: say so, and what to do, as the last line
        print(json.dumps(summary), flush=True)
        hint = nobody_listens(replay_target(path, instrument), counts["peers_at_start"] > 0)
        print(f"afm replay: error: {hint}", file=sys.stderr)
        return 1
    if counts["unmatched"]:
        log.warning("%d messages found no subscriber (unmatched)", counts["unmatched"])
    if drain and drain.unread_bytes:
        log.warning(
            "subscribers had not taken %d bytes after %.1f s of draining: lost at close",
            drain.unread_bytes,
            drain_s,
        )
    if drain and drain.peers_lost:
        log.warning(
            "the links to %d peers closed while replaying (a peer left, or a subscriber "
            "stalled for 5 s): what they held is lost",
            drain.peers_lost,
        )
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
