"""Scale-out through a router: `afm router`, services in client mode, the link cut.

Everything here runs as plain processes on loopback; the namespace test also puts the
emulator and the featurizer in two network namespaces joined only through the router.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest

from afm_core import keys, pipeline
from afm_core.transport import TransportConfig, free_endpoint
from tests import helpers
from tests.helpers import Tap

PY = sys.executable
#: a slow, paced stream (25 MS/s, 380 chunks/s) that two shared cores keep up with; raw
#: never blocks the source, so a link that cannot take a chunk in time (rare here) loses
#: it, counted: the tests count a fault's gaps from the count before it
STREAM = [
    "--pace",
    "realtime",
    "--sample-rate",
    "25e6",
    "--chunk",
    "65536",
    "--start-hz",
    "165000",
    "--stop-hz",
    "167000",
    "--step-hz",
    "500",
    "--dwell",
    "0.5",
    "--repeats",
    "0",
    "-q",
]
UP_S = 120  # start-up under load (imports, numba, the sweep table) has taken 25 s here


def free_port() -> int:
    return int(free_endpoint().rsplit(":", 1)[1])


def wait_port(host: str, port: int, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection((host, port), 0.2).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listening on {host}:{port} after {timeout} s")


def spawn(cmd: list[str], prefix: list[str] = ()) -> subprocess.Popen:
    return helpers.spawn([*prefix, *cmd], stdout=subprocess.DEVNULL)


def router_cmd(*listen: str) -> list[str]:
    return [PY, "-m", "services.router", *(a for ep in listen for a in ("-l", ep))]


def client_cmds(endpoint: str) -> dict[str, list[str]]:
    c = ["-m", "client", "-e", endpoint, "--log-level", "WARNING"]
    return {
        "fpga_sim": [PY, "-m", pipeline.FPGA_SIM.module, *c, *STREAM],
        "featurizer": [PY, "-m", pipeline.FEATURIZER.module, *c, "--thin", "10"],
    }


def stop_all(procs: dict[str, subprocess.Popen]) -> dict[str, int]:
    codes = {}
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for name, p in procs.items():
        try:
            codes[name] = p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[name] = p.wait()
    return codes


def errors(procs: dict[str, subprocess.Popen]) -> str:
    out = []
    for n, p in procs.items():
        out.append(f"--- {n}\n{helpers.log_of(p)[-3000:]}")
    return "\n".join(out)


def watch(endpoint: str) -> Tap:
    """A client-mode test session: counts windows, keeps the Status of each service."""
    cfg = TransportConfig(mode="client", connect=[endpoint])
    return Tap(cfg, keys.WINDOWS, "status/*", latest_only=[keys.WINDOWS])


def flowing(w: Tap, timeout: float, where: str) -> None:
    """Windows arrive and keep arriving (two reads 1 s apart, both growing)."""
    w.wait(lambda s: s.count(keys.WINDOWS) > 0, timeout, f"windows {where}")
    n = w.count(keys.WINDOWS)
    w.wait(lambda s: s.count(keys.WINDOWS) > n + 10, 30, f"windows still coming {where}")


@pytest.mark.slow
def test_clients_through_router_survive_a_router_restart() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs = {"router": spawn(router_cmd(ep))}
    watcher = None
    try:
        wait_port("127.0.0.1", port)
        for name, cmd in client_cmds(ep).items():
            procs[name] = spawn(cmd)
        watcher = watch(ep)
        up = {"fpga_sim", "featurizer", "router"}
        watcher.wait(
            lambda s: all(s.status(n) for n in up), UP_S, "services up", lambda: errors(procs)
        )
        # the router sees its three clients (the two services and this test)
        watcher.wait(
            lambda s: s.status("router").gauges.get("clients", 0) >= 3,
            10,
            "the router's three clients",
            lambda: watcher.status("router"),
        )
        flowing(watcher, 60, "through the router")
        # raw never blocks the source: a chunk a link could not take in time is already a
        # counted gap; the fault's own are counted from here
        g0, l0 = (
            watcher.counter("featurizer", "gaps"),
            watcher.counter("featurizer", "samples_lost"),
        )

        # the link cut: the router dies (SIGKILL: no goodbye) and is away for 5 s
        procs["router"].kill()
        procs["router"].wait()
        time.sleep(5.0)
        during = watcher.count(keys.WINDOWS)
        procs["router"] = spawn(router_cmd(ep))  # the same port
        wait_port("127.0.0.1", port)
        # every client reconnects by itself; the featurizer counts the hole in the stream
        watcher.wait(lambda s: s.count("status/router") > 0, 30, "the router's status")
        watcher.wait(
            lambda s: s.counter("featurizer", "gaps") >= g0 + 1,
            60,
            "the featurizer's gap",
            lambda: errors(procs),
        )
        assert watcher.counter("featurizer", "samples_lost") > l0
        watcher.wait(lambda s: s.count(keys.WINDOWS) > during + 50, 60, "50 more windows")
        for name in ("fpga_sim", "featurizer"):
            assert procs[name].poll() is None, (name, errors(procs))
    finally:
        if watcher:
            watcher.close()
        codes = stop_all(procs)
    assert codes == {"router": 0, "fpga_sim": 0, "featurizer": 0}, errors(procs)


# --- the featurizer's link cut, on a relay between it and the router ----------------------


class LinkRelay:
    """A TCP relay standing for the featurizer's network link to the router. ``down()``:
    every connection reset and new ones refused (the cable pulled, the switch port dead);
    ``stall()``: bytes stop moving but connections stay (a link that drops everything
    silently); ``up()``: as before."""

    def __init__(self, target_port: int) -> None:
        self.target = target_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.linked = threading.Event()
        self.linked.set()
        self.moving = threading.Event()
        self.moving.set()
        self.lock = threading.Lock()
        self.conns: list[socket.socket] = []
        self.accepted = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.listener.accept()
            except OSError:
                return  # closed
            if not self.linked.is_set():
                c.close()
                continue
            try:
                u = socket.create_connection(("127.0.0.1", self.target), 2)
            except OSError:
                c.close()
                continue
            with self.lock:
                self.conns += [c, u]
                self.accepted += 1
            for a, b in ((c, u), (u, c)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                self.moving.wait()
                data = src.recv(1 << 16)
                if not data:
                    break
                self.moving.wait()
                dst.sendall(data)
        except OSError:
            pass  # the other direction closed it, or down() did
        finally:
            src.close()
            dst.close()

    def down(self) -> None:
        self.linked.clear()
        with self.lock:
            conns, self.conns = self.conns, []
        linger_0 = struct.pack("ii", 1, 0)  # no lingering: what is in flight is gone
        for c in conns:
            with contextlib.suppress(OSError):  # already closed by its pump
                c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, linger_0)
                c.shutdown(socket.SHUT_RDWR)  # wakes the pump blocked in recv
            c.close()

    def stall(self) -> None:
        self.moving.clear()

    def up(self) -> None:
        self.moving.set()
        self.linked.set()

    def close(self) -> None:
        self.listener.close()
        self.down()


@pytest.mark.slow
def test_featurizer_link_down_5_s_reconnects_and_counts_the_lost_windows() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs = {"router": spawn(router_cmd(ep))}
    watcher = relay = None
    try:
        wait_port("127.0.0.1", port)
        relay = LinkRelay(port)
        cmds = client_cmds(ep)
        procs["fpga_sim"] = spawn(cmds["fpga_sim"])
        feat = cmds["featurizer"]
        feat[feat.index(ep)] = f"tcp/127.0.0.1:{relay.port}"  # its link runs through the relay
        procs["featurizer"] = spawn(feat)
        watcher = watch(ep)
        watcher.wait(
            lambda s: s.status("fpga_sim") and s.status("featurizer"),
            UP_S,
            "services up",
            lambda: errors(procs),
        )
        flowing(watcher, 60, "through the relay")
        # a chunk the link could not take in time is already a counted gap (raw never
        # blocks the source): the fault's own are counted from here
        before = {
            name: watcher.counter("featurizer", name)
            for name in ("gaps", "samples_lost", "periods_lost", "windows_lost")
        }

        # the link down for 5 s: the featurizer's connection reset, reconnects refused
        relay.down()
        time.sleep(5.0)
        during = watcher.count(keys.WINDOWS)
        relay.up()
        watcher.wait(
            lambda s: s.counter("featurizer", "gaps") >= before["gaps"] + 1,
            60,
            "the featurizer's gap",
            lambda: errors(procs),
        )
        assert relay.accepted >= 2, "the featurizer did not reconnect"
        for name in ("samples_lost", "periods_lost", "windows_lost"):
            assert watcher.counter("featurizer", name) > before[name], (
                name,
                watcher.status("featurizer"),
            )
        watcher.wait(lambda s: s.count(keys.WINDOWS) > during + 50, 60, "50 more windows")

        # a stalled link for 5 s (nothing moves, nothing is reset): it resumes by itself,
        # and whatever it cost is counted
        gaps, lost = (
            watcher.counter("featurizer", "gaps"),
            watcher.counter("featurizer", "samples_lost"),
        )
        relay.stall()
        time.sleep(5.0)
        relay.up()
        n = watcher.count(keys.WINDOWS)
        watcher.wait(
            lambda s: s.count(keys.WINDOWS) > n + 50, 60, "50 more windows", lambda: errors(procs)
        )
        if watcher.counter("featurizer", "gaps") > gaps:
            assert watcher.counter("featurizer", "samples_lost") > lost
        for name in ("fpga_sim", "featurizer"):
            assert procs[name].poll() is None, (name, errors(procs))
    finally:
        if watcher:
            watcher.close()
        if relay:
            relay.close()
        codes = stop_all(procs)
    assert codes == {"router": 0, "fpga_sim": 0, "featurizer": 0}, errors(procs)


# --- two network namespaces, joined through the router on two veth pairs -----------------


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


@pytest.fixture
def namespaces():
    """(ns_a, ns_b): the emulator's and the featurizer's network namespaces, each with a
    veth pair to this (root) namespace: 10.77.1.1 <-> ns_a 10.77.1.2,
    10.77.2.1 <-> ns_b 10.77.2.2. Skips where the machine refuses namespaces."""
    if shutil.which("ip") is None:
        pytest.skip("network namespaces: the ip command (iproute2) is not installed")
    if os.geteuid() != 0:
        pytest.skip("network namespaces: `ip netns add` needs root")
    tag = f"{os.getpid() % 100000}"
    made: list[str] = []
    try:
        for i, ns in ((1, f"mwa{tag}"), (2, f"mwb{tag}")):
            r = _ip("netns", "add", ns)
            if r.returncode:
                pytest.skip(f"network namespaces refused: ip netns add: {r.stderr.strip()}")
            made.append(ns)
            host, peer = f"mwh{i}{tag}", f"mwp{i}{tag}"
            steps = [
                ("link", "add", host, "type", "veth", "peer", "name", peer),
                ("link", "set", peer, "netns", ns),
                ("addr", "add", f"10.77.{i}.1/24", "dev", host),
                ("link", "set", host, "up"),
                ("-n", ns, "addr", "add", f"10.77.{i}.2/24", "dev", peer),
                ("-n", ns, "link", "set", peer, "up"),
                ("-n", ns, "link", "set", "lo", "up"),
            ]
            for step in steps:
                r = _ip(*step)
                if r.returncode:
                    pytest.skip(f"veth refused: ip {' '.join(step)}: {r.stderr.strip()}")
        yield made[0], made[1]
    finally:
        for ns in made:  # deleting a namespace deletes its veth end, and so the pair
            _ip("netns", "del", ns)


@pytest.mark.slow
def test_emulator_and_featurizer_in_two_namespaces_through_a_router(namespaces) -> None:
    ns_a, ns_b = namespaces
    port = free_port()
    lo = f"tcp/127.0.0.1:{port}"
    procs = {"router": spawn(router_cmd(lo, f"tcp/10.77.1.1:{port}", f"tcp/10.77.2.1:{port}"))}
    watcher = None
    try:
        wait_port("127.0.0.1", port)
        fpga = client_cmds(f"tcp/10.77.1.1:{port}")["fpga_sim"]
        feat = client_cmds(f"tcp/10.77.2.1:{port}")["featurizer"]
        procs["fpga_sim"] = spawn(fpga, ["ip", "netns", "exec", ns_a])
        procs["featurizer"] = spawn(feat, ["ip", "netns", "exec", ns_b])
        watcher = watch(lo)
        up = {"fpga_sim", "featurizer"}
        watcher.wait(
            lambda s: all(s.status(n) for n in up), UP_S, "services up", lambda: errors(procs)
        )
        flowing(watcher, 60, "across the namespaces")
        watcher.wait(lambda s: s.counter("featurizer", "chunks_ok"), 10, "chunks_ok")
    finally:
        if watcher:
            watcher.close()
        codes = stop_all(procs)
    assert codes == {"router": 0, "fpga_sim": 0, "featurizer": 0}, errors(procs)
