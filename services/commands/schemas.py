"""``afm schemas``: the JSON Schema of every message, regenerated from the message
models."""

from __future__ import annotations

import argparse


def add(sub) -> None:
    """``afm schemas``, on the top-level subparsers ``sub``."""
    sc = sub.add_parser(
        "schemas",
        help="write the JSON Schema of every message (afm_core/schemas/ by default)",
        description="Regenerate the committed JSON Schemas from the message models.",
    )
    sc.add_argument("--write", metavar="DIR", help="write them here instead")
    sc.set_defaults(func=_cmd_schemas)


def _cmd_schemas(args: argparse.Namespace) -> int:
    from afm_core.messages import SCHEMA_DIR, write_schemas

    for path in write_schemas(args.write or SCHEMA_DIR):
        print(path)
    return 0
