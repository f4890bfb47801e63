"""``afm secure init``: a secured network's CA, certificates, passwords and Zenoh config
files, the parser beside what it runs."""

from __future__ import annotations

import sys

from services.commands import group


def add(sub) -> None:
    """``afm secure`` and its subcommands, on the top-level subparsers ``sub``."""
    _add_init(group(sub, "secure", "a secured network: TLS, users and access rules"))


def _add_init(sec_sub) -> None:
    """``afm secure init``."""
    si = sec_sub.add_parser(
        "init",
        help="make a CA, the router's TLS certificate, passwords and Zenoh config files",
        description="Writes into DIR: ca.pem, router.pem (+ keys), users.txt, router.json5 "
        "(TLS listener, users, access rules: 'instrument' may do everything on afm/**, "
        "'controller' may only subscribe to alerts and status and ask the read-only "
        "state, 'operator' (afm hold) that and also modes, periods and the drive queryable, "
        "anyone else gets nothing), "
        "instrument.json5, controller.json5 and operator.json5 for the clients. Secrets are "
        "mode 0600.",
        epilog="Then: afm router -l tls/0.0.0.0:7447 -c DIR/router.json5 on the router host; "
        "every service with -m client -e tls/HOST:7447 -c DIR/instrument.json5; a controller "
        "with -c DIR/controller.json5, afm hold with -c DIR/operator.json5. Or all on one "
        "machine: afm up --secure DIR.",
    )
    si.add_argument("dir", help="folder to write (made if missing)")
    si.add_argument(
        "--host",
        action="append",
        default=None,
        metavar="NAME",
        help="a name or address the router is reached by, repeatable; clients verify it "
        "(default: localhost and 127.0.0.1)",
    )
    si.add_argument(
        "--seen-at",
        metavar="PATH",
        help="the folder as the config files' readers see it, e.g. /secure where "
        "docker/compose.secure.yaml mounts it (default: DIR, absolute)",
    )
    si.add_argument("--force", action="store_true", help="remake an existing one (new passwords)")
    si.set_defaults(func=_cmd_secure_init)


def _cmd_secure_init(args) -> int:
    from afm_core.security import DEFAULT_HOSTS, ROLES, init_secure_dir

    try:
        hosts = tuple(args.host or DEFAULT_HOSTS)
        sd = init_secure_dir(args.dir, hosts, force=args.force, seen_at=args.seen_at)
    except FileExistsError as exc:
        print(f"afm secure init: error: {exc}", file=sys.stderr)
        return 1
    clients = ", ".join(sd.client_config(r).name for r in ROLES)
    print(f"wrote {sd.path}: router {sd.router_config.name}, clients {clients}, CA ca.pem")
    return 0
