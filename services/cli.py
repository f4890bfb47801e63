"""``afm``: the one command of ModeWatch. ``afm --help`` lists the subcommands.

The face of the library: argv in, a command run, one line on a mistake (exit 2). Each
service keeps its own parser; ``afm NAME ...`` hands it the rest of the line. The built-in
commands' parsers and what they run are in :mod:`services.commands`, a module a group."""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Sequence

from pydantic import ValidationError

from afm_core.about import software_version
from afm_core.config import UserError, describe
from services.commands import EPILOG, bench, mcap, model, schemas, secure, sim


class UsageError(UserError):
    """A command line its parser refuses (an unknown flag, a value not among the
    choices or refused by the flag's type): ``prog`` is the command's."""

    def __init__(self, prog: str, message: str) -> None:
        super().__init__(f"{message}; see {prog} --help")
        self.prog = prog


def _refuse(parser: argparse.ArgumentParser, message: str):
    raise UsageError(parser.prog, message)


class Parser(argparse.ArgumentParser):
    """argparse, with a refused command line said on one line (UsageError) instead of
    the usage text and then the line; ``--help`` as ever."""

    def error(self, message: str):
        _refuse(self, message)


def check_args(parser: argparse.ArgumentParser, argv: Sequence[str]) -> None:
    """Parse ``argv`` as a service's own ``parser`` will, before the service is run:
    what it refuses (afm up's ``--preset`` and ``--record-raw``, checked by its parser
    before it starts anything) is a UsageError, one line."""
    parser.error = functools.partial(_refuse, parser)
    parser.parse_args(argv)


def build_parser() -> argparse.ArgumentParser:
    """``afm``'s parser: the built-in commands, each group's added by its module, and the
    services, whose own parsers take the rest of their command line."""
    parser = Parser(
        prog="afm",
        description="ModeWatch: live recognition of modal interaction in tapping-mode AFM.",
        epilog=EPILOG,
    )
    parser.add_argument("--version", action="version", version=f"afm {software_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sim.add(sub)
    _add_services(sub)
    for commands in (model, schemas, bench, mcap, secure):
        commands.add(sub)
    return parser


#: Services runnable as ``afm NAME ...`` (each also as ``python -m services.MODULE``);
#: their own parsers take the rest of the command line.
SERVICES = {
    "up": ("services.up", "the live pipeline on one Zenoh network: fpga-sim to inference"),
    "fpga-sim": ("services.fpga_sim", "the simulated FPGA: raw chunks, truth, control"),
    "featurizer": ("services.featurizer", "ring-buffer featurizer: periods and windows"),
    "inference": ("services.inference", "QRNN inference: forecasts, mode flags, alerts"),
    "alerts": ("services.alerts", "print mode alerts, a line each (a controller's view)"),
    "hold": (
        "services.hold",
        "keep mode 2 (or 3) active while a sample is scanned: sets the drive frequency",
    ),
    "foxglove": (
        "services.foxglove",
        "serve the live instrument to the Foxglove app (WebSocket, ws://localhost:8765)",
    ),
    "record": ("services.recorder", "record afm/<instrument>/** to rotating MCAP files"),
    "router": ("services.router", "a Zenoh router for machines without zenohd (scale-out)"),
    "replay": ("services.replay", "republish an MCAP recording with its original timing"),
    "analyze": (
        "replay.analyze",
        "re-run featurizer and inference offline on a recording: flags, alerts, speed, "
        "F1/AUC against truth, agreement with the live flags",
    ),
    "report": (
        "replay.report",
        "figures of a recording as PNG and one HTML page: frequency response with flags, "
        "orbits, hidden units, alert timeline",
    ),
}


def _add_services(sub) -> None:
    for name, (_, help) in SERVICES.items():
        sub.add_parser(name, help=help, add_help=False)


def _one_line(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        return describe(exc)
    return "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def _command(args: argparse.Namespace) -> str:
    """``sim sweep`` of ``afm sim sweep ...``."""
    return " ".join(filter(None, (args.command, getattr(args, f"{args.command}_command", None))))


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command. A mistake in what it was given (UserError; a ValueError of a
    built-in command's library) is one line, ``afm COMMAND: error: ...``, exit 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in SERVICES else ""
    try:
        if command:
            import importlib

            module = importlib.import_module(SERVICES[command][0])
            check_args(module.build_parser(), argv[1:])
            return module.cli(argv[1:])
        args = build_parser().parse_args(argv)
        command = _command(args)
        try:
            return int(args.func(args) or 0)
        except UserError:
            raise
        except ValueError as exc:  # what the library refuses a caller (a step <= 0, ...)
            raise UserError(_one_line(exc)) from None
    except UserError as exc:
        prog = exc.prog if isinstance(exc, UsageError) else f"afm {command}".strip()
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("afm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
