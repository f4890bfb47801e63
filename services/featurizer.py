"""featurizer: raw chunks in; per-period scalars and thinned period windows out.

python -m services.featurizer --help     (or: afm featurizer --help)
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from afm_core import keys
from afm_core import messages as m
from afm_core.features.node import FeaturizerConfig, FeaturizerNode
from afm_core.model.shipped import default_points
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

log = logging.getLogger("afm.featurizer")
SERVICE = "featurizer"


def serve(
    node: FeaturizerNode, session: Session, instrument: str, stopper: Stopper, inbox_size: int = 16
) -> int:
    pubs = {
        name: session.publisher(keys.key(instrument, name)) for name in (keys.PERIODS, keys.WINDOWS)
    }
    session.subscribe(
        keys.key(instrument, keys.RUN_START), lambda key, payload: announce(node, payload)
    )
    inbox = session.inbox(keys.key(instrument, keys.RAW), maxsize=inbox_size)
    resume = ResumeFile(instrument, SERVICE)
    node.resumed = resume.load()
    while not stopper.stopped:
        item = inbox.get(timeout=0.2)
        node.counters["raw_via_shm"] = inbox.via_shm
        resume.save(node.position())
        if item is None:
            continue
        t0 = time.perf_counter()
        outputs = node.process_payload(item[1], time.time_ns())
        t1 = time.perf_counter()
        for name, msg, arrays in outputs:
            pubs[name].put(m.encode(msg, arrays))
        node.counters["process_us"] += int(1e6 * (t1 - t0))
        node.counters["publish_us"] += int(1e6 * (time.perf_counter() - t1))
    resume.save(node.position(), force=True)
    return 0


def announce(node: FeaturizerNode, payload: bytes) -> None:
    """Zenoh's thread: a run/start heard (its chunks are followed at once)."""
    if not node.runs.announce_payload(payload):
        node.counters["rejected_run_start"] += 1


def main(config: FeaturizerConfig, instrument: str, transport: TransportConfig) -> int:
    stopper = Stopper()
    node = FeaturizerNode(config, on_reject=RejectLog(log, "chunk"))
    with (
        Session(transport) as session,
        StatusBeat(
            session,
            instrument,
            SERVICE,
            lambda: node.counters,
            lambda: "running",
            lambda: node.run_id,
        ),
    ):
        return serve(node, session, instrument, stopper)


#: flags whose field name reads badly on a command line
FLAGS = {"points_per_period": "--points", "n_bins": "--bins"}


def own_defaults() -> dict[str, int]:
    """The service's defaults over the model's: the points the shipped model reads."""
    return {"points_per_period": default_points()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afm featurizer",
        description="Ring-buffer featurizer: cuts the raw stream into oscillation periods at "
        "drive phase 0 (hysteresis zero crossings when chunks carry no phase), publishes "
        "every period's scalars and every k-th period's u and u-dot window.",
    )
    add_settings(p, FeaturizerConfig, SERVICE, flags=FLAGS, defaults=own_defaults())
    add_transport_args(p)
    return p


def cli(argv: list[str] | None = None) -> int:
    return service_cli(
        "featurizer",
        build_parser(),
        argv,
        lambda a: settings_of(a, FeaturizerConfig, SERVICE, defaults=own_defaults()),
        lambda a, config, transport: main(config, a.instrument, transport),
    )


if __name__ == "__main__":
    sys.exit(cli())
