"""The pipeline, declared once: its stages, what each reads and writes, and the command
that runs it. Everything that starts or wires the stages reads this module: ``afm up``
(services/up.py), the benchmarks, the tests' helpers and the check of
docker/compose.yaml; each node names the stage it implements (``Node.STAGE``) and a test
checks that it reads and writes what is declared here.

A port is a key name under ``afm/<instrument>/`` and the message type it carries. The
data flow::

    fpga_sim ──raw, truth, run/start, run/stop──▶ featurizer ──periods, windows──▶
    inference ──pred, modes, alerts──▶ controllers

Observers (the recorder, the Foxglove bridge) take what they are given and write no data
key; a controller (``afm hold``) reads periods and sets the drive through fpga_sim's
``drive`` queryable. Outside the data graph every stage beats on ``status/<stage>``,
and fpga_sim answers ``control`` (a Zenoh query, not a stream). Only ``raw`` may lose
data on the way: the emulated FPGA drops what it cannot hand over and says so in the
next chunk (``lossy``); every other key is delivered or its loss is counted by the consumer.

Pure data: importing this module starts nothing and loads neither torch nor the
simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

from afm_core import keys
from afm_core import messages as m


@dataclass(frozen=True)
class Port:
    """A key name under afm/<instrument>/ and the message type it carries."""

    name: str
    message: type[m.Message]
    #: the source drops what it cannot hand over in time (an FPGA's FIFO), and counts it
    lossy: bool = False


RAW = Port(keys.RAW, m.RawChunk, lossy=True)
TRUTH = Port(keys.TRUTH, m.Truth)
RUN_START = Port(keys.RUN_START, m.RunStart)
RUN_STOP = Port(keys.RUN_STOP, m.RunStop)
PERIODS = Port(keys.PERIODS, m.PeriodScalars)
WINDOWS = Port(keys.WINDOWS, m.PeriodWindows)
PRED = Port(keys.PRED, m.Forecast)
MODES = Port(keys.MODES, m.Modes)
ALERTS = Port(keys.ALERTS, m.Alert)


@dataclass(frozen=True)
class Stage:
    """One process of the pipeline: its status name, the ``afm`` command (and Python
    module) that runs it, what it reads and writes. ``hub``: on one machine it listens
    and the others connect to it (the instrument side). ``observer``: it takes every key
    it is given and writes none (it is not part of the data flow's check)."""

    name: str
    command: str
    module: str
    inputs: tuple[Port, ...]
    outputs: tuple[Port, ...]
    hub: bool = False
    observer: bool = False

    def reads(self, name: str) -> bool:
        return any(p.name == name for p in self.inputs)


FPGA_SIM = Stage(
    "fpga_sim",
    "fpga-sim",
    "services.fpga_sim",
    inputs=(),
    outputs=(RAW, TRUTH, RUN_START, RUN_STOP),
    hub=True,
)
FEATURIZER = Stage(
    "featurizer",
    "featurizer",
    "services.featurizer",
    inputs=(RAW, RUN_START),
    outputs=(PERIODS, WINDOWS),
)
INFERENCE = Stage(
    "inference",
    "inference",
    "services.inference",
    inputs=(WINDOWS, RUN_START),
    outputs=(PRED, MODES, ALERTS),
)
#: the data flow, source first (``afm up`` starts them in this order, the source held
#: back until its consumers listen: ``--wait-for``)
CHAIN: tuple[Stage, ...] = (FPGA_SIM, FEATURIZER, INFERENCE)

_EVERY = (RAW, TRUTH, RUN_START, RUN_STOP, PERIODS, WINDOWS, PRED, MODES, ALERTS)
RECORDER = Stage("recorder", "record", "services.recorder", _EVERY, (), observer=True)
FOXGLOVE = Stage(
    "foxglove",
    "foxglove",
    "services.foxglove",
    (RAW, TRUTH, RUN_START, RUN_STOP, PERIODS, MODES, ALERTS),
    (),
    observer=True,
)
OBSERVERS: tuple[Stage, ...] = (RECORDER, FOXGLOVE)
#: a closed-loop controller: reads the periods' scalars and asks fpga_sim's ``drive``
#: queryable for a drive frequency (a query, not a stream: it writes no data key)
HOLD = Stage("hold", "hold", "services.hold", (PERIODS, RUN_START), ())
CONTROLLERS: tuple[Stage, ...] = (HOLD,)
STAGES: tuple[Stage, ...] = (*CHAIN, *OBSERVERS, *CONTROLLERS)
BY_NAME = {s.name: s for s in STAGES}


def producer(name: str, stages: tuple[Stage, ...] = STAGES) -> Stage | None:
    """The stage that writes key name ``name`` (None: no stage does)."""
    found = [s for s in stages if any(p.name == name for p in s.outputs)]
    return found[0] if len(found) == 1 else None


def problems(stages: tuple[Stage, ...] = STAGES) -> list[str]:
    """What is wrong with a set of stages, in words (empty: nothing): an input no stage
    writes, a key two stages write or that carries two message types, a port whose
    message type is not the one ``keys.SCHEMAS`` names for its key, a stage name twice."""
    out = []
    names = [s.name for s in stages]
    out += [f"stage {n!r} declared twice" for n in sorted({n for n in names if names.count(n) > 1})]
    writers: dict[str, list[str]] = {}
    types: dict[str, set[type]] = {}
    for s in stages:
        for p in s.outputs:
            writers.setdefault(p.name, []).append(s.name)
        for p in (*s.inputs, *s.outputs):
            types.setdefault(p.name, set()).add(p.message)
            schema = keys.SCHEMAS.get(p.name)
            if schema is not None and schema != p.message.SCHEMA:
                out.append(f"{s.name}: {p.name} carries {p.message.SCHEMA}, keys says {schema}")
    for name, who in sorted(writers.items()):
        if len(who) > 1:
            out.append(f"{name} is written by {', '.join(who)}")
    for name, ts in sorted(types.items()):
        if len(ts) > 1:
            out.append(f"{name} carries {sorted(t.SCHEMA for t in ts)}")
    for s in stages:
        for p in s.inputs:
            if p.name not in writers:
                out.append(f"{s.name} reads {p.name}, which no stage writes")
    return out
