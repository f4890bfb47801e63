"""hold: a closed-loop controller that keeps mode 2 (or 3) active while fpga_sim scans a
sample (the node afm_core.hold.HoldNode, the stage afm_core.pipeline.HOLD).

It uses only the public controller API: it subscribes to ``periods`` (and run/start),
asks ``drive`` for a frequency (a query: answered at once, in force from the next
chunk) and beats on ``status/hold`` with what it is doing (state, counters, gauges:
drive frequency, the measured harmonic ratio, the frequencies it held at). On a secured
network it joins as ``operator`` (the identity that may set the drive).

    python -m services.hold --help     (or: afm hold --help)
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time

from afm_core import keys
from afm_core import messages as m
from afm_core.hold import HoldConfig, HoldNode
from afm_core.pipeline import HOLD
from afm_core.transport import QueryError, Session, TransportConfig
from services._node import Receiver
from services._runner import (
    RejectLog,
    StatusBeat,
    Stopper,
    add_transport_args,
    service_cli,
)
from services._settings import add_settings, settings_of

log = logging.getLogger("afm.hold")
SERVICE = HOLD.name
#: the longest a drive query waits for its answer (fpga_sim answers within a chunk)
QUERY_S = 3.0


def ask_drive(session: Session, instrument: str, hz: float) -> m.DriveReply | None:
    """One drive query (nan: a read); None when nothing answered in time (Zenoh's
    timeout included), or the answer was not a DriveReply."""
    payload = b"" if math.isnan(hz) else m.DriveRequest(drive_hz=hz).model_dump_json().encode()
    try:
        replies = session.query(keys.key(instrument, keys.DRIVE), payload, timeout=QUERY_S)
    except QueryError as exc:  # a timeout, or the queryable's error: asked again
        log.debug("drive query: %s", exc)
        return None
    for raw in replies:
        try:
            return m.DriveReply.model_validate_json(raw)
        except ValueError:
            log.warning("a drive reply that is not one: %r", bytes(raw[:80]))
    return None


def serve(node: HoldNode, session: Session, instrument: str, stopper: Stopper) -> int:
    """Periods in; drive queries out as the node asks; a log line at each change of what
    it does."""
    rx = Receiver(4096)
    session.subscribe(
        keys.key(instrument, keys.RUN_START), lambda key, payload: node.announce(payload)
    )
    session.subscribe(keys.key(instrument, keys.PERIODS), rx.on_sample)
    c = node.counters
    doing = node.doing
    retry_at = 0.0
    last = None
    waiting = False
    while not stopper.stopped:
        rx.event.wait(0.05)
        t0 = time.perf_counter()
        for key, payload, t_ns in rx.drain():
            node.process(keys.name_of(key)[1], payload, t_ns)
        c["process_us"] += int(1e6 * (time.perf_counter() - t0))
        c["receiver_overflow"] = rx.overflow
        if time.monotonic() < retry_at:
            continue
        hz = node.take_request()
        if hz is not None:
            t0 = time.perf_counter()
            reply = ask_drive(session, instrument, hz)
            c["query_us"] += int(1e6 * (time.perf_counter() - t0))
            node.answered(reply)
            if reply is None or not reply.ok:
                why = "no answer" if reply is None else reply.error
                if not waiting:  # once, until the drive answers (fpga_sim may be starting)
                    log.warning("drive %s: %s (asking again every second)", _hz(hz), why)
                waiting = True
                retry_at = time.monotonic() + 1.0
            elif waiting:
                waiting = False
                log.info("the drive answers: %.3f kHz", reply.drive_hz / 1e3)
        if node.last is not last and node.last is not None:
            last = node.last
            log.debug("measured %.3f kHz: r %.4g, amplitude %.3f nm, p %.2f (%s)",
                      last.drive_hz / 1e3, last.ratio, last.amplitude_nm, last.probability,
                      node.doing)  # fmt: skip
        if node.doing != doing:
            doing = node.doing
            log.info("%s", node.state())
    return 0


def _hz(hz: float) -> str:
    return "read" if math.isnan(hz) else f"{hz / 1e3:.3f} kHz"


def main(config: HoldConfig, instrument: str, transport: TransportConfig) -> int:
    stopper = Stopper()
    node = HoldNode(config, on_reject=RejectLog(log, "periods"))
    with (
        Session(transport) as session,
        StatusBeat(
            session,
            instrument,
            SERVICE,
            lambda: node.counters,
            node.state,
            lambda: node.run_id,
            gauges=node.gauges,
        ),
    ):
        return serve(node, session, instrument, stopper)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm hold",
        description="Keep mode 2 (or 3) active while fpga_sim scans a sample (fpga-sim "
        "--scan): climbs the drive frequency from below the hysteresis to where the mode's "
        "harmonic over the fundamental peaks on the tapping branch, holds it there, and "
        "re-acquires when the material under the tip changes. Reads periods, sets "
        "afm/<instrument>/drive, reports on status/hold. Secured: join with "
        "-z client -e tls/HOST:PORT -c DIR/operator.json5 (-z/--zenoh-mode: --mode here "
        "is the cantilever's).",
    )
    add_settings(p, HoldConfig, SERVICE)
    add_transport_args(p, mode_flags=("-z", "--zenoh-mode"))
    return p


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "hold",
        build_parser(),
        argv,
        lambda a: settings_of(a, HoldConfig, SERVICE),
        lambda a, config, transport: main(config, a.instrument, transport),
    )


if __name__ == "__main__":
    sys.exit(cli())
