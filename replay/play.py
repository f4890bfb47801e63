"""replay: republish a recording onto Zenoh with its original timing.

    afm replay FILE --help     (the process: services/replay.py)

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

import contextlib
import logging
import time
from collections import Counter
from typing import Protocol

from afm_core import keys
from afm_core.transport import Session
from replay import mcap_io

log = logging.getLogger("afm.replay")


class Stops(Protocol):
    """What ends a loop of replays early (services._runner.Stopper is one)."""

    @property
    def stopped(self) -> bool: ...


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
        f"a consumer of instrument {instrument}: 'afm foxglove -i {instrument}', 'afm alerts "
        f"-i {instrument}' or 'afm record -i {instrument}'"
    )
    if connected:
        return f"no subscriber to afm/{instrument}/** on this network: start {consumers}"
    return (
        "nothing on this network to replay to (no peer reached): start 'afm up' or "
        f"'afm router' (or give -e the endpoint of one), then {consumers}"
    )


def play(
    path: str,
    session: Session,
    rate: float = 1.0,
    loop: bool = False,
    topics: list[str] | None = None,
    instrument: str | None = None,
    stopper: Stops | None = None,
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
