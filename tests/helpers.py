"""What the integration tests share: waiting for a condition, service processes whose
stderr goes to a file, and a tap that keeps what a subscriber heard."""

from __future__ import annotations

import contextlib
import json
import subprocess
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Collection
from dataclasses import dataclass

from afm_core import keys
from afm_core import messages as m
from afm_core.transport import EPHEMERAL_ENDPOINT, Session, TransportConfig


def poll(
    predicate: Callable[[], bool],
    timeout: float,
    interval: float = 0.05,
    lock: contextlib.AbstractContextManager | None = None,
) -> bool:
    """Whether ``predicate()`` comes true within ``timeout`` seconds, asked every
    ``interval`` (under ``lock`` when given: the state a subscriber's thread writes)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with lock if lock is not None else contextlib.nullcontext():
            if predicate():
                return True
        time.sleep(interval)
    return False


def spawn(cmd: list[str], stdout=subprocess.PIPE) -> subprocess.Popen:
    """A service process; stderr to a file (``log_of``): a pipe nobody reads fills at
    64 KiB and blocks the service mid-write, which looks like a hang on stop (seen once:
    fpga_sim did not exit in 20 s of SIGTERM)."""
    log = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (closed with the process)
    p = subprocess.Popen(cmd, stdout=stdout, stderr=log, text=True)
    p.log = log
    return p


def log_of(p: subprocess.Popen) -> str:
    """Everything the process wrote to stderr so far."""
    p.log.seek(0)
    return p.log.read()


@dataclass(slots=True)
class _Heard:
    """One payload as it arrived: when (``time.monotonic()``, s), its bytes, and the
    message, decoded when first asked for (on the test's thread, never Zenoh's)."""

    t: float
    payload: bytes
    decoded: m.Decoded | None = None


def _decoded(h: _Heard) -> m.Decoded:
    if h.decoded is None:
        h.decoded = m.decode(h.payload)
    return h.decoded


class Tap:
    """A test-side Zenoh session that keeps what it hears on afm/<instrument>/<name> for
    each of ``names`` (default ``**``, every key): per name, in arrival order, every
    payload as received with its arrival time; names in ``latest_only`` keep their newest
    payload alone (and a count of all): streams of tens of MB/s that a test only counts
    or samples. Nothing is decoded until asked for.

    ``where``: an endpoint to connect to (as a peer, listening on a loopback port of its
    own so that the peers mesh), a ``TransportConfig``, or an open ``Session`` to
    subscribe on (borrowed: ``close()`` leaves it open)."""

    def __init__(
        self,
        where: str | TransportConfig | Session,
        *names: str,
        instrument: str = keys.DEFAULT_INSTRUMENT,
        latest_only: Collection[str] = (),
    ) -> None:
        self.instrument = instrument
        self.latest_only = frozenset(latest_only)
        self.lock = threading.RLock()  # predicates given to wait() call the methods below
        self._heard: dict[str, list[_Heard]] = defaultdict(list)
        self._count: Counter[str] = Counter()
        self._owned = not isinstance(where, Session)
        if isinstance(where, str):
            where = TransportConfig(connect=[where], listen=[EPHEMERAL_ENDPOINT])
        self.session = Session(where) if self._owned else where
        self._subs = [
            self.session.subscribe(keys.key(instrument, n), self._on) for n in names or ["**"]
        ]

    def _on(self, key: str, payload: bytes) -> None:
        name, heard = keys.name_of(key)[1], _Heard(time.monotonic(), payload)
        with self.lock:
            self._count[name] += 1
            if name in self.latest_only:
                self._heard[name] = [heard]
            else:
                self._heard[name].append(heard)

    def _kept(self, name: str) -> list[_Heard]:
        with self.lock:
            return list(self._heard.get(name, ()))

    def names(self) -> set[str]:
        """The names heard so far."""
        with self.lock:
            return set(self._count)

    def count(self, name: str) -> int:
        """How many payloads arrived on ``name`` (``latest_only`` ones included)."""
        with self.lock:
            return self._count[name]

    def payloads(self, name: str) -> list[bytes]:
        return [h.payload for h in self._kept(name)]

    def times(self, name: str) -> list[float]:
        """When each kept payload of ``name`` arrived, ``time.monotonic()`` s."""
        return [h.t for h in self._kept(name)]

    def messages(self, name: str) -> list[m.Decoded]:
        """The kept payloads of ``name``, decoded (each once)."""
        return [_decoded(h) for h in self._kept(name)]

    def status(self, service: str) -> m.Status | None:
        """The latest Status of ``service``; None before its first."""
        kept = self._kept(f"{keys.STATUS}/{service}")
        return _decoded(kept[-1]).msg if kept else None

    def counter(self, service: str, name: str) -> int:
        """A counter of the latest Status of ``service``; 0 where there is none yet."""
        st = self.status(service)
        return st.counters.get(name, 0) if st else 0

    def wait(
        self,
        predicate: Callable[[Tap], object],
        timeout: float,
        what: str,
        detail: Callable[[], object] | None = None,
    ) -> None:
        """Return once ``predicate(self)`` is true (asked under the lock); after
        ``timeout`` s an AssertionError naming ``what``, what was heard, and ``detail()``
        (a process's log, say)."""
        if poll(lambda: bool(predicate(self)), timeout, lock=self.lock):
            return
        more = f"\n{detail()}" if detail is not None else ""
        raise AssertionError(f"{what}: not within {timeout} s; {self!r}{more}")

    def __repr__(self) -> str:
        with self.lock:
            count = dict(self._count)
        statuses = {}
        for service in (n.split("/", 1)[1] for n in count if n.startswith(f"{keys.STATUS}/")):
            try:
                st = self.status(service)
                statuses[service] = (st.state, st.uptime_s, st.counters)
            except m.MessageError as exc:  # what a test itself put on a status key
                statuses[service] = str(exc)
        return f"Tap({self.instrument}: heard {count}; statuses {statuses})"

    def control(self, **request) -> m.ControlReply:
        """fpga_sim's first reply to ``request`` (command=..., sweep=...)."""
        key = keys.key(self.instrument, keys.CONTROL)
        return m.ControlReply.model_validate_json(
            self.session.query(key, json.dumps(request).encode())[0]
        )

    def close(self) -> None:
        if self._owned:
            self.session.close()
        else:
            for sub in self._subs:
                sub.close()

    def __enter__(self) -> Tap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
