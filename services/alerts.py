"""alerts: a controller-side listener; one line per alert on stdout.

python -m services.alerts --help     (or: afm alerts --help)

On a terminal each alert is one line a person reads; piped (or with ``--json``) it is
the Alert as one JSON line (schema afm.Alert), which is what a program should parse.
Whether it is connected to anything is said on stderr when it changes.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from afm_core import messages as m
from afm_core.client import AlertClient
from afm_core.transport import TransportConfig
from services._runner import Stopper, add_transport_args, service_cli


def alert_line(a: m.Alert) -> str:
    """One alert for a person: when, which mode, onset or clear, where, how sure, which
    run (the periods and every threshold are in the JSON)."""
    when = (
        time.strftime("%H:%M:%S", time.localtime(a.t_ns / 1e9))
        + f".{a.t_ns // 1_000_000 % 1000:03d}"
    )
    what = "ON " if a.transition == "onset" else "off"
    why = "" if a.cause == "debounced" else f" ({a.cause.replace('_', ' ')})"
    sure = (
        f"p {a.probability:.2f} by {a.source}, {a.debounce_windows} windows"
        if a.cause == "debounced"
        else ""
    )
    return (
        f"{when}  mode {a.mode} {what} at {a.drive_frequency_hz / 1e3:.3f} kHz{why}"
        f"{'  ' + sure if sure else ''}  run {a.run_id}"
    )


def modes_line(msg: m.Modes) -> str:
    """A Modes message (a batch of windows) for a person: its frequencies and flags."""
    f = msg.drive_frequency_hz
    flags = []
    for mode, fl in ((2, msg.mode2), (3, msg.mode3)):
        src = fl.alert_source if fl.alert_source in fl.active else next(iter(fl.active), "")
        active = fl.active.get(src, [])
        share = sum(active) / len(active) if active else 0.0
        flags.append(f"m{mode} {100 * share:3.0f}% ({src})")
    return (
        f"modes {msg.n_windows:3d} windows {min(f) / 1e3:.3f}-{max(f) / 1e3:.3f} kHz  "
        + "  ".join(flags)
    )


def main(
    transport: TransportConfig,
    instrument: str,
    modes: bool = False,
    state: bool = False,
    count: int = 0,
    as_json: bool | None = None,
) -> int:
    stopper = Stopper()
    lock = threading.Lock()
    printed = 0
    done = threading.Event()
    as_json = not sys.stdout.isatty() if as_json is None else as_json

    def show(msg: m.Message) -> None:
        nonlocal printed
        if as_json:
            text = msg.model_dump_json()
        else:
            text = alert_line(msg) if isinstance(msg, m.Alert) else modes_line(msg)
        with lock:
            sys.stdout.write(text + "\n")
            sys.stdout.flush()
            if isinstance(msg, m.Alert):
                printed += 1
                if count and printed >= count:
                    done.set()

    where = ", ".join(transport.connect) or "peers on this network"
    with AlertClient(transport, instrument, callback=show, modes=modes) as client:
        print(f"alerts: listening for afm/{instrument}/alerts via {where}", file=sys.stderr)
        if state:
            try:
                reply = client.state(timeout=10.0)
                sweep = reply.sweep
                text = (
                    reply.model_dump_json()
                    if as_json
                    else (
                        f"instrument {instrument}: {reply.state}, run {reply.run_id or '-'}, sweep "
                        f"{sweep.start_hz / 1e3:.3f}-{sweep.stop_hz / 1e3:.3f} kHz"
                    )
                )
                with lock:
                    sys.stdout.write(text + "\n")
                    sys.stdout.flush()
            except Exception as exc:  # no instrument yet: say so, keep listening
                print(f"alerts: instrument state unavailable: {exc}", file=sys.stderr)
        linked: bool | None = None
        next_check = 0.0
        while not stopper.stopped and not done.is_set():
            now = time.monotonic()
            if now >= next_check:  # say when the link comes and goes, not every second
                next_check = now + 2.0
                up = client.connected()
                if up != linked:
                    print(
                        "alerts: connected"
                        if up
                        else f"alerts: not connected to {where}; "
                        "waiting (is the instrument running? afm up starts one)",
                        file=sys.stderr,
                        flush=True,
                    )
                    linked = up
            stopper.wait(0.1)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm alerts",
        description="Print every mode alert (onset/clear of mode 2 or 3): one readable line "
        "each on a terminal; one JSON line each (schema afm.Alert) when piped or with "
        "--json. Ctrl-C stops.",
    )
    p.add_argument("--modes", action="store_true", help="also print every Modes message")
    p.add_argument(
        "--state", action="store_true", help="first print the instrument's state (ControlReply)"
    )
    p.add_argument("--count", type=int, default=0, help="exit after this many alerts (0: never)")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument(
        "--json",
        dest="as_json",
        action="store_true",
        default=None,
        help="JSON lines (the default when piped)",
    )
    fmt.add_argument(
        "--text",
        dest="as_json",
        action="store_false",
        help="readable lines (the default on a terminal)",
    )
    add_transport_args(p)
    return p


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "alerts",
        build_parser(),
        argv,
        lambda a: None,
        lambda a, _, transport: main(transport, a.instrument, a.modes, a.state, a.count, a.as_json),
    )


if __name__ == "__main__":
    sys.exit(cli())
