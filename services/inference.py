"""inference: period windows in; forecasts, mode flags and debounced alerts out.

python -m services.inference --help     (or: afm inference --help)
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from collections import deque

import torch

from afm_core import keys
from afm_core import messages as m
from afm_core.inference import InferenceConfig, InferenceNode
from afm_core.transport import Session, TransportConfig
from services._resume import ResumeFile
from services._runner import (
    RejectLog,
    StatusBeat,
    Stopper,
    add_transport_args,
    service_cli,
)
from services._settings import add_settings, settings_of

log = logging.getLogger("afm.inference")
SERVICE = "inference"


class Receiver:
    """Windows payloads as they arrive, taken from Zenoh's thread at once into a deque
    (so the featurizer never waits on us: overload is the node's queue to handle, by
    dropping its oldest windows), and a wake-up for the loop."""

    def __init__(self, cap: int = 65536) -> None:
        self._q: deque[tuple[bytes, int]] = deque()
        self._cap = cap
        self.overflow = 0
        self.event = threading.Event()

    def on_sample(self, key: str, payload: bytes) -> None:
        if len(self._q) >= self._cap:  # far beyond the node's queue: the oldest go
            self._q.popleft()
            self.overflow += 1
        self._q.append((payload, time.time_ns()))
        self.event.set()

    def drain(self) -> list[tuple[bytes, int]]:
        self.event.clear()
        out = []
        while self._q:
            out.append(self._q.popleft())
        return out


def serve(
    node: InferenceNode,
    session: Session,
    instrument: str,
    stopper: Stopper,
    slow_ms: float = 0.0,
) -> int:
    pubs = {
        name: session.publisher(keys.key(instrument, name))
        for name in (keys.PRED, keys.MODES, keys.ALERTS)
    }
    rx = Receiver()
    resume = ResumeFile(instrument, SERVICE)
    node.resumed = resume.load()

    def announce(key: str, payload: bytes) -> None:  # Zenoh's thread: a run/start heard
        if not node.runs.announce_payload(payload):
            node.counters["rejected_run_start"] += 1

    session.subscribe(keys.key(instrument, keys.RUN_START), announce)
    session.subscribe(keys.key(instrument, keys.WINDOWS), rx.on_sample)

    def publish(outputs) -> None:
        for name, msg, arrays in outputs:
            pubs[name].put(m.encode(msg, arrays or None))
            if name == keys.ALERTS:
                log.info(
                    "mode %d %s at %.0f Hz (%s)",
                    msg.mode,
                    msg.transition,
                    msg.drive_frequency_hz,
                    msg.cause,
                )

    while not stopper.stopped:
        wait = node.wait_s(time.time_ns())
        rx.event.wait(0.2 if wait is None else min(wait, 0.2))
        for payload, t_ns in rx.drain():
            publish(node.ingest(payload, t_ns))
        node.counters["receiver_overflow"] = rx.overflow
        resume.save(node.position())
        if node.due(time.time_ns()):
            t0 = time.perf_counter()
            batch = node.analyse()
            if slow_ms:
                time.sleep(slow_ms / 1e3)  # fault injection: a model this much slower
            t1 = time.perf_counter()
            if batch is not None:
                publish(node.emit(batch, time.time_ns()))
            node.counters["model_us"] += int(1e6 * (t1 - t0))
            node.counters["publish_us"] += int(1e6 * (time.perf_counter() - t1))
    publish(node.close(time.time_ns()))
    resume.save(node.position(), force=True)
    return 0


def state(node: InferenceNode) -> str:
    """What status says. Windows the model cannot read are the network's input, never
    this service's configuration: they are refused and counted (``rejected_model_mismatch``)
    and the service waits for windows it can read; status says why nothing is analysed."""
    if node.mismatch and not node.counters["windows_analysed"]:
        return f"waiting: every windows message refused ({node.mismatch})"
    return "running"


def main(
    config: InferenceConfig,
    instrument: str,
    transport: TransportConfig,
    slow_ms: float = 0.0,
    threads: int = 1,
    nice: int = 0,
) -> int:
    stopper = Stopper()
    torch.set_num_threads(threads)
    if nice:
        os.nice(nice)
    try:
        node = InferenceNode(config, on_reject=RejectLog(log, "windows"))
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"inference: error: cannot use the model: {exc}", file=sys.stderr)
        return 2
    log.info("model ready: %s", node.describe())
    with (
        Session(transport) as session,
        StatusBeat(
            session,
            instrument,
            SERVICE,
            lambda: node.counters,
            lambda: state(node),
            lambda: node.run_id,
            gauges=node.gauges,
        ),
    ):
        return serve(node, session, instrument, stopper, slow_ms)


#: flags whose field name reads badly on a command line
FLAGS = {
    "model_path": "--model",
    "debounce.windows": "--debounce",
    "debounce.threshold_on": "--threshold-on",
    "debounce.threshold_off": "--threshold-off",
    "debounce.hysteresis": "--hysteresis",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm inference",
        description="QRNN inference on the featurizer's windows: per micro-batch the mode 2 "
        "and 3 flags of every window (Modes), the forecast of the next period (Forecast) "
        "and debounced onset/clear alerts (Alert). An alert source (--source-mode2/3) is a "
        "flag source of the model (qrnn, qrnn_mean, qrnn_unit, harmonic, ptp) or both "
        "(qrnn and harmonic agree); by default the model's choice.",
    )
    add_settings(p, InferenceConfig, SERVICE, flags=FLAGS)
    g = p.add_argument_group("the process")
    g.add_argument(
        "--slow-ms",
        type=float,
        default=0.0,
        help="fault injection: sleep this long per batch (overload tests)",
    )
    g.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    g.add_argument(
        "--nice",
        type=int,
        default=0,
        help="scheduling niceness added at start, so that analysis yields the cores to "
        "acquisition (fpga_sim, featurizer), which cannot wait (default: %(default)s; 10 "
        "starved inference on two loaded cores: it could not stop within 15 s)",
    )
    add_transport_args(p)
    return p


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "inference",
        build_parser(),
        argv,
        lambda a: settings_of(a, InferenceConfig, SERVICE),
        lambda a, config, transport: main(
            config, a.instrument, transport, a.slow_ms, a.threads, a.nice
        ),
    )


if __name__ == "__main__":
    sys.exit(cli())
