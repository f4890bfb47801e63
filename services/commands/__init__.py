"""The built-in commands of ``afm``, a module a group (sim, model: train and eval,
schemas, bench, mcap: inspect and mcap recover, secure), each with ``add(sub)`` that puts
its parsers on the top-level subparsers, beside the functions they run. Shared here: the
epilog, a group of subcommands, JSON on stdout."""

from __future__ import annotations

import json

from afm_core.tidy import tidy

EPILOG = "Run 'afm COMMAND --help' for a command's options."


def print_json(x, indent: int = 2) -> None:
    print(json.dumps(tidy(x), indent=indent))


def group(sub, name: str, help: str):
    """A command that only holds subcommands (``afm sim ...``); returns their subparsers."""
    parser = sub.add_parser(name, help=help, description=help, epilog=EPILOG)
    return parser.add_subparsers(dest=f"{name}_command", metavar="SUBCOMMAND", required=True)
