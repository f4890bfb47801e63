"""A secured network: TLS on the router, user/password identities, access rules.

Allowed and denied paths, each proved on a live router with the files `afm secure init`
writes: the instrument identity does everything on afm/**; the controller receives alerts
and status and may ask the read-only state, nothing else, and what it publishes or asks
otherwise reaches nobody; the operator (afm hold) also receives modes and periods and
asks the drive, which the controller cannot, and its control query reaches nobody; a
session without the CA, without a user, or with a wrong password is refused, and told
why (Zenoh itself says only "Unable to connect"); the router logs each refusal at its
default level.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from afm_core import keys
from afm_core import messages as m
from afm_core.security import init_secure_dir
from afm_core.transport import OpenError, Session, TransportConfig, TransportError, free_endpoint
from tests.helpers import Tap, log_of, poll, spawn

INSTRUMENT = "sim0"


@pytest.fixture
def secured(tmp_path):
    """(secure dir, port, client factory) around a TLS router made from router.json5."""
    sd = init_secure_dir(tmp_path / "net")
    port = int(free_endpoint().rsplit(":", 1)[1])
    router = Session(
        TransportConfig(
            mode="router",
            listen=[f"tls/127.0.0.1:{port}"],
            config_file=str(sd.router_config),
            shm_pool_mib=None,
        )
    )
    opened: list[Session] = []

    def client(config: str | Path | None, endpoint: str | None = None) -> Session:
        s = Session(
            TransportConfig(
                mode="client",
                connect=[endpoint or f"tls/localhost:{port}"],
                config_file=str(config) if config else None,
            )
        )
        opened.append(s)
        return s

    try:
        yield sd, port, client
    finally:
        for s in opened:
            s.close()
        router.close()


def test_controller_reads_alerts_and_status_and_can_do_nothing_else(secured) -> None:
    sd, _, client = secured
    inst_a = client(sd.client_config("instrument"))  # the publishing services
    inst_b = client(sd.client_config("instrument"))  # a consuming service
    ctl = client(sd.client_config("controller"))
    names = ("alerts", "status/featurizer", "raw", "periods", "windows", "modes", "control")
    to_ctl = Tap(ctl, *names, instrument=INSTRUMENT)
    to_b = Tap(inst_b, instrument=INSTRUMENT)
    to_a = Tap(inst_a, instrument=INSTRUMENT)
    inst_a.queryable(keys.key(INSTRUMENT, keys.CONTROL), lambda _: b'{"state": "running"}')
    inst_a.queryable(keys.key(INSTRUMENT, keys.STATE), lambda _: b'{"state": "read only"}')

    pubs = {n: inst_a.publisher(keys.key(INSTRUMENT, n)) for n in names[:-1]}
    ctl_pubs = {n: ctl.publisher(keys.key(INSTRUMENT, n)) for n in ("raw", "periods", "alerts")}

    # allowed: the instrument's samples reach the other instrument session and, for alerts
    # and status only, the controller (published until the links and routes are up)
    def published_and_read(inbox: Tap) -> bool:
        for p in pubs.values():
            p.put(b"a")
        return {"alerts", "status/featurizer"} <= inbox.names()

    to_ctl.wait(published_and_read, 20, "alerts and status at the controller")
    to_b.wait(lambda s: set(names[:-1]) <= s.names(), 20, "every name at the instrument")
    # allowed: an instrument session's state query is answered
    assert inst_b.query(keys.key(INSTRUMENT, keys.CONTROL), b"{}", timeout=5) == [
        b'{"state": "running"}'
    ]

    # allowed: the controller asks the read-only state
    assert ctl.query(keys.key(INSTRUMENT, keys.STATE), b"", timeout=5) == [
        b'{"state": "read only"}'
    ]
    # denied: whatever the controller publishes or asks reaches no instrument session
    for p in ctl_pubs.values():
        p.put(b"forged by the controller")
    assert ctl.query(keys.key(INSTRUMENT, keys.CONTROL), b'{"command": "stop"}', timeout=3) == []
    for p in pubs.values():  # a last round from the instrument: the links are still up
        p.put(b"z")
    to_b.wait(lambda s: b"z" in s.payloads("raw"), 20, "the last round")
    time.sleep(0.5)
    for inbox in (to_b, to_a):
        got = {n: inbox.payloads(n) for n in inbox.names()}
        assert all(b"forged by the controller" not in inbox.payloads(n) for n in names), got
    # denied: the controller received none of raw, periods, windows, modes (the only
    # samples of those names it holds are its own, delivered inside its own session)
    for n in ("raw", "periods", "windows", "modes"):
        assert set(to_ctl.payloads(n)) <= {b"forged by the controller"}, (n, to_ctl.payloads(n))
    assert to_ctl.payloads("alerts").count(b"z") == 1


def test_operator_asks_the_drive_and_reads_modes_the_controller_cannot(secured) -> None:
    sd, _, client = secured
    inst = client(sd.client_config("instrument"))
    ctl = client(sd.client_config("controller"))
    op = client(sd.client_config("operator"))
    asked: dict[str, list[bytes]] = {keys.DRIVE: [], keys.CONTROL: []}

    def answer(name: str):
        def handler(payload: bytes) -> bytes:
            asked[name].append(payload)
            return b'{"drive_hz": 166000.0}' if name == keys.DRIVE else b'{"state": "running"}'

        return handler

    for name in asked:
        inst.queryable(keys.key(INSTRUMENT, name), answer(name))
    names = ("modes", "periods", "alerts", "raw", "windows")
    to_op = Tap(op, *names, instrument=INSTRUMENT)
    to_ctl = Tap(ctl, *names, instrument=INSTRUMENT)
    to_inst = Tap(inst, "raw", instrument=INSTRUMENT)
    pubs = {n: inst.publisher(keys.key(INSTRUMENT, n)) for n in names}
    op_raw = op.publisher(keys.key(INSTRUMENT, keys.RAW))
    op_status = op.publisher(keys.status(INSTRUMENT, "hold"))
    op_other = op.publisher(keys.status(INSTRUMENT, "fpga_sim"))
    statuses = Tap(inst, f"{keys.STATUS}/*", instrument=INSTRUMENT)

    def published_and_read(inbox: Tap) -> bool:
        for pub in pubs.values():
            pub.put(b"a")
        return {"modes", "periods", "alerts"} <= inbox.names()

    # allowed: the operator receives modes, periods and alerts, and its drive query is answered
    to_op.wait(published_and_read, 20, "modes, periods and alerts at the operator")
    drive = keys.key(INSTRUMENT, keys.DRIVE)
    assert op.query(drive, b'{"drive_hz": 166000.0}', timeout=5) == [b'{"drive_hz": 166000.0}']
    assert asked[keys.DRIVE] == [b'{"drive_hz": 166000.0}']
    # denied: the controller's drive query and the operator's commands reach no queryable
    assert ctl.query(drive, b'{"drive_hz": 1.0}', timeout=3) == []
    assert op.query(keys.key(INSTRUMENT, keys.CONTROL), b'{"command": "stop"}', timeout=3) == []
    op_raw.put(b"forged by the operator")

    def beat(t: Tap) -> bool:
        op_other.put(b"forged status")
        op_status.put(b"hold beats")
        return t.count("status/hold") > 0

    # allowed: afm hold's own status beat reaches the instrument (fpga_sim waits for it);
    # denied: another service's status key
    statuses.wait(beat, 20, "the operator's status/hold at the instrument")
    for pub in pubs.values():  # a last round: the links are still up
        pub.put(b"z")
    to_op.wait(lambda t: b"z" in t.payloads("modes"), 20, "the last round at the operator")
    to_inst.wait(lambda t: b"z" in t.payloads("raw"), 20, "the last round at the instrument")
    to_ctl.wait(lambda t: b"z" in t.payloads("alerts"), 20, "the last round at the controller")
    time.sleep(0.5)
    assert asked == {keys.DRIVE: [b'{"drive_hz": 166000.0}'], keys.CONTROL: []}
    assert b"forged by the operator" not in to_inst.payloads("raw")
    assert statuses.payloads("status/fpga_sim") == []  # another service's status: denied
    # denied: the operator received no raw data or windows (but its own), the controller
    # no modes or periods
    assert set(to_op.payloads("raw")) <= {b"forged by the operator"}
    assert to_op.payloads("windows") == []
    assert to_ctl.payloads("modes") == [] and to_ctl.payloads("periods") == []


def _variant(sd, tmp_path: Path, name: str, edit) -> Path:
    cfg = json.loads(sd.client_config("controller").read_text())
    edit(cfg)
    path = tmp_path / f"{name}.json5"
    path.write_text(json.dumps(cfg))
    return path


def test_sessions_without_the_right_credentials_are_refused(secured, tmp_path) -> None:
    sd, port, client = secured

    def no_user(c):
        del c["transport"]["auth"]

    def wrong_password(c):
        c["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"

    def unknown_user(c):
        c["transport"]["auth"]["usrpwd"]["user"] = "mallory"

    def no_ca(c):
        del c["transport"]["link"]

    # each refusal, and the cause its error names
    refused = {
        "no user": (_variant(sd, tmp_path, "no-user", no_user), "none is given"),
        "wrong password": (
            _variant(sd, tmp_path, "wrong", wrong_password),
            "authentication refused: the router refused user 'controller'",
        ),
        "unknown user": (
            _variant(sd, tmp_path, "unknown", unknown_user),
            "authentication refused: the router refused user 'mallory'",
        ),
        "the CA not trusted": (
            _variant(sd, tmp_path, "no-ca", no_ca),
            "TLS refused: the router's certificate is not trusted",
        ),
    }
    for why, (cfg, said) in refused.items():
        with pytest.raises(OpenError) as exc:
            client(cfg)
            pytest.fail(f"a session with {why} was let in")
        assert str(exc.value).startswith(f"cannot join tls/localhost:{port}: "), exc.value
        assert said in str(exc.value) and not exc.value.retry, (why, str(exc.value))
        assert isinstance(exc.value, TransportError)  # what callers caught before
    with pytest.raises(OpenError, match="it is a TLS listener: join tls/"):  # plain tcp
        client(None, f"tcp/127.0.0.1:{port}")
    assert client(sd.client_config("controller")).zid  # the real file still works


def test_a_session_with_nothing_to_join_says_so_and_may_retry(tmp_path) -> None:
    sd = init_secure_dir(tmp_path / "net")
    ep = f"tls/localhost:{free_endpoint().rsplit(':', 1)[1]}"
    cfg = TransportConfig(
        mode="client", connect=[ep], config_file=str(sd.client_config("controller"))
    )
    with pytest.raises(OpenError) as exc:
        Session(cfg)
    assert str(exc.value) == f"cannot join {ep}: nothing listens there" and exc.value.retry


def test_a_service_refused_its_login_says_why_in_one_line(secured, tmp_path) -> None:
    """The client's side of a refused login: one line naming the endpoint and the
    cause, exit 2 (a configuration: `afm up` does not restart it), no traceback."""
    sd, port, _ = secured

    def wrong_password(c):
        c["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"

    cfg = _variant(sd, tmp_path, "wrong", wrong_password)
    ep = f"tls/localhost:{port}"
    out = subprocess.run(
        [sys.executable, "-m", "services.alerts", "-m", "client", "-e", ep, "-c", str(cfg)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out.stderr
    assert out.stderr.splitlines() == [
        f"alerts: error: cannot join {ep}: authentication refused: the router refused user "
        f"'controller' (wrong password, or a user it does not know: transport/auth/usrpwd "
        f"in {cfg})"
    ], out.stderr


def test_router_logs_refused_sessions_at_its_default_level(tmp_path) -> None:
    """`afm router` at its default level (INFO) logs each refused session: Zenoh says
    so only in its own log (a wrong password at DEBUG), which was off."""
    sd = init_secure_dir(tmp_path / "net")
    port = int(free_endpoint().rsplit(":", 1)[1])
    listen = ["-l", f"tls/127.0.0.1:{port}", "-c", str(sd.router_config)]
    router = spawn(
        [sys.executable, "-m", "services.router", *listen],
        stdout=subprocess.DEVNULL,  # Zenoh's log goes with the router's own, to stderr
    )
    try:
        assert poll(lambda: "listening on" in log_of(router), 60), log_of(router)

        def wrong_password(c):
            c["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"

        def no_ca(c):
            del c["transport"]["link"]

        seen = {
            "Invalid password": _variant(sd, tmp_path, "wrong", wrong_password),
            "UnknownCA": _variant(sd, tmp_path, "no-ca", no_ca),
        }
        for said, cfg in seen.items():
            with pytest.raises(OpenError):
                Session(
                    TransportConfig(
                        mode="client", connect=[f"tls/localhost:{port}"], config_file=str(cfg)
                    )
                )
            assert poll(lambda said=said: said in log_of(router), 10), (
                f"the router did not log {said!r} in 10 s: {log_of(router)[-2000:]}"
            )
    finally:
        router.send_signal(signal.SIGINT)
        try:
            router.wait(30)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()
    assert router.returncode == 0, log_of(router)[-2000:]
    assert "Traceback" not in log_of(router)


@pytest.mark.slow
def test_afm_up_secure_runs_the_pipeline_for_a_read_only_controller(tmp_path) -> None:
    """`afm up --secure DIR`: makes DIR, runs every service as a TLS client of its own
    router; a controller gets every service's status and no raw data."""
    port = int(free_endpoint().rsplit(":", 1)[1])
    net = tmp_path / "net"
    log = open(tmp_path / "up.err", "w+")  # noqa: SIM115 (a file: a pipe could fill and block)
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--secure", str(net), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=log,
        text=True,
    )
    sessions: list[Session] = []
    try:
        deadline = time.monotonic() + 60
        while not (net / "controller.json5").is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert (net / "controller.json5").is_file(), "afm up --secure made no secured network"
        assert oct((net / "users.txt").stat().st_mode & 0o777) == "0o600"
        ep = f"tls/localhost:{port}"

        def join(role: str) -> Session:
            cfg = str(net / f"{role}.json5")
            for _ in range(600):  # the router is still starting
                try:
                    s = Session(TransportConfig(mode="client", connect=[ep], config_file=cfg))
                    sessions.append(s)
                    return s
                except TransportError:
                    time.sleep(0.1)
            raise AssertionError(f"the {role} never joined {ep}")

        ctl, inst = join("controller"), join("instrument")
        to_ctl = Tap(ctl, "status/*", keys.RAW, instrument=INSTRUMENT)
        to_inst = Tap(inst, keys.RAW, instrument=INSTRUMENT)
        services = {"status/fpga_sim", "status/featurizer", "status/router"}
        to_ctl.wait(lambda s: services <= s.names(), 120, "every status", proc.poll)
        to_inst.wait(lambda s: bool(s.payloads("raw")), 60, "raw at the instrument")
        st = m.decode(to_ctl.payloads("status/featurizer")[-1], expect=m.Status).msg
        assert st.service == "featurizer"
        assert to_ctl.payloads("raw") == [], "the controller received raw data"
        from afm_core.client import AlertClient

        client = AlertClient(ctl)  # the controller's API on its own session
        # 30 s: once, in a loaded full run, the first query through the TLS router got no
        # reply within 10 s (passes in 17 s alone); what delayed it is not known
        assert client.state(timeout=30).state == "running"
        client.close()
        ctl_control = ctl.query(keys.key(INSTRUMENT, keys.CONTROL), b'{"command": "stop"}', 3)
        assert ctl_control == [], "a controller's command reached the instrument"
        assert inst.query(keys.key(INSTRUMENT, keys.CONTROL), b'{"command": "state"}', 10)
    finally:
        for s in sessions:
            s.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    log.seek(0)
    err = log.read()
    assert proc.returncode == 0, err[-3000:]
    assert not re.search(r"Traceback", err), err[-3000:]
    assert os.path.isfile(net / "router.json5")
