"""The controller's side: alerts (and the flag stream) as they arrive, and the
instrument's state.

    with AlertClient(TransportConfig(connect=["tcp/127.0.0.1:7447"])) as alerts:
        print(alerts.state())                 # the instrument: running or idle, run id
        for alert in alerts:                   # blocks; ends when closed
            print(alert.mode, alert.transition, alert.drive_frequency_hz)

or ``AlertClient(..., callback=fn)`` to have ``fn(alert)`` called on Zenoh's thread.
Undecodable payloads are counted in ``rejected``, never raised.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator

from afm_core import keys
from afm_core import messages as m
from afm_core.transport import Session, TransportConfig


class AlertClient:
    """Subscribes to ``alerts`` (and ``modes`` with ``modes=True``) of one instrument.

    Without a callback, messages wait in a bounded queue (``maxsize``; when full the
    oldest is dropped and counted in ``dropped``) for :meth:`get` or iteration.
    """

    def __init__(
        self,
        transport: TransportConfig | Session,
        instrument: str = keys.DEFAULT_INSTRUMENT,
        callback: Callable[[m.Message], None] | None = None,
        modes: bool = False,
        maxsize: int = 4096,
    ) -> None:
        self.instrument = keys.check_instrument(instrument)
        self._own = not isinstance(transport, Session)
        self.session = Session(transport) if self._own else transport
        self.callback = callback
        self._q: queue.Queue[m.Message] = queue.Queue(maxsize)
        self._closed = threading.Event()
        self.received = 0
        self.rejected = 0
        self.dropped = 0
        self.session.subscribe(keys.key(instrument, keys.ALERTS), self._on)
        if modes:
            self.session.subscribe(keys.key(instrument, keys.MODES), self._on)

    def __enter__(self) -> AlertClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _on(self, key: str, payload: bytes) -> None:
        try:
            msg = m.decode(payload).msg
        except m.MessageError:
            self.rejected += 1
            return
        if not isinstance(msg, m.Alert | m.Modes):
            self.rejected += 1
            return
        self.received += 1
        if self.callback is not None:
            self.callback(msg)
            return
        while True:
            try:
                self._q.put_nowait(msg)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout: float | None = None) -> m.Message | None:
        """The next alert (or Modes), or None after ``timeout`` seconds or once closed."""
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def __iter__(self) -> Iterator[m.Message]:
        while not self._closed.is_set():
            msg = self.get(timeout=0.1)
            if msg is not None:
                yield msg

    def state(self, timeout: float = 10.0) -> m.ControlReply:
        """The instrument's state (fpga_sim's read-only ``state`` queryable, which a
        controller's access rules allow where they deny ``control``). Asked again until
        ``timeout``: a client just opened has no route to the instrument for its first
        moments (a single query then finds nobody), nor has one whose instrument is still
        starting. TimeoutError if none answered by then."""
        key = keys.key(self.instrument, keys.STATE)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            replies = self.session.query(key, b"", timeout=max(min(left, 1.0), 0.05))
            if replies:
                return m.ControlReply.model_validate_json(replies[0])
            if deadline - time.monotonic() <= 0 or self._closed.is_set():
                raise TimeoutError(f"no instrument answered on {key} in {timeout} s")
            self._closed.wait(min(0.1, max(deadline - time.monotonic(), 0)))

    def connected(self) -> bool:
        """Whether this client's session has a link to anything (a router or a peer)."""
        return bool(self.session.links())

    def close(self) -> None:
        """Stop iterating; close the session if this client opened it."""
        self._closed.set()
        if self._own:
            self.session.close()
