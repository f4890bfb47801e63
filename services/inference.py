"""inference: period windows in; forecasts, mode flags and debounced alerts out (the
stage afm_core.pipeline.INFERENCE, run by services/_node.py).

python -m services.inference --help     (or: afm inference --help)
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time

import torch

from afm_core import keys
from afm_core.inference import InferenceConfig, InferenceNode
from afm_core.pipeline import INFERENCE
from afm_core.transport import Session, TransportConfig
from services._node import serve
from services._runner import (
    RejectLog,
    StatusBeat,
    Stopper,
    add_transport_args,
    service_cli,
)
from services._settings import add_settings, settings_of

log = logging.getLogger("afm.inference")
SERVICE = INFERENCE.name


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

    def stamp() -> int:  # the time outputs are stamped with, after the model's work
        if slow_ms:
            time.sleep(slow_ms / 1e3)  # fault injection: a model this much slower
        return time.time_ns()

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
        # windows through a deque that never waits: the featurizer never waits on us
        return serve(node, session, instrument, stopper, "queue", 65536, stamp, on_output=log_alert)


def log_alert(out) -> None:
    name, msg, _ = out
    if name == keys.ALERTS:
        log.info(
            "mode %d %s at %.0f Hz (%s)",
            msg.mode,
            msg.transition,
            msg.drive_frequency_hz,
            msg.cause,
        )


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
