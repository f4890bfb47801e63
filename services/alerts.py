"""alerts: a controller-side listener; one JSON line per alert on stdout.

python -m services.alerts --help     (or: afm alerts --help)
"""

from __future__ import annotations

import argparse
import sys
import threading

from afm_core import messages as m
from afm_core.client import AlertClient
from afm_core.transport import TransportConfig
from services._runner import Stopper, add_transport_args, service_cli


def main(
    transport: TransportConfig,
    instrument: str,
    modes: bool = False,
    state: bool = False,
    count: int = 0,
) -> int:
    stopper = Stopper()
    lock = threading.Lock()
    printed = 0
    done = threading.Event()

    def show(msg: m.Message) -> None:
        nonlocal printed
        with lock:
            sys.stdout.write(msg.model_dump_json() + "\n")
            sys.stdout.flush()
            if isinstance(msg, m.Alert):
                printed += 1
                if count and printed >= count:
                    done.set()

    with AlertClient(transport, instrument, callback=show, modes=modes) as client:
        if state:
            try:
                show_state = client.state(timeout=5.0)
                sys.stdout.write(show_state.model_dump_json() + "\n")
                sys.stdout.flush()
            except Exception as exc:  # no instrument yet: say so, keep listening
                print(f"alerts: instrument state unavailable: {exc}", file=sys.stderr)
        while not stopper.stopped and not done.is_set():
            stopper.wait(0.1)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm alerts",
        description="Print every mode alert (onset/clear of mode 2 or 3) as one JSON line "
        "(schema afm.Alert); Ctrl-C stops.",
    )
    p.add_argument("--modes", action="store_true", help="also print every Modes message")
    p.add_argument(
        "--state", action="store_true", help="first print the instrument's state (ControlReply)"
    )
    p.add_argument("--count", type=int, default=0, help="exit after this many alerts (0: never)")
    add_transport_args(p)
    return p


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "alerts",
        build_parser(),
        argv,
        lambda a: None,
        lambda a, _, transport: main(transport, a.instrument, a.modes, a.state, a.count),
    )


if __name__ == "__main__":
    sys.exit(cli())
