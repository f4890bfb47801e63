"""afm replay at --rate max into a plain subscriber over real Zenoh on loopback: the
subscriber receives exactly what the replay reports published, also when it is slower
than the replay (the replay drains before it closes); what the replay cannot vouch for
it says."""

from __future__ import annotations

import json
import sys
import threading
import time

import pytest

from afm_core import keys
from afm_core.transport import Session, TransportConfig, free_endpoint
from replay import mcap_io as io
from tests.helpers import log_of, poll, spawn
from tests.unit.test_mcap_io import synthetic

REPLAY = [sys.executable, "-m", "services.cli", "replay"]

#: what the consumer spends on a message: the replay at rate max is done putting while
#: most of the recording is still on its way. Before the replay drained, of these 1201
#: messages 505 arrived at a subscriber with shared memory on (2 or 4 ms a message) and
#: 912 at one with it off (4 ms; at 2 ms the link's buffers held the rest long enough).
SLOWER = [
    pytest.param(256, 0.002, id="subscriber-shm"),
    pytest.param(0, 0.004, id="subscriber-tcp", marks=pytest.mark.slow),  # ~5 s consuming
]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """1201 messages: raw chunks (8 KiB, over the shared-memory threshold), status JSON
    and one garbage payload (replay does not decode), as test_mcap_io writes them."""
    path = tmp_path_factory.mktemp("replay") / "r.mcap"
    sent = synthetic(900)
    f = io.McapFile(path)
    for topic, payload, t in sent:
        f.write(topic, payload, t)
    f.close()
    return path, [payload for _, payload, _ in sent]


class Subscriber:
    """A plain subscriber on afm/sim0-replay/** that keeps every payload in arrival
    order, ``cost`` seconds of work on each (a consumer slower than the replay)."""

    def __init__(self, endpoint: str, shm_mib: int, cost: float = 0.0) -> None:
        self.session = Session(TransportConfig(listen=[endpoint], shm_pool_mib=shm_mib))
        self.lock = threading.Lock()
        self.got: list[bytes] = []
        self.cost = cost
        self.session.subscribe(keys.key("sim0-replay", "**"), self._on)

    def _on(self, key: str, payload: bytes) -> None:
        if self.cost:
            time.sleep(self.cost)  # the consumer's work, not a wait for anything
        with self.lock:
            self.got.append(payload)

    def close(self) -> None:
        self.session.close()


def _replay(path, endpoint: str, *flags: str) -> dict:
    """``afm replay`` at rate max into ``endpoint``; its summary."""
    replay = spawn([*REPLAY, str(path), "-e", endpoint, "--rate", "max", *flags])
    try:
        out, _ = replay.communicate(timeout=120)
        assert replay.returncode == 0, log_of(replay)
    finally:
        if replay.poll() is None:
            replay.kill()
    return json.loads(out.strip().splitlines()[-1])


def _took_exactly(sub: Subscriber, payloads: list[bytes], summary: dict) -> None:
    published = summary["published"]
    assert published == len(payloads), summary

    def taken() -> int:
        return len(sub.got)

    # when the replay has exited, the last ones may still be in the subscriber's own
    # callback queue (in its process, past any loss at the replay's close)
    arrived = poll(lambda: taken() >= published, 30, 0.05, sub.lock)
    with sub.lock:
        got = list(sub.got)
    assert arrived, f"the subscriber took {len(got)} of the {published} messages published"
    # exactly those, none twice, in the recorded order
    assert len(got) == published
    assert got == payloads


@pytest.mark.parametrize(("sub_shm", "cost"), [pytest.param(256, 0.0, id="fast"), *SLOWER])
def test_a_subscriber_receives_exactly_what_replay_at_max_rate_published(
    recording, sub_shm, cost
) -> None:
    """Also one slower than the replay: the replay drains before it closes."""
    path, payloads = recording
    ep = free_endpoint()
    sub = Subscriber(ep, sub_shm, cost)
    try:
        summary = _replay(path, ep)
        _took_exactly(sub, payloads, summary)
    finally:
        sub.close()
    # every message found the subscriber, whose session had read them all before the
    # replay closed, on a link the replay could follow to it
    assert summary["unmatched"] == 0 and summary["unmatched_keys_at_start"] == 0, summary
    assert summary["drained"] is True and summary["undrained_bytes"] == 0, summary
    assert summary["unseen_links"] == 0 and summary["peers_lost"] == 0, summary


def test_replay_over_shared_memory_says_it_cannot_follow_delivery(recording) -> None:
    """Asked for shared memory (--shm-mib), the replay drains the link all the same but
    counts it unseen: the subscriber may still hold buffers it has not opened."""
    path, payloads = recording
    ep = free_endpoint()
    sub = Subscriber(ep, 256)
    try:
        summary = _replay(path, ep, "--shm-mib", "256")
    finally:
        sub.close()
    assert summary["published"] == len(payloads), summary
    assert summary["unseen_links"] == 1, summary


@pytest.mark.slow  # Zenoh gives a put up after 5 s blocked
def test_a_subscriber_that_never_reads_is_reported_not_drained(recording) -> None:
    """Its link backs up, a put blocks for 5 s and Zenoh closes the link with what it held;
    later puts still see a match. The replay cannot say what got through, but says that
    it was not everything."""
    path, _ = recording
    ep = free_endpoint()
    stalled = Session(TransportConfig(listen=[ep]))
    stalled.inbox(keys.key("sim0-replay", "**"), maxsize=2)  # never read
    try:
        summary = _replay(path, ep, "--drain-s", "2")
    finally:
        stalled.close()
    assert summary["drained"] is False and summary["peers_lost"] == 1, summary
