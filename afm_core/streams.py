"""What a stream's counters may do, and how a consumer finds a stream again.

Every consumer keeps a high-water mark of what it accepted (a raw chunk's ``seq`` and
``first_sample``, a window's ``period_index``, a key's ``seq``) and rejects what goes back.
A mark taken from a single message is a mark anyone on the network can set: one raw chunk
of the live run with ``seq = 2**62`` would make every real chunk after it "out of order",
for good. So a consumer believes a forward jump only if the stream's rate allows it in the
time since its last accepted message (:func:`jump_limit`), and a stream that it keeps
rejecting while the messages follow one another (a source that really restarted, a replay
of the same run) is adopted again after :data:`RESYNC_AFTER` of them (:class:`Resync`).
Both are counted by the caller (``rejected_implausible``, ``resyncs``).
"""

from __future__ import annotations

from collections import deque
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

#: rejected messages in a row, each following the one before, that make a stream the
#: consumer's again (8 raw chunks: 8 ms at 250 MS/s)
RESYNC_AFTER = 8
#: a forward jump is believed if it is at most twice the rate times the time since the
#: last accepted message, plus this much of the rate (a burst, a consumer descheduled)
SLACK_S = 1.0


#: the most a message's lateness (received minus published) widens the limit: a consumer
#: descheduled for seconds takes the messages it queued meanwhile, then a fresh one that is
#: seconds ahead of them, moments later
MAX_LATE_S = 60.0


def jump_limit(
    rate_per_s: float, elapsed_ns: int, late_ns: int = 0, slack_s: float = SLACK_S
) -> float:
    """The largest forward step a stream of ``rate_per_s`` can take in ``elapsed_ns``
    since the last accepted message, which was ``late_ns`` old when it was received
    (clamped to 0..:data:`MAX_LATE_S`: a clock that went back counts as none, a source
    clock far off, or a forged time, as at most that)."""
    late = min(max(late_ns, 0) / 1e9, MAX_LATE_S)
    return rate_per_s * (2.0 * (max(elapsed_ns, 0) / 1e9 + late) + slack_s)


class Resync:
    """Rejected messages that follow one another form a candidate stream; after ``after``
    in a row it is adopted (:meth:`offer` answers True, and the caller restarts on it).

    "Follow" is ``last < seq <= last + max_step``: a few messages lost on the way do not
    break it, a forged one between real ones does. The caller calls :meth:`clear` when it
    accepts a message: a candidate must arrive without the accepted stream between, so
    a flood of forged messages cannot take over from a live source that keeps arriving.
    """

    def __init__(self, after: int = RESYNC_AFTER, max_step: int = 4) -> None:
        if after < 1 or max_step < 1:
            raise ValueError(f"after {after} and max_step {max_step} must be >= 1")
        self.after, self.max_step = after, max_step
        self.clear()

    def clear(self) -> None:
        self._last: tuple[object, int] | None = None
        self._n = 0

    def offer(self, seq: int, stream: object = None) -> bool:
        """A rejected message of ``stream`` (e.g. its run id) with ``seq``: True when it
        completes a candidate stream of ``after`` messages (then forgotten)."""
        last = self._last
        follows = (
            last is not None and last[0] == stream and last[1] < seq <= last[1] + self.max_step
        )
        self._n = self._n + 1 if follows else 1
        self._last = (stream, seq)
        if self._n < self.after:
            return False
        self.clear()
        return True


class Position(BaseModel):
    """Where a consumer is in a run: the last message it accepted (and, for raw, the
    sample after it). A consumer that restarts mid-run and is handed its predecessor's
    position counts as missed only what came after it (``*_before_join``), not the run."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    run_id: str
    seq: Annotated[int, Field(ge=0)]
    next_sample: Annotated[int, Field(ge=0)] = 0


def missed_before(position: Position | None, run_id: str, seq: int) -> tuple[int, int]:
    """(messages, from sample) a consumer never saw before a first message of ``run_id``
    with ``seq``: from the run's start, or from ``position`` if it is of that run."""
    if position is None or position.run_id != run_id or position.seq >= seq:
        return seq, 0
    return seq - position.seq - 1, position.next_sample


class RunGate:
    """Which run a consumer follows. The first run it sees it takes at once; another when
    that run's start has been announced to it (:meth:`announce`: fpga_sim publishes
    run/start before the run's first chunk), or once :data:`RESYNC_AFTER` of its
    messages have come one after another with none of the followed run's between (a
    run/start this consumer missed). So one forged message of another run neither ends
    the run nor clears its alerts; it is refused (``other_run``) and counted."""

    def __init__(self, remember: int = 64) -> None:
        self.run: str | None = None
        self._announced: deque[str] = deque(maxlen=remember)
        self._resync = Resync()

    def announce(self, run_id: str) -> None:
        self._announced.append(run_id)

    def announce_payload(self, payload: bytes) -> bool:
        """A run/start payload as published: its run announced; False for one that is
        not a RunStart (nothing announced: the caller counts it)."""
        from afm_core import messages as m

        try:
            self.announce(m.decode(payload, expect=m.RunStart).msg.run_id)
        except m.MessageError:
            return False
        return True

    def admit(self, run_id: str, seq: int) -> bool:
        """Whether a message of ``run_id`` (its ``seq``) is of the followed run, or now
        makes its run the followed one (then :attr:`run` changes)."""
        if run_id == self.run:
            self._resync.clear()
            return True
        if self.run is None or run_id in self._announced or self._resync.offer(seq, run_id):
            self.run = run_id
            self._resync.clear()
            return True
        return False
