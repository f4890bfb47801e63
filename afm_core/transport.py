"""The Zenoh session: the only module that imports zenoh.

Defaults: peer mode, multicast scouting off, explicit endpoints on loopback. The
instrument side (fpga_sim) listens on ``DEFAULT_ENDPOINT``; every other service connects
to it (and listens on an ephemeral loopback port of its own, so the peers gossip each
other's addresses and mesh directly). ``mode="client"`` connects to a router instead;
``mode="router"`` is one (``afm router``, for machines without zenohd). A session that
cannot open raises ``OpenError`` saying why in words (``EndpointInUseError``: a listen
port taken, and by whom), where Zenoh's own error says only that it could not.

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

import contextlib
import errno
import ipaddress
import json
import logging
import os
import re
import socket
import ssl
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from afm_core import keys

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


def init_zenoh_log(default: str) -> None:
    """Zenoh's own log (its Rust side: plain lines on stdout, uncoloured unless NO_COLOR
    is set otherwise) at ``default``, a RUST_LOG filter ("warn,zenoh_link_tls=info"),
    unless the RUST_LOG environment variable gives one. Once a process."""
    os.environ.setdefault("NO_COLOR", "1")  # its ANSI colours even into a file otherwise
    zenoh.init_log_from_env_or(default)


class OpenError(TransportError):
    """A session that did not open, with the cause in words: Zenoh's own error names
    none ("Unable to connect to any of [...]" whether nothing listens, the router's
    certificate is not trusted or the password is wrong). ``retry``: whether the same
    configuration may succeed later (nothing listened yet), rather than needing a fix."""

    def __init__(self, message: str, retry: bool = False) -> None:
        super().__init__(message)
        self.retry = retry


class EndpointInUseError(OpenError):
    """A listen endpoint whose port another socket holds."""


def port_in_use(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a TCP listener holds ``port`` on ``host`` (so Zenoh could not listen there).
    SO_REUSEADDR, as Zenoh's listener has: connections of a listener gone, still in
    TIME_WAIT, do not count. Any other refusal (a port below 1024, an address not of this
    host) is not "in use": Zenoh's listener meets it and says so itself."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def port_holder(port: int) -> str | None:
    """Who listens on TCP ``port`` of this host, "pid N (command line)", from the socket's
    inode in /proc/net/tcp{,6} and the /proc/*/fd links to it; None where it cannot be
    seen (another user's process, no /proc)."""
    inodes = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(name) as f:
                rows = [line.split() for line in f.readlines()[1:]]
        except OSError:
            continue
        inodes |= {
            f"socket:[{r[9]}]" for r in rows if r[3] == "0A" and int(r[1][-4:], 16) == port
        }  # 0A: TCP_LISTEN
    if not inodes:
        return None
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
            if not any(os.readlink(f"/proc/{pid}/fd/{fd}") in inodes for fd in fds):
                continue
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:  # gone meanwhile, or not ours to read
            continue
        return f"pid {pid} ({cmd[:200]})" if cmd else f"pid {pid}"
    return None


def _open_error(cfg: TransportConfig, conf: zenoh.Config, exc: zenoh.ZError) -> OpenError:
    """What went wrong when ``zenoh.open`` failed, in words: the listen endpoint in use
    and who holds it; for each connect endpoint, what a plain TCP connection and a TLS
    handshake of its own to it show (``_why_not_joined``)."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.", "", str(exc)).strip()  # Zenoh's source lines
    if "Address already in use" in text:
        for ep in cfg.listen:
            addr = _sockaddr(ep)
            if addr and addr[1] and port_in_use(addr[1], str(addr[0])):
                holder = port_holder(addr[1])
                return EndpointInUseError(f"{ep} is in use" + (f" by {holder}" if holder else ""))
        return EndpointInUseError(text)
    if cfg.connect and "Unable to connect" in text:
        why = [(ep, *_why_not_joined(ep, conf, cfg.config_file)) for ep in cfg.connect]
        return OpenError(
            "; ".join(f"cannot join {ep}: {reason}" for ep, reason, _ in why),
            retry=any(retry for _, _, retry in why),
        )
    return OpenError(text)


def _why_not_joined(
    endpoint: str, conf: zenoh.Config, config_file: str | None, timeout: float = 2.0
) -> tuple[str, bool]:
    """(why a session could not join ``endpoint``, whether trying again may help), from
    one connection of its own: nothing listening, TLS refused (the router's certificate
    not trusted, or no TLS where the endpoint says tls/ or TLS where it says tcp/), else
    the login (a router that refuses one says nothing to the client but a close)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.split("?")[0].split("#")[0].rpartition(":")
    host = host.strip("[]")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return "Zenoh could not connect", True

    def setting(key: str):
        try:
            return json.loads(conf.get_json(key))
        except (zenoh.ZError, ValueError):
            return None

    try:
        sock = socket.create_connection((host, int(port)), timeout)
    except ConnectionRefusedError:
        return "nothing listens there", True
    except TimeoutError:
        return f"no answer in {timeout:.0f} s", True
    except OSError as exc:
        return f"cannot reach it ({exc.strerror or exc})", True
    ca = setting("transport/link/tls/root_ca_certificate")
    if proto == "tls":
        ctx = ssl.create_default_context()  # the system's CAs too, as Zenoh's client
        if ca:
            ctx.load_verify_locations(ca)
        ctx.check_hostname = setting("transport/link/tls/verify_name_on_connect") is not False
    else:  # does a tcp/ endpoint speak TLS?
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    try:
        with sock, ctx.wrap_socket(sock, server_hostname=host):
            tls = True
    except ssl.SSLCertVerificationError as exc:
        return (
            f"TLS refused: the router's certificate is not trusted ({exc.verify_message}): "
            f"not signed by {ca or 'a CA this session trusts (no root_ca_certificate)'}, "
            f"or not made for {host!r}"
        ), False
    except (ssl.SSLError, OSError) as exc:
        if proto == "tls":
            return f"TLS refused ({exc}): is it a TLS listener?", False
        tls = False  # not TLS: a Zenoh listener that refused the session
    if proto == "tcp" and tls:
        return f"it is a TLS listener: join tls/{addr} with its CA (-c FILE)", False
    user = setting("transport/auth/usrpwd/user")
    where = f"transport/auth/usrpwd in {config_file}" if config_file else "-c FILE"
    if not user:
        after = "TLS handshake" if proto == "tls" else "connection"
        return (
            f"it refused the session after the {after}: authentication refused? It may want "
            f"a user and password, and none is given ({where})"
        ), False
    return (
        f"authentication refused: the router refused user {user!r} (wrong password, or a "
        f"user it does not know: {where})"
    ), False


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


class Subscription:
    """A subscriber of a :class:`Session`; ``close()`` stops its callbacks (samples for it
    then stop coming to this process: a subscriber nobody needs costs nothing)."""

    def __init__(self, session: Session, sub: zenoh.Subscriber) -> None:
        self._session, self._sub = session, sub

    def close(self) -> None:
        if self._sub is None:
            return
        self._session._forget(self._sub)
        self._sub.undeclare()
        self._sub = None


def encoding_of(key: str) -> zenoh.Encoding:
    """What a key's samples are, for any Zenoh client: ``application/json;afm.Alert`` for
    JSON messages, ``application/octet-stream;afm.RawChunk`` for binary frames (the schema
    after the ';' is the message type: ``afm_core/schemas/<it>.json``), the default
    ``zenoh/bytes`` for a key this project does not define."""
    known = keys.schema_of(key)
    if known is None:
        return zenoh.Encoding.ZENOH_BYTES
    schema, binary = known
    base = zenoh.Encoding.APPLICATION_OCTET_STREAM if binary else zenoh.Encoding.APPLICATION_JSON
    return base.with_schema(schema)


def zenoh_config(cfg: TransportConfig) -> zenoh.Config:
    conf = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    # every sample carries its publisher's timestamp (Zenoh's HLC: NTP64 time and the
    # session id), so a client need not trust the payload's t_ns alone
    conf.insert_json5(
        "timestamping/enabled", json.dumps({"router": True, "peer": True, "client": True})
    )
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
        conf = zenoh_config(cfg)
        try:
            self._z = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise _open_error(cfg, conf, exc) from exc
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
        that link only); ``reliable=False`` is best effort with DROP. Every sample carries
        the encoding of what the key holds (:func:`encoding_of`)."""
        if reliable and not block:
            qos = (zenoh.CongestionControl.DROP, zenoh.Reliability.RELIABLE)
        elif reliable:
            qos = (zenoh.CongestionControl.BLOCK, zenoh.Reliability.RELIABLE)
        else:
            qos = (zenoh.CongestionControl.DROP, zenoh.Reliability.BEST_EFFORT)
        pub = self._z.declare_publisher(
            key, congestion_control=qos[0], reliability=qos[1], encoding=encoding_of(key)
        )
        self._declared.append(pub)
        return Publisher(pub, key)

    def subscribe(self, key: str, callback: Callable[[str, bytes], None]) -> Subscription:
        """Call ``callback(key, payload)`` on Zenoh's thread for every sample, until the
        session closes or the returned subscription is closed."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # a callback must never take the session's thread down
                log.exception("subscriber callback on %s failed", key)

        sub = self._z.declare_subscriber(key, on_sample)
        self._declared.append(sub)
        return Subscription(self, sub)

    def _forget(self, declared: object) -> None:
        with contextlib.suppress(ValueError):
            self._declared.remove(declared)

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
                query.reply(key, handler(payload), encoding=encoding_of(key))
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

    def links(self) -> dict[str, str]:
        """This session's links now: ``src->dst`` -> the peer's zid."""
        return {f"{link.src}->{link.dst}": str(link.zid) for link in self._z.info.links()}

    def unread(self) -> dict[str, tuple[int, bool]] | None:
        """Per link of this session (``src->dst``): (bytes sent on it that the far end has
        not read yet, whether the far end could be seen). The bytes are this socket's send
        queue plus, where the far end is a socket on this host, its receive queue; where
        it is not (another host, a link that is not TCP) only what has not reached the
        peer's kernel is known. A link to a peer that takes shared memory is never seen
        to the end: what it read may still hold buffers of this process it has not
        opened (they are invalidated when this session goes). None where the kernel's
        TCP table cannot be read (not Linux).

        Zenoh has no acknowledgement and no flush for a publication: this is the only
        sign that a subscriber's session has taken what was put."""
        try:
            table = _tcp_table()
        except OSError:
            return None
        shm = {str(t.zid) for t in self._z.info.transports() if t.is_shm}
        out = {}
        for link in self._z.info.links():
            src, dst = _sockaddr(str(link.src)), _sockaddr(str(link.dst))
            mine = table.get((src, dst), (0, 0)) if src and dst else (0, 0)
            theirs = table.get((dst, src)) if src and dst else None
            out[f"{link.src}->{link.dst}"] = (
                mine[0] + (theirs[1] if theirs else 0),
                theirs is not None and str(link.zid) not in shm,
            )
        return out

    def drain(
        self,
        timeout: float,
        quiet: float = 0.2,
        interval: float = 0.01,
        since: dict[str, str] | None = None,
    ) -> Drain | None:
        """Wait (up to ``timeout`` s) until the far ends of this session's links have read
        everything sent on them, and nothing more came for ``quiet`` s (Zenoh's own queue
        empties into the sockets meanwhile). Call it after the last put and before
        ``close()``: closing with data in flight loses it at the subscriber (its unread
        bytes go with the reset of the closed link, and shared-memory buffers with the
        session that owned them). ``since``: the links (``links()``) there were when the
        puts began; a peer whose link among them is gone by the end is counted lost, as
        is a peer left with no link at all (Zenoh drops the link of a put blocked for
        5 s, and puts after that can still see a match and go nowhere). None where it
        cannot be seen (``unread``)."""
        deadline = time.monotonic() + timeout
        calm_since: float | None = None
        last: dict[str, tuple[int, bool]] = {}
        lost = 0
        while True:
            now_unread = self.unread()
            if now_unread is None:
                return None
            # a link that closed while it still held data took that data with it
            lost += sum(n for name, (n, _) in last.items() if name not in now_unread)
            last = now_unread
            pending = sum(n for n, _ in last.values())
            now = time.monotonic()
            if pending:
                calm_since = None
            elif calm_since is None:
                calm_since = now
            calm = calm_since is not None and now - calm_since >= quiet
            if calm or now >= deadline:
                linked = {str(link.zid) for link in self._z.info.links()}
                cut = {zid for name, zid in (since or {}).items() if name not in last}
                cut |= {str(t.zid) for t in self._z.info.transports()} - linked
                return Drain(
                    drained=calm and not lost and not cut,
                    unread_bytes=pending + lost,
                    unseen_links=sum(not seen for _, seen in last.values()),
                    peers_lost=len(cut),
                )
            time.sleep(interval)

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


@dataclass(frozen=True)
class Drain:
    """What ``Session.drain`` saw last."""

    #: every link's far end read everything, the links stayed quiet, and none closed
    drained: bool
    #: sent and not read by the far ends when the wait ended (a link that closed with data
    #: still in it counted too)
    unread_bytes: int
    #: links whose far end this host cannot see (another host: delivery known up to the
    #: peer's kernel) or that carry shared memory (known up to the peer's socket)
    unseen_links: int
    #: peers whose link of ``since`` closed, or left with no link: what those links held
    #: is lost, and not in ``unread_bytes``
    peers_lost: int = 0


def _plain(ip: ipaddress.IPv4Address | ipaddress.IPv6Address):
    """An IPv4-mapped IPv6 address (a dual-stack socket's view) as the IPv4 one."""
    return getattr(ip, "ipv4_mapped", None) or ip


def _sockaddr(locator: str):
    """(address, port) of a TCP-based Zenoh locator ("tcp/127.0.0.1:7447",
    "tls/[::1]:7447?..."); None for anything else."""
    proto, _, addr = locator.partition("/")
    if proto not in ("tcp", "tls", "ws"):
        return None
    host, _, port = addr.split("?")[0].split("#")[0].rpartition(":")
    try:
        return _plain(ipaddress.ip_address(host.strip("[]"))), int(port)
    except ValueError:
        return None


def _proc_addr(text: str):
    """/proc/net/tcp's "0100007F:1D27": each 32-bit word of the address in host order."""
    hexip, hexport = text.split(":")
    raw = bytes.fromhex(hexip)
    words = (int.from_bytes(raw[i : i + 4], "big") for i in range(0, len(raw), 4))
    packed = b"".join(struct.pack("=I", w) for w in words)
    return _plain(ipaddress.ip_address(packed)), int(hexport, 16)


def _tcp_table() -> dict[tuple, tuple[int, int]]:
    """(local, remote) -> (send queue, receive queue) of every established TCP socket of
    this host's network namespace. OSError where there is no /proc/net/tcp."""
    table = {}
    found = False
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            f = open(name)  # noqa: SIM115 (closed just below)
        except FileNotFoundError:
            continue
        found = True
        with f:
            next(f)  # the header
            for line in f:
                p = line.split()
                if p[3] != "01":  # TCP_ESTABLISHED
                    continue
                tx, rx = (int(x, 16) for x in p[4].split(":"))
                table[(_proc_addr(p[1]), _proc_addr(p[2]))] = (tx, rx)
    if not found:
        raise OSError("no /proc/net/tcp")
    return table
