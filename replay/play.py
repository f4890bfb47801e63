"""replay: republish a recording onto Zenoh with its original timing.

    python -m replay.play FILE --help     (or: afm replay --help)

Messages go out in log-time order (the order the recorder received them), spaced as
they were received, divided by ``--rate`` (0 or ``max``: no waiting).

Replay is never mistaken for live data: every key's instrument is rewritten, by default
to ``<original>-replay`` (``--as-instrument NAME`` chooses another). The payload bytes
are unchanged: a message's own ``instrument`` field still names the instrument that
recorded it, which is the honest provenance; consumers tell live from replay by the key.
With ``--loop`` the file plays again and again; sequence numbers then restart each pass
(a consumer sees what it sees at a new run).

Nothing is lost silently. Before the first message the replay waits (``--wait-s``) for
every key to have a subscriber; a message put on a key that has none is counted
``unmatched``, not ``published`` (Zenoh drops it: it goes to nobody). After the last
message the session is drained before it closes (``--drain-s``): it stays open until the
subscribers' sessions have read everything sent to them. Closing with messages in flight
lost them at a subscriber slower than the replay (measured, 1183 messages at rate max to
one taking 5 ms a message: 593 arrived with shared memory, 815-942 without): the closed
link's reset takes the bytes the subscriber had not read yet, and shared-memory buffers
go with the process that owned them. The summary says whether the drain finished
(``drained``), what it left unread (``undrained_bytes``) and over how many links delivery
could not be followed to the subscriber's session (``unseen_links``: peers on other
hosts, taken as far as their kernel; links carrying shared memory). Zenoh itself
acknowledges nothing: the drain watches the links' socket queues (``Session.drain``).
``peers_lost`` counts peers whose link closed while the replay ran: a subscriber that
stalls for 5 s has its link closed by Zenoh, with what it held, and later puts can still
see a match and go nowhere (measured: to a subscriber that never read, all 1201 counted
published and the socket queues alone looked drained); ``drained`` is then false.

Replay does not use shared memory unless ``--shm-mib`` asks for it: its buffers are
invalidated when the replay exits, and a subscriber may hold references it has read off
the link but not yet opened (it is blocked handing earlier messages to a slow consumer),
which no drain can see (49 of 1201 were lost that way under load). Without it the replay
at rate max was no slower here (9.3 MB: 0.05-0.08 s against 0.16-0.23 s with shared
memory; 282 MB: about 0.4 s either way).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from collections import Counter

from afm_core import keys
from afm_core.transport import Session, TransportConfig
from replay import mcap_io
from services._runner import Stopper, add_transport_args, service_cli

log = logging.getLogger("afm.replay")


def replay_key(topic: str, instrument: str | None) -> str:
    """The key a recorded topic is republished on: its instrument replaced (by default
    with '<original>-replay')."""
    orig, name = keys.name_of(topic)
    return keys.key(instrument or f"{orig}-replay", name)


def replay_target(path: str, instrument: str | None) -> str:
    """The instrument ``path`` is replayed as."""
    for topic in mcap_io.topics_of(path, [f"{keys.PREFIX}/*"]):
        with contextlib.suppress(ValueError):
            return keys.name_of(replay_key(topic, instrument))[0]
    return instrument or "?"


def nobody_listens(instrument: str, connected: bool) -> str:
    """What to do when no subscriber takes the replay, in one line."""
    consumers = (
        f"start a consumer of instrument {instrument} first, e.g. 'afm foxglove -i "
        f"{instrument}', 'afm alerts -i {instrument}' or 'afm record -i {instrument}'"
    )
    if connected:
        return f"no subscriber to afm/{instrument}/** on this network: {consumers}"
    return (
        "nothing on this network to replay to (no peer reached): start 'afm up' or "
        f"'afm router' first (or pass -e ENDPOINT), then {consumers}"
    )


def play(
    path: str,
    session: Session,
    rate: float = 1.0,
    loop: bool = False,
    topics: list[str] | None = None,
    instrument: str | None = None,
    stopper: Stopper | None = None,
    wait_s: float = 3.0,
    links: dict[str, str] | None = None,
    sleep=time.sleep,
    clock=time.monotonic,
) -> Counter[str]:
    """Publish every message of ``path`` (``topics``: fnmatch patterns on the key name
    after the instrument, e.g. ``raw``, ``status/*``). ``rate`` 0 = as fast as possible.
    Waits up to ``wait_s`` for every key to have a subscriber before the first message.
    Counts ``published`` (put while the key had a subscriber) and ``unmatched`` (put while
    it had none: delivered to nobody). ``links`` gets the session's links once the wait is
    over (for ``Session.drain``)."""
    # the keys of a file, never its views (Foxglove topics, "/" first: made again by
    # whoever listens)
    patterns = [f"{keys.PREFIX}/*/{t}" for t in topics] if topics else [f"{keys.PREFIX}/*"]
    pubs = {}
    for topic in mcap_io.topics_of(path, patterns):
        with contextlib.suppress(ValueError):  # not one of ours: counted when met
            key = replay_key(topic, instrument)
            pubs[key] = session.publisher(key)
    # declarations travel on their own: give subscribers a moment to become known, so
    # the first messages do not go out to nobody
    deadline = clock() + wait_s
    while pubs and not all(p.matched for p in pubs.values()) and clock() < deadline:
        sleep(0.01)
    counts: Counter[str] = Counter()
    counts["unmatched_keys_at_start"] = sum(not p.matched for p in pubs.values())
    peers = session.links()
    counts["peers_at_start"] = len(peers)
    if links is not None:
        links.update(peers)
    if pubs and counts["unmatched_keys_at_start"] == len(pubs):
        log.warning("%s", nobody_listens(keys.name_of(next(iter(pubs)))[0], bool(peers)))
    while True:
        t0_wall, t0_log = clock(), None
        for rec in mcap_io.read_messages(path, patterns):
            if stopper is not None and stopper.stopped:
                return counts
            try:
                key = replay_key(rec.topic, instrument)
            except ValueError:
                counts["skipped_foreign_topic"] += 1
                continue
            if t0_log is None:
                t0_log = rec.log_time
            if rate > 0:
                delay = t0_wall + (rec.log_time - t0_log) / 1e9 / rate - clock()
                if delay > 0:
                    sleep(delay)
            pub = pubs[key]
            # read before the put: a put on a key nobody subscribes to goes nowhere
            matched = pub.matched
            pub.put(rec.data)
            if matched:
                counts["published"] += 1
                counts["published_bytes"] += len(rec.data)
            else:
                counts["unmatched"] += 1
        counts["passes"] += 1
        if not loop or (stopper is not None and stopper.stopped):
            return counts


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
