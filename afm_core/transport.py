"""The Zenoh session: the only module that imports zenoh.

Defaults: peer mode, multicast scouting off, explicit endpoints on loopback. The
instrument side (fpga_sim) listens on ``DEFAULT_ENDPOINT``; every other service connects
to it (and listens on an ephemeral loopback port of its own, so the peers gossip each
other's addresses and mesh directly). ``mode="client"`` connects to a router instead;
``mode="router"`` is one (``afm router``, for machines without zenohd).

Everything a recorder takes and nothing may lose goes RELIABLE with congestion control
BLOCK: under load a publisher waits rather than drops (the default DROP loses
messages). Payloads above 3 KiB use Zenoh's shared memory, which 1.10 enables by default
between processes on one host (measured 2-4x faster than TCP here); ``shm_pool_mib``
sizes its pool. Measured on the raw stream: with Zenoh's 16 MiB default or 64 MiB about
half the 512 KiB chunks fell back to TCP (the pool was still held by chunks in flight);
256 MiB carried 97 % and ran the two-process stream 15 % faster; 1 GiB ran 2.5x slower
(fresh pages faulted in across the whole pool).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from typing import Annotated, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger(__name__)

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
EPHEMERAL_ENDPOINT = "tcp/127.0.0.1:0"
#: the longest a non-blocking (DROP) put waits for a congested link, microseconds
DROP_WAIT_US = 100


def free_endpoint() -> str:
    """A loopback tcp endpoint on a port that was free a moment ago (for a listener that
    others must be told about before it starts: benchmarks, tests)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


#: what Zenoh raises when a session cannot open (an endpoint in use, no router to reach)
TransportError = zenoh.ZError


class TransportConfig(BaseModel):
    """How a service joins the Zenoh network (the shared -m/-e/-l/-c flags)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Annotated[Literal["peer", "client", "router"], Field(description="Zenoh mode")] = "peer"
    connect: Annotated[list[str], Field(description="Endpoints to connect to")] = []
    listen: Annotated[list[str], Field(description="Endpoints to listen on")] = []
    config_file: Annotated[
        str | None, Field(description="A Zenoh JSON5 config file applied first")
    ] = None
    multicast_scouting: Annotated[bool, Field(description="Multicast scouting")] = False
    shm_pool_mib: Annotated[
        int | None,
        Field(description="Shared-memory pool, MiB (0: off; None: Zenoh's default)", ge=0),
    ] = 256


def zenoh_config(cfg: TransportConfig) -> zenoh.Config:
    conf = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    # a DROP put waits at most this long for room in a link's queue (Zenoh's defaults,
    # 1 ms and 50 ms for a fragmented message, would let a slow link stall the clock)
    drop = "transport/link/tx/queue/congestion_control/drop"
    conf.insert_json5(f"{drop}/wait_before_drop", json.dumps(DROP_WAIT_US))
    conf.insert_json5(f"{drop}/max_wait_before_drop_fragments", json.dumps(DROP_WAIT_US))
    if cfg.shm_pool_mib == 0:
        conf.insert_json5("transport/shared_memory/enabled", "false")
    elif cfg.shm_pool_mib is not None:
        conf.insert_json5("transport/shared_memory/enabled", "true")
        conf.insert_json5(
            "transport/shared_memory/transport_optimization/pool_size",
            json.dumps(cfg.shm_pool_mib * 1024 * 1024),
        )
    return conf


class Publisher:
    """A declared publisher: ``put(bytes)``. Reliable publishers block under congestion."""

    def __init__(self, pub: zenoh.Publisher, key: str) -> None:
        self._pub, self.key = pub, key

    def put(self, payload: bytes | bytearray | str) -> None:
        self._pub.put(payload)

    @property
    def matched(self) -> bool:
        """Whether a matching subscriber is known yet (declarations travel on their own:
        puts right after a session connects can find nobody and go nowhere)."""
        return bool(self._pub.matching_status.matching)


class Inbox:
    """Samples of a subscription in Zenoh's own bounded FIFO channel, read by the caller.

    No Python runs on Zenoh's receive thread (a Python callback there made the
    featurizer 30-50 % slower: every sample took the GIL from the processing thread).
    When the channel is full the receive thread waits, so back-pressure reaches a BLOCK
    publisher instead of anything being dropped here.
    """

    #: idle polls back off to this (s): the worst latency added to a first sample
    MAX_POLL = 0.001

    def __init__(self, sub) -> None:
        self._sub = sub
        self.received = 0
        self.via_shm = 0  # of those, how many came through shared memory

    def get(self, timeout: float) -> tuple[str, bytes] | None:
        """The next (key, payload), or None after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        pause = 0.00005
        while True:
            sample = self._sub.try_recv()
            if sample is not None:
                self.received += 1
                if sample.payload.as_shm() is not None:
                    self.via_shm += 1
                return str(sample.key_expr), sample.payload.to_bytes()
            if time.monotonic() >= deadline:
                return None
            time.sleep(pause)
            pause = min(2 * pause, self.MAX_POLL)


class Session:
    """One Zenoh session and what it declared; ``close()`` (or ``with``) releases it."""

    def __init__(self, cfg: TransportConfig) -> None:
        self.config = cfg
        self._z = zenoh.open(zenoh_config(cfg))
        self._declared: list = []

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def zid(self) -> str:
        return str(self._z.zid())

    def connected(self) -> dict[str, str]:
        """The sessions this one has a transport with: zid -> "client", "peer" or "router"."""
        return {str(t.zid): str(t.whatami).lower() for t in self._z.info.transports()}

    def publisher(self, key: str, reliable: bool = True, block: bool = True) -> Publisher:
        """RELIABLE + BLOCK by default; ``block=False``: RELIABLE + DROP, a put that never
        waits for a slow link beyond ``DROP_WAIT_US`` (what it cannot queue is dropped for
        that link only); ``reliable=False`` is best effort with DROP."""
        if reliable and not block:
            pub = self._z.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE,
            )
        elif reliable:
            pub = self._z.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        else:
            pub = self._z.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.BEST_EFFORT,
            )
        self._declared.append(pub)
        return Publisher(pub, key)

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> None:
        """Call ``callback(key, payload)`` on Zenoh's thread for every sample."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # a callback must never take the session's thread down
                log.exception("subscriber callback on %s failed", key)

        self._declared.append(self._z.declare_subscriber(key, on_sample))

    def inbox(self, key: str, maxsize: int = 32) -> Inbox:
        """Subscribe ``key`` into a bounded channel read by the caller's thread."""
        sub = self._z.declare_subscriber(key, zenoh.handlers.FifoChannel(maxsize))
        self._declared.append(sub)
        return Inbox(sub)

    def queryable(self, key: str, handler: Callable[[bytes], bytes]) -> None:
        """Answer queries on ``key`` with ``handler(query payload)``; an exception
        becomes an error reply carrying its message."""

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                query.reply(key, handler(payload))
            except Exception as exc:
                query.reply_err(f"{type(exc).__name__}: {exc}")

        self._declared.append(self._z.declare_queryable(key, on_query))

    def query(self, key: str, payload: bytes, timeout: float = 10.0) -> list[bytes]:
        """Ask ``key``; the payloads of the ok replies. Error replies raise QueryError."""
        out = []
        for reply in self._z.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
            else:
                raise QueryError(reply.err.payload.to_bytes().decode(errors="replace"))
        return out

    def close(self) -> None:
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception:  # already gone with a broken session; closing anyway
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        self._z.close()


class QueryError(RuntimeError):
    """A queryable answered with an error."""
