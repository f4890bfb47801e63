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


def play(
    path: str,
    session: Session,
    rate: float = 1.0,
    loop: bool = False,
    topics: list[str] | None = None,
    instrument: str | None = None,
    stopper: Stopper | None = None,
    wait_s: float = 3.0,
    sleep=time.sleep,
    clock=time.monotonic,
) -> Counter[str]:
    """Publish every message of ``path`` (``topics``: fnmatch patterns on the key name
    after the instrument, e.g. ``raw``, ``status/*``). ``rate`` 0 = as fast as possible.
    Waits up to ``wait_s`` for every key to have a subscriber before the first message."""
    patterns = [f"{keys.PREFIX}/*/{t}" for t in topics] if topics else None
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
            pubs[key].put(rec.data)
            counts["published"] += 1
            counts["published_bytes"] += len(rec.data)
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
    return p


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "replay",
        build_parser(),
        argv,
        lambda a: a.as_instrument and keys.check_instrument(a.as_instrument),
        lambda a, _, transport: main(
            a.file, transport, a.rate, a.loop, a.topics, a.as_instrument, a.wait_s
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
) -> int:
    stopper = Stopper()
    t = time.perf_counter()
    try:
        with Session(transport) as session:
            counts = play(path, session, rate, loop, topics, instrument, stopper, wait_s)
    except (mcap_io.McapError, OSError) as exc:
        print(f"replay: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({**counts, "seconds": round(time.perf_counter() - t, 3)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
