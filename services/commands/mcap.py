"""``afm inspect`` and ``afm mcap recover``: a recording's summary, and a crashed one
salvaged, each parser beside what it runs."""

from __future__ import annotations

import argparse
import json

from afm_core.config import input_file
from services.commands import group, print_json


def add(sub) -> None:
    """``afm inspect`` and ``afm mcap``, on the top-level subparsers ``sub``."""
    _add_inspect(sub)
    _add_recover(group(sub, "mcap", "MCAP file tools"))


def _add_inspect(sub) -> None:
    """``afm inspect``."""
    ins = sub.add_parser(
        "inspect",
        help="an MCAP recording's topics, counts, rates, duration, sequence gaps, metadata",
        description="Reads every record (a crashed file up to its tear) and prints JSON.",
    )
    ins.add_argument("file", help="a .mcap file")
    ins.set_defaults(func=_cmd_inspect)


def _cmd_inspect(args: argparse.Namespace) -> int:
    from replay.mcap_io import summarize

    input_file(args.file, "an MCAP recording", ".mcap")
    print_json(summarize(args.file))
    return 0


def _add_recover(mcap_sub) -> None:
    """``afm mcap recover``."""
    rc = mcap_sub.add_parser(
        "recover",
        help="salvage every complete record of a crashed recording into a valid file",
        description="Copies every message of every complete chunk of FILE (no footer, a torn "
        "last chunk) with its topic, schema, times and bytes into a finished MCAP file.",
    )
    rc.add_argument("file", help="the damaged .mcap")
    rc.add_argument("-o", "--out", help="output (default: FILE.recovered.mcap)")
    rc.set_defaults(func=_cmd_mcap_recover)


def _cmd_mcap_recover(args: argparse.Namespace) -> int:
    import dataclasses

    from replay.mcap_io import recover

    input_file(args.file, "an MCAP recording", ".mcap")
    out = args.out or args.file.removesuffix(".mcap") + ".recovered.mcap"
    print(json.dumps({"out": out, **dataclasses.asdict(recover(args.file, out))}, indent=2))
    return 0
