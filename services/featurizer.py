"""featurizer: raw chunks in; per-period scalars and thinned period windows out (the
stage afm_core.pipeline.FEATURIZER, run by services/_node.py).

python -m services.featurizer --help     (or: afm featurizer --help)
"""

from __future__ import annotations

import argparse
import logging
import sys

from afm_core.features.node import FeaturizerConfig, FeaturizerNode
from afm_core.model.shipped import default_points
from afm_core.pipeline import FEATURIZER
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

log = logging.getLogger("afm.featurizer")
SERVICE = FEATURIZER.name


def main(config: FeaturizerConfig, instrument: str, transport: TransportConfig) -> int:
    stopper = Stopper()
    node = FeaturizerNode(config, on_reject=RejectLog(log, "chunk"))
    with (
        Session(transport) as session,
        StatusBeat(
            session, instrument, SERVICE, lambda: node.counters, node.state, lambda: node.run_id
        ),
    ):
        # raw through Zenoh's own channel: no Python on its receive thread (the module)
        return serve(node, session, instrument, stopper, intake="fifo", depth=16)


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
