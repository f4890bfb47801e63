"""`afm secure init`: the files, their modes, the certificate chain, the access rules."""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess
import sys

import pytest

from afm_core import keys
from afm_core.security import ROLES, SecureDir, access_rules, init_secure_dir


def test_init_writes_every_file_with_secrets_private(tmp_path) -> None:
    sd = init_secure_dir(tmp_path / "net", hosts=("localhost", "10.0.0.7", "zenohd"))
    assert sd.exists()
    secret = ["ca-key.pem", "router-key.pem", "users.txt", "router.json5"]
    secret += [f"{r}.json5" for r in ROLES]
    for name in secret:
        assert stat.S_IMODE((sd.path / name).stat().st_mode) == 0o600, name
    assert stat.S_IMODE(sd.path.stat().st_mode) == 0o700
    users = dict(line.split(":", 1) for line in (sd.path / "users.txt").read_text().split())
    assert set(users) == set(ROLES)
    for role in ROLES:  # each client file carries its own user and that user's password
        auth = json.loads(sd.client_config(role).read_text())["transport"]["auth"]["usrpwd"]
        assert auth == {"user": role, "password": users[role]}
    assert len(set(users.values())) == len(ROLES)  # a password of its own each
    assert all(len(users[r]) >= 32 for r in ROLES)


def test_router_certificate_is_signed_by_the_ca_for_the_given_hosts(tmp_path) -> None:
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    sd = init_secure_dir(tmp_path / "net", hosts=("localhost", "10.0.0.7", "zenohd"))
    ca = x509.load_pem_x509_certificate(sd.ca.read_bytes())
    cert = x509.load_pem_x509_certificate((sd.path / "router.pem").read_bytes())
    ca.public_key().verify(
        cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm)
    )
    assert cert.issuer == ca.subject
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "zenohd"}
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("10.0.0.7")]
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca


def test_init_refuses_to_overwrite_unless_forced(tmp_path) -> None:
    sd = init_secure_dir(tmp_path / "net")
    before = (sd.path / "users.txt").read_text()
    with pytest.raises(FileExistsError):
        init_secure_dir(sd.path)
    assert (sd.path / "users.txt").read_text() == before
    init_secure_dir(sd.path, force=True)
    assert (sd.path / "users.txt").read_text() != before
    # a network made before the operator role: its passwords are in use, kept too
    before = (sd.path / "users.txt").read_text()
    sd.client_config("operator").unlink()
    with pytest.raises(FileExistsError, match="part of a secured network, without operator"):
        init_secure_dir(sd.path)
    assert (sd.path / "users.txt").read_text() == before
    with pytest.raises(ValueError, match="host"):
        init_secure_dir(tmp_path / "other", hosts=())


def test_controller_rules_read_only_alerts_and_status() -> None:
    acl = access_rules()
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    policy = {p["id"]: p for p in acl["policies"]}["controller"]
    granted = [rules[r] for r in policy["rules"]]
    reads = {f"{keys.PREFIX}/*/{keys.ALERTS}", f"{keys.PREFIX}/*/{keys.STATUS}/**"}
    state = {f"{keys.PREFIX}/*/{keys.STATE}"}

    def allowed(flow: str, keys_: set[str]) -> set[str]:
        return {
            msg
            for r in granted
            if flow in r["flows"] and set(r["key_exprs"]) == keys_
            for msg in r["messages"]
        }

    assert all(r["permission"] == "allow" for r in granted)
    assert all(set(r["key_exprs"]) in (reads, state) for r in granted)
    # alerts and status: subscriptions in, samples out; state: a query in, its reply out
    assert allowed("ingress", reads) == {"declare_subscriber"}
    assert allowed("egress", reads) == {"put", "delete"}
    assert allowed("ingress", state) == {"query"}
    assert allowed("egress", state) == {"reply"}


