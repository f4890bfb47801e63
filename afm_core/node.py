"""What every pipeline node is: a pure object that takes payloads and gives messages.

A node names the stage it implements (``STAGE``, from :mod:`afm_core.pipeline`), and so
its ports: it is handed payloads of its inputs and returns ``(key name, message,
arrays)`` of its outputs. No I/O, no clock of its own: the caller gives the time.

- ``process(name, payload, now_ns)``: one payload of input ``name``. A run/start is
  taken here too (it announces the run the node will follow, :class:`RunGate`).
- ``poll(now_ns, clock)``: what timers make due at ``now_ns`` (the inference batch
  timer); ``wait_s(now_ns)`` says when the next one is (None: nothing pending).
  ``clock`` is called for the time an output is stamped with, after the work: a node
  whose work takes time (a model call) must not stamp its outputs with the time before.
- ``close(now_ns)``: the node stops; what it still owes (a clear of every active mode).
- ``counters`` (monotonic, every rejection by reason), ``gauges()``, ``state()``.

What the nodes shared before this base, it holds once: counting and logging a rejected
payload, each output key's sequence numbers (from 0 in each run), the run followed and
the count of what a node that joined a run late never saw (``*_before_join``, less
what a predecessor's ``resumed`` position says it saw).

The services run any node the same way (services/_node.py); ``afm analyze`` runs them
over a recording with its messages' times as the clock.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import ClassVar

import numpy as np
from pydantic import BaseModel

from afm_core import keys
from afm_core import messages as m
from afm_core.pipeline import Stage
from afm_core.streams import Position, RunGate, missed_before

#: (key name, message, arrays): what a node emits for its service to publish
Output = tuple[str, m.Message, dict[str, np.ndarray]]
Clock = Callable[[], int]


class Node:
    """The base of the pipeline's nodes (see the module)."""

    STAGE: ClassVar[Stage]
    #: the settings model the node is built with (its service makes flags of it)
    CONFIG: ClassVar[type[BaseModel]]

    def __init__(self, on_reject: Callable[[str, str], None] | None = None) -> None:
        self.counters: Counter[str] = Counter()
        self.on_reject = on_reject or (lambda reason, detail: None)
        #: the run followed; the service announces each run/start it hears
        self.runs = RunGate()
        #: where a predecessor of this node stopped (the service hands it over at start):
        #: a restart mid-run counts as missed what came after it, not the whole run
        self.resumed: Position | None = None
        self._run: str | None = None
        self._seq_out = {p.name: 0 for p in self.STAGE.outputs}

    # --- the protocol -----------------------------------------------------------------
    def process(self, name: str, payload: bytes, now_ns: int) -> list[Output]:
        """One payload of input ``name`` received at ``now_ns``."""
        if name == keys.RUN_START:
            self.announce(payload)
            return []
        return self.take(name, payload, now_ns)

    def take(self, name: str, payload: bytes, now_ns: int) -> list[Output]:
        """A data payload (every input but run/start)."""
        raise NotImplementedError

    def poll(self, now_ns: int, clock: Clock) -> list[Output]:
        """What the node's timers make due at ``now_ns`` (stamped with ``clock()``)."""
        return []

    def wait_s(self, now_ns: int) -> float | None:
        """Seconds until ``poll`` has something to do (None: nothing pending)."""
        return None

    def close(self, now_ns: int) -> list[Output]:
        """The node stops: what it still owes."""
        return []

    def gauges(self) -> dict[str, float]:
        return {}

    def state(self) -> str:
        return "running"

    def position(self) -> Position | None:
        """Where this node is in its run, for a successor (None: nowhere yet)."""
        return None

    @property
    def run_id(self) -> str:
        return self._run or ""

    # --- what the nodes share ---------------------------------------------------------
    def announce(self, payload: bytes) -> None:
        """A run/start heard: its run is followed from its first message (the service
        calls it on Zenoh's thread: RunGate's announce is one deque append)."""
        if not self.runs.announce_payload(payload):
            self.counters["rejected_run_start"] += 1

    def reject(self, reason: str, detail: str) -> list[Output]:
        """Count (``rejected``, ``rejected_<reason>``) and log a payload refused; no output."""
        self.counters["rejected"] += 1
        self.counters[f"rejected_{reason}"] += 1
        self.on_reject(reason, detail)
        return []

    def next_seq(self, name: str) -> int:
        """The next sequence number of output ``name`` in this run."""
        seq = self._seq_out[name]
        self._seq_out[name] = seq + 1
        return seq

    def restart_seqs(self) -> None:
        """A new run: every output counts from 0 again."""
        self._seq_out = dict.fromkeys(self._seq_out, 0)

    def joined(self, run_id: str, seq: int, unit: str) -> int:
        """A first message (``seq``) of run ``run_id``: count ``<unit>_before_join``, the
        messages of the run this node never saw (none at seq 0; after a predecessor's
        position, only those after it), and return the sample the count starts from."""
        missed, since = missed_before(self.resumed, run_id, seq) if seq > 0 else (0, 0)
        self.counters[f"{unit}_before_join"] += missed
        self.resumed = None  # it speaks of one run only
        return since
