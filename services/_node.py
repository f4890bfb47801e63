"""Any pipeline node as a process: its stage's inputs subscribed, its outputs published,
its status beating, its run position kept for a successor. The featurizer and inference
services are this and their settings.

How an input is taken is the one choice a stage makes (``intake``):

- ``fifo``: Zenoh's own bounded channel, read by this thread (``Session.inbox``). No
  Python runs on Zenoh's receive thread (a Python callback there made the featurizer
  30-50 % slower); when the channel is full Zenoh's thread waits, so the wait reaches
  the publisher, which for raw drops at the source and counts it (an FPGA's FIFO).
- ``queue``: a callback on Zenoh's thread appends to a deque that never waits (the
  oldest go past ``cap``, counted ``receiver_overflow``): the featurizer never waits on
  inference; overload is the node's own queue to handle.

run/start is always a callback (a few per run): the node follows a run from its first
message. The loop: take what has arrived, hand each payload to ``node.process``, then
``node.poll`` its timers; publish every output; save the run position once a second.
``process_us``, ``poll_us`` and ``publish_us`` count where the time went.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Literal

from afm_core import keys
from afm_core import messages as m
from afm_core.node import Clock, Node, Output
from afm_core.transport import Session
from services._resume import ResumeFile
from services._runner import Stopper

Intake = Literal["fifo", "queue"]


class Receiver:
    """Payloads as they arrive, taken from Zenoh's thread at once into a deque (the
    ``queue`` intake), and a wake-up for the loop."""

    def __init__(self, cap: int = 65536) -> None:
        self._q: deque[tuple[str, bytes, int]] = deque()
        self._cap = cap
        self.overflow = 0
        self.event = threading.Event()

    def on_sample(self, key: str, payload: bytes) -> None:
        if len(self._q) >= self._cap:  # far beyond the node's queue: the oldest go
            self._q.popleft()
            self.overflow += 1
        self._q.append((key, payload, time.time_ns()))
        self.event.set()

    def drain(self) -> list[tuple[str, bytes, int]]:
        self.event.clear()
        out = []
        while self._q:
            out.append(self._q.popleft())
        return out


def serve(
    node: Node,
    session: Session,
    instrument: str,
    stopper: Stopper,
    intake: Intake = "fifo",
    depth: int = 16,
    clock: Clock = time.time_ns,
    on_output: Callable[[Output], None] | None = None,
) -> int:
    """Run ``node`` until stopped (see the module). ``depth``: the fifo's size, or the
    queue's cap. ``clock`` stamps what ``poll`` emits after its work (a fault injection
    can make it slower). ``on_output`` sees every output after it is published."""
    stage = node.STAGE
    pubs = {p.name: session.publisher(keys.key(instrument, p.name)) for p in stage.outputs}
    data = [p.name for p in stage.inputs if p.name != keys.RUN_START]
    if stage.reads(keys.RUN_START):
        session.subscribe(
            keys.key(instrument, keys.RUN_START), lambda key, payload: node.announce(payload)
        )
    resume = ResumeFile(instrument, stage.name)
    node.resumed = resume.load()
    c = node.counters

    def publish(outputs: list[Output]) -> None:
        t0 = time.perf_counter()
        for out in outputs:
            name, msg, arrays = out
            pubs[name].put(m.encode(msg, arrays or None))
            if on_output is not None:
                on_output(out)
        c["publish_us"] += int(1e6 * (time.perf_counter() - t0))

    def handle(key: str, payload: bytes, t_ns: int) -> None:
        t0 = time.perf_counter()
        outputs = node.process(keys.name_of(key)[1], payload, t_ns)
        c["process_us"] += int(1e6 * (time.perf_counter() - t0))
        publish(outputs)

    def timers() -> None:
        t0 = time.perf_counter()
        outputs = node.poll(time.time_ns(), clock)
        if outputs:
            c["poll_us"] += int(1e6 * (time.perf_counter() - t0))
            publish(outputs)

    if intake == "fifo":
        (name,) = data  # one data input: a fifo is read one sample at a time
        inbox = session.inbox(keys.key(instrument, name), maxsize=depth)
        while not stopper.stopped:
            wait = node.wait_s(time.time_ns())
            item = inbox.get(timeout=0.2 if wait is None else min(wait, 0.2))
            c["raw_via_shm"] = inbox.via_shm
            if item is not None:
                handle(*item, time.time_ns())
            timers()
            resume.save(node.position)
    else:
        rx = Receiver(depth)
        for name in data:
            session.subscribe(keys.key(instrument, name), rx.on_sample)
        while not stopper.stopped:
            wait = node.wait_s(time.time_ns())
            rx.event.wait(0.2 if wait is None else min(wait, 0.2))
            for item in rx.drain():
                handle(*item)
            c["receiver_overflow"] = rx.overflow
            timers()
            resume.save(node.position)
    publish(node.close(time.time_ns()))
    resume.save(node.position, force=True)
    return 0
