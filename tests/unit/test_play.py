"""replay.play on a fake session and a fake clock: order, timing, rate, loop, keys."""

from __future__ import annotations

import json

import pytest

from replay import mcap_io as io
from replay.play import play, replay_key
from tests.unit.test_mcap_io import RAW, STATUS, raw_payload, status_payload


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


class FakeSession:
    """Records (clock time, key, payload) of every put; keys in ``nobody`` never have a
    subscriber."""

    def __init__(self, clock: FakeClock, nobody: frozenset[str] = frozenset()) -> None:
        self.clock = clock
        self.puts: list[tuple[float, str, bytes]] = []
        self.nobody = nobody

    def publisher(self, key: str):
        session = self

        class Pub:
            matched = key not in session.nobody

            def put(self, payload) -> None:
                session.puts.append((session.clock(), key, payload))

        return Pub()

    def links(self) -> dict[str, str]:
        return {"peer": "tcp/127.0.0.1:1"}


@pytest.fixture
def recording(tmp_path):
    """Raw every 10 ms, status every 100 ms, for 0.5 s (log times in ns)."""
    path = tmp_path / "r.mcap"
    f = io.McapFile(path)
    sent = []
    for i in range(50):
        t = 1_000_000_000 + i * 10_000_000
        sent.append((RAW, raw_payload(i, 256), t))
        if i % 10 == 0:
            sent.append((STATUS, status_payload(i // 10), t + 1))
    for topic, payload, t in sent:
        f.write(topic, payload, t)
    f.close()
    return path, sent


@pytest.mark.parametrize("rate", [1.0, 4.0])
def test_original_order_and_spacing_divided_by_the_rate(recording, rate) -> None:
    path, sent = recording
    clock = FakeClock()
    session = FakeSession(clock)
    counts = play(str(path), session, rate=rate, sleep=clock.sleep, clock=clock)
    assert counts["published"] == len(sent) and counts["unmatched_keys_at_start"] == 0
    assert [p for _, _, p in session.puts] == [p for _, p, _ in sent]
    t0 = session.puts[0][0]
    for (t, _, _), (_, _, log) in zip(session.puts, sent, strict=True):
        assert t - t0 == pytest.approx((log - sent[0][2]) / 1e9 / rate, abs=1e-9)
    # keys move to the replay instrument; payload bytes do not change
    assert {k for _, k, _ in session.puts} == {"afm/sim0-replay/raw", "afm/sim0-replay/status/x"}


def test_max_rate_never_waits_and_topics_and_instrument_are_chosen(recording) -> None:
    path, sent = recording
    clock = FakeClock()
    session = FakeSession(clock)
    play(str(path), session, rate=0, topics=["status/*"], instrument="lab", clock=clock)
    assert clock.t == 100.0  # no sleep at all
    assert [p for _, _, p in session.puts] == [p for t, p, _ in sent if t == STATUS]
    assert {k for _, k, _ in session.puts} == {"afm/lab/status/x"}


def test_loop_plays_again_until_stopped(recording) -> None:
    path, sent = recording

    clock = FakeClock()
    session = FakeSession(clock)

    class StopAfter:  # SIGTERM after two passes and three messages
        @property
        def stopped(self) -> bool:
            return len(session.puts) >= 2 * len(sent) + 3

    stop = StopAfter()
    counts = play(str(path), session, rate=0, loop=True, stopper=stop, clock=clock)
    assert counts["passes"] == 2 and counts["published"] == 2 * len(sent) + 3
    assert [p for _, _, p in session.puts[len(sent) : 2 * len(sent)]] == [p for _, p, _ in sent]


def test_puts_on_a_key_nobody_subscribes_to_are_counted_unmatched_not_published(
    recording,
) -> None:
    path, sent = recording
    clock = FakeClock()
    session = FakeSession(clock, nobody=frozenset({"afm/sim0-replay/status/x"}))
    counts = play(str(path), session, rate=0, wait_s=2.0, sleep=clock.sleep, clock=clock)
    assert clock.t == pytest.approx(102.0)  # waited the whole wait_s for the status key
    n_status = sum(t == STATUS for t, _, _ in sent)
    assert counts["unmatched_keys_at_start"] == 1
    assert counts["unmatched"] == n_status
    assert counts["published"] == len(sent) - n_status
    assert counts["published_bytes"] == sum(len(p) for t, p, _ in sent if t == RAW)
    assert len(session.puts) == len(sent)  # still put: counted, not skipped


def test_replay_key_rewrites_only_the_instrument() -> None:
    assert replay_key("afm/sim0/status/featurizer", None) == "afm/sim0-replay/status/featurizer"
    assert replay_key("afm/sim0/raw", "bench2") == "afm/bench2/raw"
    with pytest.raises(ValueError):
        replay_key("other/thing", None)


def test_a_replay_nobody_takes_says_what_to_start(tmp_path, capsys) -> None:
    """Nothing listens where the replay connects: exit 1, the summary, then one line
    naming what to start and the instrument to give it."""
    from afm_core.transport import TransportConfig, free_endpoint
    from services.replay import main

    path = tmp_path / "r.mcap"
    f = io.McapFile(path)
    f.write(RAW, raw_payload(0, 256), 1_000_000_000)
    f.close()
    transport = TransportConfig(
        connect=[free_endpoint()], listen=["tcp/127.0.0.1:0"], shm_pool_mib=0
    )
    assert main(str(path), transport, rate=0, wait_s=0.2, drain_s=0.2) == 1
    out, err = capsys.readouterr()
    assert json.loads(out.strip().splitlines()[-1])["unmatched"] == 1
    (line,) = [x for x in err.splitlines() if x.startswith("afm replay: error:")]
    assert "start 'afm up' or 'afm router'" in line and "-i sim0-replay" in line
