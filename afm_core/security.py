"""A secured ModeWatch network: TLS, user/password identities and access control, all
Zenoh's own mechanisms, written as Zenoh config files.

    afm secure init DIR        (or: afm up --secure DIR, which makes DIR when it is missing)

``init_secure_dir`` writes into DIR:

| file | what |
|---|---|
| ca.pem, ca-key.pem | a certificate authority made for this network (keep the key offline) |
| router.pem, router-key.pem | the router's TLS certificate, signed by the CA, for ``hosts`` |
| users.txt | ``user:password`` lines, read by the router only |
| router.json5 | the router: TLS listener, the users, the access-control rules |
| instrument.json5 | what every instrument service joins with (user ``instrument``) |
| controller.json5 | what a controller joins with (user ``controller``) |
| operator.json5 | what a closed-loop controller (``afm hold``) joins with (user ``operator``) |

Every file that holds a secret is mode 0600; DIR, when it is made, 0700. An existing DIR
that others may write to (group or world writable, /tmp's 1777 too) is refused: they
could swap ca.pem or a client file for their own, and a chmod now would not undo what
they may already have put there. Sessions join the router as clients on
``tls/HOST:PORT`` with one of the three client files (``-m client -e tls/... -c FILE``).

The rules (``access_rules``), default deny:
- ``instrument`` may do everything on ``afm/**``: publish, subscribe, query, answer;
- ``controller`` may subscribe to ``afm/*/alerts`` and ``afm/*/status/**`` and receive
  them, and ask ``afm/*/state`` (read only), nothing else: it cannot publish raw data,
  periods or windows, cannot query the instrument's ``control`` queryable (its
  commands), and cannot declare a queryable of its own;
- ``operator`` may do what ``controller`` may, and also subscribe to ``afm/*/modes`` and
  ``afm/*/periods`` and receive them, ask ``afm/*/drive`` (the drive frequency), and
  publish its own status (``afm/*/status/hold``: fpga_sim waits for it before a run);
  it cannot query ``control`` or publish anything else. ``controller`` cannot ask
  ``drive``;
- any other session matches no subject and gets nothing.

Certificates are made with ``cryptography`` (the reference Python binding of OpenSSL's
primitives) rather than by shelling out to an ``openssl`` binary that slim images lack.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

from afm_core import keys
from afm_core.pipeline import HOLD

ROLES = ("instrument", "controller", "operator")
#: every message kind Zenoh's access control filters
ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
#: the files' names (the table above), spelled once
CA, CA_KEY, ROUTER_CERT, ROUTER_KEY, USERS = (
    "ca.pem",
    "ca-key.pem",
    "router.pem",
    "router-key.pem",
    "users.txt",
)
CERT_DAYS = 825  # the longest server-certificate lifetime common TLS clients accept


@dataclass(frozen=True)
class SecureDir:
    """The files of one secured network (see the module docstring)."""

    path: Path

    @property
    def ca(self) -> Path:
        return self.path / CA

    @property
    def router_config(self) -> Path:
        return self.path / "router.json5"

    def client_config(self, role: str) -> Path:
        if role not in ROLES:
            raise ValueError(f"role {role!r} is not one of {ROLES}")
        return self.path / f"{role}.json5"

    def files(self) -> tuple[Path, ...]:
        """The files a network needs: the CA, the users, the router's and every client's."""
        return (self.ca, self.path / USERS, self.router_config, *map(self.client_config, ROLES))

    def missing(self) -> list[str]:
        """The names of ``files()`` not there (a network made before a role was added
        lacks that role's client file)."""
        return [p.name for p in self.files() if not p.is_file()]

    def exists(self) -> bool:
        return not self.missing()


def access_rules() -> dict:
    """The ``access_control`` section of the router's config (see the module docstring)."""
    prefix = keys.PREFIX
    read = [f"{prefix}/*/{keys.ALERTS}", f"{prefix}/*/{keys.STATUS}/**"]
    state = [f"{prefix}/*/{keys.STATE}"]
    hold_read = [f"{prefix}/*/{keys.MODES}", f"{prefix}/*/{keys.PERIODS}"]
    drive = [f"{prefix}/*/{keys.DRIVE}"]
    # afm hold beats on its own status key (fpga_sim waits for it before a run, afm up
    # shows it); nothing else an operator publishes goes anywhere
    hold_status = [f"{prefix}/*/{keys.STATUS}/{HOLD.name}"]
    status_subscriptions = [f"{prefix}/*/{keys.STATUS}/*", f"{prefix}/*/{keys.STATUS}/**"]
    controller_rules = [
        "controller-subscribe",
        "controller-receive",
        "controller-ask-state",
        "controller-state-reply",
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "instrument-all",
                "messages": ALL_MESSAGES,
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": [f"{prefix}/**"],
            },
            {  # the controller declares its subscriptions (in) and receives samples (out)
                "id": "controller-subscribe",
                "messages": ["declare_subscriber"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": read,
            },
            {
                "id": "controller-receive",
                "messages": ["put", "delete"],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": read,
            },
            {  # the read-only state queryable: its query in, the reply out
                "id": "controller-ask-state",
                "messages": ["query"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": state,
            },
            {
                "id": "controller-state-reply",
                "messages": ["reply"],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": state,
            },
            {  # the operator (afm hold) also reads modes and periods
                "id": "operator-subscribe",
                "messages": ["declare_subscriber"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": hold_read,
            },
            {
                "id": "operator-receive",
                "messages": ["put", "delete"],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": hold_read,
            },
            {  # and sets the drive: its query in, the reply out
                "id": "operator-ask-drive",
                "messages": ["query"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": drive,
            },
            {
                "id": "operator-drive-reply",
                "messages": ["reply"],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": drive,
            },
            {  # and beats on its own status key: its puts in, and (so that its session
                # sends them) the subscribers' declarations of that key out
                "id": "operator-status",
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": hold_status,
            },
            {  # (fpga_sim and afm up subscribe to status/* and status/**: declarations,
                # no data)
                "id": "operator-status-interest",
                "messages": ["declare_subscriber"],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": [*hold_status, *status_subscriptions],
            },
        ],
        "subjects": [
            {"id": "instrument", "usernames": ["instrument"]},
            {"id": "controller", "usernames": ["controller"]},
            {"id": "operator", "usernames": ["operator"]},
        ],
        "policies": [
            {"id": "instrument", "rules": ["instrument-all"], "subjects": ["instrument"]},
            {"id": "controller", "rules": controller_rules, "subjects": ["controller"]},
            {
                "id": "operator",
                "rules": [
                    *controller_rules,
                    "operator-subscribe",
                    "operator-receive",
                    "operator-ask-drive",
                    "operator-drive-reply",
                    "operator-status",
                    "operator-status-interest",
                ],
                "subjects": ["operator"],
            },
        ],
    }


def check_private(folder: Path) -> None:
    """ValueError, naming ``folder`` and its mode, where it exists and its group or
    others may write to it; nothing where it does not exist yet (it is made 0700)."""
    try:
        mode = stat.S_IMODE(folder.stat().st_mode)
    except FileNotFoundError:
        return
    if mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise ValueError(
            f"{folder} is mode {mode:04o}: others may write to it and replace the network's "
            f"certificates and keys; give a folder of your own (chmod 700 {folder}) or a new one"
        )


def _write(path: Path, text: str | bytes, secret: bool = False) -> None:
    data = text.encode() if isinstance(text, str) else text
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if secret else 0o644)  # O_CREAT's mode is ignored for an old file


def _json(obj: dict) -> str:
    return json.dumps(obj, indent=2) + "\n"  # JSON is JSON5


def _certificates(d: Path, hosts: tuple[str, ...]) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = dt.datetime.now(dt.UTC)

    def name(cn: str) -> x509.Name:
        return x509.Name(
            [
                x509.NameAttribute(NameOID.ORGANIZATION_NAME, "ModeWatch network"),
                x509.NameAttribute(NameOID.COMMON_NAME, cn),
            ]
        )

    def pem_key(k) -> bytes:
        return k.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(name("ModeWatch CA"))
        .issuer_name(name("ModeWatch CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=3650))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )

    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name("ModeWatch router"))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=CERT_DAYS))
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
        )
        .sign(ca_key, hashes.SHA256())
    )
    pem = serialization.Encoding.PEM
    _write(d / CA, ca.public_bytes(pem))
    _write(d / CA_KEY, pem_key(ca_key), secret=True)
    _write(d / ROUTER_CERT, cert.public_bytes(pem))
    _write(d / ROUTER_KEY, pem_key(key), secret=True)


def init_secure_dir(
    path: str | Path,
    hosts: tuple[str, ...] = DEFAULT_HOSTS,
    force: bool = False,
    seen_at: str | None = None,
) -> SecureDir:
    """Make a secured network's CA, router certificate (valid for ``hosts``), passwords
    and config files in ``path``. Refuses (FileExistsError) to overwrite one that exists
    unless ``force``: new passwords would lock out every machine configured with the old;
    one that holds part of a network (an older one, without a later role's file) too.
    ``seen_at``: the folder as the config files' readers will see it (a container's
    mount point, e.g. /secure); default: ``path`` itself, absolute. Refuses
    (ValueError) a folder others may write to (see the module docstring)."""
    sd = SecureDir(Path(path))
    missing = sd.missing()
    if len(missing) < len(sd.files()) and not force:  # a part too: its passwords are in use
        if not missing:
            raise FileExistsError(f"{sd.path} already holds a secured network (force to remake it)")
        raise FileExistsError(
            f"{sd.path} holds part of a secured network, without {', '.join(missing)} (made "
            "before those were?); force to remake it, with new passwords for every identity"
        )
    if not hosts:
        raise ValueError("the router certificate needs at least one host name or address")
    check_private(sd.path)
    if not sd.path.exists():  # a folder given that exists keeps its mode (the files are 0600)
        sd.path.mkdir(parents=True, mode=0o700)
        os.chmod(sd.path, 0o700)  # mkdir's mode passes through the umask
    d = sd.path.resolve()
    seen = Path(seen_at) if seen_at else d
    _certificates(d, tuple(hosts))
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    _write(d / USERS, "".join(f"{u}:{p}\n" for u, p in passwords.items()), secret=True)
    tls = {"root_ca_certificate": str(seen / CA)}
    router = {
        "mode": "router",
        "transport": {
            "link": {
                "tls": {
                    **tls,
                    "listen_certificate": str(seen / ROUTER_CERT),
                    "listen_private_key": str(seen / ROUTER_KEY),
                }
            },
            "auth": {"usrpwd": {"dictionary_file": str(seen / USERS)}},
        },
        "access_control": access_rules(),
    }
    _write(sd.router_config, _json(router), secret=True)
    for role, password in passwords.items():
        client = {
            "transport": {
                "link": {"tls": {**tls, "verify_name_on_connect": True}},
                "auth": {"usrpwd": {"user": role, "password": password}},
            }
        }
        _write(sd.client_config(role), _json(client), secret=True)
    return sd