def _grants(role: str) -> set[tuple[str, str, str]]:
    """(flow, message, key expression) that ``role``'s policy allows."""
    acl = access_rules()
    rules = {r["id"]: r for r in acl["rules"]}
    (policy,) = [p for p in acl["policies"] if p["subjects"] == [role]]
    subject = {s["id"]: s for s in acl["subjects"]}[role]
    assert subject["usernames"] == [role]
    out = set()
    for r in map(rules.__getitem__, policy["rules"]):
        assert r["permission"] == "allow"
        out |= {(f, m, k) for f in r["flows"] for m in r["messages"] for k in r["key_exprs"]}
    return out


def test_operator_rules_add_modes_periods_and_drive_to_the_controllers() -> None:
    p = keys.PREFIX
    drive, control = f"{p}/*/{keys.DRIVE}", f"{p}/*/{keys.CONTROL}"
    hold = {f"{p}/*/{keys.MODES}", f"{p}/*/{keys.PERIODS}"}
    status = f"{p}/*/{keys.STATUS}/**"
    own_status = f"{p}/*/{keys.STATUS}/hold"
    extra = {("ingress", "declare_subscriber", k) for k in hold}
    extra |= {("egress", m, k) for k in hold for m in ("put", "delete")}
    extra |= {("ingress", "query", drive), ("egress", "reply", drive)}
    # afm hold beats on its own status key (and learns who subscribes to it)
    extra |= {("ingress", "put", own_status)}
    extra |= {
        ("egress", "declare_subscriber", k)
        for k in (own_status, f"{p}/*/{keys.STATUS}/*", f"{p}/*/{keys.STATUS}/**")
    }
    controller, operator = _grants("controller"), _grants("operator")
    assert operator == controller | extra
    assert not controller & extra  # the controller reads no modes or periods, asks no drive
    assert all(k != drive for _, _, k in controller)
    for g in (controller, operator):  # neither commands, answers, or reads **
        read = {k for f, m, k in g if m in ("put", "delete") and f == "egress"}
        assert control not in {k for _, _, k in g} and {k for k in read if "**" in k} == {status}
    assert {m for f, m, _ in controller if f == "ingress"} == {"declare_subscriber", "query"}
    assert {m for f, m, _ in controller if f == "egress"} == {"put", "delete", "reply"}
    # what the operator may publish: its own status, nothing else
    assert {k for f, m, k in operator if f == "ingress" and m == "put"} == {own_status}
    assert {s["id"] for s in access_rules()["subjects"]} == set(ROLES)


def test_router_config_is_one_zenoh_accepts(tmp_path) -> None:
    from afm_core.transport import TransportConfig, zenoh_config

    sd = init_secure_dir(tmp_path / "net")
    for path in (sd.router_config, *map(sd.client_config, ROLES)):
        zenoh_config(
            TransportConfig(mode="client", connect=["tls/localhost:7447"], config_file=str(path))
        )
    with pytest.raises(ValueError):
        SecureDir(sd.path).client_config("admin")


@pytest.mark.parametrize("mode", [0o777, 0o1777, 0o770], ids=lambda m: f"{m:04o}")
def test_init_refuses_a_folder_others_may_write_to(tmp_path, mode) -> None:
    """An existing folder writable by its group or by anyone (before: left 0777,
    silently) is refused before anything is written into it, and left as it was."""
    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, mode)
    with pytest.raises(ValueError, match=re.escape(f"{d} is mode {mode:04o}: others may write")):
        init_secure_dir(d)
    assert list(d.iterdir()) == [] and stat.S_IMODE(d.stat().st_mode) == mode
    os.chmod(d, 0o755)  # readable by others is fine: the secrets in it are 0600
    assert init_secure_dir(d).exists()


def test_secure_init_in_a_world_writable_folder_exits_2_in_one_line(tmp_path) -> None:
    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, 0o777)
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "secure", "init", str(d)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out.stderr
    assert len(out.stderr.splitlines()) == 1 and f"{d} is mode 0777" in out.stderr, out.stderr
    assert list(d.iterdir()) == []
